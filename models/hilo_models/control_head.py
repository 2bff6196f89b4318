"""Control head: decoder step tokens to bounded (acceleration, steering angle)."""

from __future__ import annotations

import math

import torch
from torch import nn

from . import schema
from .config import WayformerConfig


class ControlHead(nn.Module):
    """LN + Linear(d, steps_per_query * 2) per step query, tanh-scaled into
    [accel_min, accel_max] m/s² and ±steer_max rad.

    Query q decodes steps q*steps_per_query … (q+1)*steps_per_query - 1.
    Initialised with small weights and an acceleration bias such that a zero
    pre-activation maps to exactly 0 m/s² (an untrained model about coasts).
    """

    def __init__(self, cfg: WayformerConfig) -> None:
        super().__init__()
        self.d = cfg.d_model
        self.norm = nn.LayerNorm(cfg.d_model)
        self.linear = nn.Linear(cfg.d_model, 2 * cfg.steps_per_query)
        self.accel_mid = 0.5 * (cfg.accel_max + cfg.accel_min)  # m/s²
        self.accel_half = 0.5 * (cfg.accel_max - cfg.accel_min)  # m/s²
        self.steer_max = cfg.steer_max  # rad
        with torch.no_grad():
            nn.init.normal_(self.linear.weight, std=cfg.head_init_std)
            self.linear.bias.zero_()
            self.linear.bias[0::2] = math.atanh(-self.accel_mid / self.accel_half)
        n_out = 2 * cfg.steps_per_query
        scale = torch.tensor([self.accel_half, self.steer_max]).repeat(cfg.steps_per_query)
        shift = torch.tensor([self.accel_mid, 0.0]).repeat(cfg.steps_per_query)
        # The affine map tanh -> (accel, steer) as a diagonal Gemm: a broadcast Mul/Add over a
        # trailing axis of 2 is an order of magnitude slower in ONNX Runtime (measured).
        self.register_buffer("out_weight", torch.diag(scale), persistent=False)  # (n_out, n_out)
        self.register_buffer("out_bias", shift, persistent=False)  # (n_out,)
        self.n_out = n_out

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        """steps: (B, Q, d). Returns controls (B, T_F, 2): accel m/s², steer rad."""
        raw = torch.tanh(self.linear(self.norm(steps.reshape(-1, self.d))))  # (B*Q, n_out) in (-1, 1)
        out = nn.functional.linear(raw, self.out_weight, self.out_bias)  # (B*Q, n_out)
        return out.reshape(-1, schema.T_F, 2)  # (B, T_F, 2)
