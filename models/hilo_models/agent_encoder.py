"""Agent encoder: each agent's own history and attributes, once per batch row."""

from __future__ import annotations

import torch
from torch import nn

from . import schema, scaling
from .config import WayformerConfig

N_HIST = schema.T_H * len(schema.HIST_FEATURES)  # flattened history features


class AgentEncoder(nn.Module):
    """MLP over the flattened, scaled history (T_H x 8) and attributes (4) of each agent.

    Runs once on the B rows; neighbours reuse these tokens by gathering rows
    (HPTR-style shared encoding), so no history is encoded twice.
    """

    def __init__(self, cfg: WayformerConfig) -> None:
        super().__init__()
        d = cfg.d_model
        inv = scaling.inverse_scale(scaling.HIST_SCALE, scaling.ATTR_SCALE, repeat=(schema.T_H, 1))
        self.mlp = nn.Sequential(scaling.ScaledLinear(inv, d), nn.ReLU(), nn.Linear(d, d))
        self.norm = nn.LayerNorm(d)

    def forward(self, agent_hist: torch.Tensor, agent_attr: torch.Tensor) -> torch.Tensor:
        """agent_hist: (B, T_H, 8); agent_attr: (B, 4). Returns agent tokens (B, d)."""
        x = torch.cat([agent_hist.reshape(-1, N_HIST), agent_attr], dim=1)  # (B, T_H*8 + 4)
        return self.norm(self.mlp(x))  # (B, d)
