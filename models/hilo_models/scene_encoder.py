"""Scene encoder: latent queries cross-attend over [self, K neighbours, M polylines]."""

from __future__ import annotations

import torch
from torch import nn

from . import schema
from .attention import AttentionBlock, FeedForwardBlock, LatentAttention, key_bias
from .config import WayformerConfig

N_TOKENS = 1 + schema.K + schema.M  # scene tokens per agent: self, neighbours, polylines


class SceneEncoder(nn.Module):
    """Perceiver/Wayformer-style latent encoder, per agent: f_enc(X, M) -> Z.

    `n_latents` learned queries cross-attend over the agent's scene tokens
    (padding masked with a finite bias), then refine with self-attention.
    Each token slot (self, neighbour rank k, polyline rank m) has a learned
    embedding, so the encoder knows token type and distance rank.
    """

    def __init__(self, cfg: WayformerConfig) -> None:
        super().__init__()
        d, z = cfg.d_model, cfg.n_latents
        self.mask_bias = cfg.mask_bias
        self.cross = LatentAttention(d, cfg.pool_heads, z, N_TOKENS, cfg.score_clip)
        self.cross_ff = FeedForwardBlock(d, cfg.ffn_mult, z)
        self.self_blocks = nn.ModuleList(
            nn.ModuleList([AttentionBlock(d, cfg.attn_heads, z), FeedForwardBlock(d, cfg.ffn_mult, z)])
            for _ in range(cfg.n_latent_self_layers)
        )

    def forward(
        self,
        agent_tok: torch.Tensor,
        nbr_tok: torch.Tensor,
        nbr_valid: torch.Tensor,
        map_tok: torch.Tensor,
        map_valid: torch.Tensor,
    ) -> torch.Tensor:
        """agent_tok: (B, d); nbr_tok: (B, K, d); nbr_valid: (B, K); map_tok: (B, M, d);
        map_valid: (B, M). Returns the scene latent Z: (B, Z, d)."""
        tokens = torch.cat([agent_tok.unsqueeze(1), nbr_tok, map_tok], dim=1)  # (B, 1+K+M, d)
        self_valid = torch.ones_like(nbr_valid[:, :1])  # (B, 1): the agent itself is always there
        valid = torch.cat([self_valid, nbr_valid, map_valid], dim=1)  # (B, 1+K+M)
        bias = key_bias(valid, self.mask_bias)  # (B, 1, 1+K+M)
        z = self.cross.latents + self.cross(tokens, bias)  # (B, Z, d), residual on the latents
        z = self.cross_ff(z)  # (B, Z, d)
        for attn, ff in self.self_blocks:
            z = ff(attn(z))  # (B, Z, d)
        return z
