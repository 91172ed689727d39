"""Build training data from the simulator: randomised episodes, counterfactual labels, the
paper's three QA rounds with AEB-Prompts (half of them wrong), balanced 1:1:1 and split 9:1
by episode. Writes DIR/train.json, DIR/test.json, DIR/frames/, DIR/manifest.json and
DIR/DATASHEET.md."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

MAX_WINDOW_S = 4.0  # [s] oldest to newest frame; the suites' hazards come about 5 s in


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--samples", type=int, default=10_000, help="samples in all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=5, help="frames per window")
    parser.add_argument("--frame-size", type=int, default=384, help="[px] square frames")
    parser.add_argument("--frame-spacing", type=float, default=0.4,
                        help="[s] between a window's frames")
    parser.add_argument("--test-share", type=float, default=0.1, help="of episodes")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from .build import BuildConfig, build

    problems = []
    if args.samples < 3:
        problems.append("--samples must be at least 3 (one per class)")
    if not 1 <= args.frames <= 32:
        problems.append("--frames must be within 1..32")
    if not 16 <= args.frame_size <= 2048:
        problems.append("--frame-size must be within 16..2048")
    if not 0.0 <= args.test_share < 1.0:
        problems.append("--test-share must be within [0, 1)")
    if args.workers < 1:
        problems.append("--workers must be at least 1")
    if args.frame_spacing <= 0:
        problems.append("--frame-spacing must be positive")
    elif (args.frames - 1) * args.frame_spacing > MAX_WINDOW_S:
        problems.append(f"--frames x --frame-spacing spans more than {MAX_WINDOW_S} s: the "
                        "first full window would come after most hazards")
    if args.seed < 0:
        problems.append("--seed must be >= 0")
    if args.out.exists() and not args.out.is_dir():
        problems.append(f"--out {args.out} exists and is not a folder")
    if problems:
        print("dual-aeb data build: " + "; ".join(problems), file=sys.stderr)
        return 2
    cfg = BuildConfig(out=args.out, samples=args.samples, seed=args.seed, frames=args.frames,
                      frame_size=args.frame_size, frame_spacing_s=args.frame_spacing,
                      test_share=args.test_share, workers=args.workers)
    manifest = build(cfg, progress=not args.no_progress)
    summary = {k: manifest[k] for k in ("samples", "by_class", "wrong_prompt_share",
                                        "episodes_run", "build_seconds")}
    print(json.dumps(summary))
    return 0
