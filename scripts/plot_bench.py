"""Plots hilo-bench's JSON: daemon step time against agents (p50/p99/p99.9/max, one session),
the stage split at each N, and the multi-session and budget runs beside them; with --markdown,
also writes the figures as Markdown tables.

    python scripts/plot_bench.py --json out/bench/bench.json --out out/bench/bench.png \
        --markdown out/bench/bench.md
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


def _f(v: float) -> str:
    return f"{v:.2f}" if v < 100 else f"{v:.0f}"


def markdown(report: dict) -> str:
    """The JSON's figures as Markdown tables (runs, transports, baseline, the machine's floor)."""
    out = []
    budget = report.get("budget_ms", 40)
    j = report.get("wake_jitter")
    if j:
        out.append(f"Machine: {report.get('machine', {}).get('cpu', '?')}, "
                   f"{report.get('machine', {}).get('cores', '?')} cores. Wake-up lateness of a "
                   f"{j['policy']} thread sleeping {j['sleep_us']} µs ({j['samples']} sleeps): p50 "
                   f"{j['late_ms']['p50']:.3f}, p99.9 {j['late_ms']['p999']:.3f}, max "
                   f"{j['late_ms']['max']:.3f} ms; {j['over_1ms']} over 1 ms.\n")
    out.append(f"Budget {budget} ms. Daemon step = hilod's request received → response sent; round "
               "trip = the client's request written → reply read; late = round trip over budget + 1 ms "
               "or no reply. Stage columns are medians.\n")
    out.append("| run | agents × sessions | steps | load threads | daemon step p50 / p99 / p99.9 / max (ms) "
               "| round trip max (ms) | late | fallback | featurize | planner | motion (ms) |")
    out.append("|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in report.get("runs", []):
        s, st = r["step_ms"], r["stages_ms"]
        name = r["label"] + (f" ({Path(r['model']).name})" if r.get("model") else "")
        out.append(f"| {name} | {r['agents']} × {r['sessions']} | {r['steps']} | {r.get('load_threads', 0)} | "
                   f"{_f(s['p50'])} / {_f(s['p99'])} / {_f(s['p999'])} / {_f(s['max'])} | "
                   f"{_f(r.get('round_trip_ms', {}).get('max', 0.0))} | {r['late_responses']} | "
                   f"{r['fallback_fraction']:.3g} | {_f(st.get('featurize', 0.0))} | "
                   f"{_f(st.get('planner', 0.0))} | {_f(st.get('motion', 0.0))} |")
    swaps = [(r, w) for r in report.get("runs", []) for w in r.get("swaps", [])]
    if swaps:
        out.append("\nSwaps:\n")
        for r, w in swaps:
            out.append(f"- {Path(w['model']).name}: sent after step {w['sent_after_step']}, serving from "
                       f"step {w['serving_from_step']}; {w['reply']}")
    t = report.get("transport")
    if t:
        out.append("\n| payload | transport | request bytes | bare p50 / p99 (µs) | bare + writing the controls p50 | "
                   "whole exchange p50 / p99 (µs) | exchange waits |")
        out.append("|---|---|---:|---|---:|---|---|")
        for n in sorted((k for k in t if k.startswith("agents_")), key=lambda k: int(k.split("_")[1])):
            for name in ("iceoryx2", "uds", "tcp"):
                e = t[n][name]
                x = e.get("exchange", {})
                fill = e.get("rtt_with_fill_us", {}).get("p50", float("nan"))
                slept = ", ".join(f"{k} {v['rtt_us']['p50']:.1f}" for k, v in e.get("variants", {}).items())
                bare = f"{e['rtt_us']['p50']:.1f} / {e['rtt_us']['p99']:.1f}" + (f" ({slept})" if slept else "")
                whole = f"{x['rtt_us']['p50']:.1f} / {x['rtt_us']['p99']:.1f}" if x else "—"
                out.append(f"| {n.split('_')[1]} agents | {name} | {e['payload_bytes']} | {bare} | {fill:.1f} | "
                           f"{whole} | {x.get('wait', '—')} |")
            i = t[n]["iceoryx2"]
            if "p50_speedup_vs_uds" in i:
                out.append(f"| | iceoryx2 / UDS at the median | | {i['p50_speedup_vs_uds']:.1f}× | "
                           f"{i.get('p50_speedup_vs_uds_with_fill', float('nan')):.1f}× | "
                           f"{i.get('exchange', {}).get('p50_speedup_vs_uds', float('nan')):.1f}× | |")
    b = report.get("baseline")
    if b:
        out.append(f"\nBaseline ({b['scenario']}, {b.get('steps', '?')} steps): Python TraCI + numpy + "
                   f"onnxruntime step p50 / p99 {b['python_step_ms']['p50']:.2f} / {b['python_step_ms']['p99']:.2f} ms, "
                   f"hilo-sumo step {b['hilo_step_ms']['p50']:.2f} / {b['hilo_step_ms']['p99']:.2f} ms: "
                   f"speedup {b['speedup']:.2f}× at the median.")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--markdown", type=Path, help="also write the figures as Markdown tables")
    args = p.parse_args(argv)
    report = json.loads(args.json.read_text())
    plot(report, args.out)
    if args.markdown:
        args.markdown.write_text(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
