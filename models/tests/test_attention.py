"""The attention modules compute standard multi-head attention, with finite masks."""

from __future__ import annotations

import math

import pytest
import torch

from hilo_models.attention import LatentAttention, MultiHeadAttention, key_bias


def reference_mha(q, k, v, n_heads, bias=None):
    """Textbook multi-head attention on projected q (B, Lq, d), k, v (B, Lk, d)."""
    b, lq, d = q.shape
    dh = d // n_heads
    split = lambda x: x.reshape(x.shape[0], x.shape[1], n_heads, dh).transpose(1, 2)  # noqa: E731
    scores = split(q) @ split(k).transpose(-1, -2) / math.sqrt(dh)  # (B, h, Lq, Lk)
    if bias is not None:
        scores = scores + bias
    out = torch.softmax(scores, -1) @ split(v)  # (B, h, Lq, dh)
    return out.transpose(1, 2).reshape(b, lq, d)


@pytest.mark.parametrize("heads", [1, 2, 4])
def test_multi_head_attention_matches_the_textbook(heads):
    torch.manual_seed(0)
    mha = MultiHeadAttention(16, heads, lq=3, lk=5)
    q, kv = torch.randn(2, 3, 16), torch.randn(2, 5, 16)
    ref = reference_mha(mha.q_proj(q), mha.k_proj(kv), mha.v_proj(kv), heads)
    assert torch.allclose(mha(q, kv), mha.out_proj(ref), atol=1e-5)


@pytest.mark.parametrize("heads", [1, 4])
def test_latent_attention_matches_the_textbook(heads):
    torch.manual_seed(1)
    att = LatentAttention(16, heads, n_latents=3, n_tokens=6, score_clip=12.0)
    tokens = torch.randn(2, 6, 16)
    valid = torch.tensor([[1, 1, 0, 1, 0, 1], [1, 0, 0, 0, 0, 0]], dtype=torch.float32)
    q = att.q_proj(att.norm_q(att.latents)).expand(2, -1, -1)  # (B, Z, d)
    bias = (1 - valid)[:, None, None, :] * -1e9  # exact masking for the reference
    ref = reference_mha(q, att.k_proj(tokens), att.v_proj(tokens), heads, bias)
    got = att(tokens, key_bias(valid, -60.0))
    assert torch.allclose(got, att.out_proj(ref), atol=1e-5)


def test_masked_tokens_have_no_influence():
    torch.manual_seed(2)
    att = LatentAttention(8, 2, n_latents=2, n_tokens=4, score_clip=12.0)
    tokens = torch.randn(1, 4, 8)
    bias = key_bias(torch.tensor([[1.0, 0.0, 1.0, 0.0]]), -60.0)
    before = att(tokens, bias)
    tokens[:, 1] = 1e3  # a masked token, however large, gets no weight
    assert torch.allclose(att(tokens, bias), before, atol=1e-5)


def test_a_fully_masked_row_is_finite():
    torch.manual_seed(3)
    att = LatentAttention(8, 2, n_latents=2, n_tokens=4, score_clip=12.0)
    out = att(torch.randn(3, 4, 8), key_bias(torch.zeros(3, 4), -60.0))
    assert torch.isfinite(out).all()


def test_key_bias_is_finite():
    bias = key_bias(torch.tensor([[0.0, 1.0]]), -60.0)
    assert torch.isfinite(bias).all() and bias.shape == (1, 1, 2)
    assert bias[0, 0, 0] == -60.0 and bias[0, 0, 1] == 0.0
