"""Shared fixtures of the MLLM tests: the tiny model built once per session, a live server."""

from __future__ import annotations

from pathlib import Path

import pytest
from mllm_helpers import live_server


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from services.mllm_aeb.tiny import build_tiny

    return build_tiny(tmp_path_factory.mktemp("tiny") / "model")


@pytest.fixture(scope="session")
def tiny_model(tiny_dir: Path):
    from services.mllm_aeb.model import DualAEBModel

    return DualAEBModel.from_pretrained(tiny_dir, device="cpu", dtype="float32")


@pytest.fixture(scope="session")
def tiny_runner(tiny_model):
    from services.mllm_aeb.runner import ModelRunner

    return ModelRunner(tiny_model, max_new_tokens=8)


@pytest.fixture(scope="session")
def served(tiny_dir: Path, tiny_runner):
    """(base_url, app) of a live MLLM service on the tiny model."""
    from services.mllm_aeb.app import create_app
    from services.mllm_aeb.config import MLLMSettings

    settings = MLLMSettings(model=tiny_dir, max_batch_size=8, max_wait_ms=30.0,
                            max_new_tokens=8, max_queue=64)
    app = create_app(settings, runner=tiny_runner)
    with live_server(app) as url:
        yield url, app
