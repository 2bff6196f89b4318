"""Multi-head attention with finite key masks, latent-query attention, pre-norm blocks.

Own implementation rather than `nn.MultiheadAttention`: it exports to plain
Gemm/MatMul/Softmax ONNX ops with static shapes (only the batch axis is
dynamic). Masks are an additive bias built from valid flags: a *finite*
negative number, never -inf, so a fully masked row gives a uniform (finite)
average instead of NaN. Masked logits are first clipped to ±score_clip and
the bias is small enough that exp() never leaves float32's normal range.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .layers import TokenLinear, TokenMLP


def key_bias(valid: torch.Tensor, mask_bias: float) -> torch.Tensor:
    """Additive attention bias from key valid flags.

    valid: (B, Lk), 1 = attend, 0 = masked.  Returns (B, 1, Lk): 0 for valid
    keys, `mask_bias` (finite, negative) for masked ones.
    """
    return ((1.0 - valid) * mask_bias).unsqueeze(1)  # (B, 1, Lk)


def head_mask(d_model: int, n_heads: int) -> torch.Tensor:
    """(h, d) 0/1 matrix: row j selects the d_model/h channels of head j."""
    d_head = d_model // n_heads
    channel_head = torch.arange(d_model) // d_head  # (d,)
    return (channel_head[None, :] == torch.arange(n_heads)[:, None]).float()  # (h, d)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention of lq queries over lk keys (both fixed), n_heads heads.

    Unmasked: every use in this model attends over tokens that are always valid.
    """

    def __init__(self, d_model: int, n_heads: int, lq: int, lk: int) -> None:
        super().__init__()
        self.h, self.dh, self.lq, self.lk = n_heads, d_model // n_heads, lq, lk
        self.q_proj = TokenLinear(d_model, d_model, lq)
        self.k_proj = TokenLinear(d_model, d_model, lk)
        self.v_proj = TokenLinear(d_model, d_model, lk)
        self.out_proj = TokenLinear(d_model, d_model, lq)
        self.scale = 1.0 / math.sqrt(self.dh)

    def _heads(self, x: torch.Tensor, length: int) -> torch.Tensor:
        """(B, length, d) -> (B, h, length, dh); no copy with one head."""
        if self.h == 1:
            return x.reshape(-1, 1, length, self.dh)  # (B, 1, length, d)
        return x.reshape(-1, length, self.h, self.dh).transpose(1, 2)  # (B, h, length, dh)

    def forward(self, q_in: torch.Tensor, kv_in: torch.Tensor) -> torch.Tensor:
        """q_in: (B, lq, d) or (1, lq, d) (broadcast); kv_in: (B, lk, d). Returns (B, lq, d)."""
        q = self._heads(self.q_proj(q_in) * self.scale, self.lq)  # (B, h, lq, dh)
        k = self._heads(self.k_proj(kv_in), self.lk)  # (B, h, lk, dh)
        v = self._heads(self.v_proj(kv_in), self.lk)  # (B, h, lk, dh)
        attn = torch.softmax(q @ k.transpose(-1, -2), dim=-1)  # (B, h, lq, lk)
        out = attn @ v  # (B, h, lq, dh)
        if self.h > 1:
            out = out.transpose(1, 2)  # (B, lq, h, dh)
        return self.out_proj(out.reshape(-1, self.lq, self.h * self.dh))  # (B, lq, d)


class LatentAttention(nn.Module):
    """Learned latent queries attending over n_tokens masked keys: multi-head attention pooling.

    Mathematically out_proj(MHA(q_proj(LN(latents)), k_proj(tokens), v_proj(tokens))),
    written so that the (B, n_tokens, d) tensor is read only twice. The queries
    are constants, so the key projection folds into one Gemm from tokens to
    per-head scores; softmax rows sum to one, so the value projection, the head
    selection and the output projection fold into one Gemm applied after pooling,
    on n_latents rows. All folded weights depend only on parameters and are
    constant-folded in the ONNX export.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        n_latents: int,
        n_tokens: int,
        score_clip: float,
    ) -> None:
        super().__init__()
        self.h, self.z, self.n, self.d = n_heads, n_latents, n_tokens, d_model
        self.score_clip = score_clip
        self.latents = nn.Parameter(torch.randn(n_latents, d_model) * 0.02)  # (Z, d)
        self.norm_q = nn.LayerNorm(d_model)
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.register_buffer("head_mask", head_mask(d_model, n_heads), persistent=False)  # (h, d)
        self.scale = 1.0 / math.sqrt(d_model // n_heads)

    def _score_weight(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight (Z*h, d) and bias (Z*h,) mapping a token to its logit for each (latent, head)."""
        q = self.q_proj(self.norm_q(self.latents)) * self.scale  # (Z, d)
        q_heads = (q.unsqueeze(1) * self.head_mask).reshape(self.z * self.h, self.d)  # (Z*h, d)
        return q_heads @ self.k_proj.weight, q_heads @ self.k_proj.bias  # (Z*h, d), (Z*h,)

    def _value_weight(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight (d, h*d) and bias (d,) from the h pooled tokens of a latent to its output."""
        w_heads = self.head_mask.unsqueeze(2) * self.v_proj.weight.unsqueeze(0)  # (h, d, d)
        w_v = w_heads.permute(1, 0, 2).reshape(self.d, self.h * self.d)  # (d, h*d)
        w = self.out_proj.weight @ w_v  # (d, h*d)
        b = self.out_proj.weight @ self.v_proj.bias + self.out_proj.bias  # (d,)
        return w, b

    def forward(self, tokens: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """tokens: (B, n_tokens, d); bias: (B, 1, n_tokens). Returns the attended latents (B, Z, d)."""
        w_score, b_score = self._score_weight()
        scores = nn.functional.linear(tokens.reshape(-1, self.d), w_score, b_score)  # (B*N, Z*h)
        scores = scores.reshape(-1, self.n, self.z * self.h).transpose(1, 2)  # (B, Z*h, N)
        scores = torch.clamp(scores, -self.score_clip, self.score_clip) + bias  # (B, Z*h, N)
        pooled = torch.softmax(scores, dim=-1) @ tokens  # (B, Z*h, d)
        w_out, b_out = self._value_weight()
        out = nn.functional.linear(pooled.reshape(-1, self.h * self.d), w_out, b_out)  # (B*Z, d)
        return out.reshape(-1, self.z, self.d)  # (B, Z, d)


class AttentionBlock(nn.Module):
    """Pre-norm residual attention: x + Attn(LN(x), ctx). Self-attention iff lk is None.

    The context of a cross-attention is not normalised here: every context of
    this model is already layer-normalised by the module that made it.
    """

    def __init__(self, d_model: int, n_heads: int, lq: int, lk: int | None = None) -> None:
        super().__init__()
        self.is_self = lk is None
        self.norm_q = nn.LayerNorm(d_model)
        self.attn = MultiHeadAttention(d_model, n_heads, lq, lq if lk is None else lk)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, lq, d), or (1, lq, d) for queries shared by the batch (cross only);
        ctx: (B, lk, d), required iff cross. Returns (B, lq, d)."""
        q = self.norm_q(x)  # (B, lq, d)
        if self.is_self:
            return x + self.attn(q, q)  # (B, lq, d)
        if ctx is None:
            raise ValueError("cross-attention block called without a context")
        return x + self.attn(q, ctx)  # (B, lq, d)


class FeedForwardBlock(nn.Module):
    """Pre-norm residual MLP over n_tokens tokens: x + W2·ReLU(W1·LN(x)), hidden ffn_mult*d."""

    def __init__(self, d_model: int, ffn_mult: int, n_tokens: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.mlp = TokenMLP(d_model, ffn_mult * d_model, d_model, n_tokens)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, n_tokens, d) -> (B, n_tokens, d)."""
        return x + self.mlp(self.norm(x))
