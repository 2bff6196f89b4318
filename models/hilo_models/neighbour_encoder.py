"""Neighbour tokens: gathered agent tokens fused with a relative-pose embedding."""

from __future__ import annotations

import torch
from torch import nn

from . import schema, scaling
from .config import WayformerConfig


def sanitize_rows(idx: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Replace row indices outside [0, n_rows) with the agent's own row.

    idx: (B, K) int64 rows into the batch. Returns (B, K). An out-of-range index
    would make the ONNX Gather fail for the whole batch; the daemon validates
    indices too, this only keeps a bad one local to its agent.
    """
    own = torch.arange(idx.shape[0], dtype=idx.dtype, device=idx.device).unsqueeze(1)  # (B, 1)
    bad = (idx < 0) | (idx >= n_rows)  # (B, K)
    return torch.where(bad, own, idx)  # (B, K)


class NeighbourEncoder(nn.Module):
    """Neighbour k of agent b = agent token of row nbr_idx[b, k], fused with MLP(nbr_feat[b, k]).

    The gathered token describes the neighbour in its own frame (its own
    history); the relative-pose MLP places it in the agent's frame.
    """

    def __init__(self, cfg: WayformerConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.d = d
        self.token_proj = nn.Linear(d, d)
        inv = scaling.inverse_scale(scaling.NBR_SCALE)
        self.rel_in = nn.Sequential(scaling.ScaledLinear(inv, d), nn.ReLU())
        self.rel_out = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d)

    def forward(
        self, agent_tok: torch.Tensor, nbr_idx: torch.Tensor, nbr_feat: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """agent_tok: (B, d); nbr_idx: (B, K) int64; nbr_feat: (B, K, 8).

        Returns neighbour tokens (B, K, d) and their valid flags (B, K).
        """
        proj = self.token_proj(agent_tok)  # (B, d), once per row, before the gather
        rows = sanitize_rows(nbr_idx, agent_tok.shape[0]).reshape(-1)  # (B*K,)
        gathered = torch.index_select(proj, 0, rows)  # (B*K, d)
        feat = nbr_feat.reshape(-1, len(schema.NBR_FEATURES))  # (B*K, 8)
        fused = torch.relu(self.rel_out(self.rel_in(feat)) + gathered)  # (B*K, d)
        tok = self.norm(self.out(fused)).reshape(-1, schema.K, self.d)  # (B, K, d)
        return tok, nbr_feat[:, :, schema.NBR_VALID]  # (B, K, d), (B, K)
