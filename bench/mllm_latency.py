"""MLLM latency by mode and batch size, on the tiny model and on the real 0.5B architecture.

    python bench/mllm_latency.py --arch tiny                     # seconds on a CPU
    python bench/mllm_latency.py --arch 0.5b --frames 1 --max-new-tokens 8 --batch-sizes 1,4
    python bench/mllm_latency.py --arch both --device cuda --frames 5 --json out.json  # a GPU

The 0.5B is llava-onevision-qwen2-0.5b-ov's architecture built from its config
(services/mllm_aeb/reference) with random weights: latency does not depend on weight values,
so nothing is downloaded. Random weights rarely emit a stop token, so every round decodes the
full --max-new-tokens: the decoding modes are timed at their cap (a worst case).

Timed: `ModelRunner.run_batch` (frames already decoded; no HTTP), per (mode, batch size), the
median (or, with --stat min, the minimum) over --repeats after --warmup runs; cells run
interleaved. Reported: batch latency, throughput (requests/s), prefill tokens (first forward,
per request, video placeholders included), tokens fed in all, the throughput gain over batch 1
and the latency ratio to signal at each batch size.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PROMPT = ("Initial decision: A collision with the black vehicle ahead is expected in 1.2 "
          "seconds, and I decide to brake.")


def _machine(device) -> str:
    import torch

    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def _load(arch: str, device: str, dtype: str):
    from services.mllm_aeb.hub import reference_model
    from services.mllm_aeb.model import DualAEBModel
    from services.mllm_aeb.tiny import build_tiny

    if arch == "tiny":
        out = Path(tempfile.mkdtemp(prefix="tiny-dual-aeb-"))
        return DualAEBModel.from_pretrained(build_tiny(out / "model"), device=device,
                                            dtype=dtype)
    return reference_model(device=device, dtype=dtype)


def bench_arch(arch: str, args: argparse.Namespace) -> list[dict]:
    import numpy as np
    import torch

    from proto import Mode
    from services.mllm_aeb.jobs import Job
    from services.mllm_aeb.runner import ModelRunner

    t0 = time.perf_counter()
    model = _load(arch, args.device, args.dtype)
    runner = ModelRunner(model, max_new_tokens=args.max_new_tokens)
    print(f"[{arch}] built in {time.perf_counter() - t0:.1f} s on {runner.device} "
          f"({runner.dtype}); {sum(p.numel() for p in model.parameters()) / 1e6:.1f}M params",
          file=sys.stderr)
    prep = model.preprocessing
    rng = np.random.default_rng(0)
    max_b = max(args.batch_sizes)
    pixels = [rng.standard_normal((args.frames, 3, prep.height, prep.width)).astype(np.float32)
              for _ in range(max_b)]
    sync = torch.cuda.synchronize if runner.device.type == "cuda" else (lambda: None)
    modes = [Mode(m) for m in args.modes]
    cells = [(mode, batch) for batch in args.batch_sizes for mode in modes]
    jobs = {(mode, b): [Job(pixels[i], PROMPT, mode) for i in range(b)] for mode, b in cells}
    for cell in cells:
        for _ in range(args.warmup):
            runner.run_batch(jobs[cell])
    times: dict[tuple, list[float]] = {cell: [] for cell in cells}
    results = {}
    # Interleaved (repeat -> batch -> mode): load from other processes on a shared machine
    # then hits every mode alike instead of one cell.
    for _ in range(args.repeats):
        for cell in cells:
            sync()
            t = time.perf_counter()
            results[cell] = runner.run_batch(jobs[cell])
            sync()
            times[cell].append(time.perf_counter() - t)
            print(f"[{arch}] {cell[0].value:8s} b={cell[1]}: {times[cell][-1] * 1000:9.1f} ms",
                  file=sys.stderr, flush=True)
    rows = []
    for mode, batch in cells:
        ts = times[(mode, batch)]
        latency = min(ts) if args.stat == "min" else statistics.median(ts)
        first = results[(mode, batch)][0]
        rows.append({"arch": arch, "model": model.name, "mode": mode.value, "batch": batch,
                     "frames": args.frames, "max_new_tokens": args.max_new_tokens,
                     "latency_ms": latency * 1000, "throughput_rps": batch / latency,
                     "stat": args.stat, "repeats": len(ts),
                     "all_ms": [round(t * 1000, 2) for t in ts],
                     "prefill_tokens": first.prefill_tokens, "fed_tokens": first.fed_tokens,
                     "device": _machine(runner.device),
                     "dtype": str(runner.dtype).removeprefix("torch.")})
    rows.sort(key=lambda r: (args.modes.index(r["mode"]), r["batch"]))
    del model, runner
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    return rows


def table(rows: list[dict]) -> str:
    """Markdown: one row per (arch, mode, batch), with the ratio to signal at that batch."""
    lines = ["| model | device | mode | batch | frames | latency [ms] | throughput [req/s] | "
             "x batch-1 throughput | prefill tokens | tokens fed | latency / signal |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    by = {(r["arch"], r["mode"], r["batch"]): r for r in rows}
    for r in rows:
        sig = by.get((r["arch"], "signal", r["batch"]))
        one = by.get((r["arch"], r["mode"], 1))
        ratio = f"{r['latency_ms'] / sig['latency_ms']:.1f}" if sig else "-"
        gain = f"{r['throughput_rps'] / one['throughput_rps']:.1f}" if one else "-"
        lines.append(f"| {r['arch']} | {r['device']} ({r['dtype']}) | {r['mode']} | "
                     f"{r['batch']} | {r['frames']} | {r['latency_ms']:.1f} | "
                     f"{r['throughput_rps']:.2f} | {gain} | {r['prefill_tokens']} | "
                     f"{r['fed_tokens']} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", choices=["tiny", "0.5b", "both"], default="tiny")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--modes", type=lambda s: s.split(","), default=["full", "decision",
                                                                         "signal"])
    parser.add_argument("--batch-sizes", type=lambda s: [int(x) for x in s.split(",")],
                        default=[1, 4, 8])
    parser.add_argument("--frames", type=int, default=5, help="window (Bench2Drive: 5)")
    parser.add_argument("--max-new-tokens", type=int, default=32, help="cap per round")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--stat", choices=["median", "min"], default="median",
                        help="min suits a shared machine (other load only adds time)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: keep)")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for arch in (["tiny", "0.5b"] if args.arch == "both" else [args.arch]):
        rows += bench_arch(arch, args)
        if args.json:  # keep what is done even if a later arch runs out of time
            args.json.write_text(json.dumps(rows, indent=2) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
