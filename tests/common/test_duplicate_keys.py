"""A key given twice in one JSON object is refused, naming the key, wherever it sits."""

from __future__ import annotations

import json
import re

import pytest
from pydantic import BaseModel, ValidationError

from proto import Limits
from services.common import http
from services.common.http import reject_duplicate_keys, validate_body


def _refused(body: bytes) -> str:
    with pytest.raises(ValidationError) as info:
        reject_duplicate_keys(body, "Thing")
    (error,) = info.value.errors()
    assert error["type"] == "duplicate_key"
    return error["loc"][0]


def test_a_repeated_key_is_named_at_any_depth() -> None:
    assert _refused(b'{"a": 1, "a": 2}') == "a"
    assert _refused(b'{"ego": {"x": 1, "y": 2, "x": 3}, "z": 0}') == "x"
    assert _refused(b'{"agents": [{"id": "a"}, {"id": "b", "speed": 1, "speed": 1}]}') == "speed"
    assert _refused(b'{"\\u0061": 1, "a": 2}') == "a"  # one key, however spelled
    assert _refused(b'{"a": 1, "\\u0061": 2}') == "a"


def test_a_key_that_reads_like_the_parsers_message_is_named_whole() -> None:
    key = 'x" at line 1 column 2'
    body = json.dumps({"k": 0}).replace('"k"', f'{json.dumps(key)}: 1, {json.dumps(key)}')
    assert _refused(body.encode()) == key
    assert _refused(b'{"line\\nbreak": 1, "line\\nbreak": 2}') == "line\nbreak"


def test_the_first_repeat_in_parse_order_is_named() -> None:
    # objects close innermost first: the inner object's repeat is met before the outer one's
    assert _refused(b'{"k": 1, "inner": {"j": 1, "j": 2}, "k": 2}') == "j"
    assert _refused(b'{"p": {"m": 1, "m": 2}, "q": {"n": 1, "n": 2}}') == "m"
    assert _refused(b'{"a": 1, "b": 2, "b": 3, "a": 4}') == "b"


@pytest.mark.parametrize("body", [b'{"a": 1, "b": {"a": 2}, "c": [{"a": 3}, {"a": 4}]}',
                                  b"[1, 2, 3]", b'"just a string"', b"{}", b"not json",
                                  b'{"a": 1', b"[" * 100_000])
def test_what_repeats_no_key_passes(body: bytes) -> None:
    reject_duplicate_keys(body, "Thing")  # a body that is not JSON is the model's to refuse


class Thing(BaseModel):
    a: int


def test_a_parsed_body_the_parser_still_refuses_fails_closed(monkeypatch) -> None:
    # as if a newer jiter worded its duplicate-key message otherwise: the repeat is still
    # refused (422), not let through with the last value
    monkeypatch.setattr(http, "_DUPLICATE", re.compile(r"(?!)"))
    with pytest.raises(ValidationError) as info:
        validate_body(b'{"a": 1, "a": 2}', Thing, Limits())
    (error,) = info.value.errors()
    assert error["type"] == "json_invalid" and "duplicate" in error["msg"]
    assert validate_body(b'{"a": 1}', Thing, Limits()).a == 1
    reject_duplicate_keys(b"not json", "Thing")  # unparsed: still the model's to refuse
