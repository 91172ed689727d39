"""Write the JSON Schemas of the wire messages: `python -m proto.export [--check]`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pydantic import BaseModel

from . import DecideRequest, DecideResponse, InferRequest, InferResponse, RuleDecision, Scene

SCHEMA_DIR = Path(__file__).parent / "schemas"
MESSAGES: dict[str, type[BaseModel]] = {
    "scene": Scene,
    "rule_decision": RuleDecision,
    "infer_request": InferRequest,
    "infer_response": InferResponse,
    "decide_request": DecideRequest,
    "decide_response": DecideResponse,
}


def render(model: type[BaseModel]) -> str:
    """The committed text of one schema: sorted keys, two-space indent, trailing newline."""
    return json.dumps(model.model_json_schema(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="fail if a schema file is stale")
    args = parser.parse_args(argv)
    stale = []
    for name, model in MESSAGES.items():
        path = SCHEMA_DIR / f"{name}.json"
        text = render(model)
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(path.name)
        else:
            path.write_text(text)
    if stale:
        print(f"stale schemas: {', '.join(stale)}; run `python -m proto.export`", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
