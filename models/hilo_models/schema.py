"""Feature schema `hilo.features.v1`: the Python side's one source of truth.

Mirrors `docs/features.md` (the contract with the daemon's featurizer). Every
other module takes names, shapes, dtypes and constants from here; nothing else
spells out a tensor shape of the contract.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEMA_ID = "hilo.features.v1"  # must equal the daemon's schema id
KIND = "motion"  # `hilo.kind` of every model of this package

T_H = 10  # history steps (1.0 s at DT), oldest first, last = now
T_F = 20  # future control steps (2.0 s)
K = 8  # nearest neighbours per agent
M = 16  # nearest lane polylines per agent
L = 8  # points per polyline (2 m apart)
W = 10  # command waypoints (one per 0.2 s at the target speed)
DT = 0.1  # seconds per step
MANEUVERS = ("keep", "accelerate", "yield", "stop", "change_left", "change_right")
N_MAN = len(MANEUVERS)  # 6 manoeuvre codes, index = code

# Per-step features of `agent_hist`.
HIST_FEATURES = ("x", "y", "cos", "sin", "speed", "accel", "yaw_rate", "valid")
# Per-agent features of `agent_attr`.
ATTR_FEATURES = ("length", "width", "lane_speed_limit", "controlled")
# Per-neighbour features of `nbr_feat`.
NBR_FEATURES = ("dx", "dy", "cos", "sin", "vx", "vy", "length", "valid")
# Per-point features of `map_pts`.
POINT_FEATURES = ("x", "y", "cos", "sin")
# Per-polyline features of `map_attr`.
MAP_FEATURES = ("speed_limit", "width", "on_route", "red", "yellow", "green", "current", "valid")
# Per-agent features of `cmd_attr`.
CMD_FEATURES = ("target_speed", "valid")

BATCH_AXIS = "B"  # the name of the one dynamic axis (axis 0 of every tensor)

VARIANTS = ("command", "passive")  # model variants of this package


@dataclass(frozen=True)
class TensorSpec:
    """One named tensor of the contract; `shape` omits the leading batch axis B."""

    name: str  # input or output name in the ONNX graph
    dtype: np.dtype  # numpy dtype (float32 or int64)
    shape: tuple[int, ...]  # shape after the batch axis

    def full_shape(self, batch: int) -> tuple[int, ...]:
        """Shape with the batch axis, (batch, *shape)."""
        return (batch, *self.shape)


F32 = np.dtype(np.float32)
I64 = np.dtype(np.int64)

PASSIVE_INPUTS = (
    TensorSpec("agent_hist", F32, (T_H, len(HIST_FEATURES))),  # (B, T_H, 8)
    TensorSpec("agent_attr", F32, (len(ATTR_FEATURES),)),  # (B, 4)
    TensorSpec("nbr_idx", I64, (K,)),  # (B, K)
    TensorSpec("nbr_feat", F32, (K, len(NBR_FEATURES))),  # (B, K, 8)
    TensorSpec("map_pts", F32, (M, L, len(POINT_FEATURES))),  # (B, M, L, 4)
    TensorSpec("map_attr", F32, (M, len(MAP_FEATURES))),  # (B, M, 8)
)
COMMAND_INPUTS = PASSIVE_INPUTS + (
    TensorSpec("cmd_maneuver", I64, ()),  # (B,)
    TensorSpec("cmd_waypoints", F32, (W, 2)),  # (B, W, 2)
    TensorSpec("cmd_attr", F32, (len(CMD_FEATURES),)),  # (B, 2)
)
OUTPUT = TensorSpec("controls", F32, (T_F, 2))  # (B, T_F, 2): accel m/s², steer rad

# Index of the valid flag in the feature axis of each tensor that has one.
HIST_VALID = HIST_FEATURES.index("valid")
NBR_VALID = NBR_FEATURES.index("valid")
MAP_VALID = MAP_FEATURES.index("valid")
CMD_VALID = CMD_FEATURES.index("valid")


def inputs_for(variant: str) -> tuple[TensorSpec, ...]:
    """The ordered input specs of a model variant ("command" or "passive")."""
    if variant == "command":
        return COMMAND_INPUTS
    if variant == "passive":
        return PASSIVE_INPUTS
    raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")


def input_names(variant: str) -> tuple[str, ...]:
    """The ordered input names of a model variant."""
    return tuple(spec.name for spec in inputs_for(variant))
