"""Synthetic inputs of schema v1: plausible values with padding, for tests, export and benchmarks.

Not training data (training data are recorded by the daemon, docs/dataset.md).
"""

from __future__ import annotations

import numpy as np

from . import schema


def synthetic_inputs(batch: int, variant: str = "command", seed: int = 0) -> dict[str, np.ndarray]:
    """A dict input name -> array with the contract's dtype and shape (batch, ...).

    Agents drive forward at 0-15 m/s with some invalid history steps, a few
    padded neighbours (self index, valid 0) and padded polylines/points.
    """
    rng = np.random.default_rng(seed)
    b = batch
    speed = rng.uniform(0.0, 15.0, b).astype(np.float32)  # (B,)

    t_ago = (schema.T_H - 1 - np.arange(schema.T_H)) * schema.DT  # (T_H,) seconds before now
    hist = np.zeros((b, schema.T_H, 8), np.float32)  # (B, T_H, 8)
    hist[:, :, 0] = -speed[:, None] * t_ago  # x behind the bumper
    hist[:, :, 1] = rng.normal(0.0, 0.1, (b, schema.T_H))  # y
    hist[:, :, 2] = 1.0  # cos
    hist[:, :, 4] = speed[:, None]  # speed
    hist[:, :, 5] = rng.normal(0.0, 0.5, (b, schema.T_H))  # accel
    hist[:, :, 6] = rng.normal(0.0, 0.05, (b, schema.T_H))  # yaw rate
    hist[:, :, 7] = 1.0
    n_missing = rng.integers(0, schema.T_H, b)  # (B,) oldest steps not yet observed
    missing = np.arange(schema.T_H)[None, :] < n_missing[:, None]  # (B, T_H)
    hist[missing] = 0.0

    attr = np.stack(
        [
            rng.uniform(3.5, 12.0, b),  # length
            rng.uniform(1.6, 2.6, b),  # width
            rng.choice([8.33, 13.89, 22.22], b),  # lane speed limit
            rng.integers(0, 2, b),  # controlled
        ],
        axis=-1,
    ).astype(np.float32)  # (B, 4)

    nbr_idx = rng.integers(0, b, (b, schema.K)).astype(np.int64)  # (B, K)
    nbr_valid = rng.uniform(size=(b, schema.K)) < 0.7  # (B, K)
    nbr_idx = np.where(nbr_valid, nbr_idx, np.arange(b)[:, None]).astype(np.int64)
    theta = rng.normal(0.0, 0.5, (b, schema.K))  # (B, K)
    nbr = np.stack(
        [
            rng.uniform(-40.0, 40.0, (b, schema.K)),  # dx
            rng.uniform(-15.0, 15.0, (b, schema.K)),  # dy
            np.cos(theta),
            np.sin(theta),
            rng.uniform(-2.0, 15.0, (b, schema.K)),  # vx
            rng.normal(0.0, 1.0, (b, schema.K)),  # vy
            rng.uniform(3.5, 12.0, (b, schema.K)),  # length
            np.ones((b, schema.K)),
        ],
        axis=-1,
    ).astype(np.float32)  # (B, K, 8)
    nbr[~nbr_valid] = 0.0

    pts = np.zeros((b, schema.M, schema.L, 4), np.float32)  # (B, M, L, 4)
    phi = rng.normal(0.0, 0.3, (b, schema.M, 1))  # (B, M, 1) lane heading
    s = 2.0 * np.arange(schema.L)[None, None, :]  # (1, 1, L) metres along the lane
    x0 = rng.uniform(-20.0, 30.0, (b, schema.M, 1))
    y0 = rng.uniform(-12.0, 12.0, (b, schema.M, 1))
    pts[..., 0] = x0 + s * np.cos(phi)
    pts[..., 1] = y0 + s * np.sin(phi)
    pts[..., 2] = np.cos(phi)
    pts[..., 3] = np.sin(phi)
    n_pts = rng.integers(2, schema.L + 1, (b, schema.M, 1))  # (B, M, 1) real points
    pts[np.arange(schema.L)[None, None, :] >= n_pts] = 0.0
    map_valid = rng.uniform(size=(b, schema.M)) < 0.8  # (B, M)
    pts[~map_valid] = 0.0
    light = rng.integers(0, 4, (b, schema.M))  # 0 none, 1 red, 2 yellow, 3 green
    map_attr = np.stack(
        [
            rng.choice([8.33, 13.89, 22.22], (b, schema.M)),  # speed limit
            rng.uniform(2.8, 3.6, (b, schema.M)),  # width
            rng.integers(0, 2, (b, schema.M)),  # on route
            light == 1,
            light == 2,
            light == 3,
            np.broadcast_to(np.arange(schema.M)[None, :] == 0, (b, schema.M)),  # current lane first
            np.ones((b, schema.M)),
        ],
        axis=-1,
    ).astype(np.float32)  # (B, M, 8)
    map_attr[~map_valid] = 0.0

    out = {
        "agent_hist": hist,
        "agent_attr": attr,
        "nbr_idx": nbr_idx,
        "nbr_feat": nbr,
        "map_pts": pts,
        "map_attr": map_attr,
    }
    if variant == "command":
        target = rng.uniform(0.0, 15.0, b).astype(np.float32)  # (B,)
        t_wp = 0.2 * (1 + np.arange(schema.W))  # (W,)
        wp = np.zeros((b, schema.W, 2), np.float32)  # (B, W, 2)
        wp[:, :, 0] = target[:, None] * t_wp
        wp[:, :, 1] = rng.normal(0.0, 0.5, (b, 1)) * t_wp
        out["cmd_maneuver"] = rng.integers(0, schema.N_MAN, b).astype(np.int64)  # (B,)
        out["cmd_waypoints"] = wp
        out["cmd_attr"] = np.stack([target, np.ones(b, np.float32)], -1).astype(np.float32)
    for spec in schema.inputs_for(variant):
        assert out[spec.name].dtype == spec.dtype and out[spec.name].shape == spec.full_shape(b)
    return out
