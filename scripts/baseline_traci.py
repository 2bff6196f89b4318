#!/usr/bin/env python3
"""The alternative a user would write instead of hilo: one Python loop over TraCI.

Every step it reads the scene from SUMO over TraCI, builds the model's inputs in numpy, runs the
same ONNX model through onnxruntime in Python and places every vehicle where the first control
takes it, then steps SUMO. It is the Python baseline of the benchmark: what a `hilo-sumo run
--control all --model M` step costs when done the obvious way, and `scripts/test_baseline.py`
checks that it computes the same thing.

    .venv/bin/python3 scripts/baseline_traci.py --scenario build/scenarios/grid/grid.sumocfg \
        --steps 1000 --model models/onnx/wayformer-command.onnx --seed 42 \
        --out out/baseline --json out/baseline/baseline.json

What is ported, and from where (all in `scripts/hilo_np/`):

* SUMO start (`sim.py`): the options of `SumoOptions::args` (bridge/src/sumo.rs): `--step-length
  0.1 --seed S --collision.action warn --collision.check-junctions --collision.mingap-factor 0
  --no-step-log --log sumo.log` and the `--output-prefix` that puts every output under
  `OUT` (never next to the scenario); the `sumo` binary of the eclipse-sumo wheel, over TraCI.
* Reads (`sim.py`): every vehicle's position, angle, speed, acceleration, lane and lane position
  (one TraCI variable subscription per vehicle), its route ahead from `getNextLinks` when its lane
  changes, every traffic light's state; the bookkeeping of `bridge/src/scene.rs` exactly (agent ids
  by first appearance; a vehicle placed last step reports the pose it was placed at; otherwise
  acceleration and yaw rate are one-step differences; the first step's acceleration is SUMO's).
* The map (`roadmap.py`): `bridge/src/map.rs` (lanes with internal lanes, successors through the
  via lane, neighbours, traffic-light link slots) and `daemon/src/scene/map.rs` (f32 centrelines,
  arc lengths, projection, the 20 m lane grid and its query order, `match_lane`).
* The daemon's ingest (`features.py`, `session.rs`): lane matching of off-lane agents and of agents
  on a lane against their heading, validation, history rings (restart after a gap).
* Features (`features.py`): `featurizer.rs` for the whole schema `hilo.features.v1`, with each
  agent's path (`path.rs` `Path::follow`, look-ahead horizon + 10 m as in `Tracks::build`).
* Commands: every vehicle gets the command a user would write, "keep to the route at the speed
  limit": `rules::decide`'s free-road branch, ported exactly -- target speed = the lane's limit
  lowered for the curves of the path ahead (`Samples::curve_speed`, at least 1 m/s), manoeuvre
  `accelerate` below 85 % of it else `keep`, and W_ref = `rules::waypoints(path, v, target, None)`
  (the `ramp()` at +1.5 / -3 m/s^2, points along the route's lane centrelines).
* Control (`sim.py`): `control.rs` + `kinematics.rs` -- the first control, clamped, through the
  front-bumper bicycle model (wheelbase max(0.6 length, 1 m)); `moveToXY(keepRoute=3)` (exact
  position on the own route; `keepRoute=2` plus a reroute to the old destination after the step
  for a vehicle 3, 13, 23, ... steps on no lane) and `setSpeed`, speed and lane-change modes 0 on
  the first placement; vehicles placed at the end of their last edge are removed as arrived.

What is simplified (so this loop does less work than hilod, never more):

* The rest of the rule-based command policy: no leaders, stop lines, give-way points or lane
  changes in the commands (hilod's rules yield, stop and change lanes), no Stackelberg ordering.
* No safety shield (hilod caps the model's acceleration behind leaders and at red lights).
* No fallback ladder: a non-finite control hands the vehicle to SUMO for the step (hilod answers
  with its expert); no budget, no metrics, no summary beyond the timing JSON.
* Neighbours and polylines at exactly equal distances (common: a junction's internal lanes start
  at one point) keep the daemon's candidate order, which is its order too as long as it sorts
  stably (up to 16 candidates); beyond that Rust's `select_nth_unstable` may reorder them (the model
  is invariant to that) or, when the cut at M = 16 falls inside such a group, keep other members
  of it (about 2.6 % of the agents of a dense recording, where the controls then differ).

Timing: per step, wall time of the whole step and of its stages `read` (vehicles, routes, arrivals,
signals), `features` (ingest, paths, commands, tensors), `model` (one onnxruntime run, 1 intra-op
thread, like hilod), `apply` (bicycle model and placements) and `sumo_step`. Nearest-rank
percentiles, as hilo's summary.json computes them.

`--observe` lets SUMO's drivers drive (nothing is placed, no model is run) and marks every vehicle
controlled, as `hilo-sumo record` does; with `--dump DIR --dump-every N` it writes the features of
every N-th step to `DIR/step_XXXXX.npz` (plus `agent_id` and the pose `x`, `y`, `heading`, and
the rankings with their ties: see `features.featurize`), for comparison with hilod's recording.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from hilo_np.features import Session, agent_paths, featurize, keep_commands  # noqa: E402
from hilo_np.schema import INPUTS, T_H  # noqa: E402
from hilo_np.sim import TraciSim  # noqa: E402

STAGES = ("read", "features", "model", "apply", "sumo_step")


def percentiles(samples: list[float]) -> dict[str, float]:
    """`Percentiles::of` (bridge/src/summary.rs): nearest rank."""
    if not samples:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    s = sorted(samples)

    def rank(q: float) -> float:
        k = math.ceil(q * len(s))
        return s[min(max(k, 1), len(s)) - 1]

    return {"p50": rank(0.5), "p99": rank(0.99), "p999": rank(0.999), "max": s[-1]}


def load_model(path: Path, threads: int = 1):
    """An onnxruntime session set up like hilod's (`daemon/src/motion/onnx.rs`)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.enable_mem_pattern = False
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    if meta.get("hilo.schema") != "hilo.features.v1":
        raise SystemExit(f"{path}: schema {meta.get('hilo.schema')!r}, expected hilo.features.v1")
    names = [i.name for i in sess.get_inputs()]
    return sess, names


def run(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    sim = TraciSim(Path(args.scenario), args.seed, out / "sumo", dt=args.dt, label=f"baseline-{id(args)}")
    model = names = None
    if not args.observe:
        model, names = load_model(Path(args.model), args.threads)
        # Warm up (hilod warms its model up after loading).
        z = {n: np.zeros((4,) + shape, dtype) for n, dtype, shape in INPUTS}
        z["nbr_idx"][:] = np.arange(4)[:, None]
        for _ in range(3):
            model.run(None, {n: z[n] for n in names})
    try:
        roadmap = sim.road_map()
        sess = Session(roadmap)
        dump = Path(args.dump) if args.dump else None
        if dump:
            dump.mkdir(parents=True, exist_ok=True)
        step_ms: list[float] = []
        stage_ms: dict[str, list[float]] = {s: [] for s in STAGES}
        agents_n: list[int] = []
        placed_total = 0
        controlled_total = 0
        finite_rows = 0
        model_rows = 0
        ctl_min = np.full(2, np.inf)
        ctl_max = np.full(2, -np.inf)
        last_print = time.monotonic()
        steps_done = 0
        for k in range(args.steps):
            t0 = time.perf_counter()
            sim.read(controlled=not args.observe)
            if not args.observe:
                sim.remove_arrived(sim.arrivals())
            signals = sim.signals()
            t1 = time.perf_counter()

            req = sim.agents(all_controlled=args.observe)
            seen, ok = sess.ingest(k, req)
            rows = seen.take(ok)
            feats = None
            want_dump = dump is not None and k % args.dump_every == 0
            if len(rows) and (want_dump or not args.observe):
                paths = agent_paths(roadmap, rows)
                cmd = keep_commands(roadmap, rows, paths)
                if not args.observe:
                    # Commands only for the vehicles driven (all of them with --control all).
                    c = rows.controlled
                    cmd.valid &= c
                feats = featurize(sess, rows, paths, signals, cmd, debug=want_dump)
                if want_dump:
                    np.savez(dump / f"step_{k:05d}.npz", agent_id=rows.id, x=rows.x, y=rows.y,
                             heading=rows.heading, **feats)
            t2 = time.perf_counter()

            controls = None
            if model is not None and feats is not None:
                controls = model.run(None, {n: feats[n] for n in names})[0][:, 0, :]
                fin = np.isfinite(controls).all(1)
                finite_rows += int(fin.sum())
                model_rows += len(controls)
                if fin.any():
                    ctl_min = np.minimum(ctl_min, controls[fin].min(0))
                    ctl_max = np.maximum(ctl_max, controls[fin].max(0))
            t3 = time.perf_counter()

            if not args.observe:
                # Every controlled vehicle: placed through the bicycle model, or released.
                order = [sim.order[i] for i in np.flatnonzero(ok)]
                refused = [sim.tracks[sim.order[i]] for i in np.flatnonzero(~ok)]
                if controls is not None:
                    ctl = rows.controlled
                    driven = [s for s, c in zip(order, ctl) if c]
                    placed_total += sim.apply(driven, controls[ctl, 0], controls[ctl, 1])
                    controlled_total += len(driven)
                for t in refused:
                    sim.release(t)
                controlled_total += len(refused)
            t4 = time.perf_counter()

            sim.step()
            t5 = time.perf_counter()
            steps_done = k + 1
            if k >= args.warmup:
                step_ms.append((t5 - t0) * 1e3)
                for name, (a, b) in zip(STAGES, [(t0, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5)]):
                    stage_ms[name].append((b - a) * 1e3)
                agents_n.append(len(req))
            now = time.monotonic()
            if not args.no_progress and now - last_print >= args.progress_s:
                last_print = now
                recent = step_ms[-50:] or [0.0]
                print(f"[baseline] step {k + 1}/{args.steps}  vehicles {len(req)}  "
                      f"step {np.median(recent):.1f} ms (median of the last {len(recent)})",
                      file=sys.stderr, flush=True)
            if len(req) == 0 and k > 0 and sim.expected() == 0:
                break
    finally:
        sim.close()
    result = {
        "scenario": str(args.scenario),
        "steps": steps_done,
        "warmup": args.warmup,
        "mode": "observe" if args.observe else "control all",
        "seed": args.seed,
        "model": None if args.observe else str(args.model),
        "agents": {"mean": float(np.mean(agents_n)) if agents_n else 0.0,
                   "max": int(max(agents_n)) if agents_n else 0},
        "python_step_ms": percentiles(step_ms),
        "stages_ms": {s: percentiles(v)["p50"] for s, v in stage_ms.items()},
        "stages_ms_p99": {s: percentiles(v)["p99"] for s, v in stage_ms.items()},
        "stage_notes": {
            "sumo_step": "simulationStep over TraCI, including the transfer of every vehicle's "
                         "subscribed variables (returned with the step), and the reroutes after remaps",
            "read": "parsing the subscription results, new vehicles' size and subscription, routes "
                    "(getNextLinks) of vehicles that changed lane, arrivals, traffic-light states",
            "features": "numpy: ingest, paths, keep-at-the-limit commands, the nine input tensors",
            "model": "one onnxruntime run over every vehicle (1 intra-op thread)",
            "apply": "bicycle model, moveToXY + setSpeed per vehicle over TraCI",
        },
        "controlled_vehicle_steps": controlled_total,
        "placed_fraction": placed_total / controlled_total if controlled_total else 0.0,
        "controls": {"rows": model_rows, "finite_fraction": finite_rows / model_rows if model_rows else 0.0,
                     "accel_range": [float(ctl_min[0]), float(ctl_max[0])] if model_rows else None,
                     "steer_range": [float(ctl_min[1]), float(ctl_max[1])] if model_rows else None},
        "history_steps": T_H,
    }
    return result


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", required=True, help=".sumocfg file")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--model", default="models/onnx/wayformer-command.onnx", help="ONNX motion model")
    p.add_argument("--seed", type=int, default=42, help="SUMO's seed (hilo-sumo's default is 42)")
    p.add_argument("--out", required=True, help="output folder (SUMO's outputs go to OUT/sumo)")
    p.add_argument("--json", required=True, help="where to write the timing JSON")
    p.add_argument("--warmup", type=int, default=0, help="steps left out of the statistics")
    p.add_argument("--dt", type=float, default=0.1)
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--observe", action="store_true",
                   help="SUMO's drivers drive; no model; every vehicle marked controlled (as hilo-sumo record)")
    p.add_argument("--dump", help="with --observe: write the features of every --dump-every step here")
    p.add_argument("--dump-every", type=int, default=10)
    p.add_argument("--progress-s", type=float, default=5.0, help="seconds between progress lines")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    result = run(args)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    s = result["python_step_ms"]
    print(f"[baseline] {result['steps']} steps, {result['agents']['mean']:.0f} vehicles mean "
          f"({result['agents']['max']} max): step p50 {s['p50']:.2f} ms, p99 {s['p99']:.2f} ms, "
          f"max {s['max']:.2f} ms -> {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
