"""Control decoder: learned step queries, cross-attention to the context, self-attention."""

from __future__ import annotations

import torch
from torch import nn

from .attention import AttentionBlock, FeedForwardBlock
from .config import WayformerConfig


class DecoderLayer(nn.Module):
    """Cross-attention of the step queries to the context, self-attention over [intention,
    steps] (or steps), then an MLP."""

    def __init__(self, cfg: WayformerConfig, n_ctx: int, n_seq: int) -> None:
        super().__init__()
        d, h, q = cfg.d_model, cfg.attn_heads, cfg.n_step_queries
        self.n_seq = n_seq
        self.cross_attn = AttentionBlock(d, h, q, n_ctx)
        self.self_attn = AttentionBlock(d, h, n_seq)
        self.ff = FeedForwardBlock(d, cfg.ffn_mult, q)

    def forward(
        self, steps: torch.Tensor, ctx: torch.Tensor, intention: torch.Tensor | None
    ) -> torch.Tensor:
        """steps: (B, Q, d), or (1, Q, d) for the shared learned queries; ctx: (B, n_ctx, d);
        intention: (B, 1, d) or None. Returns (B, Q, d)."""
        steps = self.cross_attn(steps, ctx)  # (B, Q, d)
        if intention is None:
            steps = self.self_attn(steps)  # (B, Q, d)
        else:
            seq = self.self_attn(torch.cat([intention, steps], dim=1))  # (B, 1+Q, d)
            steps = seq[:, 1:]  # (B, Q, d)
        return self.ff(steps)  # (B, Q, d)


class ControlDecoder(nn.Module):
    """Decode the control rollout from the scene latent Z and, optionally, an intention token.

    Q = T_F / steps_per_query learned step queries; each decodes steps_per_query
    consecutive control steps (see ControlHead). The context of the
    cross-attention is [Z, intention] (command variant) or Z (passive); the
    self-attention runs over [intention, steps] or steps. So the command
    reaches the steps by both. Every context token is valid: no mask here.
    """

    def __init__(self, cfg: WayformerConfig, with_intention: bool) -> None:
        super().__init__()
        n_ctx = cfg.n_latents + (1 if with_intention else 0)
        n_seq = cfg.n_step_queries + (1 if with_intention else 0)
        self.step_queries = nn.Parameter(torch.randn(cfg.n_step_queries, cfg.d_model) * 0.02)
        self.layers = nn.ModuleList(
            DecoderLayer(cfg, n_ctx, n_seq) for _ in range(cfg.n_decoder_layers)
        )

    def forward(self, z: torch.Tensor, intention: torch.Tensor | None = None) -> torch.Tensor:
        """z: (B, Z, d); intention: (B, 1, d) or None. Returns step tokens (B, Q, d)."""
        # Not expanded to the batch: the first cross-attention's query projection of these
        # constants is constant-folded, and the residual broadcasts.
        steps = self.step_queries.unsqueeze(0)  # (1, Q, d)
        ctx = z if intention is None else torch.cat([z, intention], dim=1)  # (B, n_ctx, d)
        for layer in self.layers:
            steps = layer(steps, ctx, intention)  # (B, Q, d)
        return steps
