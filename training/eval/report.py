"""The report files: `report.json` (every number), `report.md` (the paper-style tables, the
confusion matrix, calibration), `pr_curve.png` and `reliability.png` (matplotlib, Agg).

`report.json` nests the evaluated model's block (see `.score`) at the top level, so that
`report["braking"]["precision"]`, `report["braking"]["confusion"]`,
`report["text"]["decision"]["bleu4"]` and `report["n"]` are the model's, with
`report["baselines"][name]` holding the same keys for each baseline that ran (plus `skipped`
and `note`). Rates are fractions in [0, 1] there; the Markdown shows percentages as the paper.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .metrics import LABELS, UNPARSED
from .score import TASKS

__all__ = ["write_report"]


def _pct(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{100 * value:.2f}"


def _num(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _rows(report: dict) -> list[tuple[str, dict]]:
    return [(report["method"], report)] + list(report.get("baselines", {}).items())


def _markdown(report: dict, plots: list[str]) -> str:
    lines = [f"# Open-loop evaluation: {report['method']}", ""]
    src = report["source"]
    lines += [f"Data `{report['data']}`: {report['n']} sample(s) evaluated"
              + (f", {report['missing']} without a prediction" if report.get("missing") else "")
              + f". Source: {src['kind']} `{src['path']}`"
              + (f", mode `{src['mode']}`" if src.get("mode") else "")
              + f". Brake threshold {report['braking']['threshold']}.", ""]

    lines += ["## Paper table (open-loop)", "",
              "P / R: braking head at the threshold; B4 / M / R-L: over every answered round "
              "(percent; – where not applicable).", "",
              "| Method | n | P | R | B4 | M | R-L |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, block in _rows(report):
        t = block["text_all"]
        lines.append(f"| {name} | {block['n']} | {_pct(block['braking']['precision'])} | "
                     f"{_pct(block['braking']['recall'])} | {_pct(t['bleu4'])} | "
                     f"{_pct(t['meteor'])} | {_pct(t['rougeL'])} |")

    lines += ["", "## Braking signal", "",
              "Head: probability >= threshold. \"brak\": the paper's rule (the decision answer "
              "contains \"brak\"). Meta: the answer's leading meta-action is \"Emergency "
              "braking\". AP: average precision of the probability; ECE: 10 equal-width bins.",
              "", "| Method | n | P | R | F1 | AP | ECE | P brak | R brak | P meta | R meta |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, block in _rows(report):
        b, brak, meta = block["braking"], block["braking_text"]["brak"], \
            block["braking_text"]["meta_action"]
        lines.append(f"| {name} | {b['n']} | {_pct(b['precision'])} | {_pct(b['recall'])} | "
                     f"{_pct(b['f1'])} | {_pct(b['average_precision'])} | {_num(b['ece'])} | "
                     f"{_pct(brak['precision'])} | {_pct(brak['recall'])} | "
                     f"{_pct(meta['precision'])} | {_pct(meta['recall'])} |")

    lines += ["", "## Text generation per round", "",
              "| Method | Round | n | B4 | M | R-L |", "|---|---|---:|---:|---:|---:|"]
    for name, block in _rows(report):
        for task in TASKS:
            t = block["text"][task]
            if t["n"]:
                lines.append(f"| {name} | {task} | {t['n']} | {_pct(t['bleu4'])} | "
                             f"{_pct(t['meteor'])} | {_pct(t['rougeL'])} |")
    if not report["meteor"]["available"]:
        lines += ["", f"METEOR unavailable: {report['meteor']['reason']}"]

    for name, block in _rows(report):
        conf = block["braking"]["confusion"]
        if not any(sum(row.values()) for row in conf.values()):
            continue
        cols = [a.value for a in LABELS] + [UNPARSED]
        lines += ["", f"## Confusion matrix: {name}", "",
                  "Rows: label; columns: meta-action parsed from the decision answer.", "",
                  "| label \\ predicted | " + " | ".join(cols) + " |",
                  "|---|" + "---:|" * len(cols)]
        for label, row in conf.items():
            lines.append(f"| {label} | " + " | ".join(str(row[c]) for c in cols) + " |")

    b = report["braking"]
    if b["n"]:
        lines += ["", f"## Calibration: {report['method']}", "",
                  f"ECE {_num(b['ece'])} (10 equal-width bins of the brake probability).", "",
                  "| bin | n | mean probability | fraction emergency |", "|---|---:|---:|---:|"]
        for row in b["reliability"]:
            lines.append(f"| [{row['lo']:.1f}, {row['hi']:.1f}{']' if row['hi'] >= 1 else ')'}"
                         f" | {row['n']} | {_num(row['mean_probability'])} | "
                         f"{_num(row['positive_rate'])} |")
    if plots:
        lines += [""] + [f"![{Path(p).stem}]({p})" for p in plots]
    notes = list(report.get("notes", []))
    notes += [f"{name}: {block['note']}" for name, block in report.get("baselines", {}).items()
              if block.get("note")]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _plots(report: dict, out: Path) -> list[str]:
    """The PR curve (baselines as operating points) and the reliability diagram; [] when the
    model gave no brake probabilities."""
    b = report["braking"]
    if not b["n"]:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    if b["pr_curve"]:
        recall = [0.0] + [r for _, _, r in b["pr_curve"]]
        precision = [b["pr_curve"][0][1]] + [p for _, p, _ in b["pr_curve"]]
        ax.step(recall, precision, where="post",
                label=f"{report['method']} (AP {_num(b['average_precision'])})")
    for name, block in _rows(report):
        p, r = block["braking"]["precision"], block["braking"]["recall"]
        if p is not None and r is not None:
            ax.plot([r], [p], "o", label=f"{name} @ {b['threshold']}")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.02),
           title="Emergency braking: precision-recall")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "pr_curve.png")
    plt.close(fig)
    written.append("pr_curve.png")

    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    rows = [r for r in b["reliability"] if r["n"]]
    ax.bar([r["lo"] for r in b["reliability"]],
           [r["positive_rate"] or 0.0 for r in b["reliability"]], width=0.1, align="edge",
           edgecolor="black", alpha=0.6, label="fraction emergency")
    ax.plot([r["mean_probability"] for r in rows], [r["positive_rate"] for r in rows], "o-",
            color="C1", label="bin mean probability")
    ax.plot([0, 1], [0, 1], "--", color="grey", label="perfect calibration")
    ax.set(xlabel="brake probability", ylabel="fraction emergency braking", xlim=(0, 1),
           ylim=(0, 1), title=f"Reliability (ECE {_num(b['ece'])})")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "reliability.png")
    plt.close(fig)
    written.append("reliability.png")
    return written


def write_report(report: dict, out: Path) -> list[Path]:
    """Write the report files into `out` (created); returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    plots = _plots(report, out)
    (out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    (out / "report.md").write_text(_markdown(report, plots))
    return [out / "report.json", out / "report.md"] + [out / p for p in plots]
