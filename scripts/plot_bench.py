"""Plots hilo-bench's JSON: daemon step time against agents (p50/p99/p99.9/max, one session),
the stage split at each N, and the multi-session and budget runs beside them.

    python scripts/plot_bench.py --json out/bench/bench.json --out out/bench/bench.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

STAGES = ("featurize", "planner", "motion", "ingest", "queue", "wakeup", "request_write", "response_read")


def plot(report: dict, out: Path) -> None:
    runs = report.get("runs", [])
    scale = sorted((r for r in runs if r.get("label") == "scale"), key=lambda r: r["agents"])
    others = [r for r in runs if r.get("label") != "scale"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    if scale:
        n = [r["agents"] for r in scale]
        for key, style in (("p50", "o-"), ("p99", "s-"), ("p999", "^-"), ("max", "x--")):
            ax.plot(n, [r["step_ms"][key] for r in scale], style, label=key)
        ax.set_xscale("log")
        ax.set_xticks(n, [str(v) for v in n])
    ax.axhline(report.get("budget_ms", 40), color="red", lw=1, ls=":", label="budget")
    ax.set_xlabel("agents (one session)")
    ax.set_ylabel("daemon step (ms)")
    ax.set_title("step time against N")
    ax.legend(fontsize=8)

    ax = axes[1]
    if scale:
        bottom = [0.0] * len(scale)
        labels = [str(r["agents"]) for r in scale]
        for stage in STAGES:
            vals = [r["stages_ms"].get(stage, 0.0) for r in scale]
            ax.bar(labels, vals, bottom=bottom, label=stage)
            bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_xlabel("agents")
    ax.set_ylabel("median per stage (ms)")
    ax.set_title("where the time goes")
    ax.legend(fontsize=7)

    ax = axes[2]
    if others:
        names = [f"{r['label']}\n{r['agents']}x{r['sessions']}" + (f"\n+{r['load_threads']} load" if r.get("load_threads") else "")
                 for r in others]
        x = range(len(others))
        ax.bar([i - 0.2 for i in x], [r["step_ms"]["p99"] for r in others], width=0.4, label="p99")
        ax.bar([i + 0.2 for i in x], [r["round_trip_ms"]["max"] for r in others], width=0.4, label="round trip max")
        ax.set_xticks(list(x), names, fontsize=7)
        ax.axhline(report.get("budget_ms", 40) + 1, color="red", lw=1, ls=":", label="budget + 1 ms")
    ax.set_ylabel("ms")
    ax.set_title("sessions, budget under load, real SUMO")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    plot(json.loads(args.json.read_text()), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
