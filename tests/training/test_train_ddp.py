"""Two `gloo` processes under torchrun reach the losses of one process with the same global
batch (batch_size x devices x grad_accum = 4), and only rank 0 writes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_support import make_data

from training.train import TrainConfig, train
from training.train.checkpoint import load_state
from training.train.logs import read_rows

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from services.mllm_aeb.tiny import build_tiny

    return build_tiny(tmp_path_factory.mktemp("tiny") / "model")


def test_two_processes_match_one(tiny_dir: Path, tmp_path: Path) -> None:
    data = make_data(tmp_path / "data", n_train=8, n_test=2)
    common = {"data": data, "init": tiny_dir, "epochs": 2, "lr": 2e-3, "vision_lr": 1e-3,
              "warmup_ratio": 0.0, "eval_each_epoch": False, "progress": False,
              "torch_threads": 1}
    torch.set_num_threads(1)
    single = train(TrainConfig(out=tmp_path / "one", batch_size=2, grad_accum=2,
                               save_steps=0, **common))
    assert single.steps == 4  # 8 samples / 4 per step x 2 epochs

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", "-m", "cli.main", "train", "--data", str(data), "--out", str(tmp_path / "two"),
           "--init", str(tiny_dir), "--epochs", "2", "--lr", "2e-3", "--vision-lr", "1e-3",
           "--warmup-ratio", "0", "--no-eval-each-epoch", "--no-progress",
           "--torch-threads", "1", "--batch-size", "1", "--grad-accum", "2",
           "--save-steps", "2"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_rows(tmp_path / "two" / "train_log.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]  # one writer: no duplicated rows
    assert all(r["samples"] == 4 for r in rows)
    keys = ("loss", "lm_loss", "brake_loss", "grad_norm")
    np.testing.assert_allclose([[r[k] for k in keys] for r in rows],
                               [[r[k] for k in keys] for r in single.rows], rtol=2e-5)
    state = load_state(tmp_path / "two" / "checkpoint-2")
    assert state["world_size"] == 2 and len(state["rng"]) == 2
    assert (tmp_path / "two" / "model.safetensors").is_file()
