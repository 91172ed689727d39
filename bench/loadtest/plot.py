"""Latency percentiles against offered load (matplotlib, Agg backend): one point per stream
count, all streams together, with the budget and the late line."""

from __future__ import annotations

from pathlib import Path

from .stats import LATE_SLACK_MS

__all__ = ["plot_latency_vs_load"]

SERIES = (("p50", "p50"), ("p90", "p90"), ("p99", "p99"), ("max", "max"))


def plot_latency_vs_load(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    runs = sorted(report["runs"], key=lambda r: r["offered_rps"])
    load = [r["offered_rps"] for r in runs]
    budget = report["config"]["budget_ms"]
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for key, label in SERIES:
        values = [r["kinds"]["all"]["latency_ms"][key] for r in runs]
        ax.plot(load, [float("nan") if v is None else v for v in values], marker="o",
                label=label)
    ax.axhline(budget, color="black", linestyle="--", linewidth=1, label=f"budget {budget:g} ms")
    ax.axhline(budget + LATE_SLACK_MS, color="red", linestyle=":", linewidth=1,
               label=f"late: budget + {LATE_SLACK_MS:g} ms")
    ax.set_xlabel("offered load [requests/s]  (streams x Hz)")
    ax.set_ylabel("latency from intended send [ms]")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    title = "Gateway latency vs offered load"
    if report.get("profile"):
        title += f" (MLLM latency profile {report['profile']['name']}, not a device)"
    ax.set_title(title, fontsize=9)
    for r in runs:
        ax.annotate(f"{r['streams']}", (r["offered_rps"], budget), textcoords="offset points",
                    xytext=(0, 4), fontsize=7, ha="center")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
