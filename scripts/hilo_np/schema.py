"""Constants of the feature schema `hilo.features.v1` (`daemon/src/schema.rs`, docs/features.md)."""

from __future__ import annotations

import numpy as np

SCHEMA_ID = "hilo.features.v1"
T_H = 10  # history steps, oldest first, last = now
T_F = 20  # future control steps
K = 8  # neighbours per agent
M = 16  # lane polylines per agent
L = 8  # points per polyline
L_SPACING = np.float32(2.0)  # m between polyline points
W = 10  # command waypoints
W_DT = np.float32(0.2)  # s between waypoints
D_HIST, D_ATTR, D_NBR, D_PT, D_MAP = 8, 4, 8, 4, 8
DT = 0.1
NBR_RADIUS = np.float32(50.0)
MAP_RADIUS = np.float32(40.0)

#: Model inputs in order: (name, dtype, shape after the batch axis).
INPUTS: list[tuple[str, type, tuple[int, ...]]] = [
    ("agent_hist", np.float32, (T_H, D_HIST)),
    ("agent_attr", np.float32, (D_ATTR,)),
    ("nbr_idx", np.int64, (K,)),
    ("nbr_feat", np.float32, (K, D_NBR)),
    ("map_pts", np.float32, (M, L, D_PT)),
    ("map_attr", np.float32, (M, D_MAP)),
    ("cmd_maneuver", np.int64, ()),
    ("cmd_waypoints", np.float32, (W, 2)),
    ("cmd_attr", np.float32, (2,)),
]

NONE_U32 = 0xFFFFFFFF  # "no lane" / "no slot"
ROUTE_LANES = 6  # route lanes per agent in a request (wire/src/types.rs)

# Manoeuvre codes (wire/src/types.rs `Maneuver`).
KEEP, ACCELERATE, YIELD, STOP, CHANGE_LEFT, CHANGE_RIGHT = range(6)

# Signal codes (wire/src/types.rs `SIGNAL_*`) and SUMO's state characters.
SIGNAL_NONE, SIGNAL_RED, SIGNAL_YELLOW, SIGNAL_GREEN, SIGNAL_GREEN_MINOR, SIGNAL_OFF = range(6)
SIGNAL_OF_CHAR = {"r": 1, "s": 1, "u": 1, "y": 2, "G": 3, "g": 4, "o": 5, "O": 5}

F32_PI = np.float32(np.pi)
F32_TAU = np.float32(2.0 * np.pi)


def wrap_angle(a: np.ndarray | np.float32) -> np.ndarray:
    """`hilo_wire::kinematics::wrap_angle` in f32: to (-pi, pi] (fmod, then one correction)."""
    a = np.fmod(np.asarray(a, dtype=np.float32), F32_TAU)
    a = np.where(a > F32_PI, a - F32_TAU, a)
    return np.where(a <= -F32_PI, a + F32_TAU, a).astype(np.float32)
