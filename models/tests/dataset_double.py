"""A test double of `hilod --record-dataset`: small deterministic `hilo.dataset.v1` folders.

Follows docs/dataset.md: manifest.json, shards/shard_NNNNN/{meta.json, *.npy}; every array
of the format with its dtype and shape; nbr_idx shard-global and inside the row's scene.
Scenes: agents on parallel lanes of a straight road (rotated and shifted in the world per
scene), each driving a future from the bicycle model under a per-agent manoeuvre
(accelerate, yield/stop, keep, optional gentle steering), so `fut_controls` integrate
exactly to `fut_pose` and the hindsight command explains the future. Some agents leave
before the future is complete. Not a featurizer: just plausible, consistent values.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hilo_models import schema

LANE_WIDTH = 3.5  # m between parallel lanes
RECORD_EVERY = 10  # steps between recorded scenes


def bicycle_step(x, y, h, v, a, d, wb, dt=schema.DT):
    """numpy mirror of hilo_wire::kinematics::step (arrays of agents)."""
    a = np.clip(a, -9.0, 4.0)
    d = np.clip(d, -0.6, 0.6)
    v1 = np.maximum(v + a * dt, 0.0)
    vm = 0.5 * (v + v1)
    turn = vm * np.sin(d) / wb * dt
    direction = h + 0.5 * turn + d
    return x + vm * np.cos(direction) * dt, y + vm * np.sin(direction) * dt, h + turn, v1


def inverse_controls(pose, v0, wb, dt=schema.DT):
    """numpy mirror of hilo_wire::kinematics::inverse along each logged future (n, T_F, 4)."""
    prev = np.concatenate([np.stack([np.zeros_like(v0)] * 3 + [v0], -1)[:, None], pose[:, :-1]], 1)
    accel = (pose[..., 3] - prev[..., 3]) / dt
    vm = 0.5 * (pose[..., 3] + prev[..., 3])
    dh = np.angle(np.exp(1j * (pose[..., 2] - prev[..., 2])))
    s = np.clip(dh * wb[:, None] / np.maximum(vm, 1e-9) / dt, -1.0, 1.0)
    steer = np.where(vm < 0.1, 0.0, np.arcsin(s))
    return np.stack([np.clip(accel, -9.0, 4.0), np.clip(steer, -0.6, 0.6)], -1)


def _scene(rng: np.random.Generator, n: int, step: int, first_id: int) -> dict[str, np.ndarray]:
    k_nbr = schema.K
    lane = rng.integers(0, 3, n)  # (n,)
    s_along = np.zeros(n)
    for ln in range(3):  # spaced along each lane: no footprint overlap now
        idx = np.flatnonzero(lane == ln)
        s_along[idx] = np.cumsum(rng.uniform(14.0, 30.0, len(idx)))
    theta_s = rng.uniform(-np.pi, np.pi)  # road direction in the world
    base = rng.uniform(-500.0, 500.0, 2)
    rot = np.array([[np.cos(theta_s), -np.sin(theta_s)], [np.sin(theta_s), np.cos(theta_s)]])
    road = np.stack([s_along, lane * LANE_WIDTH], -1)  # (n, 2) road frame
    world = base + road @ rot.T  # (n, 2)
    origin = np.concatenate([world, np.full((n, 1), theta_s)], -1)  # (n, 3) float64

    length = np.where(rng.uniform(size=n) < 0.1, 10.0, rng.uniform(4.0, 5.0, n)).astype(np.float32)
    width = np.full(n, 1.8, np.float32)
    v0 = rng.uniform(0.0, 14.0, n)
    maneuver = rng.choice([0, 1, 2, 3], n, p=[0.4, 0.25, 0.25, 0.1])  # keep, accelerate, yield, stop
    accel = np.select([maneuver == 1, maneuver == 2, maneuver == 3], [1.5, -1.5, -4.0], 0.0)
    steer_amp = np.where(rng.uniform(size=n) < 0.3, rng.uniform(-0.03, 0.03, n), 0.0)

    t_f = schema.T_F
    ctrl = np.zeros((n, t_f, 2))
    ctrl[:, :, 0] = accel[:, None]
    ctrl[:, :, 1] = steer_amp[:, None] * np.sin(np.linspace(0, np.pi, t_f))[None, :]
    pose = np.zeros((n, t_f, 4))
    x = y = h = np.zeros(n)
    v = v0.copy()
    wb = np.maximum(0.6 * length, 1.0)
    for k in range(t_f):
        x, y, h, v = bicycle_step(x, y, h, v, ctrl[:, k, 0], ctrl[:, k, 1], wb)
        pose[:, k] = np.stack([x, y, h, v], -1)
    ctrl = inverse_controls(pose, v0, wb)  # what the daemon records: the inverse of the poses
    leave = np.where(rng.uniform(size=n) < 0.1, rng.integers(1, t_f, n), t_f)  # (n,) steps present
    valid = (np.arange(t_f)[None, :] < leave[:, None]).astype(np.float32)  # (n, T_F)
    pose *= valid[..., None]
    ctrl *= valid[..., None]
    complete = leave == t_f

    hist = np.zeros((n, schema.T_H, 8), np.float32)
    t_ago = (schema.T_H - 1 - np.arange(schema.T_H)) * schema.DT
    hist[:, :, 0] = -v0[:, None] * t_ago
    hist[:, :, 2] = 1.0
    hist[:, :, 4] = v0[:, None]
    hist[:, :, 7] = 1.0
    attr = np.stack([length, width, np.full(n, 13.89), np.ones(n)], -1).astype(np.float32)

    dist = np.linalg.norm(world[:, None] - world[None, :], axis=-1)  # (n, n)
    np.fill_diagonal(dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :k_nbr]  # (n, <=K)
    nbr_idx = np.tile(np.arange(n)[:, None], (1, k_nbr))
    nbr_feat = np.zeros((n, k_nbr, 8), np.float32)
    for i in range(n):
        for slot, j in enumerate(order[i]):
            if not np.isfinite(dist[i, j]) or dist[i, j] > 60.0:
                continue
            d_road = road[j] - road[i]  # same heading: agent frame == road frame
            nbr_idx[i, slot] = j
            nbr_feat[i, slot] = [d_road[0], d_road[1], 1.0, 0.0, v0[j], 0.0, length[j], 1.0]

    pts = np.zeros((n, schema.M, schema.L, 4), np.float32)
    map_attr = np.zeros((n, schema.M, 8), np.float32)
    for m, dy in enumerate((0.0, LANE_WIDTH, -LANE_WIDTH)):
        pts[:, m, :, 0] = 2.0 * np.arange(schema.L)
        pts[:, m, :, 1] = dy
        pts[:, m, :, 2] = 1.0
        map_attr[:, m] = [13.89, LANE_WIDTH, float(m == 0), 0, 0, 1, float(m == 0), 1]

    v_t = pose[:, -1, 3]
    hs_man = np.where(v_t < 0.5, 3, np.where(v_t < v0 - 1, 2, np.where(v_t > v0 + 1, 1, 0)))
    hs_wp = pose[:, 1::2, :2].astype(np.float32)  # (n, W, 2): one per 0.2 s
    hs_attr = np.stack([v_t * complete, complete], -1).astype(np.float32)
    hs_man = np.where(complete, hs_man, 0)
    hs_wp *= complete[:, None, None]
    noisy = rng.uniform(size=n) < 0.3  # the run-time policy is sometimes wrong
    cmd_man = np.where(noisy, 0, maneuver)
    target = np.where(cmd_man == 1, v0 + 3, np.where(cmd_man == 2, np.maximum(v0 - 3, 0), v0))
    target = np.where(cmd_man == 3, 0.0, target)
    t_wp = 0.2 * (1 + np.arange(schema.W))
    cmd_wp = np.zeros((n, schema.W, 2), np.float32)
    cmd_wp[:, :, 0] = 0.5 * (v0 + target)[:, None] * t_wp[None, :]
    return {
        "agent_hist": hist,
        "agent_attr": attr,
        "nbr_idx": nbr_idx.astype(np.int64),
        "nbr_feat": nbr_feat,
        "map_pts": pts,
        "map_attr": map_attr,
        "cmd_maneuver": cmd_man.astype(np.int64),
        "cmd_waypoints": cmd_wp,
        "cmd_attr": np.stack([target, np.ones(n)], -1).astype(np.float32),
        "hs_maneuver": hs_man.astype(np.int64),
        "hs_waypoints": hs_wp,
        "hs_attr": hs_attr,
        "fut_pose": pose.astype(np.float32),
        "fut_valid": valid,
        "fut_controls": ctrl.astype(np.float32),
        "origin": origin.astype(np.float64),
        "agent_id": np.arange(first_id, first_id + n, dtype=np.int64),
        "step": np.full(n, step, np.int64),
    }


def write_dataset(root: Path, shards: int = 2, scenes_per_shard: int = 5, seed: int = 0,
                  agents: tuple[int, int] = (12, 30), scenario: str = "synthetic") -> Path:
    """Write a dataset folder at `root` (created) and return it."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    entries = []
    step = 20
    total_rows = total_scenes = 0
    for s in range(shards):
        scenes = []
        for _ in range(scenes_per_shard):
            scenes.append(_scene(rng, int(rng.integers(*agents)), step, 1000 * step))
            step += RECORD_EVERY
        arrays = {k: np.concatenate([sc[k] for sc in scenes]) for k in scenes[0]}
        sizes = [len(sc["step"]) for sc in scenes]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        arrays["nbr_idx"] = arrays["nbr_idx"] + np.repeat(offsets[:-1], sizes)[:, None]
        arrays["scene_offsets"] = offsets
        rel = f"shards/shard_{s:05d}"
        folder = root / rel
        folder.mkdir(parents=True, exist_ok=True)
        for name, arr in arrays.items():
            np.save(folder / f"{name}.npy", arr)
        rows = int(offsets[-1])
        meta = {"format": "hilo.dataset.v1", "schema": schema.SCHEMA_ID, "session": f"s{seed}",
                "scenes": len(scenes), "rows": rows, "first_step": int(arrays["step"][0]),
                "last_step": int(arrays["step"][-1]), "t_future": schema.T_F, "dt": schema.DT}
        (folder / "meta.json").write_text(json.dumps(meta))
        entries.append({"path": rel, "scenes": len(scenes), "rows": rows})
        total_rows += rows
        total_scenes += len(scenes)
    manifest = {"format": "hilo.dataset.v1", "schema": schema.SCHEMA_ID, "scenario": scenario,
                "scenario_path": f"scenarios/{scenario}", "seed": seed, "steps": step,
                "record_every": RECORD_EVERY, "dt": schema.DT, "scenes": total_scenes,
                "rows": total_rows, "shards": entries}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root
