"""Input scaling: raw SI features (agent frame) to roughly unit-range values.

The daemon sends raw SI units; models do their own scaling (docs/features.md).
Each tensor's features are divided by a fixed per-feature scale. The division
is folded into the weights of the first linear layer that reads the features
(`ScaledLinear`), so it costs no ONNX op at inference: for that layer,
W·(x / s) + b = (W / s)·x + b exactly.
"""

from __future__ import annotations

import torch
from torch import nn

from . import schema

# agent_hist: x, y, cos, sin, speed, accel, yaw rate, valid
HIST_SCALE = (20.0, 5.0, 1.0, 1.0, 15.0, 3.0, 0.5, 1.0)
# agent_attr: length, width, lane speed limit, controlled
ATTR_SCALE = (5.0, 2.0, 15.0, 1.0)
# nbr_feat: dx, dy, cos, sin, vx, vy, length, valid
NBR_SCALE = (30.0, 30.0, 1.0, 1.0, 15.0, 15.0, 5.0, 1.0)
# map_pts: x, y, cos, sin
POINT_SCALE = (40.0, 40.0, 1.0, 1.0)
# map_attr: speed limit, width, on route, red, yellow, green, current, valid
MAP_SCALE = (15.0, 3.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
# cmd_waypoints: x, y
WAYPOINT_SCALE = (40.0, 40.0)
# cmd_attr: target speed, valid
CMD_SCALE = (15.0, 1.0)

assert len(HIST_SCALE) == len(schema.HIST_FEATURES)
assert len(ATTR_SCALE) == len(schema.ATTR_FEATURES)
assert len(NBR_SCALE) == len(schema.NBR_FEATURES)
assert len(POINT_SCALE) == len(schema.POINT_FEATURES)
assert len(MAP_SCALE) == len(schema.MAP_FEATURES)
assert len(CMD_SCALE) == len(schema.CMD_FEATURES)


def inverse_scale(*groups: tuple[float, ...], repeat: tuple[int, ...] | None = None) -> torch.Tensor:
    """1/scale for a feature vector made of the concatenation of `groups`, group i
    repeated repeat[i] times (e.g. T_H history steps). Returns (F,)."""
    repeat = repeat or (1,) * len(groups)
    parts = [torch.tensor(g, dtype=torch.float32).repeat(r) for g, r in zip(groups, repeat)]
    return 1.0 / torch.cat(parts)  # (F,)


class ScaledLinear(nn.Linear):
    """Linear layer on features divided by fixed scales: y = W·(x / s) + b, one Gemm.

    Input (N, F) with F = len(inv_scale); output (N, out_features).
    """

    def __init__(self, inv_scale: torch.Tensor, out_features: int, bias: bool = True) -> None:
        super().__init__(inv_scale.numel(), out_features, bias=bias)
        self.register_buffer("inv_scale", inv_scale.clone(), persistent=False)  # (F,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, F) raw features -> (N, out_features)."""
        return nn.functional.linear(x, self.weight * self.inv_scale, self.bias)
