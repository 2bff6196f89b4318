"""Write a model card (Markdown) for an exported ONNX motion model, from its own metadata.

    python -m hilo_models.card --onnx X.onnx --out X.md [--latency] [--iters 200]

Everything in the card is read from the file: `hilo.*` metadata (what it was trained on,
its metrics and hyper-parameters), the provenance `doc_string` (variant and config, hence
the parameter count), its size. --latency also times onnxruntime at B = 300 (1 and 2
intra-op threads, synthetic inputs, sessions configured as the daemon's) and puts p50/p99
in the card, with the machine's load average (other processes skew timings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import onnx

from . import schema
from .bench_ort import time_session
from .config import WayformerConfig
from .metadata import UNTRAINED
from .onnx_io import ort_session
from .synthetic import synthetic_inputs
from .wayformer import build_model, count_parameters

LATENCY_BATCH = 300  # agents per call in the latency measurement (a dense scenario)


class CardError(ValueError):
    """The ONNX file is not a hilo motion model."""


def read_model(path: Path) -> tuple[dict[str, str], dict]:
    """(metadata_props, provenance) of an exported model."""
    if not path.is_file():
        raise CardError(f"{path} does not exist")
    proto = onnx.load(str(path), load_external_data=False)
    meta = {p.key: p.value for p in proto.metadata_props}
    if meta.get("hilo.kind") != schema.KIND:
        raise CardError(f"{path}: hilo.kind={meta.get('hilo.kind')!r}, not a hilo motion model")
    try:
        prov = json.loads(proto.doc_string)
    except json.JSONDecodeError:
        prov = {}
    return meta, prov


def measure_latency(path: Path, variant: str, iters: int = 200, warmup: int = 20) -> list[dict]:
    """p50/p99 ms of session.run at B = LATENCY_BATCH for 1 and 2 intra-op threads."""
    inputs = synthetic_inputs(LATENCY_BATCH, variant, seed=LATENCY_BATCH)
    out = []
    for threads in (1, 2):
        t = time_session(ort_session(path, threads=threads), inputs, iters, warmup) * 1e3
        out.append({"threads": threads, "batch": LATENCY_BATCH, "p50_ms": float(np.percentile(t, 50)),
                    "p99_ms": float(np.percentile(t, 99))})
    return out


def _driver(path: str) -> str:
    """Who drove a recording, short: `sumo`, `expert`, or a model file as its last two path parts."""
    parts = Path(path).parts
    return "/".join(parts[-2:]) if path.endswith((".onnx", ".pt")) else path


def _fmt(x, digits: int = 3) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and not isinstance(x, bool) else str(x)


def _io_table(variant: str) -> list[str]:
    lines = ["| name | dtype | shape |", "|---|---|---|"]
    for spec in (*schema.inputs_for(variant), schema.OUTPUT):
        dims = ", ".join(["B", *map(str, spec.shape)]) + ("," if not spec.shape else "")
        lines.append(f"| `{spec.name}` | {spec.dtype.name} | ({dims}) |")
    return lines


def render_card(path: Path, meta: dict[str, str], prov: dict, latency: list[dict] | None = None) -> str:
    """The card's Markdown."""
    variant = meta.get("hilo.variant", "?")
    metrics = json.loads(meta.get("hilo.metrics") or "{}")
    trained_raw = meta.get("hilo.trained_on", UNTRAINED)
    try:
        trained = json.loads(trained_raw)
    except json.JSONDecodeError:
        trained = None
    cfg = WayformerConfig.from_dict(prov["config"]) if "config" in prov else WayformerConfig()
    params = count_parameters(build_model(variant, cfg)) if variant in schema.VARIANTS else None
    train = metrics.get("train", {})
    val = metrics.get("validation", {})
    what = ("the **command-conditioned Wayformer**: it realises a high-level command (manoeuvre, "
            "waypoints W_ref, target speed) as controls" if variant == "command" else
            "the **passive Wayformer** baseline: the same network without command inputs")
    out = [
        f"# {path.stem}",
        "",
        f"hilo's low-level motion model, {what}. It maps each agent's scene features "
        f"(`{meta.get('hilo.schema')}`, docs/features.md) to a {schema.T_F}-step control rollout "
        f"(acceleration m/s², front-wheel steering rad, dt = {meta.get('hilo.dt')} s) that the bicycle "
        "model of `hilo_wire::kinematics` integrates; the daemon executes the first step and re-plans "
        "every step.",
        "",
        "## Inputs and output",
        "",
        *(_io_table(variant) if variant in schema.VARIANTS else []),
        "",
        f"`B` (agents) is the only dynamic axis. Metadata: `hilo.kind={meta.get('hilo.kind')}`, "
        f"`hilo.t_hist={meta.get('hilo.t_hist')}`, `hilo.t_future={meta.get('hilo.t_future')}`, "
        f"`hilo.maneuvers={meta.get('hilo.maneuvers')}`.",
        "",
        "## Training data",
        "",
    ]
    if trained is None or trained_raw == UNTRAINED:
        out.append(f"`hilo.trained_on`: {trained_raw} (no training: a seeded initialisation).")
    else:
        out += ["Recorded by `hilo-sumo record`, every vehicle (docs/dataset.md): driven by SUMO's own "
                "drivers with their logged futures, or driven by a model through hilod with the recovery "
                "expert's rollouts as futures (co-training, docs/cotraining.md):", "",
                "| dataset | scenario | seed | sim steps | record every | driven by | futures | scenes | rows |",
                "|---|---|---|---|---|---|---|---|---|"]
        for d in trained.get("datasets", []):
            out.append(f"| {d.get('name')} | {d.get('scenario')} | {d.get('seed')} | {d.get('steps')} | "
                       f"{d.get('record_every')} | {_driver(d.get('driver', 'sumo'))} | "
                       f"{d.get('label', 'logged')} | {d.get('scenes')} | {d.get('rows')} |")
        split = train.get("split", {})
        if split:
            out += ["", f"Split by scene: {split.get('train_scenes')} training scenes "
                    f"({split.get('train_rows')} rows); the last 10% of each dataset's scenes "
                    f"({split.get('val_scenes')}) for validation."]
    out += ["", "## Objective and hyper-parameters", ""]
    if train.get("init"):
        out += [f"Fine-tuned from the weights of `{_driver(train['init'])}` (the previous co-training "
                "round), on all the data above.", ""]
    if train:
        loss = train.get("loss", {})
        out += [
            "L_low = L_traj + λs·L_smooth + λc·L_coll + λu·L_ctrl (`hilo_models/losses.py`): "
            "L_traj the mean "
            "distance (m) between the integrated and logged positions plus "
            f"{_fmt(loss.get('heading_weight'))} m/rad × heading error; L_smooth squared jerk and steering "
            "rate; L_coll the overlap of footprint discs with neighbours' logged futures; L_ctrl Huber on "
            "the logged controls (acceleration from the logged speeds, steering from `fut_controls`).",
            "",
            f"λs = {loss.get('smooth_weight')}, λc = {loss.get('coll_weight')}, "
            f"λu = {loss.get('control_weight')}; AdamW lr {train.get('lr')} (warm-up "
            f"{train.get('warmup_steps')} steps, cosine), weight decay {train.get('weight_decay')}, "
            f"gradient clip {train.get('grad_clip')}; {train.get('steps')} steps of ~"
            f"{train.get('rows_per_batch')} rows (whole scenes), {train.get('epochs')} epochs, seed "
            f"{train.get('seed')}.",
        ]
        if loss.get("startup_weight"):
            out += ["", f"Rows that move off from rest (speed now below {loss.get('rest_speed')} m/s, "
                    f"the target above {loss.get('startup_speed')} m/s) count 1 + "
                    f"{loss.get('startup_weight')} times in L_traj and L_ctrl."]
        if loss.get("changepoint_weight"):
            out += ["", f"Other rows whose target's mean acceleration over its first "
                    f"{loss.get('changepoint_horizon')} steps departs from the acceleration now by "
                    f"more than {loss.get('changepoint_accel')} m/s² count 1 + "
                    f"{loss.get('changepoint_weight')} times in L_traj and L_ctrl."]
        if loss.get("exec_weight"):
            accel = (f" plus {loss.get('exec_accel')} × that of the acceleration error"
                     if loss.get("exec_accel") else "")
            out += ["", f"L_exec with λe = {loss.get('exec_weight')}: the first control step, the one the "
                    "daemon executes, against the expert's on the expert-labelled rows (Huber of the "
                    f"lateral-acceleration error{accel}, m/s²)."]
        if train.get("logged_share"):
            out += ["", f"Rows with SUMO's logged futures kept at no less than "
                    f"{train['logged_share']:.0%} of the training rows (their scenes repeated "
                    f"{train.get('logged_repeat')} times)."]
        if variant == "command" and "commands" in train:
            c = train["commands"]
            out += ["", f"Commands per training row: hindsight {c.get('hindsight')}, run-time rule-based "
                    f"{c.get('runtime')}, none {c.get('none')}."]
        final = train.get("final_losses", {})
        if final:
            out += ["", "Final training losses (mean of the last 50 steps): "
                    + ", ".join(f"{k} {_fmt(v, 4)}" for k, v in final.items()) + "."]
    else:
        out.append("Not trained.")
    out += ["", "## Metrics (open loop, 2 s horizon, rows with a complete future)", ""]
    if val:
        out += ["Validation scenes:", "", "| commands | ADE m | FDE m |", "|---|---|---|"]
        for source in ("runtime", "hindsight", "none"):
            if f"ade_{source}" in val:
                out.append(f"| {source} | {_fmt(val[f'ade_{source}'])} | {_fmt(val[f'fde_{source}'])} |")
        out.append(f"\n({val.get('rows')} rows.)")
    held = metrics.get("heldout")
    if held and isinstance(held.get("results"), list):
        names = ", ".join(f"{d.get('name')} ({d.get('scenario')}, seed {d.get('seed')})"
                          for d in held.get("data", []))
        out += ["", f"Held-out recording {names}, {held.get('rows')} rows ({held.get('split')} scenes):", "",
                "| model | commands | ADE m | FDE m |", "|---|---|---|---|"]
        for r in held["results"]:
            out.append(f"| {r.get('model')} | {r.get('commands') or '-'} | {_fmt(r.get('ade'))} | "
                       f"{_fmt(r.get('fde'))} |")
    if not val and not held:
        out.append("None recorded.")
    out += ["", "## Size and latency", "",
            f"{path.stat().st_size:,} bytes; {params:,} parameters; d_model {cfg.d_model}, "
            f"{cfg.n_latents} latents, {cfg.n_step_queries} step queries × {cfg.steps_per_query} steps."]
    if latency:
        out += ["", f"ONNX Runtime {_ort_version()}, B = {LATENCY_BATCH}, synthetic inputs (load average "
                f"{os.getloadavg()[0]:.2f} when measured):", "",
                "| intra-op threads | p50 ms | p99 ms |", "|---|---|---|"]
        for r in latency:
            out.append(f"| {r['threads']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} |")
    out += [
        "",
        "## Limitations",
        "",
    ]
    recorded = trained.get("datasets", []) if isinstance(trained, dict) else []
    if any(d.get("label") == "expert" for d in recorded):
        out += ["- Imitates SUMO's own drivers and, on the states its earlier rounds drove into, the "
                "rule-based recovery expert (co-training, docs/cotraining.md), with that expert's gaps "
                "(docs/expert.md). No learned high level (PPO) yet. The ADE above is open loop; "
                "closed-loop behaviour is measured in docs/cotraining.md, not here."]
    else:
        out += ["- Imitates SUMO's own driver models in the recorded scenarios only; the ADE above is "
                "open loop, and closed-loop behaviour (compounding errors) is measured by the "
                "closed-loop runs, not here.",
                "- No recovery supervision or PPO co-training (the paper's hybrid scheme): pure "
                "imitation with smoothness and collision regularisers."]
    out += [
        "- The collision term uses the neighbours' logged futures, not their reactions.",
        "- Fixed shapes of `hilo.features.v1` (8 neighbours, 16 polylines); do not call with B = 0.",
    ]
    if variant == "command":
        out.append("- At serving it is fed the run-time rule-based commands; its quality depends on them.")
    datasets = trained.get("datasets", []) if isinstance(trained, dict) else []
    cfg_name = trained.get("config", "default") if isinstance(trained, dict) else "default"
    data_args = " ".join(f"../data/{d.get('name')}" for d in datasets) or "../data/NAME"
    out += [
        "",
        "## Reproduce",
        "",
        "```sh",
        "cd models",
        f"../.venv/bin/python -m hilo_models.train --variant {variant} --data {data_args} "
        f"--config {cfg_name} --seed {train.get('seed', 0)} --out ../build/models/{variant}.pt",
        f"../.venv/bin/python -m hilo_models.export --variant {variant} "
        f"--checkpoint ../build/models/{variant}.pt "
        f"--out {path.name} [--metrics-json EVAL.json]",
        f"../.venv/bin/python -m hilo_models.card --onnx {path.name} --out {path.stem}.md --latency",
        "```",
        "",
        "Same data, config, seed, torch version and thread count give the same weights.",
        "",
    ]
    return "\n".join(out)


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hilo_models.card", description=__doc__.split("\n")[0])
    p.add_argument("--onnx", required=True, type=Path, help="exported model")
    p.add_argument("--out", type=Path, help="card to write (default: beside the model, .md)")
    p.add_argument("--latency", action="store_true", help="measure ORT latency at B=300")
    p.add_argument("--iters", type=int, default=200, help="timed runs per latency measurement")
    args = p.parse_args(argv)
    try:
        meta, prov = read_model(args.onnx)
    except CardError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    latency = measure_latency(args.onnx, meta["hilo.variant"], args.iters) if args.latency else None
    out = args.out or args.onnx.with_suffix(".md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_card(args.onnx, meta, prov, latency))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
