"""Model configuration: one frozen dataclass, every field commented."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from . import schema


@dataclass(frozen=True)
class WayformerConfig:
    """Size and output bounds of the (command-conditioned or passive) Wayformer."""

    d_model: int = 48  # width of every token (agents, neighbours, polylines, latents, steps)
    pool_heads: int = 4  # heads of the latent queries' attention over the scene tokens (nearly free)
    attn_heads: int = 1  # heads of the latent self-attention and the decoder attention (over 4-6
    #   tokens per agent, each extra head costs ~4 transposes and batched MatMuls: measured ~2x)
    ffn_mult: int = 2  # feed-forward hidden width = ffn_mult * d_model
    n_latents: int = 4  # Perceiver-style latent queries of the scene encoder, per agent
    n_latent_self_layers: int = 1  # self-attention blocks on the latents after the cross-attention
    n_decoder_layers: int = 1  # decoder layers (cross-attention to context, self-attention, MLP)
    steps_per_query: int = 4  # control steps decoded by each learned step query (T_F / this = queries)
    point_hidden: int = 16  # width of the per-point layer of the polyline PointNet (before max-pool)
    accel_min: float = -9.0  # m/s², lower bound of the acceleration output (tanh-scaled)
    accel_max: float = 4.0  # m/s², upper bound of the acceleration output
    steer_max: float = 0.6  # rad, bound of |front-wheel steering angle|
    head_init_std: float = 0.005  # std of the control head's initial weights (untrained: ~coasting)
    mask_bias: float = -60.0  # additive attention bias of masked keys: finite (no NaN), and small
    #   enough in magnitude that exp() stays in float32's normal range (ORT's softmax is ~9x slower on
    #   inputs below about -87: measured); with score_clip a masked key's weight is <= e^-36
    score_clip: float = 12.0  # attention logits of masked attention are clipped to ±this before the bias

    def __post_init__(self) -> None:
        for name in ("pool_heads", "attn_heads"):
            if self.d_model % getattr(self, name) != 0:
                raise ValueError(f"d_model={self.d_model} is not divisible by {name}")
        if self.steps_per_query < 1 or schema.T_F % self.steps_per_query != 0:
            raise ValueError(f"steps_per_query={self.steps_per_query} must divide T_F={schema.T_F}")
        if not self.accel_min < 0.0 < self.accel_max:
            raise ValueError("need accel_min < 0 < accel_max so that zero control is reachable")
        if self.steer_max <= 0.0:
            raise ValueError("steer_max must be positive")
        if not self.mask_bias + 2.0 * self.score_clip <= -30.0:
            raise ValueError("need mask_bias + 2*score_clip <= -30 so masked keys get no weight")
        if self.mask_bias - 2.0 * self.score_clip < -87.0:
            raise ValueError("need mask_bias - 2*score_clip >= -87 to keep exp() out of denormals")

    @property
    def n_step_queries(self) -> int:
        """Learned step queries of the decoder: T_F / steps_per_query."""
        return schema.T_F // self.steps_per_query

    def to_dict(self) -> dict[str, Any]:
        """Plain dict, for JSON provenance and checkpoints."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "WayformerConfig":
        """Inverse of `to_dict`; unknown keys are an error (a config from another version)."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown WayformerConfig fields: {sorted(unknown)}")
        return cls(**data)
