"""`dual-aeb build-tiny-model --out DIR`: write the embedded tiny Dual-AEB model.

About 1M parameters (SigLIP 2 layers, Qwen2 4 layers, a 1024-token BPE trained here), built
from fixed seeds: the same bytes on every build. Serve it with `dual-aeb serve mllm --model DIR`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="directory to write")


def run(args: argparse.Namespace) -> int:
    from .tiny import build_tiny

    out = build_tiny(args.out)
    print(f"wrote the tiny Dual-AEB model to {out}")
    return 0
