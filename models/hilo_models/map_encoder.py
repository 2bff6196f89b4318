"""Map tokens: a PointNet over each lane polyline, fused with the polyline's attributes."""

from __future__ import annotations

import torch
from torch import nn

from . import schema, scaling
from .config import WayformerConfig

N_PT = len(schema.POINT_FEATURES)  # features per point (x, y, cos, sin)


class MapEncoder(nn.Module):
    """Per-point layer ReLU(W·p + b) + max-pool over the L points, then a linear fusion
    with the scaled map_attr and a LayerNorm.

    Padding points are all zero, so they map to ReLU(b). The per-point bias is
    kept <= 0 (b = -softplus(θ)), so padding maps to exactly 0, and since ReLU
    features are >= 0 the plain max-pool equals the max over the real points:
    no point mask is needed (a mask costs more than the PointNet itself in
    ONNX Runtime at B = 300: measured). A polyline without real points pools to 0
    and is masked by its valid flag in the scene encoder.
    """

    def __init__(self, cfg: WayformerConfig) -> None:
        super().__init__()
        d, h = cfg.d_model, cfg.point_hidden
        self.d, self.h = d, h
        self.point = scaling.ScaledLinear(scaling.inverse_scale(scaling.POINT_SCALE), h)
        self.point_bias_raw = nn.Parameter(torch.full((h,), -2.0))  # (h,) bias = -softplus(this)
        self.fuse = scaling.ScaledLinear(scaling.inverse_scale((1.0,) * h, scaling.MAP_SCALE), d)
        self.norm = nn.LayerNorm(d)

    def forward(
        self, map_pts: torch.Tensor, map_attr: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """map_pts: (B, M, L, 4); map_attr: (B, M, 8).

        Returns polyline tokens (B, M, d) and their valid flags (B, M).
        """
        pts = map_pts.reshape(-1, N_PT)  # (B*M*L, 4)
        bias = -nn.functional.softplus(self.point_bias_raw)  # (h,) <= 0, constant-folded
        weight = self.point.weight * self.point.inv_scale  # (h, 4)
        feat = torch.relu(nn.functional.linear(pts, weight, bias))  # (B*M*L, h), 0 for padding
        pooled = feat.reshape(-1, schema.L, self.h).amax(dim=1)  # (B*M, h)
        attr = map_attr.reshape(-1, len(schema.MAP_FEATURES))  # (B*M, 8)
        tok = self.norm(self.fuse(torch.cat([pooled, attr], dim=1)))  # (B*M, d)
        return tok.reshape(-1, schema.M, self.d), map_attr[:, :, schema.MAP_VALID]  # (B, M, d), (B, M)
