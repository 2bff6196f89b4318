"""Intention encoder: the high-level command (a_RL, W_ref, target speed) as one token."""

from __future__ import annotations

import torch
from torch import nn

from . import schema, scaling
from .config import WayformerConfig


class IntentionEncoder(nn.Module):
    """Embedding(manoeuvre) + MLP(flattened waypoints, cmd_attr), one token per agent.

    An agent whose command is not valid (cmd_attr valid flag 0) gets a learned
    "no command" token instead. Manoeuvre codes outside [0, N_MAN) are clamped
    (the daemon validates them; this keeps the ONNX Gather in range).
    """

    def __init__(self, cfg: WayformerConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.maneuver_emb = nn.Embedding(schema.N_MAN, d)
        inv = scaling.inverse_scale(scaling.WAYPOINT_SCALE, scaling.CMD_SCALE, repeat=(schema.W, 1))
        self.mlp = nn.Sequential(scaling.ScaledLinear(inv, d), nn.ReLU(), nn.Linear(d, d))
        self.norm = nn.LayerNorm(d)
        self.no_command = nn.Parameter(torch.randn(d) * 0.02)  # (d,)

    def forward(
        self, cmd_maneuver: torch.Tensor, cmd_waypoints: torch.Tensor, cmd_attr: torch.Tensor
    ) -> torch.Tensor:
        """cmd_maneuver: (B,) int64; cmd_waypoints: (B, W, 2); cmd_attr: (B, 2).

        Returns intention tokens (B, 1, d).
        """
        code = torch.clamp(cmd_maneuver, 0, schema.N_MAN - 1)  # (B,)
        x = torch.cat([cmd_waypoints.reshape(-1, schema.W * 2), cmd_attr], dim=1)  # (B, W*2 + 2)
        tok = self.norm(self.maneuver_emb(code) + self.mlp(x))  # (B, d)
        valid = cmd_attr[:, schema.CMD_VALID : schema.CMD_VALID + 1]  # (B, 1)
        tok = valid * tok + (1.0 - valid) * self.no_command  # (B, d)
        return tok.unsqueeze(1)  # (B, 1, d)
