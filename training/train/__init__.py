"""Fine-tuning the Dual-AEB MLLM (`dual-aeb train`): the paper's LM + braking-head objective.

    config.py      TrainConfig: every knob, its default and reason; resolve_config
    presets.py     `--preset tiny`: a fresh small LLaVA-OneVision and its from-scratch recipe
    dataset.py     samples -> ids, labels (-100 outside the answers), <AEB> position, frames
    objective.py   the forward the service runs, LM cross-entropy + BCE-with-logits sums
    loop.py        setup -> loop -> checkpoints; DDP under torchrun
    distributed.py this rank among torchrun's, the collectives the loop needs
    checkpoint.py  model in the service's layout + trainer_state.pt (resume), model card
    evaluate.py    the per-epoch test-split evaluation with `dual-aeb eval`'s code
    logs.py        train_log.jsonl, eval_log.jsonl, train_curves.png
    cli.py         the command

Importing this package loads no torch (the CLI parser is built without it); `train` and the
torch-side modules load on first use. See docs/train.md.
"""

from __future__ import annotations

from .config import TrainConfig, TrainInputError, resolve_config

__all__ = ["TrainConfig", "TrainInputError", "resolve_config", "train"]


def __getattr__(name: str):
    if name == "train":
        from .loop import train

        return train
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
