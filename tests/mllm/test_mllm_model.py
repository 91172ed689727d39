"""The model: byte-identical tiny builds, save/load, the hub's layout, batched = unbatched."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from mllm_helpers import make_frames

from proto import Action, Mode
from services.mllm_aeb.frames import decode_frames
from services.mllm_aeb.hub import HUB_FILES, REFERENCE_DIR, write_hub_layout
from services.mllm_aeb.jobs import Job
from services.mllm_aeb.model import HEAD_FILE, DualAEBModel
from services.mllm_aeb.runner import ModelRunner
from services.mllm_aeb.tiny import build_tiny

REFERENCE = REFERENCE_DIR


def _hashes(d: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}


def _jobs(model, mode, prompts=("Initial decision: I decide to brake.", "", "x " * 20),
          n_frames=(5, 1, 3)):
    return [Job(decode_frames(make_frames(n, seed=i), model.preprocessing, max_frames=16,
                              max_pixels=10**6), p, mode)
            for i, (p, n) in enumerate(zip(prompts, n_frames, strict=True))]


def test_tiny_build_is_byte_identical_and_about_1m_parameters(tiny_dir, tiny_model, tmp_path):
    again = build_tiny(tmp_path / "again")
    assert _hashes(again) == _hashes(tiny_dir)
    n_params = sum(p.numel() for p in tiny_model.parameters())
    assert 0.5e6 < n_params < 2e6
    assert {"config.json", "model.safetensors", HEAD_FILE, "tokenizer.json",
            "preprocessor_config.json"} <= set(_hashes(tiny_dir))
    assert not list(tiny_dir.glob("*.bin"))  # safetensors only


def test_video_placeholders_follow_the_config(tiny_model):
    cfg = tiny_model.llava.config.vision_config
    side = cfg.image_size // cfg.patch_size
    assert tiny_model.video_token_count(8) == 8 * (-(-side // 2)) ** 2 + 1


def test_batched_answers_equal_unbatched_ones(tiny_runner, tiny_model):
    for mode in Mode:
        jobs = _jobs(tiny_model, mode)
        alone = [tiny_runner.run_batch([j])[0] for j in jobs]
        together = tiny_runner.run_batch(jobs)
        for a, b in zip(alone, together, strict=True):
            assert a.action == b.action and a.answers == b.answers
            assert a.brake_probability == pytest.approx(b.brake_probability, abs=1e-5)
            assert a.prefill_tokens == b.prefill_tokens


def test_modes_answer_the_rounds_they_ask(tiny_runner, tiny_model):
    (full,) = tiny_runner.run_batch(_jobs(tiny_model, Mode.FULL, ("p",), (2,)))
    (decision,) = tiny_runner.run_batch(_jobs(tiny_model, Mode.DECISION, ("p",), (2,)))
    (signal,) = tiny_runner.run_batch(_jobs(tiny_model, Mode.SIGNAL, ("p",), (2,)))
    assert set(full.answers) == {"scenario", "objects", "decision"}
    assert set(decision.answers) == {"decision"} and signal.answers == {}
    assert signal.fed_tokens == signal.prefill_tokens  # one forward
    assert full.fed_tokens > decision.fed_tokens > signal.fed_tokens
    for r in (full, decision, signal):
        assert isinstance(r.action, Action) and 0.0 <= r.brake_probability <= 1.0


def test_full_mode_reuses_the_kv_cache_across_rounds(tiny_runner, tiny_model):
    """Round 2 and 3 are fed on top of round 1: the video is encoded exactly once."""
    calls = []
    tower = tiny_model.llava.model.vision_tower
    handle = tower.register_forward_hook(lambda *_: calls.append(1))
    try:
        tiny_runner.run_batch(_jobs(tiny_model, Mode.FULL, ("p",), (3,)))
    finally:
        handle.remove()
    assert calls == [1]


def test_save_load_answers_identically(tiny_model, tiny_runner, tmp_path):
    tiny_model.save_pretrained(tmp_path / "copy")
    again = ModelRunner(DualAEBModel.from_pretrained(tmp_path / "copy"), max_new_tokens=8)
    for mode in Mode:
        jobs = _jobs(tiny_model, mode)
        for a, b in zip(tiny_runner.run_batch(jobs), again.run_batch(jobs), strict=True):
            assert (a.action, a.answers) == (b.action, b.answers)
            assert a.brake_probability == pytest.approx(b.brake_probability, abs=1e-6)


# ---- the hub's layout ------------------------------------------------------------------


def _keys(d, prefix=""):
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict) and k.endswith("_config"):
            out |= _keys(v, prefix + k + ".")
    return out


def _hub_dir(out: Path) -> Path:
    """A small model laid out exactly as llava-onevision-qwen2-0.5b-ov-hf, with its keys."""
    return write_hub_layout(
        out, text={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                   "num_attention_heads": 2, "num_key_value_heads": 1},
        vision={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                "num_attention_heads": 2, "image_size": 56})


def test_a_hub_layout_directory_loads_unchanged(tmp_path):
    hub = _hub_dir(tmp_path / "llava-onevision-qwen2-0.5b-ov-hf")
    assert set(_hashes(hub)) == set(HUB_FILES)
    reference = json.loads((REFERENCE / "config.json").read_text())
    assert _keys(json.loads((hub / "config.json").read_text())) == _keys(reference)
    before = _hashes(hub)
    model = DualAEBModel.from_pretrained(hub)
    assert _hashes(hub) == before  # loading writes nothing
    assert model.ids.video == 151647 and model.ids.aeb == 151648  # fits the 152000 rows
    assert model.tokens_per_frame == 4  # 56 / 14 = 4 patches a side, pooled to 2 x 2
    runner = ModelRunner(model, max_new_tokens=3)
    for mode in Mode:
        (result,) = runner.run_batch(_jobs(model, mode, ("Initial decision: brake.",), (2,)))
        assert 0.0 <= result.brake_probability <= 1.0
    model.save_pretrained(tmp_path / "with-head")
    assert (tmp_path / "with-head" / HEAD_FILE).exists()
    again = DualAEBModel.from_pretrained(tmp_path / "with-head")
    assert again.ids.aeb == 151648
    assert np.isclose(float(again.head(torch.ones(1, 16))), float(model.head(torch.ones(1, 16))))


def test_loading_refuses_pickles_and_missing_dirs(tmp_path):
    with pytest.raises(FileNotFoundError):
        DualAEBModel.from_pretrained(tmp_path / "nothing")
    (tmp_path / "pickled").mkdir()
    (tmp_path / "pickled" / "config.json").write_text(
        (REFERENCE / "config.json").read_text())
    (tmp_path / "pickled" / "pytorch_model.bin").write_bytes(b"not loaded")
    with pytest.raises(Exception):  # noqa: B017 - transformers' own error: no safetensors
        DualAEBModel.from_pretrained(tmp_path / "pickled")


def test_ensure_tiny_builds_once_into_an_existing_directory(tmp_path, tiny_dir):
    from services.mllm_aeb.tiny import ensure_tiny

    cache = tmp_path / "volume"
    cache.mkdir()  # e.g. a mounted volume: it exists and cannot be renamed onto
    assert ensure_tiny(cache) == cache
    assert _hashes(cache) == _hashes(tiny_dir)  # no leftovers of the build
    stamp = (cache / "model.safetensors").stat().st_mtime_ns
    ensure_tiny(cache)
    assert (cache / "model.safetensors").stat().st_mtime_ns == stamp  # not rebuilt


def test_the_default_model_is_the_shipped_one_else_the_tiny_build(tmp_path, tiny_dir,
                                                                   monkeypatch):
    import shutil

    from services.mllm_aeb import config

    shipped = tmp_path / "shipped"
    monkeypatch.setattr(config, "EMBEDDED_MODEL_DIR", shipped)
    cache = tmp_path / "cache"
    assert config.default_model_dir(cache) == cache  # nothing shipped: the tiny build
    assert (cache / "dual_aeb.json").is_file()
    shutil.copytree(tiny_dir, shipped)
    assert config.default_model_dir(tmp_path / "other") == shipped
    assert not (tmp_path / "other").exists()
