"""Checkpoints: the model in the MLLM service's layout plus the trainer's resumable state.

    OUT/                       final model (`DualAEBModel.save_pretrained`) + README.md card
    OUT/checkpoint-<step>/     the model at that step + trainer_state.pt

`trainer_state.pt` holds everything `--resume` needs to continue bit for bit: optimizer and
scheduler states, the RNG states of every rank (torch, CUDA, numpy, python), the step, the
epoch and the data position (micro-batches of that epoch already consumed), and the run's
config. It holds tensors and plain containers only and loads with `weights_only=True`:
nothing is unpickled beyond torch's safe types (numpy's RNG key goes in as a tensor).
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import numpy as np
import torch

from .config import TrainInputError

__all__ = ["STATE_FILE", "capture_rng", "checkpoint_dirs", "load_state", "restore_rng",
           "save_checkpoint", "write_card"]

STATE_FILE = "trainer_state.pt"
STATE_FORMAT = 1
_PREFIX = "checkpoint-"


def capture_rng() -> dict:
    """This process's RNG states as tensors and plain values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)),
                       "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)},
             "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state((np_state["kind"], np_state["keys"].numpy().astype(np.uint32),
                         np_state["pos"], np_state["has_gauss"], np_state["cached"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(model, out_dir: Path, state: dict) -> Path:
    """The model (service layout) and `state` (see the module docstring) into `out_dir`."""
    out_dir = Path(out_dir)
    model.save_pretrained(out_dir)
    tmp = out_dir / (STATE_FILE + ".tmp")
    torch.save({"format": STATE_FORMAT, **state}, tmp)
    tmp.replace(out_dir / STATE_FILE)  # the state file last: a checkpoint with it is complete
    return out_dir


def load_state(checkpoint: Path) -> dict:
    """`trainer_state.pt` of a checkpoint folder; TrainInputError naming --resume if unusable."""
    path = Path(checkpoint) / STATE_FILE
    if not path.is_file():
        raise TrainInputError(f"--resume {checkpoint}: no {STATE_FILE} (pass an "
                              f"OUT/{_PREFIX}<step> folder written by `dual-aeb train`)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise TrainInputError(f"--resume {checkpoint}: {STATE_FILE} is unreadable "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise TrainInputError(f"--resume {checkpoint}: {STATE_FILE} has an unknown format")
    return state


def checkpoint_dirs(out: Path) -> list[Path]:
    """OUT's checkpoint-<step> folders, oldest step first."""
    found = [p for p in Path(out).glob(f"{_PREFIX}*")
             if p.is_dir() and p.name[len(_PREFIX):].isdigit()]
    return sorted(found, key=lambda p: int(p.name[len(_PREFIX):]))


def rotate(out: Path, keep: int | None) -> None:
    """Delete all but the newest `keep` checkpoint folders (None: keep all)."""
    if keep is None:
        return
    for old in checkpoint_dirs(out)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def write_card(out: Path, *, config: dict, summary: dict, command: str) -> Path:
    """README.md in the Hugging Face model-card layout: what, how it was made, numbers."""
    base = str(config.get("init") or f"preset:{config.get('preset')}")
    front = {"library_name": "transformers", "pipeline_tag": "video-text-to-text",
             "tags": ["dual-aeb", "llava-onevision", "autonomous-emergency-braking"],
             "base_model": base}
    lines = ["---"] + [f"{k}: {json.dumps(v)}" for k, v in front.items()] + ["---", "",
             f"# {Path(out).name}", "",
             "A Dual-AEB MLLM (LLaVA-OneVision with an `<AEB>` token and a braking head), "
             "written by `dual-aeb train`; load it with `dual-aeb serve mllm --model DIR`.", "",
             "## How it was made", "", f"    {command}", "",
             "```json", json.dumps(config, indent=1, sort_keys=True, default=str), "```", "",
             "## Numbers", "", "```json", json.dumps(summary, indent=1, sort_keys=True,
                                                     default=str), "```", "",
             "## Limits", "",
             "Trained on the data named above only; the per-epoch evaluation is open loop on "
             "that data's test split (see eval_log.jsonl). Not a safety-certified system.", ""]
    path = Path(out) / "README.md"
    path.write_text("\n".join(lines))
    return path
