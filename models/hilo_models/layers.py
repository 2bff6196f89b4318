"""Token-wise layers that export to fused 2-D ONNX Gemms.

A Linear on a (B, L, d) tensor exports as MatMul + a separate bias Add (ONNX
Runtime only fuses the bias, and a following ReLU, into a 2-D Gemm). The token
counts L of this model are all fixed by the schema, so these layers flatten
to (B*L, d) with static shapes, which keeps every projection one fused kernel
and the graph free of dynamic Shape arithmetic.
"""

from __future__ import annotations

import torch
from torch import nn


class TokenLinear(nn.Linear):
    """nn.Linear over the last axis of (B, n_tokens, in_features) through a 2-D Gemm."""

    def __init__(self, in_features: int, out_features: int, n_tokens: int, bias: bool = True) -> None:
        super().__init__(in_features, out_features, bias=bias)
        self.n_tokens = n_tokens

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, n_tokens, in) -> (B, n_tokens, out)."""
        y = super().forward(x.reshape(-1, self.in_features))  # (B*n_tokens, out)
        return y.reshape(-1, self.n_tokens, self.out_features)  # (B, n_tokens, out)


class TokenMLP(nn.Module):
    """Linear -> ReLU -> Linear over the tokens of (B, n_tokens, in); ReLU fuses into the Gemm."""

    def __init__(self, in_features: int, hidden: int, out_features: int, n_tokens: int) -> None:
        super().__init__()
        self.n_tokens = n_tokens
        self.in_features = in_features
        self.out_features = out_features
        self.net = nn.Sequential(
            nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, out_features)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, n_tokens, in) -> (B, n_tokens, out)."""
        y = self.net(x.reshape(-1, self.in_features))  # (B*n_tokens, out)
        return y.reshape(-1, self.n_tokens, self.out_features)  # (B, n_tokens, out)
