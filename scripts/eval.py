#!/usr/bin/env python3
"""Evaluation harness: the closed-loop metrics of Table 1 (docs/architecture.md) plus held-out open-loop ADE.

Usage, from the repository root with the project's venv::

    .venv/bin/python scripts/eval.py --out out/eval [--steps 3000]
        [--command-model models/onnx/wayformer-command.onnx]
        [--passive-model models/onnx/wayformer-passive.onnx]
        [--heldout-data data/bologna_acosta-s1]
        [--scenarios grid=build/scenarios/grid/grid.sumocfg,
                     bologna_acosta=scenarios/third_party/bologna_acosta/run.sumocfg]
        [--seeds 42[,43,...]] [--budget-ms MS]
        [--bin-dir target/release] [--skip-closed-loop] [--skip-open-loop]

1. **Closed loop.** Every scenario runs once per controller and SUMO seed, one run at a time:
   ``hilo-sumo run --scenario S --steps N --seed K --control all --out OUT/<scenario>/<controller>``
   (``<controller>-s<K>`` for a seed other than 42) with SUMO's own drivers (``sumo``), the
   rule-based expert (``expert``: hilod without a model), the passive Wayformer (``passive``) and
   the command-conditioned Wayformer (``command``). Each daemon run gets its own hilod on a service
   prefix of its own. A run that fails stops the harness with its folder, ``bridge.log`` and
   ``hilod.log`` named.
2. **Open loop.** ``python -m hilo_models.evaluate`` (run in ``models/``) scores both ONNX files
   on the held-out recording: ADE/FDE over 2 s with the command model fed the run-time, the
   hindsight and no commands, next to the constant-velocity baseline.
3. **One table.** ``OUT/table.md`` (rows = scenario × controller × seed, Table 1's metrics, ADE,
   the serving columns, the paper's row; with several seeds, a second table of each metric's mean
   over the seeds with its 95 % confidence interval, Student's t), ``OUT/table.json`` (format
   ``hilo.eval.v1``) and ``OUT/table.png`` (the means, with the intervals as error bars).

``--skip-closed-loop`` runs no simulation and reads the ``summary.json`` each run left under
``--out`` earlier (a run without one is left out); ``--skip-open-loop`` reads ``OUT/open_loop.json``
if an earlier run left one (else ADE is "—"). Everything but ``main`` and the ``run_*`` functions
is pure, so the table can be tested on hand-made summaries (``scripts/test_eval.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

FORMAT = "hilo.eval.v1"  # `format` of table.json
REPO = Path(__file__).resolve().parent.parent  # repository root (models/ lives here)
DASH = "—"  # a value that does not apply or was not measured
RUN_RECORD = "eval_run.json"  # written into each run's folder: the command line and its wall time
DEFAULT_SEED = 42  # hilo-sumo's own default; runs at it keep the folders they always had

# Student's t at 97.5 % by degrees of freedom (n − 1 seeds), for 95 % confidence intervals.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
         10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}

# The paper's row ("ours"), quoted from Table 1 of "Beyond Self-Play" (metrics: docs/architecture.md).
PAPER_REFERENCE = {
    "avg_speed_mps": 5.45,
    "hard_accel_per_km": 0.169,
    "sharp_turn_per_km": 4.72e-2,
    "safety_flag_per_km": 4.65e-3,
    "collision_per_km": 2.37e-3,
    "ade_m": 0.527,
}


@dataclasses.dataclass(frozen=True)
class Controller:
    """Who drives the controlled vehicles in one closed-loop run."""

    key: str  # folder name and table.json `controller`
    label: str  # row label in the table and the figure
    model: str | None  # which --*-model drives it ("passive" / "command"), None without one
    uses_daemon: bool  # False for SUMO's own drivers (no hilod, no serving columns)


CONTROLLERS = (
    Controller("sumo", "SUMO drivers", None, False),
    Controller("expert", "rule-based expert", None, True),
    Controller("passive", "passive Wayformer", "passive", True),
    Controller("command", "command Wayformer", "command", True),
)
CONTROLLER_BY_KEY = {c.key: c for c in CONTROLLERS}


@dataclasses.dataclass(frozen=True)
class Column:
    """One numeric column of the table."""

    key: str  # key in a table.json row
    header: str  # Markdown header
    fmt: Callable[[float], str]  # formats a present value
    log: bool  # log scale in the figure
    in_figure: bool  # has a panel in table.png


def _sig3(x: float) -> str:
    """Three significant figures (2.00, 0.0472), scientific below 0.01 (4.65e-03), 0 as "0"."""
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:#.3g}".rstrip(".") if abs(x) >= 1e-2 else f"{x:.2e}"


COLUMNS = (
    Column("avg_speed_mps", "avg speed (m/s)", lambda x: f"{x:.2f}", False, True),
    Column("hard_accel_per_km", "hard accel /km", _sig3, True, True),
    Column("sharp_turn_per_km", "sharp turn /km", _sig3, True, True),
    Column("safety_flag_per_km", "safety flag /km", _sig3, True, True),
    Column("collision_per_km", "collision /km", _sig3, True, True),
    Column("ade_m", "ADE (m)", lambda x: f"{x:.3f}", False, True),
    Column("km_driven", "km driven", lambda x: f"{x:.1f}", False, False),
    Column("vehicles_controlled_peak", "vehicles peak", lambda x: f"{int(x)}", False, False),
    Column("daemon_step_p50_ms", "daemon step p50 (ms)", lambda x: f"{x:.2f}", False, True),
    Column("daemon_step_p99_ms", "daemon step p99 (ms)", lambda x: f"{x:.2f}", False, True),
    Column("late_responses", "late responses", lambda x: f"{int(x)}", False, False),
    Column("fallback_fraction", "fallback fraction", _sig3, True, True),
    Column("shielded_fraction", "shielded", _sig3, False, False),
)
COLUMN_BY_KEY = {c.key: c for c in COLUMNS}


class EvalError(Exception):
    """A run or input the harness cannot use; the message says which and where to look."""


# ---------------------------------------------------------------------------------------------
# Pure parts: specs, command lines, summaries → rows, table, Markdown, JSON.


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One closed-loop run: a scenario driven by a controller, with one SUMO seed."""

    scenario: str  # short name (table row, output folder)
    scenario_path: str  # the .sumocfg, as given
    controller: Controller
    model_path: str | None  # ONNX file of a learned controller
    seed: int = DEFAULT_SEED  # SUMO's seed (hilo-sumo --seed)

    def out_dir(self, out: Path) -> Path:
        name = self.controller.key
        return out / self.scenario / (name if self.seed == DEFAULT_SEED else f"{name}-s{self.seed}")

    def where(self) -> str:
        """The run's name in messages: scenario/controller, and the seed when not the default."""
        seed = "" if self.seed == DEFAULT_SEED else f" (seed {self.seed})"
        return f"{self.scenario}/{self.controller.key}{seed}"


def parse_scenarios(spec: str) -> list[tuple[str, str]]:
    """``"a=x.sumocfg,b=y.sumocfg"`` → [("a", "x.sumocfg"), ("b", "y.sumocfg")]."""
    pairs = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        name, sep, path = item.partition("=")
        if not sep or not name or not path or "/" in name:
            raise EvalError(f"--scenarios wants NAME=PATH[,NAME=PATH...] (NAME without '/'), got {item!r}")
        pairs.append((name, path))
    names = [n for n, _ in pairs]
    if not pairs or len(set(names)) != len(names):
        raise EvalError(f"--scenarios needs at least one scenario and distinct names, got {spec!r}")
    return pairs


def parse_seeds(spec: str) -> list[int]:
    """``"42,43,44"`` → [42, 43, 44]: distinct non-negative integers, at least one."""
    try:
        seeds = [int(x) for x in (s.strip() for s in spec.split(",")) if x]
    except ValueError:
        raise EvalError(f"--seeds wants SEED[,SEED...] (integers), got {spec!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise EvalError(f"--seeds needs at least one seed, distinct and not negative, got {spec!r}")
    return seeds


def plan_runs(scenarios: list[tuple[str, str]], models: dict[str, str],
              seeds: list[int] | None = None) -> list[RunSpec]:
    """Every scenario × seed × controller, scenario-major, in CONTROLLERS order."""
    return [
        RunSpec(name, path, c, models[c.model] if c.model else None, seed)
        for name, path in scenarios
        for seed in (seeds or [DEFAULT_SEED])
        for c in CONTROLLERS
    ]


def bridge_argv(spec: RunSpec, bin_dir: Path, steps: int, out: Path, service_prefix: str,
                budget_ms: float | None = None) -> list[str]:
    """The ``hilo-sumo run`` command line of one run (hilod's own budget unless ``budget_ms``)."""
    argv = [
        str(bin_dir / "hilo-sumo"), "run",
        "--scenario", spec.scenario_path,
        "--steps", str(steps),
        "--out", str(spec.out_dir(out)),
        "--no-progress",
        "--control", "all",
        "--controller", "daemon" if spec.controller.uses_daemon else "sumo",
        "--service-prefix", service_prefix,
        "--hilod", str(bin_dir / "hilod"),
        "--seed", str(spec.seed),
    ]
    if spec.model_path is not None:
        argv += ["--model", spec.model_path]
    if budget_ms is not None and spec.controller.uses_daemon:
        argv += ["--budget-ms", f"{budget_ms:g}"]
    return argv


def open_loop_argv(python: str, data: Path, models: dict[str, Path], json_out: Path) -> list[str]:
    """The ``hilo_models.evaluate`` command line (run with cwd models/; paths absolute)."""
    argv = [python, "-m", "hilo_models.evaluate", "--data", str(data.resolve())]
    for name, path in models.items():
        argv += ["--model", f"{name}={path.resolve()}"]
    return argv + ["--commands", "runtime,hindsight,none", "--json", str(json_out.resolve())]


def check_summary(spec: RunSpec, summary: dict[str, Any], steps: int) -> None:
    """Raises EvalError when a summary is not the run asked for (or its model never drove)."""
    where = f"run {spec.where()}"
    for key in ("avg_speed_mps", "hard_accel_per_km", "sharp_turn_per_km", "safety_flag_per_km",
                "collision_per_km", "km_driven", "daemon"):
        if key not in summary:
            raise EvalError(f"{where}: summary.json has no {key!r}")
    if summary.get("steps") != steps:
        raise EvalError(f"{where}: summary.json is of {summary.get('steps')} steps, not {steps} "
                        "(left by an earlier run with other --steps?)")
    if summary.get("seed", spec.seed) != spec.seed:
        raise EvalError(f"{where}: summary.json is of seed {summary.get('seed')}, not {spec.seed}")
    if spec.model_path is not None:
        driven = summary["daemon"].get("sources", {}).get("model", 0)
        if not driven:
            raise EvalError(f"{where}: the model {spec.model_path} drove no vehicle-step "
                            f"(daemon.sources = {summary['daemon'].get('sources')}); see its hilod.log")


def row_from_summary(spec: RunSpec, summary: dict[str, Any], ade: float | None,
                     wall_s: float | None) -> dict[str, Any]:
    """One table.json `closed_loop` row from a run's summary.json."""
    d = summary["daemon"]
    serving = spec.controller.uses_daemon
    step = d.get("step_ms", {})
    sources = d.get("sources") or {}
    shielded = None  # of the model's vehicle-steps, those whose acceleration the shield capped
    if spec.model_path is not None and sources.get("model") and "shielded" in sources:
        shielded = sources["shielded"] / sources["model"]
    return {
        "scenario": spec.scenario,
        "scenario_path": spec.scenario_path,
        "controller": spec.controller.key,
        "label": spec.controller.label,
        "seed": spec.seed,
        "model": spec.model_path,
        "motion_model": d.get("motion_model") or None,
        "steps": summary.get("steps"),
        "avg_speed_mps": summary["avg_speed_mps"],
        "hard_accel_per_km": summary["hard_accel_per_km"],
        "sharp_turn_per_km": summary["sharp_turn_per_km"],
        "safety_flag_per_km": summary["safety_flag_per_km"],
        "collision_per_km": summary["collision_per_km"],
        "collisions": summary.get("collisions"),
        "sumo_collisions": summary.get("sumo_collisions"),
        "sumo_only_collisions": summary.get("events", {}).get("sumo_only_collisions"),
        "km_driven": summary["km_driven"],
        "vehicles_controlled_peak": summary.get("vehicles_controlled_peak"),
        "ade_m": ade,
        "daemon_step_p50_ms": step.get("p50") if serving else None,
        "daemon_step_p99_ms": step.get("p99") if serving else None,
        "daemon_step_p999_ms": step.get("p999") if serving else None,
        "daemon_step_max_ms": step.get("max") if serving else None,
        "late_responses": d.get("late_responses") if serving else None,
        "fallback_fraction": d.get("fallback_fraction") if serving else None,
        "shielded_fraction": shielded,
        "sources": d.get("sources") if serving else None,
        "stages_p50_us": d.get("stages_p50") if serving else None,
        "stopped_early": summary.get("stopped_early"),
        "sim_wall_s": summary.get("wall_s"),
        "wall_s": wall_s,
    }


def open_loop_ade(report: dict[str, Any] | None) -> dict[str, float | None]:
    """ADE (m) by table use from a ``hilo_models.evaluate`` JSON report.

    Keys: ``passive``, ``command`` (run-time commands), ``command_hindsight``, ``command_none``,
    ``constant_velocity``; None where the report lacks it (or there is no report).
    """
    out: dict[str, float | None] = {k: None for k in
                                    ("passive", "command", "command_hindsight", "command_none",
                                     "constant_velocity")}
    for r in (report or {}).get("results", []):
        if r.get("model") == "constant_velocity":
            out["constant_velocity"] = r["ade"]
        elif r.get("model") == "passive":
            out["passive"] = r["ade"]
        elif r.get("model") == "command":
            key = {"runtime": "command", "hindsight": "command_hindsight",
                   "none": "command_none"}.get(r.get("commands"))
            if key:
                out[key] = r["ade"]
    return out


def ade_for(controller: Controller, ade: dict[str, float | None]) -> float | None:
    """The ADE column of a controller: learned models only (command: run-time commands)."""
    return ade.get(controller.model) if controller.model else None


def mean_ci95(values: list[float]) -> tuple[float, float | None]:
    """The mean of ``values`` and the half-width of its 95 % confidence interval (Student's t),
    None for a single value."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    dof = n - 1
    t = T_975.get(dof) or T_975[max(k for k in T_975 if k <= dof)]
    return mean, t * sd / math.sqrt(n)


def over_seeds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per scenario × controller, in the runs' order: every column's mean over the seeds
    that have it, and ``<column>_ci95``, the half-width of its 95 % confidence interval."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    out = []
    for (scenario, controller), runs in groups.items():
        row: dict[str, Any] = {"scenario": scenario, "controller": controller, "label": runs[0]["label"],
                               "seeds": [r["seed"] for r in runs]}
        for c in COLUMNS:
            present = [r[c.key] for r in runs if isinstance(r.get(c.key), (int, float))
                       and math.isfinite(r[c.key])]
            mean, ci = mean_ci95(present) if present else (None, None)
            row[c.key], row[f"{c.key}_ci95"] = mean, ci
        out.append(row)
    return out


def build_table(rows: list[dict[str, Any]], open_loop: dict[str, Any] | None, *, commit: str,
                dirty: bool, steps: int, models: dict[str, dict[str, Any]],
                heldout: str | None, notes: list[str]) -> dict[str, Any]:
    """The table.json document; ``over_seeds`` only when the runs are of more than one seed."""
    seeds = list(dict.fromkeys(r.get("seed", DEFAULT_SEED) for r in rows)) or [DEFAULT_SEED]
    return {
        "format": FORMAT,
        "commit": commit,
        "dirty": dirty,
        "steps": steps,
        "seeds": seeds,
        "models": models,
        "heldout_data": heldout,
        "reference": {"label": "paper (Beyond Self-Play), ours", **PAPER_REFERENCE},
        "closed_loop": rows,
        "over_seeds": over_seeds(rows) if len(seeds) > 1 else [],
        "open_loop": {"ade_m": open_loop_ade(open_loop), "report": open_loop},
        "notes": notes,
    }


def format_value(column: Column, value: Any) -> str:
    """A cell: the column's format, or "—" for a missing (None / non-finite) value."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return DASH
    return column.fmt(value)


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _md_header() -> list[str]:
    """The header and alignment rows of a table of runs: scenario, controller, every column."""
    return [_md_row(["scenario", "controller", *[c.header for c in COLUMNS]]),
            _md_row(["---", "---", *["---:" for _ in COLUMNS]])]


def format_markdown(table: dict[str, Any]) -> str:
    """table.md: caption, the one table (runs + the paper's row), the open-loop detail."""
    ade = table["open_loop"]["ade_m"]
    ade_col = COLUMN_BY_KEY["ade_m"]
    ref = table["reference"]
    dirty = " (with uncommitted changes)" if table["dirty"] else ""
    steps = table["steps"]
    seeds = table.get("seeds", [DEFAULT_SEED])
    several = len(seeds) > 1

    def model_line(name: str) -> str:
        m = table["models"].get(name)
        if not m:
            return f"{name}: not given"
        return f"`{m['path']}` ({m.get('trained_on_summary', '?')})"

    lines = [
        f"# hilo evaluation (commit `{table['commit']}`{dirty})",
        "",
        f"Closed loop: every scenario for {steps} steps of 0.1 s ({steps / 600:.1f} simulated min), "
        f"`--control all`, SUMO seed{'s' if several else ''} {', '.join(map(str, seeds))}; the metrics of Table 1 (`docs/architecture.md`) over the controlled vehicles "
        "(events per km driven by them). Rows: **SUMO drivers** — SUMO's own car-following and "
        "lane-change models (no daemon); **rule-based expert** — hilod without a motion model "
        "(safe-speed car following + steering along the route, stops at red); **passive Wayformer** — hilod with the "
        f"passive model {model_line('passive')}; **command Wayformer** — hilod with the "
        f"command-conditioned model {model_line('command')}, fed the run-time rule-based commands. "
        "The last row is the paper's (\"ours\", quoted from Table 1 of \"Beyond Self-Play\"; its scenarios differ).",
        "",
        "ADE: open loop on the held-out recording "
        f"`{table['heldout_data'] or DASH}` (SUMO's drivers, 2 s horizon, rows with a complete "
        "future), the same for every scenario's row; learned models only. The command row is with "
        "run-time commands; with hindsight commands it is "
        f"{format_value(ade_col, ade['command_hindsight'])} m, "
        f"with none {format_value(ade_col, ade['command_none'])} m; constant velocity "
        f"{format_value(ade_col, ade['constant_velocity'])} m. Serving: the daemon round trip "
        "measured by the bridge, responses later than the budget, the fraction of "
        "vehicle-steps not driven by the model/expert (fallback), and, of the learned models' "
        "vehicle-steps, those whose acceleration hilod's safety shield capped (shielded).",
        "",
        *_md_header(),
    ]
    for r in table["closed_loop"]:
        label = f"{r['label']}, seed {r.get('seed')}" if several else r["label"]
        lines.append(_md_row([r["scenario"], label, *[format_value(c, r.get(c.key)) for c in COLUMNS]]))
    lines.append(_md_row(["paper", "ours", *[format_value(c, ref.get(c.key)) for c in COLUMNS]]))
    lines.append("")
    if not table["closed_loop"]:
        lines += ["No closed-loop run in this table.", ""]
    if table.get("over_seeds"):
        lines += [
            f"Over the {len(seeds)} seeds: each metric's mean ± the half-width of its 95 % confidence "
            "interval (Student's t over the seeds' runs). Two rows whose intervals do not overlap differ "
            "beyond the seed-to-seed spread; overlapping ones are not shown to differ.",
            "",
            *_md_header(),
        ]
        for r in table["over_seeds"]:
            cells = []
            for c in COLUMNS:
                cell = format_value(c, r.get(c.key))
                ci = r.get(f"{c.key}_ci95")
                cells.append(cell if ci is None or cell == DASH else f"{cell} ± {c.fmt(ci)}")
            lines.append(_md_row([r["scenario"], r["label"], *cells]))
        lines.append("")

    report = table["open_loop"]["report"]
    if report:
        lines += [
            f"Open loop in detail ({report.get('rows')} rows, {report.get('scenes')} scenes, "
            f"split {report.get('split')}):",
            "",
            _md_row(["model", "commands", "ADE (m)", "FDE (m)"]),
            _md_row(["---", "---", "---:", "---:"]),
        ]
        for r in report.get("results", []):
            lines.append(_md_row([r["model"], str(r.get("commands") or DASH),
                                  f"{r['ade']:.3f}", f"{r['fde']:.3f}"]))
        lines.append("")
    timed = [r for r in table["closed_loop"] if r.get("wall_s") is not None]
    if timed:
        def run_name(r: dict[str, Any]) -> str:
            return f"{r['scenario']}/{r['controller']}" + (f" s{r.get('seed')}" if several else "")

        lines.append("Wall time per run (s): " + ", ".join(
            f"{run_name(r)} {r['wall_s']:.1f}" for r in timed) + ".")
        lines.append("")
    for note in table["notes"]:
        lines += [f"Note: {note}", ""]
    return "\n".join(lines)


def dumps_table(table: dict[str, Any]) -> str:
    """table.json text (strict JSON: a NaN is a bug, not a value)."""
    return json.dumps(table, indent=1, allow_nan=False) + "\n"


def trained_on_summary(trained_on: str | None, heldout_name: str | None) -> tuple[str, bool]:
    """(a short phrase for `hilo.trained_on`, whether the held-out set is among its datasets)."""
    if not trained_on or trained_on == "untrained":
        return "untrained", False
    try:
        names = [d.get("name", "?") for d in json.loads(trained_on).get("datasets", [])]
    except (json.JSONDecodeError, AttributeError):
        return f"trained on {trained_on}", False
    return "trained on " + ", ".join(names), heldout_name in names


# ---------------------------------------------------------------------------------------------
# The figure.


def plot_table(table: dict[str, Any], path: Path) -> None:
    """table.png: one panel per metric, bars grouped by scenario, one colour per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import FuncFormatter, NullFormatter

    rows = table.get("over_seeds") or table["closed_loop"]  # the means, when there are several seeds
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    panels = [c for c in COLUMNS if c.in_figure]
    ncols = 3
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 3.6 * nrows), squeeze=False)
    colours = {c.key: f"C{i}" for i, c in enumerate(CONTROLLERS)}
    width = 0.8 / len(CONTROLLERS)
    for ax, col in zip(axes.flat, panels):
        values = [r.get(col.key) for r in rows]
        present = [v for v in values if v is not None and v > 0]
        ref = table["reference"].get(col.key)
        floor = min(present + ([ref] if ref else [])) / 3 if present else 1e-3
        for i, ctrl in enumerate(CONTROLLERS):
            for j, scen in enumerate(scenarios):
                r = next((r for r in rows if r["scenario"] == scen and r["controller"] == ctrl.key), None)
                v = None if r is None else r.get(col.key)
                x = j + (i - (len(CONTROLLERS) - 1) / 2) * width
                if v is None:
                    continue
                if col.log and v <= 0:  # a zero has no bar on a log axis: mark it
                    ax.bar(x, floor, width, color=colours[ctrl.key], alpha=0.25)
                    ax.text(x, floor, "0", ha="center", va="bottom", fontsize=8)
                    continue
                ci = r.get(f"{col.key}_ci95")
                ax.bar(x, v, width, color=colours[ctrl.key],
                       yerr=None if ci is None else [[min(ci, v - floor) if col.log else ci], [ci]],
                       capsize=2, error_kw={"lw": 0.8})
        if ref is not None:
            ax.axhline(ref, color="k", ls="--", lw=1)
        cv = table["open_loop"]["ade_m"].get("constant_velocity")
        if col.key == "ade_m" and cv is not None:
            ax.axhline(cv, color="grey", ls=":", lw=1.2)
        if col.log and present:
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_title(col.header + (" (log)" if col.log and present else ""), fontsize=10)
        ax.set_xticks(range(len(scenarios)))
        ax.set_xticklabels(scenarios, fontsize=9)
        ax.grid(axis="y", alpha=0.3, which="both")
        ax.tick_params(axis="y", labelsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    handles = [Patch(color=colours[c.key], label=c.label) for c in CONTROLLERS]
    handles.append(Line2D([], [], color="k", ls="--", lw=1, label="paper (ours)"))
    handles.append(Line2D([], [], color="grey", ls=":", lw=1.2, label="constant velocity (ADE)"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=9, frameon=False)
    fig.suptitle(f"hilo evaluation, {table['steps']} steps, commit {table['commit']}"
                 + (" (dirty)" if table["dirty"] else ""), fontsize=12)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Effects: processes, files.


def run_closed_loop(spec: RunSpec, argv: list[str], out: Path, timeout_s: float) -> tuple[dict, float]:
    """Runs one bridge, output in its folder's bridge.log; (summary, wall s) or EvalError."""
    run_dir = spec.out_dir(out)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "summary.json").unlink(missing_ok=True)  # never read an earlier run's
    log_path = run_dir / "bridge.log"
    env = {k: v for k, v in os.environ.items() if k not in ("HILO_MODEL", "HILO_SCENARIO",
                                                             "HILO_SERVICE_PREFIX")}
    where = f"run {spec.where()}"
    logs = f"see {log_path}" + (f" and {run_dir / 'hilod.log'}" if spec.controller.uses_daemon else "")
    start = time.monotonic()
    with log_path.open("w") as log:
        log.write("$ " + " ".join(argv) + "\n")
        log.flush()
        try:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        except OSError as err:
            raise EvalError(f"{where}: cannot start {argv[0]}: {err}") from err
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)  # the bridge stops its hilod on Ctrl-C
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise EvalError(f"{where}: still running after {timeout_s:.0f} s, stopped; {logs}") from None
        except BaseException:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
            raise
    wall = time.monotonic() - start
    if rc != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-15:])
        raise EvalError(f"{where} failed (exit {rc}); {logs}\n--- last lines of {log_path} ---\n{tail}")
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise EvalError(f"{where}: exit 0 but no readable summary.json ({err}); {logs}") from err
    (run_dir / RUN_RECORD).write_text(json.dumps({"argv": argv, "wall_s": wall}, indent=1) + "\n")
    return summary, wall


def reuse_run(spec: RunSpec, out: Path) -> tuple[dict, float | None] | None:
    """(summary, wall s) an earlier run left under `out`, or None without a summary.json."""
    run_dir = spec.out_dir(out)
    if not (run_dir / "summary.json").is_file():
        return None
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        record = json.loads((run_dir / RUN_RECORD).read_text()) if (run_dir / RUN_RECORD).is_file() else {}
    except json.JSONDecodeError as err:
        raise EvalError(f"run {spec.where()}: unreadable output in {run_dir}: {err}")
    return summary, record.get("wall_s")


def run_open_loop(argv: list[str], log_path: Path, json_out: Path) -> dict:
    """Runs hilo_models.evaluate in models/; its report, or EvalError naming its log."""
    json_out.unlink(missing_ok=True)
    with log_path.open("w") as log:
        log.write("$ (cd models && " + " ".join(argv) + ")\n")
        log.flush()
        rc = subprocess.run(argv, cwd=REPO / "models", stdout=log, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-15:])
        raise EvalError(f"open-loop evaluation failed (exit {rc}); see {log_path}\n{tail}")
    return json.loads(json_out.read_text())


def onnx_metadata(path: Path) -> dict[str, str]:
    """The metadata_props of an ONNX file (weights not loaded)."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props}


def git_commit() -> tuple[str, bool]:
    """(short HEAD, whether tracked files differ from it)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, check=True,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD"], cwd=REPO).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return "unknown", False
    return head, dirty


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scripts/eval.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/eval"), help="output folder")
    p.add_argument("--steps", type=int, default=3000, help="steps of 0.1 s per closed-loop run")
    p.add_argument("--command-model", type=Path, default=Path("models/onnx/wayformer-command.onnx"),
                   help="the command-conditioned Wayformer (ONNX)")
    p.add_argument("--passive-model", type=Path, default=Path("models/onnx/wayformer-passive.onnx"),
                   help="the passive Wayformer (ONNX)")
    p.add_argument("--heldout-data", type=Path, default=Path("data/bologna_acosta-s1"),
                   help="recorded hilo.dataset.v1 folder for the open-loop ADE (not trained on)")
    p.add_argument("--scenarios", default="grid=build/scenarios/grid/grid.sumocfg,"
                   "bologna_acosta=scenarios/third_party/bologna_acosta/run.sumocfg",
                   help="NAME=SCENARIO[,NAME=SCENARIO...], each as hilo-sumo --scenario takes it "
                        "(a .sumocfg, a folder with one, or resco:NAME)")
    p.add_argument("--seeds", default=str(DEFAULT_SEED),
                   help="SUMO seeds, SEED[,SEED...]: every run once per seed; with several, the table "
                        "adds each metric's mean and 95 %% confidence interval over them")
    p.add_argument("--budget-ms", type=float, default=None,
                   help="hilod's per-step budget for the daemon runs (default: hilod's own)")
    p.add_argument("--bin-dir", type=Path, default=Path("target/release"), help="hilo-sumo and hilod")
    p.add_argument("--run-timeout-s", type=float, default=3600.0, help="most seconds one run may take")
    p.add_argument("--skip-closed-loop", action="store_true",
                   help="run no simulation; use the summary.json files an earlier run left under --out")
    p.add_argument("--skip-open-loop", action="store_true",
                   help="do not evaluate open loop; use OUT/open_loop.json if an earlier run left one")
    return p


def _log(msg: str) -> None:
    print(f"[eval] {msg}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _main(args)
    except EvalError as err:
        print(f"eval: error: {err}", file=sys.stderr)
        return 1


def _main(args: argparse.Namespace) -> int:
    out: Path = args.out
    scenarios = parse_scenarios(args.scenarios)
    seeds = parse_seeds(args.seeds)
    model_paths = {"passive": args.passive_model, "command": args.command_model}
    heldout_name = args.heldout_data.name if not args.skip_open_loop else None
    models: dict[str, dict[str, Any]] = {}
    notes: list[str] = []
    for name, path in model_paths.items():
        if not path.is_file():
            raise EvalError(f"--{name}-model {path} does not exist (export one, or pass --{name}-model)")
        meta = onnx_metadata(path)
        if meta.get("hilo.variant") != name:
            raise EvalError(f"--{name}-model {path} is a {meta.get('hilo.variant')!r} model, not {name!r}")
        summary, leak = trained_on_summary(meta.get("hilo.trained_on"), args.heldout_data.name)
        models[name] = {"path": str(path), "variant": name, "trained_on_summary": summary,
                        "trained_on": meta.get("hilo.trained_on")}
        if leak:
            notes.append(f"the {name} model was trained on {args.heldout_data.name}: "
                         "its ADE is not held out.")
    if not args.skip_closed_loop:
        for tool in ("hilo-sumo", "hilod"):
            if not (args.bin_dir / tool).is_file():
                raise EvalError(f"{args.bin_dir / tool} does not exist "
                                "(build with `make build`, or pass --bin-dir)")
        for name, path in scenarios:
            # `resco:NAME` is resolved (or refused, with the names there are) by hilo-sumo.
            if not path.startswith("resco:") and not Path(path).exists():
                raise EvalError(f"scenario {name}: {path} does not exist")
    if not os.environ.get("SUMO_HOME") and _sumo_home():
        os.environ["SUMO_HOME"] = _sumo_home()
    out.mkdir(parents=True, exist_ok=True)
    commit, dirty = git_commit()

    open_loop_json = out / "open_loop.json"
    report = None
    if not args.skip_open_loop:
        if not (args.heldout_data / "manifest.json").is_file():
            raise EvalError(f"--heldout-data {args.heldout_data} has no manifest.json")
        ol_argv = open_loop_argv(sys.executable, args.heldout_data, model_paths, open_loop_json)
        _log(f"open loop on {args.heldout_data}")
        start = time.monotonic()
        report = run_open_loop(ol_argv, out / "open_loop.log", open_loop_json)
        _log(f"open loop done in {time.monotonic() - start:.0f} s")
    elif open_loop_json.is_file():
        report = json.loads(open_loop_json.read_text())
        heldout_name = ",".join(d.get("name", "?") for d in report.get("data", []))
        notes.append(f"open-loop results reused from an earlier run ({open_loop_json}).")
    ade = open_loop_ade(report)

    rows = []
    for n, spec in enumerate(plan_runs(scenarios, {k: str(v) for k, v in model_paths.items()}, seeds)):
        where = spec.where()
        if args.skip_closed_loop:
            reused = reuse_run(spec, out)
            if reused is None:
                notes.append(f"run {where} left out: no {spec.out_dir(out) / 'summary.json'}.")
                continue
            summary, wall = reused
        else:
            argv = bridge_argv(spec, args.bin_dir, args.steps, out, f"hilo-eval-{os.getpid()}-{n}",
                               args.budget_ms)
            _log(f"run {where}: {' '.join(argv)}")
            summary, wall = run_closed_loop(spec, argv, out, args.run_timeout_s)
            _log(f"run {where} done in {wall:.0f} s: {summary['km_driven']:.1f} km, "
                 f"{summary['avg_speed_mps']:.2f} m/s, collision/km {summary['collision_per_km']:.3g}")
        check_summary(spec, summary, args.steps)
        if summary.get("stopped_early"):
            notes.append(f"run {where} stopped early: {summary['stopped_early']}.")
        rows.append(row_from_summary(spec, summary, ade_for(spec.controller, ade), wall))
    if args.skip_closed_loop and rows:
        notes.append("closed-loop results reused from an earlier run.")

    table = build_table(rows, report, commit=commit, dirty=dirty, steps=args.steps, models=models,
                        heldout=heldout_name, notes=notes)
    (out / "table.json").write_text(dumps_table(table))
    md = format_markdown(table)
    (out / "table.md").write_text(md)
    plot_table(table, out / "table.png")
    print(md)
    _log(f"wrote {out / 'table.md'}, {out / 'table.json'}, {out / 'table.png'}")
    return 0


def _sumo_home() -> str:
    """The eclipse-sumo wheel's SUMO_HOME (the bridge's libsumo needs it set)."""
    try:
        import sumo
    except ImportError:
        return ""
    return str(sumo.SUMO_HOME)


if __name__ == "__main__":
    raise SystemExit(main())
