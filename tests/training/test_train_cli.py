"""`dual-aeb train` end to end: the tiny preset, bad input (exit code 2 naming the flag or
path, no traceback), resume guards, and the GPU bench script's parser."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_train_support import make_data, train_cli

ROOT = Path(__file__).resolve().parents[2]
QUIET = ("--no-progress", "--torch-threads", "1")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_data(tmp_path_factory.mktemp("data"), n_train=4, n_test=2)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from services.mllm_aeb.tiny import build_tiny

    torch.set_num_threads(1)
    return build_tiny(tmp_path_factory.mktemp("tiny") / "model")


def test_preset_tiny_trains_and_serves(data: Path, tmp_path: Path, capsys) -> None:
    from services.mllm_aeb.model import DualAEBModel
    from services.mllm_aeb.runner import ModelRunner
    from training.eval.predict import sample_pixels
    from training.train.presets import PRESETS

    out = tmp_path / "ckpt"
    assert train_cli("--data", data, "--out", out, "--preset", "tiny", "--max-steps", "2",
                     "--batch-size", "2", "--eval-limit", "1", "--preset-image-size", "64",
                     *QUIET) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 2 and summary["eval"]["n"] == 1
    saved = json.loads((out / "README.md").read_text().split("```json\n")[1].split("```")[0])
    recipe = PRESETS["tiny"].recipe
    assert saved["lr"] == recipe["lr"] and saved["grad_accum"] == recipe["grad_accum"]
    model = DualAEBModel.from_pretrained(out, device="cpu", dtype="float32")
    assert model.preprocessing.height == 64 and model.llava.config.vision_config.image_size == 64
    assert model.tokenizer.get_vocab_size() == 1024
    from training.data.schema import load_samples

    sample = load_samples(data / "test.json")[0]
    pixels = sample_pixels(sample, data, model.preprocessing, max_frames=16, max_pixels=10**6)
    from proto import Mode
    from services.mllm_aeb.jobs import Job

    result = ModelRunner(model, max_new_tokens=4).run_batch(
        [Job(pixels, sample.aeb_prompt, Mode.DECISION)])[0]
    assert 0.0 <= result.brake_probability <= 1.0


def _fails(capsys, *args, code: int = 2) -> str:
    assert train_cli(*args) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_bad_input_names_the_flag_or_path(data: Path, tiny_dir: Path, tmp_path: Path,
                                          capsys) -> None:
    out = tmp_path / "o"
    assert "--data" in _fails(capsys, "--out", out, "--init", tiny_dir)
    assert "--init DIR or --preset" in _fails(capsys, "--data", data, "--out", out)
    missing = tmp_path / "nowhere"
    err = _fails(capsys, "--data", missing, "--out", out, "--init", tiny_dir)
    assert "--data" in err and str(missing) in err
    err = _fails(capsys, "--data", tmp_path, "--out", out, "--init", tiny_dir)
    assert "train.json" in err and str(tmp_path) in err
    err = _fails(capsys, "--data", data, "--out", out, "--init", data, *QUIET)
    assert "--init" in err and str(data) in err
    assert "--lr" in _fails(capsys, "--data", data, "--out", out, "--init", tiny_dir,
                            "--lr", "-1")
    assert "--max-seq-len" in _fails(capsys, "--data", data, "--out", out, "--init",
                                     tiny_dir, "--max-seq-len", "20", *QUIET)
    err = _fails(capsys, "--data", data, "--out", out, "--preset", "tiny",
                 "--preset-image-size", "100", *QUIET)
    assert "--preset-image-size" in err
    err = _fails(capsys, "--resume", data)
    assert "--resume" in err and "trainer_state.pt" in err
    with pytest.raises(SystemExit) as exc:
        train_cli("--data", data, "--out", out, "--init", tiny_dir, "--preset", "tiny")
    assert exc.value.code == 2 and "--preset" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        train_cli("--data", data, "--out", out, "--init", tiny_dir, "--batch-size", "two")
    assert exc.value.code == 2 and "--batch-size" in capsys.readouterr().err


def test_resume_guards(data: Path, tiny_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    args = ("--data", data, "--out", out, "--init", tiny_dir, "--batch-size", "1",
            "--grad-accum", "1", "--save-steps", "2", "--max-steps", "2",
            "--no-eval-each-epoch", *QUIET)
    assert train_cli(*args) == 0
    capsys.readouterr()
    err = _fails(capsys, *args)
    assert "--out" in err and "already holds" in err
    ckpt = out / "checkpoint-2"
    err = _fails(capsys, "--resume", ckpt, "--lr", "0.5")
    assert "--lr" in err and "checkpoint" in err
    assert train_cli("--resume", ckpt, "--max-steps", "2", *QUIET) == 0  # nothing left to do
    assert train_cli(*args, "--overwrite") == 0


def test_gpu_bench_script_parses_without_a_gpu() -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "gpu" / "train_05b.py"),
                           "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "--steps" in proc.stdout and "--gradient-checkpointing" in proc.stdout
