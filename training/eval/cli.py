"""`dual-aeb eval`: the paper's open-loop metrics for a model directory or a predictions file.

    dual-aeb eval [--model DIR] --data DIR/test.json --out OUT [--mode full|decision]
                  [--limit N] [--threshold 0.5] [--batch-size B]
    dual-aeb eval --predictions PRED.json --data DIR/test.json --out OUT

Scores braking precision / recall (positive = emergency braking needed), the confusion
matrix, the PR curve and calibration of the brake probability, and BLEU-4 / METEOR / ROUGE-L
per round, beside baselines (the rule AEB alone, always-normal, a frame-only classifier) on
the same samples. Writes OUT/report.json, OUT/report.md, OUT/pr_curve.png,
OUT/reliability.png (and OUT/predictions.json for --model). Exit code 2 on bad input.
See docs/eval.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]

_BASELINES = ("rule", "normal", "frame")


def _baselines(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip() and n.strip() != "none")
    unknown = [n for n in names if n not in _BASELINES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown baseline {unknown[0]!r}; choose from "
                                         f"{', '.join(_BASELINES)} (or none)")
    return names


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError("must be in [0, 1]")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be >= 1")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--model", type=Path, metavar="DIR",
                      help="a model directory (a checkpoint, `dual-aeb build-tiny-model`'s); "
                      "default, without --predictions: the MLLM service's default model")
    what.add_argument("--predictions", type=Path, metavar="PRED.json",
                      help="score a predictions file (JSON array of {id, answers, "
                      "brake_probability}) instead of running a model")
    parser.add_argument("--data", type=Path, required=True, metavar="TEST.json",
                        help="the test samples (training.data.schema format)")
    parser.add_argument("--out", type=Path, required=True, metavar="OUT",
                        help="folder for report.json, report.md and the plots")
    parser.add_argument("--mode", choices=("full", "decision"), default="full",
                        help="--model: ask all three rounds, or the decision round only")
    parser.add_argument("--limit", type=_positive, default=None, metavar="N",
                        help="evaluate the first N samples only")
    parser.add_argument("--threshold", type=_fraction, default=0.5,
                        help="brake probability at or above which braking counts as "
                        "triggered (default 0.5)")
    parser.add_argument("--batch-size", type=_positive, default=8, metavar="B",
                        help="--model: samples per forward (default 8)")
    parser.add_argument("--baselines", type=_baselines, default=_BASELINES,
                        metavar="rule,normal,frame",
                        help="baselines to score beside the model (default all; 'none')")
    parser.add_argument("--train", type=Path, default=None, metavar="TRAIN.json",
                        help="train split of the frame baseline (default: train.json beside "
                        "--data)")
    parser.add_argument("--seed", type=int, default=0, help="frame baseline seed")
    parser.add_argument("--frame-epochs", type=_positive, default=None,
                        help="frame baseline epochs (default: its own)")
    parser.add_argument("--device", default="auto", help="--model: auto, cpu, cuda, cuda:1")
    parser.add_argument("--dtype", default="auto",
                        choices=("auto", "float32", "bfloat16", "float16"))
    parser.add_argument("--max-new-tokens", type=_positive, default=32,
                        help="--model: tokens per answered round (the service's default 32)")
    parser.add_argument("--torch-threads", type=int, default=0,
                        help="--model: CPU threads for torch (0: torch's default)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from .predictions import EvalInputError

    try:
        return _run(args)
    except EvalInputError as exc:
        print(f"dual-aeb eval: error: {exc}", file=sys.stderr)
        return 2


def _load_data(path: Path):
    import json

    from pydantic import ValidationError

    from training.data.schema import Sample

    from .predictions import EvalInputError

    if not path.is_file():
        raise EvalInputError(f"data file not found: {path}")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EvalInputError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(raw, list):
        raise EvalInputError(f"{path}: expected a JSON array of samples, got "
                             f"{type(raw).__name__}")
    samples = []
    for i, item in enumerate(raw):
        try:
            samples.append(Sample.model_validate(item))
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"]) or "item"
            raise EvalInputError(f"{path}: sample {i}: {where}: {err['msg']}") from None
    if not samples:
        raise EvalInputError(f"{path}: no samples")
    return samples


def _run(args: argparse.Namespace) -> int:
    from proto import Mode

    from . import baselines as bl
    from .predictions import EvalInputError, check_ids, dump_predictions, load_predictions
    from .report import write_report
    from .score import score_method
    from .wordnet import ensure_wordnet, wordnet_reader

    progress = not args.no_progress
    data_path: Path = args.data
    all_samples = _load_data(data_path)
    notes: list[str] = []

    if args.predictions is not None:
        predictions = load_predictions(args.predictions)
        check_ids(predictions, [s.id for s in all_samples], str(args.predictions),
                  str(data_path))
        by_id = {p.id: p for p in predictions}
        samples = [s for s in all_samples if s.id in by_id][:args.limit]
        missing = len(all_samples) - len(by_id)
        if not samples:
            raise EvalInputError(f"{args.predictions}: no predictions to score")
        preds = [by_id[s.id] for s in samples]
        method = args.predictions.stem
        source = {"kind": "predictions", "path": str(args.predictions)}
    else:
        samples = all_samples[:args.limit]
        missing = 0
        from services.mllm_aeb.config import default_model_dir

        from .predict import load_model, predict

        model_dir = args.model if args.model is not None else default_model_dir()
        runner, settings = load_model(model_dir, device=args.device, dtype=args.dtype,
                                      max_new_tokens=args.max_new_tokens,
                                      torch_threads=args.torch_threads)
        preds = predict(runner, settings, samples, data_path, mode=Mode(args.mode),
                        batch_size=args.batch_size, progress=progress)
        args.out.mkdir(parents=True, exist_ok=True)
        dump_predictions(preds, args.out / "predictions.json")
        method = runner.name
        source = {"kind": "model", "path": str(model_dir), "mode": args.mode}

    wanted_text = any(p.answers.model_dump(exclude_none=True) for p in preds)
    status = ensure_wordnet() if wanted_text else None
    reader = wordnet_reader() if status is not None and status.available else None
    meteor = {"available": reader is not None,
              "reason": "" if reader is not None else
              (status.reason if status is not None else "no answers to score")}
    if wanted_text and reader is None:
        notes.append(f"METEOR not computed: {meteor['reason']}")

    report = {"method": method, "source": source, "data": str(data_path),
              "missing": missing, "meteor": meteor, "notes": notes}
    report.update(score_method(samples, preds, threshold=args.threshold, wordnet=reader,
                               progress=progress, desc=f"scoring {method}"))

    if not report["braking"]["n"]:
        notes.append("no brake_probability in the predictions: the head's precision / recall, "
                     "PR curve and calibration are not computed (see the answer-based ones)")
    report["baselines"] = {}
    for name in args.baselines:
        if name == "rule":
            base = bl.rule_baseline(samples)
        elif name == "normal":
            base = bl.normal_baseline(samples)
        else:
            train = args.train if args.train is not None else data_path.parent / "train.json"
            base = bl.frame_baseline(samples, data_path, train, seed=args.seed,
                                     epochs=args.frame_epochs, progress=progress)
        if not base.ran:
            notes.append(f"baseline {name}: {base.note or 'no samples'}")
            continue
        block = score_method(base.samples, base.predictions, threshold=args.threshold,
                             text=False)
        block.update(skipped=base.skipped, note=base.note)
        report["baselines"][name] = block

    written = write_report(report, args.out)
    _summary(report, written)
    return 0


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.2f}"


def _summary(report: dict, written: list[Path]) -> None:
    pct = _pct
    b, t, method = report["braking"], report["text_all"], report["method"]
    print(f"{method}: n={report['n']} P={pct(b['precision'])} R={pct(b['recall'])} "
          f"B4={pct(t['bleu4'])} M={pct(t['meteor'])} R-L={pct(t['rougeL'])}")
    for name, block in report["baselines"].items():
        print(f"  {name}: n={block['n']} P={pct(block['braking']['precision'])} "
              f"R={pct(block['braking']['recall'])}")
    for note in report["notes"]:
        print(f"  note: {note}")
    print(f"wrote {', '.join(str(p) for p in written)}")
