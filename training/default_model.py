"""`dual-aeb build-default-model`: rebuild the trained model the MLLM service ships.

    1. data      `dual-aeb data build` (seed 0, 10,000 samples)          unless --data
    2. train     `dual-aeb train --preset tiny`, RECIPE below (fixed seeds)
    3. export    half-precision weights into services/mllm_aeb/default_model (--out)
    4. card      MODEL_CARD.md: data, recipe, limits, and the open-loop metrics of
                 `dual-aeb eval` on a test split built with seeds the training never saw
                 (--eval-data, default: a 600-sample build with seed 1): braking in
                 decision mode (what the gateway asks) beside the baselines, the text
                 metrics of every round in full mode (the paper's three tasks)

Every step is seeded, so the same command on the same machine rebuilds the same model.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

__all__ = ["RECIPE", "add_arguments", "run"]

# the training recipe of the shipped model (dual-aeb train flags); sized so that it trains
# in about 30 minutes on the reference 2-core CPU
RECIPE: dict[str, object] = {"preset": "tiny", "mode": "mixed", "decision_share": 0.7,
                             "max_steps": 1300, "batch_size": 8, "seed": 0}
DATA_SEED, DATA_SAMPLES = 0, 10_000
EVAL_SEED, EVAL_SAMPLES = 1, 600
BRAKING_MODE = "decision"  # the gateway's mllm_mode: the braking metrics come from it
TEXT_MODE = "full"  # the three rounds: the text metrics of every task
TASKS = ("scenario", "objects", "decision")
MODEL_NAME = "dual-aeb-default"  # what the service reports as `model`


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.mllm_aeb.config import EMBEDDED_MODEL_DIR

    parser.add_argument("--work", type=Path, default=Path(".cache/default-model"),
                        help="folder for the data, the training run and the evaluation")
    parser.add_argument("--data", type=Path, default=None,
                        help="an existing `data build` folder (default: build it into --work)")
    parser.add_argument("--eval-data", type=Path, default=None,
                        help="test samples built with other seeds (default: build into --work)")
    parser.add_argument("--out", type=Path, default=EMBEDDED_MODEL_DIR,
                        help="where the model goes (default: the package's default model)")
    parser.add_argument("--max-steps", type=int, default=int(RECIPE["max_steps"]))
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--eval-limit", type=int, default=240,
                        help="test samples the card's metrics are measured on")
    parser.add_argument("--skip-eval", action="store_true")
    parser.add_argument("--eval-baselines", default="rule,normal,frame",
                        help="baselines the card scores beside the model (`dual-aeb eval "
                        "--baselines`; frame trains a CNN, about 13 min here)")
    parser.add_argument("--reuse-run", action="store_true",
                        help="skip training when --work/run already holds a finished run of "
                        "this recipe (its log reaches --max-steps)")


def _cli(*words: str) -> None:
    from cli.main import main

    code = main(list(words))
    if code:
        raise SystemExit(code)


def export_half(run_dir: Path, out: Path) -> Path:
    """The trained model with half-precision weights (the head stays fp32), in `out`."""
    from services.mllm_aeb.model import DualAEBModel

    model = DualAEBModel.from_pretrained(run_dir, device="cpu", dtype="float32")
    model.llava.half()
    model.name = MODEL_NAME
    if out.exists():
        shutil.rmtree(out)
    model.save_pretrained(out)
    return out


def run(args: argparse.Namespace) -> int:
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    data = args.data or work / "data"
    if args.data is None:
        _cli("data", "build", "--out", str(data), "--samples", str(DATA_SAMPLES),
             "--seed", str(DATA_SEED), "--workers", str(args.workers))
    run_dir = work / "run"
    if not (args.reuse_run and _finished(run_dir, args.max_steps)):
        flags = ["train", "--data", str(data), "--out", str(run_dir), "--overwrite",
                 "--no-eval-each-epoch", "--max-steps", str(args.max_steps)]
        for key, value in RECIPE.items():
            if key != "max_steps":
                flags += [f"--{key.replace('_', '-')}", str(value)]
        _cli(*flags)
    export_half(run_dir, args.out)
    reports = None
    if not args.skip_eval:
        eval_data = args.eval_data or work / "eval-data"
        if args.eval_data is None:
            _cli("data", "build", "--out", str(eval_data), "--samples", str(EVAL_SAMPLES),
                 "--seed", str(EVAL_SEED), "--test-share", "0.0", "--workers",
                 str(args.workers))
        split = eval_data / "train.json" if args.eval_data is None else eval_data
        reports = {}
        for mode, extra in ((BRAKING_MODE, ["--train", str(data / "train.json"),
                                             "--baselines", args.eval_baselines]),
                            (TEXT_MODE, ["--baselines", "none"])):
            folder = work / f"eval-{mode}"
            _cli("eval", "--model", str(args.out), "--data", str(split), "--out", str(folder),
                 "--limit", str(args.eval_limit), "--mode", mode, *extra)
            reports[mode] = json.loads((folder / "report.json").read_text())
    card = model_card(json.loads((data / "manifest.json").read_text()), run_dir, reports)
    (args.out / "MODEL_CARD.md").write_text(card)
    print(f"wrote the default model to {args.out}", file=sys.stderr)
    return 0


def _finished(run_dir: Path, steps: int) -> bool:
    log = run_dir / "train_log.jsonl"
    if not (run_dir / "model.safetensors").is_file() or not log.is_file():
        return False
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    return bool(lines) and json.loads(lines[-1]).get("step") == steps


def _flags() -> str:
    return " ".join(f"--{k.replace('_', '-')} {v}" for k, v in RECIPE.items())


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def model_card(manifest: dict, run_dir: Path, reports: dict | None) -> str:
    """What the model is, what it learnt from, how it was trained, how it scores, its limits.

    `reports`: `dual-aeb eval` report.json by mode (BRAKING_MODE, TEXT_MODE), or None."""
    log = [json.loads(line) for line in (run_dir / "train_log.jsonl").read_text().splitlines()
           if line.strip()]
    last = log[-1] if log else {}
    seconds = sum(float(r.get("seconds", 0.0)) for r in log)
    nan = float("nan")
    lines = [
        "# Dual-AEB default model", "",
        "A 5.5M-parameter LLaVA-OneVision (SigLIP 4 layers / 128 wide at 128 px, patch 16, "
        "from the road region of each frame; Qwen2 4 layers / 256 wide; a 1024-token BPE) with "
        "the `<AEB>` braking head, trained from scratch on the simulator's data. It is the "
        "MLLM service's default; `dual-aeb build-default-model` (`make model`) rebuilds it.", "",
        "## Data", "",
        f"`dual-aeb data build` generator `{manifest['generator']}`, seed {manifest['seed']}: "
        f"{manifest['train']['samples']} training samples from {manifest['train']['episodes']} "
        f"episodes, classes {manifest['train']['by_class']}, wrong prompts "
        f"{manifest['train']['wrong_prompt_share']:.1%}; 5 frames of 384 px, 0.4 s apart.", "",
        "## Recipe", "",
        f"`dual-aeb train {_flags()}` (the preset's own from-scratch recipe: AdamW lr 1e-3, "
        "warmup 3 %, cosine, batch 8, LM loss on the answers + BCE of the head, weight 1; "
        "each epoch a seeded draw of the decision share of the samples is trained in the "
        "decision form the gateway asks, the rest as the full three-round conversation).", "",
        f"{len(log)} optimizer steps, {seconds / 60:.1f} min of training on the build machine; "
        f"last loss {last.get('loss', nan):.3f} (LM {last.get('lm_loss', nan):.3f}, brake "
        f"{last.get('brake_loss', nan):.3f}). The head's loss falls to about 0 within 100 "
        "steps: at `<AEB>` the decision answer's own meta-action is in context (teacher "
        "forced in training, generated in service), so the braking signal follows the answer "
        "the model gives. Weights stored in float16.", ""]
    if reports:
        lines += ["## Open-loop metrics", "",
                  f"`dual-aeb eval` on samples of a build with seed {EVAL_SEED} (episodes the "
                  "training never saw), threshold 0.5.", ""]
    braking = (reports or {}).get(BRAKING_MODE)
    if braking is not None:
        b = braking["braking"]
        lines += [
            f"Emergency braking, `--mode {BRAKING_MODE}` (the gateway's), {braking['n']} "
            "samples:", "",
            "| method | precision | recall | F1 | AP |", "|---|---|---|---|---|",
            f"| this model | {_fmt(b.get('precision'))} | {_fmt(b.get('recall'))} | "
            f"{_fmt(b.get('f1'))} | {_fmt(b.get('average_precision'))} |"]
        for name, base in (braking.get("baselines") or {}).items():
            bb = base.get("braking", {})
            lines.append(f"| {name} | {_fmt(bb.get('precision'))} | {_fmt(bb.get('recall'))} "
                         f"| {_fmt(bb.get('f1'))} | {_fmt(bb.get('average_precision'))} |")
        lines.append("")
    text = (reports or {}).get(TEXT_MODE)
    if text is not None:
        t, b = text["text"], text["braking"]
        lines += [
            f"The three tasks, `--mode {TEXT_MODE}`, {text['n']} samples (braking "
            f"precision {_fmt(b.get('precision'))}, recall {_fmt(b.get('recall'))}):", "",
            "| task | BLEU-4 | METEOR | ROUGE-L |", "|---|---|---|---|"]
        for task in TASKS:
            m = t.get(task) or {}
            lines.append(f"| {task} | {_fmt(m.get('bleu4'))} | {_fmt(m.get('meteor'))} | "
                         f"{_fmt(m.get('rougeL'))} |")
        lines.append("")
    lines += [
        "## Limits", "",
        "It knows the simulator's world and nothing else: straight four-lane roads with or "
        "without one intersection, flat-shaded box-shaped road users, scripted behaviours, the "
        "renderer's weather and night. It has never seen a real camera frame; do not deploy it "
        "on a vehicle. Its answers are template sentences; its braking head is the signal the "
        "gateway uses.", ""]
    return "\n".join(lines)
