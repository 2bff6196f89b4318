"""Tests of the TraCI baseline (`scripts/baseline_traci.py`, `scripts/hilo_np/`), on real SUMO and
real onnxruntime.

(a) Feature parity with hilod: `hilo-sumo record` makes hilod write the exact model inputs of
    every 5th step (with `agent_id` and `step`) while SUMO's drivers drive. The baseline's observe
    mode steps the same scenario (same seed, step length and options) over TraCI, with SUMO's
    drivers, and featurizes the same steps in numpy; every tensor of every agent is compared. The
    recording is the integration tests' (`HILO_DATASET`, default `build/dataset-ci`, made by
    `tests/record.rs`: default scenario, seed 1, 400 steps, every other scene perturbed; only the
    unperturbed scenes are compared); without it one is recorded here with `target/release`.
    SUMO over TraCI and over libsumo run the same simulation bit for bit (every pose is checked
    for exact equality), so the comparison is exact up to f32 rounding (1e-3 abs tolerance;
    measured: 1e-6 on histories, 6e-5 m on waypoints at world coordinates of ~1 km). The one
    freedom allowed is the daemon's: neighbours and polylines at exactly equal distances, when
    there are more than 16 candidates, come in the order of Rust's unstable selection.
(b) A short closed-loop run on the default scenario: the model drives every vehicle, every control
    is finite and applied, and the timing JSON has its keys.

    .venv/bin/python -m pytest scripts/test_baseline.py -q
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import baseline_traci  # noqa: E402
from hilo_np.schema import ACCELERATE, KEEP  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = Path(os.environ.get("HILO_SCENARIO", ROOT / "build/scenarios/grid/grid.sumocfg"))
BIN = Path(os.environ.get("HILO_BIN_DIR", ROOT / "target/release"))
MODEL = ROOT / "models/onnx/wayformer-command.onnx"
TOL = 1e-3  # m for positions; the same absolute tolerance for directions, speeds and 0/1 flags

@pytest.fixture(autouse=True)
def _real_sumo_and_scenario():
    """These tests run the real SUMO: without it they fail and say what to do (no silent skip)."""
    if not (Path(os.environ.get("SUMO_HOME", "")) / "bin/sumo").exists():
        pytest.fail("SUMO_HOME does not name an eclipse-sumo install with bin/sumo: run `make pytest`")
    if not SCENARIO.exists():
        pytest.fail(f"{SCENARIO} missing: run `make scenario`")


# ---- the recording ---------------------------------------------------------------------------


def _load_dataset(root: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Every shard of a `hilo.dataset.v1` recording concatenated; `nbr_id` = neighbours' agent ids."""
    manifest = json.loads((root / "manifest.json").read_text())
    names = ["agent_hist", "agent_attr", "nbr_idx", "nbr_feat", "map_pts", "map_attr", "cmd_maneuver",
             "cmd_waypoints", "cmd_attr", "agent_id", "step", "perturb", "origin"]
    parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
    base = 0
    for shard in manifest["shards"]:
        d = root / shard["path"]
        for n in names:
            a = np.load(d / f"{n}.npy")
            parts[n].append(a + base if n == "nbr_idx" else a)  # shard rows -> rows of the whole
        base += len(parts["step"][-1])
    data = {n: np.concatenate(v) for n, v in parts.items()}
    data["nbr_id"] = data["agent_id"][data["nbr_idx"]]
    return manifest, data


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[dict, dict[str, np.ndarray]]:
    """hilod's recording of the default scenario: the integration tests', or a small one made here."""
    root = Path(os.environ.get("HILO_DATASET", ROOT / "build/dataset-ci"))
    if not (root / "manifest.json").exists():
        if not ((BIN / "hilo-sumo").exists() and (BIN / "hilod").exists()):
            pytest.skip(f"no recording at {root} and no {BIN}/hilo-sumo to make one (make build)")
        root = tmp_path_factory.mktemp("record") / "rec"
        run = subprocess.run(
            [str(BIN / "hilo-sumo"), "record", "--scenario", str(SCENARIO), "--steps", "300", "--seed", "1",
             "--every", "10", "--out", str(root), "--hilod", str(BIN / "hilod"), "--no-progress"],
            capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
    manifest, data = _load_dataset(root)
    assert manifest["schema"] == "hilo.features.v1"
    if Path(manifest["scenario_path"]).resolve() != SCENARIO.resolve():
        pytest.skip(f"the recording is of {manifest['scenario_path']}, not {SCENARIO}")
    return manifest, data


@pytest.fixture(scope="module")
def observed(recording, tmp_path_factory) -> tuple[dict, Path]:
    """The baseline in observe mode over the recording's steps, features dumped at its steps."""
    manifest, _ = recording
    out = tmp_path_factory.mktemp("observe")
    every = manifest["record_every"] * (2 if manifest.get("perturbed") else 1)
    res = baseline_traci.run(baseline_traci.parse([
        "--scenario", str(SCENARIO), "--steps", str(manifest["steps"]), "--seed", str(manifest["seed"]),
        "--dt", str(manifest["dt"]), "--observe", "--dump", str(out / "dump"), "--dump-every", str(every),
        "--out", str(out), "--json", str(out / "b.json"), "--no-progress"]))
    assert res["steps"] == manifest["steps"]
    return res, out / "dump"


# ---- comparing ranked lists with ties ------------------------------------------------------------


#: Rust's `select_nth_unstable` insertion-sorts (stably) up to this many elements (core's
#: `slice::select`); the daemon's neighbour and polyline rankings are stable up to here.
STABLE_UP_TO = 16


def _match_ranked(theirs: np.ndarray, mine_ext: np.ndarray, keys_ext: np.ndarray, n: int,
                  candidates: int) -> tuple[bool, int]:
    """Whether the daemon's first `n` ranked items (`theirs`, (n, F)) are the baseline's.

    `mine_ext` (n + extra, F) are the baseline's items in rank order with their ranking keys (inf =
    padding), out of `candidates`. An item must equal the baseline's at the same rank. Only among
    exactly equal keys, and only when there are more candidates than `select_nth_unstable` sorts
    stably, may the daemon's order differ: then, within a group of equal keys, any order (and, at
    the cut, any members of the group) is correct. Returns (ok, items matched inside a tie group)."""
    used = np.zeros(len(mine_ext), dtype=bool)
    tied = 0
    unstable = candidates > STABLE_UP_TO
    for p in range(n):
        if not unstable or not np.isfinite(keys_ext[p]):
            if not np.allclose(theirs[p], mine_ext[p], atol=TOL, rtol=0):
                return False, tied
            continue
        group = np.flatnonzero(keys_ext == keys_ext[p])
        if len(group) == 1:
            if not np.allclose(theirs[p], mine_ext[p], atol=TOL, rtol=0):
                return False, tied
            used[p] = True
            continue
        tied += 1
        for q in group:
            if not used[q] and np.allclose(theirs[p], mine_ext[q], atol=TOL, rtol=0):
                used[q] = True
                break
        else:
            return False, tied
    return True, tied


def test_match_ranked_accepts_only_reorderings_within_equal_keys():
    items = np.array([[0.0], [1.0], [2.0], [3.0]])
    keys = np.array([1.0, 2.0, 2.0, 2.0], dtype=np.float32)
    many = STABLE_UP_TO + 1
    assert _match_ranked(np.array([[0.0], [2.0]]), items, keys, 2, many) == (True, 1)  # tie at the cut
    assert _match_ranked(np.array([[0.0], [3.0], [1.0]]), items, keys, 3, many) == (True, 2)
    assert not _match_ranked(np.array([[1.0], [0.0]]), items, keys, 2, many)[0]  # distinct keys swapped
    assert not _match_ranked(np.array([[0.0], [2.0], [2.0]]), items, keys, 3, many)[0]  # one item twice
    assert not _match_ranked(np.array([[0.0], [2.5]]), items, keys, 2, many)[0]
    # Few candidates: the daemon's sort is stable, so equal keys keep the baseline's order too.
    assert _match_ranked(np.array([[0.0], [1.0], [2.0]]), items, keys, 3, 4) == (True, 0)
    assert not _match_ranked(np.array([[0.0], [2.0], [1.0]]), items, keys, 3, 4)[0]


# ---- (a) parity -------------------------------------------------------------------------------


def test_numpy_features_reproduce_hilods_dumped_inputs(recording, observed):
    manifest, data = recording
    _, dump = observed
    stats = {"scenes": 0, "rows": 0, "nbr_rows_stable": 0, "map_rows_stable": 0, "nbr_tied": 0, "map_tied": 0,
             "cmd_rows": 0}
    failures: list[str] = []
    worst: dict[str, float] = {}
    for f in sorted(dump.glob("step_*.npz")):
        step = int(f.stem.split("_")[1])
        rows = np.flatnonzero(data["step"] == step)
        if len(rows) == 0 or np.any(data["perturb"][rows] != 0):
            continue  # no vehicle yet, or a perturbed scene (its histories were displaced on purpose)
        z = dict(np.load(f))
        stats["scenes"] += 1
        mine = {int(a): i for i, a in enumerate(z["agent_id"])}
        ids = data["agent_id"][rows]
        assert set(mine) == set(ids.tolist()), f"step {step}: agents differ: {set(mine) ^ set(ids.tolist())}"
        r = np.array([mine[int(a)] for a in ids])
        stats["rows"] += len(rows)
        # TraCI and libsumo run the same simulation bit for bit: every pose hilod saw (the origin of
        # each row's frame, f32 widened to f64) is exactly the one the baseline read.
        for n, col in (("x", 0), ("y", 1), ("heading", 2)):
            same = z[n][r].astype(np.float64) == data["origin"][rows, col]
            if not same.all():
                failures.append(f"step {step}: {n} of {int((~same).sum())} agents not bit-identical")
        # Tensors without ranking: elementwise.
        for name in ("agent_hist", "agent_attr"):
            err = np.abs(data[name][rows].astype(np.float64) - z[name][r]).reshape(len(rows), -1).max(1)
            worst[name] = max(worst.get(name, 0.0), float(err.max()))
            for j in np.flatnonzero(err > TOL)[:3]:
                failures.append(f"step {step} agent {ids[j]}: {name} differs by {err[j]:.3g}")
        # Neighbours (agent id + features) and polylines (points + attributes), nearest first.
        nbr_id_ext = np.where(z["nbr_idx_ext"] >= 0, z["agent_id"][z["nbr_idx_ext"]], -1)
        stats["nbr_rows_stable"] += int((z["nbr_count"][r] <= STABLE_UP_TO).sum())
        stats["map_rows_stable"] += int((z["map_count"][r] <= STABLE_UP_TO).sum())
        for j, (row, i) in enumerate(zip(rows, r)):
            theirs = np.concatenate([data["nbr_id"][row][:, None], data["nbr_feat"][row]], 1)
            ext = np.concatenate([nbr_id_ext[i][:, None], z["nbr_feat_ext"][i]], 1)
            ok, tied = _match_ranked(theirs, ext, z["nbr_key_ext"][i], theirs.shape[0], z["nbr_count"][i])
            stats["nbr_tied"] += tied
            if not ok:
                failures.append(f"step {step} agent {ids[j]}: neighbours differ:\n  hilod {theirs[:, :3]}\n"
                                f"  numpy {ext[:, :3]}")
            theirs = np.concatenate([data["map_pts"][row].reshape(16, -1), data["map_attr"][row]], 1)
            ext = np.concatenate([z["map_pts_ext"][i].reshape(len(z["map_key_ext"][i]), -1),
                                  z["map_attr_ext"][i]], 1)
            ok, tied = _match_ranked(theirs, ext, z["map_key_ext"][i], theirs.shape[0], z["map_count"][i])
            stats["map_tied"] += tied
            if not ok:
                failures.append(f"step {step} agent {ids[j]}: polylines differ")
        # Commands: where hilod's rules chose the free-road branch (keep / accelerate), the
        # baseline's command must be the same command.
        free = np.isin(data["cmd_maneuver"][rows], [KEEP, ACCELERATE])
        stats["cmd_rows"] += int(free.sum())
        for name in ("cmd_maneuver", "cmd_attr", "cmd_waypoints"):
            err = np.abs(data[name][rows][free].astype(np.float64) - z[name][r][free])
            err = err.reshape(int(free.sum()), -1).max(1) if free.any() else err
            if free.any():
                worst[name] = max(worst.get(name, 0.0), float(err.max()))
            for j in np.flatnonzero(err > TOL)[:3]:
                failures.append(f"step {step} agent {ids[free][j]}: {name} differs by {err[j]:.3g}")
    print(f"\nparity: {stats}, worst abs errors {worst}")
    assert not failures, f"{len(failures)} mismatches, first: " + "\n".join(failures[:5])
    # Not vacuous: a real number of scenes, agents and free-road commands were compared.
    assert stats["scenes"] >= 10 and stats["rows"] >= 500 and stats["cmd_rows"] >= 100, stats


def test_the_model_gives_the_same_controls_on_the_baselines_features(recording, observed):
    """End to end: the ONNX model run on the baseline's tensors (with hilod's commands, which the
    baseline ports only in part) gives the controls it gives on hilod's dumped tensors.

    Left out: agents that see other polylines or neighbours than hilod's (the parity test checks
    that those differ only inside a group of exactly equal distances cut at M or K: the daemon's
    unstable selection picks which members make the cut) and the agents that have them as
    neighbours. Agents that see the same items in another order must get the same controls: the
    model is permutation invariant over polylines and neighbours."""
    def same_sets(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Per row: whether the items (axis 1) of `x` and `y` are the same up to order."""
        def canon(v):
            o = np.lexsort(np.round(v, 2).transpose(2, 0, 1)[::-1], axis=-1)
            return np.take_along_axis(v, o[..., None], 1)
        return (np.abs(canon(x) - canon(y)) <= TOL).all((1, 2))

    _, data = recording
    _, dump = observed
    model, names = baseline_traci.load_model(MODEL)
    compared = left_out = 0
    worst = 0.0
    for f in sorted(dump.glob("step_*.npz")):
        step = int(f.stem.split("_")[1])
        rows = np.flatnonzero(data["step"] == step)
        if len(rows) == 0 or np.any(data["perturb"][rows] != 0):
            continue
        z = dict(np.load(f))
        pos = {int(a): i for i, a in enumerate(z["agent_id"])}
        r = np.array([pos[int(a)] for a in data["agent_id"][rows]])
        inv = np.empty_like(r)
        inv[r] = np.arange(len(r))
        theirs = {n: data[n][rows] for n in names}
        theirs["nbr_idx"] = data["nbr_idx"][rows] - rows[0]  # a scene's rows are contiguous
        mine = {n: z[n][r] for n in names}
        mine["nbr_idx"] = inv[z["nbr_idx"][r]]
        for n in ("cmd_maneuver", "cmd_waypoints", "cmd_attr"):
            mine[n] = theirs[n]
        items = lambda d: np.concatenate([d["map_pts"].reshape(len(r), 16, -1), d["map_attr"]], 2)  # noqa: E731
        nbrs = lambda d: np.concatenate([d["nbr_idx"][..., None], d["nbr_feat"]], 2)  # noqa: E731
        other = ~(same_sets(items(theirs), items(mine)) & same_sets(nbrs(theirs), nbrs(mine)))
        affected = other | other[mine["nbr_idx"]].any(1)
        a = model.run(None, theirs)[0]
        b = model.run(None, mine)[0]
        err = np.abs(a - b).reshape(len(r), -1).max(1)[~affected]
        compared += len(err)
        left_out += int(affected.sum())
        if len(err):
            worst = max(worst, float(err.max()))
    print(f"\ncontrols: {compared} agents compared, worst |diff| {worst:.3g}; {left_out} left out (ties at the cut)")
    assert compared >= 500 and compared >= 2 * left_out, (compared, left_out)
    assert worst < 1e-4


# ---- (b) a closed-loop run -----------------------------------------------------------------------


def test_a_short_run_drives_every_vehicle_with_finite_controls(tmp_path):
    out = tmp_path / "run"
    baseline_traci.main(["--scenario", str(SCENARIO), "--steps", "30", "--model", str(MODEL), "--seed", "42",
                         "--out", str(out), "--json", str(out / "b.json"), "--no-progress"])
    res = json.loads((out / "b.json").read_text())
    for key in ("scenario", "steps", "agents", "python_step_ms", "stages_ms"):
        assert key in res, key
    assert res["steps"] == 30
    assert set(res["agents"]) >= {"mean", "max"} and res["agents"]["max"] > 0
    assert set(res["python_step_ms"]) == {"p50", "p99", "p999", "max"}
    assert set(res["stages_ms"]) == {"read", "features", "model", "apply", "sumo_step"}
    assert all(np.isfinite(v) and v >= 0 for v in res["python_step_ms"].values())
    assert res["python_step_ms"]["p50"] <= res["python_step_ms"]["p99"] <= res["python_step_ms"]["max"]
    # Every vehicle of every step got a finite control and was placed with it.
    assert res["controls"]["rows"] == res["controlled_vehicle_steps"] > 0
    assert res["controls"]["finite_fraction"] == 1.0
    assert res["placed_fraction"] == 1.0
    # SUMO wrote its outputs into the run's folder, nothing next to the scenario.
    assert (out / "sumo" / "sumo.log").exists()
    assert not any(p.name == "sumo.log" for p in SCENARIO.parent.iterdir())


def test_the_cli_writes_the_json_and_a_short_progress(tmp_path):
    out = tmp_path / "cli"
    run = subprocess.run([sys.executable, str(ROOT / "scripts/baseline_traci.py"), "--scenario", str(SCENARIO),
                          "--steps", "5", "--model", str(MODEL), "--out", str(out), "--json", str(out / "x.json")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads((out / "x.json").read_text())["steps"] == 5
    assert len(run.stderr.splitlines()) <= 3 and run.stdout == ""
    shutil.rmtree(out)
