"""The command-conditioned Wayformer and its passive variant (same encoder and decoder code).

Inputs are the tensors of `schema.COMMAND_INPUTS` (or the first six for the
passive variant), in that order; the output is `controls` (B, T_F, 2).
"""

from __future__ import annotations

import torch
from torch import nn

from . import schema
from .agent_encoder import AgentEncoder
from .config import WayformerConfig
from .control_head import ControlHead
from .decoder import ControlDecoder
from .intention_encoder import IntentionEncoder
from .map_encoder import MapEncoder
from .neighbour_encoder import NeighbourEncoder
from .scene_encoder import SceneEncoder


class MissingCommandError(ValueError):
    """The command variant was called without its three command inputs."""


class Wayformer(nn.Module):
    """Scene encoder f_enc(X, M) -> Z; intention encoder (command variant); decoder -> controls.

    Shared encoding: each agent's history is encoded once (one row per agent),
    neighbours are gathered rows of those tokens fused with relative pose, and
    each agent's latent queries attend over [self, neighbours, polylines].
    """

    def __init__(self, cfg: WayformerConfig, variant: str) -> None:
        super().__init__()
        schema.inputs_for(variant)  # validates the variant name
        self.cfg = cfg
        self.variant = variant
        self.agent_enc = AgentEncoder(cfg)
        self.nbr_enc = NeighbourEncoder(cfg)
        self.map_enc = MapEncoder(cfg)
        self.scene_enc = SceneEncoder(cfg)
        self.intention_enc = IntentionEncoder(cfg) if variant == "command" else None
        self.decoder = ControlDecoder(cfg, with_intention=variant == "command")
        self.head = ControlHead(cfg)

    def forward(
        self,
        agent_hist: torch.Tensor,
        agent_attr: torch.Tensor,
        nbr_idx: torch.Tensor,
        nbr_feat: torch.Tensor,
        map_pts: torch.Tensor,
        map_attr: torch.Tensor,
        cmd_maneuver: torch.Tensor | None = None,
        cmd_waypoints: torch.Tensor | None = None,
        cmd_attr: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Shapes as docs/features.md: agent_hist (B, T_H, 8), agent_attr (B, 4),
        nbr_idx (B, K) int64, nbr_feat (B, K, 8), map_pts (B, M, L, 4), map_attr (B, M, 8),
        cmd_maneuver (B,) int64, cmd_waypoints (B, W, 2), cmd_attr (B, 2).
        Returns controls (B, T_F, 2): acceleration m/s², steering angle rad."""
        agent_tok = self.agent_enc(agent_hist, agent_attr)  # (B, d)
        nbr_tok, nbr_valid = self.nbr_enc(agent_tok, nbr_idx, nbr_feat)  # (B, K, d), (B, K)
        map_tok, map_valid = self.map_enc(map_pts, map_attr)  # (B, M, d), (B, M)
        z = self.scene_enc(agent_tok, nbr_tok, nbr_valid, map_tok, map_valid)  # (B, Z, d)
        intention = None
        if self.intention_enc is not None:
            if cmd_maneuver is None or cmd_waypoints is None or cmd_attr is None:
                raise MissingCommandError("the command variant needs cmd_maneuver, cmd_waypoints, cmd_attr")
            intention = self.intention_enc(cmd_maneuver, cmd_waypoints, cmd_attr)  # (B, 1, d)
        return self.head(self.decoder(z, intention))  # (B, T_F, 2)


def build_model(variant: str, cfg: WayformerConfig | None = None, seed: int = 0) -> Wayformer:
    """A Wayformer in eval mode whose initial weights depend only on (variant, cfg, seed).

    The global RNG is forked, so building a model does not disturb the caller's.
    """
    cfg = cfg or WayformerConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Wayformer(cfg, variant)
    return model.eval()


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
