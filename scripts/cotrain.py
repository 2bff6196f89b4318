#!/usr/bin/env python3
"""Hybrid co-training of the command-conditioned Wayformer (docs/cotraining.md).

Usage, from the repository root with the project's venv::

    .venv/bin/python scripts/cotrain.py --out build/cotrain [--recipe default|tiny]
        [--base-data data/grid-s1 data/grid-s2 ...] [--heldout-data data/bologna_acosta-s1]
        [--grid build/scenarios/grid/grid.sumocfg] [--startup-weight W] [--rounds N]
        [--bin-dir target/release] [--fresh]

Round 0 imitates SUMO's drivers (``--base-data``, recorded by ``make data``). Round k >= 1:

1. **Record.** The round k-1 model drives every vehicle of each training scenario in closed
   loop through hilod (``hilo-sumo record --drive daemon --model M --label expert``); hilod
   labels every recorded scene with the recovery expert's rollout over T_F from that very
   state under each vehicle's command (its featurizer and expert: nothing re-implemented here).
2. **Aggregate and retrain.** The round k-1 weights are fine-tuned on the SUMO-driver data plus
   every expert-labelled recording of rounds 1..k (DAgger), with L_low (models/hilo_models/losses.py).
3. **Export, parity, evaluate.** ONNX export; torch-vs-ONNX Runtime parity on recorded scenes;
   open-loop ADE on the held-out recording; closed loop on a training scenario and the held-out
   cities, every vehicle controlled.

SUMO's drivers and the rule-based expert are run once on the evaluation scenarios as the
reference rows. Writes ``OUT/round<k>/`` (data, checkpoint, ONNX, logs, ``round.json``),
``OUT/report.json`` (format ``hilo.cotrain.v1``), ``OUT/cotraining.md`` and ``OUT/cotraining.png``.

Every stage leaves its output and is skipped when it is there, so an interrupted run carries on
where it stopped; ``OUT/plan.json`` records the plan and a run with another plan is refused
(``--fresh`` starts over). The training scenarios never include a held-out city.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import eval as harness  # scripts/eval.py: closed-loop runs and their rows

FORMAT = "hilo.cotrain.v1"  # `format` of report.json
PLAN_FORMAT = "hilo.cotrain.plan.v1"
REPO = harness.REPO
HELD_OUT = ("bologna_acosta", "cologne1", "cologne3", "ingolstadt1")  # never trained on
GRID = "grid"  # the scenario name that stands for --grid
ACOSTA = "scenarios/third_party/bologna_acosta/run.sumocfg"
METRICS = ("avg_speed_mps", "collision_per_km", "hard_accel_per_km", "sharp_turn_per_km",
           "safety_flag_per_km", "shielded_fraction", "fallback_fraction", "late_responses")


class CotrainError(Exception):
    """A stage failed or an input is unusable; the message says which and where to look."""


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A scenario by name, as ``hilo-sumo --scenario`` takes it (``grid`` is --grid)."""

    name: str  # folder name and table row
    spec: str  # .sumocfg path, resco:NAME, or GRID

    def resolve(self, grid: Path) -> str:
        return str(grid) if self.spec == GRID else self.spec

    @property
    def city(self) -> str:
        """The network's name: resco:NAME's NAME, the scenario folder's name, or grid."""
        if self.spec.startswith("resco:"):
            return self.spec.split(":", 1)[1]
        return GRID if self.spec == GRID else Path(self.spec).parent.name


@dataclasses.dataclass(frozen=True)
class Recording:
    """One closed-loop recording of a round: a training scenario and a SUMO seed."""

    scenario: Scenario
    seed: int

    @property
    def name(self) -> str:
        return f"{self.scenario.name}-s{self.seed}"


@dataclasses.dataclass(frozen=True)
class Recipe:
    """The size of a whole co-training run."""

    rounds: int  # co-training rounds after round 0
    base_config: str  # hilo_models.train --config of round 0 (from scratch)
    round_config: str  # --config of rounds >= 1 (fine-tuning the previous round)
    record_steps: int  # steps of each closed-loop recording
    train: tuple[Recording, ...]  # recordings per round (seeds are offset per round)
    eval_steps: int  # steps of each closed-loop evaluation
    evaluate: tuple[Scenario, ...]  # a training scenario first, then the held-out cities
    parity_scenes: int  # recorded scenes the parity check runs on
    startup_weight: float  # extra weight of rows that move off from rest in rounds >= 1 (measured at
    #   round 1 against 0: faster on four of the five evaluation scenarios, the same ADE)
    logged_share: float  # least share of rows with SUMO's logged futures in rounds >= 1 (without
    #   it the expert-labelled rows crowd them out and the held-out ADE against SUMO's drivers grows
    #   every round: measured 0.186, 0.204, 0.279, 0.363 m over rounds 0-3)
    exec_weight: float  # λe of L_exec, the executed first control step, in every round (without
    #   it the model plans a lane change for later at every step and never begins it)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_TRAINING = (Scenario("grid", GRID), Scenario("cologne8", "resco:cologne8"),
             Scenario("ingolstadt7", "resco:ingolstadt7"), Scenario("arterial4x4", "resco:arterial4x4"),
             Scenario("grid4x4", "resco:grid4x4"))
_EVALUATION = (Scenario("grid", GRID), Scenario("bologna_acosta", ACOSTA),
               Scenario("cologne1", "resco:cologne1"), Scenario("cologne3", "resco:cologne3"),
               Scenario("ingolstadt1", "resco:ingolstadt1"))

RECIPES = {
    "default": Recipe(
        rounds=3, base_config="default", round_config="finetune", record_steps=3000,
        train=(Recording(_TRAINING[0], 1), Recording(_TRAINING[0], 2), *(Recording(s, 1) for s in _TRAINING[1:])),
        eval_steps=3000, evaluate=_EVALUATION, parity_scenes=4, startup_weight=4.0,
        logged_share=0.5, exec_weight=3.0),
    # CI: one round end to end on the grid, a few hundred steps.
    "tiny": Recipe(
        rounds=1, base_config="tiny", round_config="tiny", record_steps=200,
        train=(Recording(_TRAINING[0], 1),), eval_steps=200, evaluate=(_EVALUATION[0],), parity_scenes=2,
        startup_weight=4.0, logged_share=0.5, exec_weight=3.0),
}


# ---------------------------------------------------------------------------------------------
# Pure parts: the plan, command lines, rows, the report.


def held_out_in(names: list[str]) -> list[str]:
    """The held-out cities among scenario or dataset names (a dataset NAME-sN counts as NAME)."""
    out = []
    for n in names:
        base = n.rsplit("-s", 1)[0] if "-s" in n else n
        if base in HELD_OUT or n in HELD_OUT:
            out.append(n)
    return out


def round_seed(recording: Recording, k: int) -> int:
    """SUMO seed of `recording` in round k: new traffic every round (seed + 100 k)."""
    return recording.seed + 100 * k


def record_argv(bin_dir: Path, rec: Recording, k: int, model: Path, steps: int, grid: Path,
                out: Path) -> list[str]:
    """``hilo-sumo record`` of one closed-loop, expert-labelled recording."""
    return [
        str(bin_dir / "hilo-sumo"), "record", "--no-progress",
        "--scenario", rec.scenario.resolve(grid), "--steps", str(steps),
        "--seed", str(round_seed(rec, k)), "--drive", "daemon", "--model", str(model.resolve()),
        "--label", "expert", "--out", str(out), "--hilod", str(bin_dir / "hilod"), "--log", "warn",
    ]


def train_argv(python: str, config: str, data: list[Path], out: Path, init: Path | None,
               startup_weight: float | None, logged_share: float | None, exec_weight: float) -> list[str]:
    """``hilo_models.train`` of one round (cwd models/, paths absolute)."""
    argv = [python, "-m", "hilo_models.train", "--variant", "command", "--config", config,
            "--seed", "0", "--threads", "1", "--no-progress",
            "--data", *[str(d.resolve()) for d in data], "--out", str(out.resolve())]
    if init is not None:
        argv += ["--init", str(init.resolve())]
    if startup_weight is not None:
        argv += ["--startup-weight", str(startup_weight)]
    if logged_share is not None:
        argv += ["--logged-share", str(logged_share)]
    if exec_weight:
        argv += ["--exec-weight", str(exec_weight)]
    return argv


def export_argv(python: str, checkpoint: Path, out: Path) -> list[str]:
    return [python, "-m", "hilo_models.export", "--variant", "command",
            "--checkpoint", str(checkpoint.resolve()), "--out", str(out.resolve())]


def parity_argv(python: str, onnx: Path, checkpoint: Path, inputs: Path, scenes: int) -> list[str]:
    return [python, "-m", "hilo_models.parity", "--onnx", str(onnx.resolve()),
            "--checkpoint", str(checkpoint.resolve()), "--inputs", str(inputs.resolve()),
            "--max-scenes", str(scenes)]


def heldout_argv(python: str, data: Path, onnx: Path, json_out: Path) -> list[str]:
    return [python, "-m", "hilo_models.evaluate", "--data", str(data.resolve()),
            "--model", f"command={onnx.resolve()}", "--commands", "runtime",
            "--json", str(json_out.resolve())]


def heldout_ade(report: dict[str, Any]) -> float | None:
    """ADE (m) of the command model with run-time commands in an evaluate report."""
    return harness.open_loop_ade(report)["command"]


def dataset_rows(folder: Path) -> int:
    """Rows of a recorded dataset, from its manifest."""
    manifest = json.loads((folder / "manifest.json").read_text())
    return sum(int(s["rows"]) for s in manifest["shards"])


def check_recording(folder: Path, model: Path) -> None:
    """CotrainError unless `model` drove the recording in `folder` (its manifest's `driver`), the
    expert labelled it, and it has rows."""
    manifest = json.loads((folder / "manifest.json").read_text())
    got = (manifest.get("driver"), manifest.get("label"))
    if got != (str(model.resolve()), "expert"):
        raise CotrainError(f"{folder}: recorded with driver {got[0]!r} and label {got[1]!r}, "
                           f"not driven by {model} with expert labels")
    if dataset_rows(folder) == 0:
        raise CotrainError(f"{folder}: no rows recorded")


def eval_spec(scenario: Scenario, controller: str, grid: Path, model: Path | None) -> harness.RunSpec:
    return harness.RunSpec(scenario.name, scenario.resolve(grid), harness.CONTROLLER_BY_KEY[controller],
                           str(model) if model else None)


def closed_loop_row(spec: harness.RunSpec, summary: dict[str, Any]) -> dict[str, Any]:
    """The report's row of one closed-loop run: Table 1's metrics and the serving figures."""
    row = harness.row_from_summary(spec, summary, None, None)
    keep = ("scenario", "controller", "km_driven", "collisions", *METRICS, "sources")
    return {k: row.get(k) for k in keep}


def share_of(value: float | None, reference: float | None) -> float | None:
    if value is None or not reference:
        return None
    return value / reference


def loss_terms(history: dict[str, Any]) -> list[str]:
    """The loss terms a training history logs per step (histories from before L_exec have no list)."""
    return history.get("loss_terms", ["total", "traj", "smooth", "coll", "ctrl"])


def format_markdown(report: dict[str, Any]) -> str:
    """cotraining.md: one table per evaluation scenario, rounds as rows, the references on top."""
    lines = [
        f"# Co-training (recipe `{report['recipe_name']}`, report written at commit "
        f"`{report['commit']}`{' with uncommitted changes' if report['dirty'] else ''})",
        "",
        f"Closed loop: {report['recipe']['eval_steps']} steps, seed 42, every vehicle controlled, "
        + (f"hilod's budget {report['eval_budget_ms']:g} ms. " if report.get("eval_budget_ms")
           else "hilod's own budget. ") +
        "Speed share: of SUMO's drivers' average speed on the same scenario and seed. Shielded: of "
        "the model's vehicle-steps, those whose acceleration the safety shield capped. Held-out ADE: "
        f"open loop on `{report['heldout_data']}` (2 s, run-time commands).",
        "",
    ]
    header = ["round", "avg speed (m/s)", "speed share", "contacts /km", "hard accel /km",
              "sharp turn /km", "safety flags /km", "shielded", "fallback", "late", "held-out ADE (m)"]
    for scenario in report["evaluate"]:
        refs = report["reference"].get(scenario, {})
        sumo_speed = (refs.get("sumo") or {}).get("avg_speed_mps")
        lines += [f"## {scenario}", "", harness._md_row(header),
                  harness._md_row(["---", *["---:" for _ in header[1:]]])]
        rows = [(label, refs.get(key), None) for key, label in (("sumo", "SUMO's drivers"),
                                                                 ("expert", "rule-based expert"))]
        rows += [(f"round {r['round']}", r["closed_loop"].get(scenario), r.get("heldout_ade_m"))
                 for r in report["rounds"]]
        for label, row, ade in rows:
            if row is None:
                continue
            cells = [label, f"{row['avg_speed_mps']:.2f}",
                     _fmt(share_of(row["avg_speed_mps"], sumo_speed), "{:.0%}"),
                     harness._sig3(row["collision_per_km"]), harness._sig3(row["hard_accel_per_km"]),
                     harness._sig3(row["sharp_turn_per_km"]), harness._sig3(row["safety_flag_per_km"]),
                     _fmt(row.get("shielded_fraction"), "{:.1%}"), _fmt(row.get("fallback_fraction"), "{:.2%}"),
                     _fmt(row.get("late_responses"), "{}"), _fmt(ade, "{:.3f}")]
            lines.append(harness._md_row(cells))
        lines.append("")
    lines += ["## Rounds", "", harness._md_row(["round", "trained from", "rows recorded (expert labels)",
                                               "rows trained on", "train steps", "val ADE (m)",
                                               "parity max abs diff", "wall (min)", "commit"]),
              harness._md_row(["---", "---", "---:", "---:", "---:", "---:", "---:", "---:", "---"])]
    for r in report["rounds"]:
        lines.append(harness._md_row([
            str(r["round"]), r["init"] or "scratch", str(r["rows_recorded"]), str(r["rows_trained"]),
            str(r["train_steps"]), _fmt(r.get("val_ade_m"), "{:.3f}"), _fmt(r.get("parity_max_abs"), "{:.1e}"),
            f"{r['wall_s'] / 60:.1f}", round_commit(r)]))
    lines.append("")
    return "\n".join(lines)


def round_commit(r: dict[str, Any]) -> str:
    """The commit a round ran at (rounds of older reports do not say)."""
    if not r.get("commit"):
        return harness.DASH
    return r["commit"] + (" (with uncommitted changes)" if r.get("dirty") else "")


def _fmt(value: Any, pattern: str) -> str:
    return harness.DASH if value is None else pattern.format(value)


def plot_report(report: dict[str, Any], path: Path) -> None:
    """cotraining.png: per metric, one line per evaluation scenario over the rounds; SUMO's
    drivers' and the expert's figures as flat dashed and dotted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("avg_speed_mps", "avg speed (m/s)"), ("collision_per_km", "contacts /km"),
              ("hard_accel_per_km", "hard accel /km"), ("sharp_turn_per_km", "sharp turn /km"),
              ("safety_flag_per_km", "safety flags /km"), ("shielded_fraction", "shielded fraction"),
              ("heldout_ade_m", "held-out ADE (m)"))
    rounds = [r["round"] for r in report["rounds"]]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, title) in zip(axes, panels):
        if key == "heldout_ade_m":
            ax.plot(rounds, [r.get("heldout_ade_m") or float("nan") for r in report["rounds"]], "o-")
        else:
            for i, scenario in enumerate(report["evaluate"]):
                c = colours[i % len(colours)]
                ys = [(r["closed_loop"].get(scenario) or {}).get(key) for r in report["rounds"]]
                ax.plot(rounds, [float("nan") if y is None else y for y in ys], "o-", color=c, label=scenario)
                for ref, style in (("sumo", "--"), ("expert", ":")):
                    v = (report["reference"].get(scenario, {}).get(ref) or {}).get(key)
                    if v is not None:
                        ax.axhline(v, color=c, ls=style, lw=0.9)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("round")
        ax.set_xticks(rounds)
    axes[0].legend(fontsize=7)
    fig.suptitle("co-training rounds (dashed: SUMO's drivers, dotted: rule-based expert)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Effects.


def _log(msg: str) -> None:
    print(f"[cotrain {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run_logged(argv: list[str], log_path: Path, what: str, cwd: Path | None = None) -> None:
    """Runs one stage's process with its output in `log_path`; CotrainError with its tail."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("HILO_MODEL", "HILO_SCENARIO",
                                                             "HILO_SERVICE_PREFIX")}
    with log_path.open("w") as log:
        log.write("$ " + " ".join(argv) + "\n")
        log.flush()
        try:
            rc = subprocess.run(argv, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
        except OSError as err:
            raise CotrainError(f"{what}: cannot start {argv[0]}: {err}") from err
    if rc != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-15:])
        raise CotrainError(f"{what} failed (exit {rc}); see {log_path}\n{tail}")


@dataclasses.dataclass
class Cotrain:
    """One co-training run: its plan, where it writes, and what it has measured."""

    recipe: Recipe
    recipe_name: str
    out: Path
    base_data: list[Path]
    heldout: Path
    grid: Path
    bin_dir: Path
    startup_weight: float | None
    eval_budget_ms: float | None = None  # hilod's budget in the closed-loop runs (None: its own)
    python: str = sys.executable

    def round_dir(self, k: int) -> Path:
        return self.out / f"round{k}"

    def plan(self) -> dict[str, Any]:
        return {"format": PLAN_FORMAT, "recipe_name": self.recipe_name, "recipe": self.recipe.to_dict(),
                "base_data": [str(p) for p in self.base_data], "heldout_data": str(self.heldout),
                "grid": str(self.grid), "startup_weight": self.startup_weight}

    def check(self) -> None:
        """Inputs exist, nothing held out is trained on, an earlier run had the same plan."""
        for tool in ("hilo-sumo", "hilod"):
            if not (self.bin_dir / tool).is_file():
                raise CotrainError(f"{self.bin_dir / tool} does not exist (build with `make build`)")
        for d in [*self.base_data, self.heldout]:
            if not (d / "manifest.json").is_file():
                raise CotrainError(f"{d} has no manifest.json (record it with `make data`)")
        leaks = held_out_in([d.name for d in self.base_data]
                            + [r.scenario.city for r in self.recipe.train])
        if leaks:
            raise CotrainError(f"held-out cities among the training data: {leaks} "
                               f"(never train on {', '.join(HELD_OUT)})")
        plan_path = self.out / "plan.json"
        if plan_path.is_file():
            earlier = json.loads(plan_path.read_text())
            if earlier != json.loads(json.dumps(self.plan())):  # tuples read back as lists
                raise CotrainError(f"{self.out} holds a run with another plan ({plan_path}); "
                                   "pass --fresh to start over, or another --out")
        self.out.mkdir(parents=True, exist_ok=True)
        plan_path.write_text(json.dumps(self.plan(), indent=1) + "\n")

    def recordings(self, k: int) -> list[Path]:
        """The expert-labelled recordings of round k."""
        return [self.round_dir(k) / "data" / rec.name for rec in self.recipe.train] if k > 0 else []

    def recorded(self, k: int) -> list[Path]:
        """The expert-labelled recordings of rounds 1..k."""
        return [d for j in range(1, k + 1) for d in self.recordings(j)]

    def record(self, k: int, model: Path) -> None:
        for rec, folder in zip(self.recipe.train, self.recordings(k)):
            if (folder / "manifest.json").is_file():
                continue
            shutil.rmtree(folder, ignore_errors=True)
            argv = record_argv(self.bin_dir, rec, k, model, self.recipe.record_steps, self.grid, folder)
            start = time.monotonic()
            run_logged(argv, self.round_dir(k) / "logs" / f"record-{rec.name}.log",
                       f"round {k}: recording {rec.name}")
            check_recording(folder, model)
            _log(f"round {k}: recorded {rec.name} ({dataset_rows(folder)} rows) in "
                 f"{time.monotonic() - start:.0f} s")

    def train(self, k: int) -> Path:
        ckpt = self.round_dir(k) / "command.pt"
        if ckpt.is_file():
            return ckpt
        data = [*self.base_data, *self.recorded(k)]
        init = None if k == 0 else self.round_dir(k - 1) / "command.pt"
        config = self.recipe.base_config if k == 0 else self.recipe.round_config
        weight = (self.recipe.startup_weight if self.startup_weight is None else self.startup_weight
                  ) if k > 0 else None
        share = self.recipe.logged_share if k > 0 else None
        start = time.monotonic()
        run_logged(train_argv(self.python, config, data, ckpt.with_suffix(".tmp.pt"), init, weight, share,
                              self.recipe.exec_weight),
                   self.round_dir(k) / "logs" / "train.log", f"round {k}: training", cwd=REPO / "models")
        tmp = ckpt.with_suffix(".tmp.pt")
        for suffix in (".history.json", "-loss.png", "-metrics.png"):
            src = tmp.with_name(tmp.name.removesuffix(".pt") + suffix)
            if src.is_file():
                src.rename(ckpt.with_name("command" + suffix))
        tmp.rename(ckpt)
        _log(f"round {k}: trained in {time.monotonic() - start:.0f} s")
        return ckpt

    def export(self, k: int, ckpt: Path) -> tuple[Path, float]:
        onnx = self.round_dir(k) / "command.onnx"
        logs = self.round_dir(k) / "logs"
        if not onnx.is_file():
            run_logged(export_argv(self.python, ckpt, onnx.with_suffix(".tmp.onnx")), logs / "export.log",
                       f"round {k}: export", cwd=REPO / "models")
            onnx.with_suffix(".tmp.onnx").rename(onnx)
        inputs = (self.recorded(k) or self.base_data)[0]
        run_logged(parity_argv(self.python, onnx, ckpt, inputs, self.recipe.parity_scenes),
                   logs / "parity.log", f"round {k}: torch-vs-ONNX Runtime parity", cwd=REPO / "models")
        return onnx, parity_max(logs / "parity.log")

    def heldout_ade(self, k: int, onnx: Path) -> float | None:
        path = self.round_dir(k) / "heldout.json"
        if not path.is_file():
            run_logged(heldout_argv(self.python, self.heldout, onnx, path.with_suffix(".tmp.json")),
                       self.round_dir(k) / "logs" / "heldout.log", f"round {k}: held-out ADE",
                       cwd=REPO / "models")
            path.with_suffix(".tmp.json").rename(path)
        return heldout_ade(json.loads(path.read_text()))

    def closed_loop(self, where: Path, controller: str, model: Path | None) -> dict[str, dict[str, Any]]:
        """Every evaluation scenario driven by `controller`: rows by scenario."""
        rows = {}
        for n, scenario in enumerate(self.recipe.evaluate):
            spec = eval_spec(scenario, controller, self.grid, model)
            reused = harness.reuse_run(spec, where)
            if reused is not None and reused[0].get("steps") == self.recipe.eval_steps:
                summary = reused[0]
            else:
                argv = harness.bridge_argv(spec, self.bin_dir, self.recipe.eval_steps, where,
                                           f"hilo-cotrain-eval-{os.getpid()}-{n}", self.eval_budget_ms)
                try:
                    summary, wall = harness.run_closed_loop(spec, argv, where, 3600.0)
                except harness.EvalError as err:
                    raise CotrainError(str(err)) from err
                _log(f"{scenario.name}/{controller}: {summary['avg_speed_mps']:.2f} m/s, "
                     f"{summary['collision_per_km']:.3g} contacts/km ({wall:.0f} s)")
            try:
                harness.check_summary(spec, summary, self.recipe.eval_steps)
            except harness.EvalError as err:
                raise CotrainError(str(err)) from err
            rows[scenario.name] = closed_loop_row(spec, summary)
        return rows

    def run_round(self, k: int) -> dict[str, Any]:
        path = self.round_dir(k) / "round.json"
        if path.is_file():
            return json.loads(path.read_text())
        start = time.monotonic()
        # The round's recordings and evaluation are made by the binaries of this commit.
        commit, dirty = harness.git_commit()
        if k > 0:
            self.record(k, self.round_dir(k - 1) / "command.onnx")
        ckpt = self.train(k)
        onnx, parity = self.export(k, ckpt)
        ade = self.heldout_ade(k, onnx)
        _log(f"round {k}: held-out ADE {ade:.3f} m, parity max abs diff {parity:.1e}")
        rows = self.closed_loop(self.round_dir(k) / "eval", "command", onnx)
        history = json.loads(ckpt.with_name("command.history.json").read_text())
        val = history["epochs"][-1] if history["epochs"] else {}
        result = {
            "round": k,
            "commit": commit,
            "dirty": dirty,
            "init": None if k == 0 else f"round {k - 1}",
            "model": str(onnx),
            "rows_recorded": sum(dataset_rows(d) for d in self.recordings(k)),
            "rows_trained": history["split"]["train_rows"],
            "train_steps": len(history["steps"]),
            "train_seconds": history["train_seconds"],
            "final_losses": {key: history["steps"][-1][key] for key in loss_terms(history)},
            "first_losses": {key: history["steps"][0][key] for key in loss_terms(history)},
            "val_ade_m": val.get("ade_runtime"),
            "parity_max_abs": parity,
            "heldout_ade_m": ade,
            "closed_loop": rows,
            "wall_s": time.monotonic() - start,
        }
        path.write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
        return result

    def run(self, rounds: int) -> dict[str, Any]:
        self.check()
        reference = {}
        for controller in ("sumo", "expert"):
            for name, row in self.closed_loop(self.out / "reference", controller, None).items():
                reference.setdefault(name, {})[controller] = row
        results = []
        for k in range(rounds + 1):
            _log(f"round {k} of {rounds}")
            results.append(self.run_round(k))
        commit, dirty = harness.git_commit()
        report = {
            **self.plan(), "format": FORMAT, "commit": commit, "dirty": dirty,
            "eval_budget_ms": self.eval_budget_ms, "evaluate": [s.name for s in self.recipe.evaluate],
            "reference": reference, "rounds": results,
        }
        (self.out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
        (self.out / "cotraining.md").write_text(format_markdown(report))
        plot_report(report, self.out / "cotraining.png")
        last = self.round_dir(rounds)
        shutil.copyfile(last / "command.onnx", self.out / "command.onnx")
        shutil.copyfile(last / "command.pt", self.out / "command.pt")
        return report


PARITY_LINE = "max |torch - onnxruntime| = "  # hilo_models.parity's verdict line


def parity_max(log: Path) -> float:
    """The max |torch − ONNX Runtime| of hilo_models.parity's verdict line in `log`."""
    for line in log.read_text().splitlines():
        if PARITY_LINE in line:
            return float(line.split(PARITY_LINE, 1)[1].split()[0])
    raise CotrainError(f"{log}: hilo_models.parity wrote no verdict line")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scripts/cotrain.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("build/cotrain"), help="output folder")
    p.add_argument("--recipe", choices=sorted(RECIPES), default="default", help="size of the run")
    p.add_argument("--rounds", type=int, help="co-training rounds after round 0 (default: the recipe's)")
    p.add_argument("--base-data", type=Path, nargs="+", required=True,
                   help="SUMO-driver datasets of round 0, kept in every round's aggregate")
    p.add_argument("--heldout-data", type=Path, required=True, help="held-out recording for the ADE")
    p.add_argument("--grid", type=Path, default=Path("build/scenarios/grid/grid.sumocfg"),
                   help="the default scenario")
    p.add_argument("--startup-weight", type=float,
                   help="extra weight of rows that move off from rest in rounds >= 1 (default: the "
                        "recipe's)")
    p.add_argument("--bin-dir", type=Path, default=Path("target/release"), help="hilo-sumo and hilod")
    p.add_argument("--eval-budget-ms", type=float,
                   help="hilod's per-step budget in the closed-loop evaluations (default: hilod's own); "
                        "a long one keeps the model answering on a machine busy with other work")
    p.add_argument("--fresh", action="store_true", help="delete --out first")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    recipe = RECIPES[args.recipe]
    rounds = recipe.rounds if args.rounds is None else args.rounds
    if args.fresh:
        shutil.rmtree(args.out, ignore_errors=True)
    if not os.environ.get("SUMO_HOME") and harness._sumo_home():
        os.environ["SUMO_HOME"] = harness._sumo_home()
    run = Cotrain(recipe, args.recipe, args.out, args.base_data, args.heldout_data, args.grid,
                  args.bin_dir, args.startup_weight, args.eval_budget_ms)
    try:
        report = run.run(rounds)
    except CotrainError as err:
        print(f"cotrain: error: {err}", file=sys.stderr)
        return 1
    print(format_markdown(report))
    _log(f"wrote {args.out / 'report.json'}, {args.out / 'cotraining.md'}, {args.out / 'cotraining.png'}, "
         f"{args.out / 'command.onnx'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
