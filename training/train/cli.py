"""`dual-aeb train`: fine-tune the Dual-AEB MLLM (LM loss on the answers + braking head BCE).

    dual-aeb train --data DIR --out CKPT (--init MODEL_DIR | --preset tiny) [--epochs 5]
                   [--lr 1e-5] [--vision-lr 2e-6] [--batch-size 8] [--grad-accum 2] ...
    dual-aeb train --resume CKPT/checkpoint-<step>            continue exactly
    torchrun --standalone --nproc_per_node N -m cli.main train ...   N processes (DDP)

Writes CKPT/ (the final model, loadable by `dual-aeb serve mllm --model CKPT`),
CKPT/checkpoint-<step>/, CKPT/train_log.jsonl, CKPT/eval_log.jsonl, CKPT/train_curves.png.
Every flag is a field of `training.train.config.TrainConfig`; defaults are the paper's recipe
for --init and the preset's for --preset. Exit code 2 on bad input. See docs/train.md.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import types
import typing
from pathlib import Path

from .config import TrainConfig, TrainInputError, flag, resolve_config

__all__ = ["add_arguments", "run"]

_REQUIRED_NEW = ("data", "out")  # required unless --resume (then the checkpoint's)


def _unwrap(annotation):
    """`X | None` -> X."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args[0] if len(args) == 1 else annotation
    return annotation


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field; defaults stay None so that only given flags count."""
    from .presets import PRESETS

    source = parser.add_mutually_exclusive_group()
    for name, info in TrainConfig.model_fields.items():
        kind = _unwrap(info.annotation)
        default = "required" if info.is_required() else info.default
        recipe = {p: spec.recipe[name] for p, spec in PRESETS.items() if name in spec.recipe}
        extra = "".join(f"; --preset {p}: {v}" for p, v in recipe.items())
        text = f"{info.description} (default: {default}{extra})"
        target = source if name in ("init", "preset") else parser
        options: dict = {"dest": name, "default": None, "help": text.replace("%", "%%")}
        if kind is bool:
            options["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is typing.Literal:
            options.update(choices=list(typing.get_args(kind)))
        elif kind in (int, float, str, Path):
            options.update(type=kind, metavar=name.split("_")[-1].upper()
                           if kind is not Path else "DIR")
        else:  # pragma: no cover - a new field type needs a case here
            raise TypeError(f"no CLI mapping for {name}: {info.annotation}")
        target.add_argument(flag(name), **options)


def _fail(message: str) -> int:
    print(f"dual-aeb train: error: {message}", file=sys.stderr)
    return 2


def _validation_message(exc) -> str:
    parts = []
    for err in exc.errors():
        loc = [str(p) for p in err["loc"]]
        where = flag(loc[0]) if loc and loc[0] in TrainConfig.model_fields else ""
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {msg}" if where else msg)
    text = "; ".join(parts)
    return text.replace("exactly one of init and preset", "exactly one of --init DIR and "
                        "--preset").replace("init and preset", "--init and --preset")


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    explicit = {k: v for k, v in vars(args).items()
                if k in TrainConfig.model_fields and v is not None}
    resume = explicit.get("resume")
    if resume is None:
        missing = [flag(k) for k in _REQUIRED_NEW if k not in explicit]
        if missing:
            return _fail(f"{' and '.join(missing)} required (or --resume CKPT/checkpoint-N)")
        if "init" not in explicit and "preset" not in explicit:
            return _fail("one of --init DIR or --preset tiny is required")
    for key, what in (("data", "folder"), ("init", "model folder"), ("resume", "folder")):
        path = explicit.get(key)
        if path is not None and not Path(path).is_dir():
            return _fail(f"{flag(key)} {path}: no such {what}")
    try:
        saved = None
        if resume is not None:
            from .checkpoint import load_state

            saved = load_state(resume)["config"]
        config = resolve_config(explicit, saved=saved)
        if not config.data.is_dir():
            return _fail(f"--data {config.data}: no such folder")
        _setup_logging()
        from .loop import train

        result = train(config, command=shlex.join(["dual-aeb", *sys.argv[1:]]))
    except ValidationError as exc:
        return _fail(_validation_message(exc))
    except TrainInputError as exc:
        return _fail(str(exc))
    last = result.rows[-1] if result.rows else {}
    print(json.dumps({"out": str(result.out), "steps": result.steps,
                      "loss": last.get("loss"), "eval": result.evals[-1] if result.evals
                      else None}))
    return 0


def _setup_logging() -> None:
    import logging
    import os

    main = os.environ.get("RANK", "0") == "0"
    logging.basicConfig(level=logging.INFO if main else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
