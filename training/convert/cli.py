"""Convert Bench2Drive or MM-AU, in their published layouts, to training samples.

    dual-aeb data convert bench2drive SRC --out DIR [--stride 5]
    dual-aeb data convert mm-au SRC --out DIR [--metadata FILE] [--detections FILE]

Writes DIR/train.json and DIR/test.json (split 9:1 by episode), DIR/manifest.json and the
frames under DIR/frames/ (hard links where possible). Input that is missing or not in the
expected layout ends with exit code 2 and a message naming the path. See docs/convert.md.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]

DATASETS = {"bench2drive": "training.convert.bench2drive", "mm-au": "training.convert.mm_au"}
EXIT_BAD_INPUT = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", choices=sorted(DATASETS), help="which dataset SRC holds")
    parser.add_argument("src", type=Path, help="the dataset folder (Bench2Drive: a clip or a "
                        "folder of clips; MM-AU: the folder holding CAP-DATA/, DADA-DATA/)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=0,
                        help="seeds the wrong prompts, the phrasings and the split")
    parser.add_argument("--stride", type=int, default=5, help="Bench2Drive: frames between "
                        "sampled current frames (10 Hz; default 5 = 0.5 s); MM-AU: unused")
    parser.add_argument("--test-share", type=float, default=0.1,
                        help="share of episodes in test.json (default 0.1: the paper's 9:1)")
    parser.add_argument("--limit", type=int, default=None,
                        help="read at most this many clips (Bench2Drive) or videos (MM-AU)")
    parser.add_argument("--metadata", type=Path, default=None,
                        help="MM-AU: the metadata file (default: found at SRC's root)")
    parser.add_argument("--detections", type=Path, default=None,
                        help="MM-AU: a dataset-level COCO detections file")


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _progress(unit: str):
    try:
        from tqdm import tqdm  # noqa: PLC0415 - light CLI imports
    except ImportError:  # the bar is a nicety
        return None
    return lambda items: tqdm(items, unit=unit, file=sys.stderr, dynamic_ncols=True)


def run(args: argparse.Namespace) -> int:
    if args.stride < 1:
        return _fail(f"--stride must be at least 1, not {args.stride}")
    if not 0.0 <= args.test_share < 1.0:
        return _fail(f"--test-share must be in [0, 1), not {args.test_share}")
    if args.limit is not None and args.limit < 1:
        return _fail(f"--limit must be at least 1, not {args.limit}")
    if not args.src.is_dir():
        return _fail(f"{args.src}: no such directory")
    module = importlib.import_module(DATASETS[args.dataset])
    from .common import ConvertOptions, LayoutError  # noqa: PLC0415

    options = ConvertOptions(seed=args.seed, stride=args.stride, test_share=args.test_share,
                             limit=args.limit)
    extra = ({"metadata": args.metadata, "detections": args.detections}
             if args.dataset == "mm-au" else {})
    unit = "clip" if args.dataset == "bench2drive" else "video"
    try:
        manifest = module.convert(args.src, args.out, options, progress=_progress(unit),
                                  **extra)
    except LayoutError as exc:
        return _fail(str(exc))
    except OSError as exc:  # unreadable input or unwritable output
        return _fail(f"{exc.filename or args.out}: {exc.strerror or exc}")
    counts = manifest["counts"]["all"]
    print(f"{manifest['samples']} samples ({', '.join(f'{k} {v}' for k, v in counts.items())}"
          f"), wrong prompts {manifest['wrong_prompt_share']}, "
          f"train {sum(manifest['counts']['train'].values())} / "
          f"test {sum(manifest['counts']['test'].values())} -> {args.out}")
    return 0
