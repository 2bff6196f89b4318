"""Torch checkpoints: variant + config + state_dict, and the provenance stored in the ONNX file.

A checkpoint is a `torch.save`d dict {"format", "variant", "config", "state_dict",
"trained_on", "metrics"}. Checkpoints are build outputs (build/, out/), never committed.
An untrained export needs no checkpoint: its `doc_string` records variant, config and
seed, and `build_model` recreates the same weights from them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .config import WayformerConfig
from .metadata import UNTRAINED
from .wayformer import Wayformer, build_model

FORMAT = "hilo_models.checkpoint.v1"  # "format" value of every checkpoint this module writes
PROVENANCE_FORMAT = "hilo_models.provenance.v1"  # "format" value of an ONNX doc_string


class CheckpointError(ValueError):
    """A checkpoint or provenance record is missing, unreadable or of another format."""


@dataclass(frozen=True)
class Checkpoint:
    """A model's weights and what they came from."""

    variant: str  # "command" or "passive"
    config: WayformerConfig  # architecture the state_dict belongs to
    state_dict: dict[str, torch.Tensor]  # the weights
    trained_on: str = UNTRAINED  # free text or JSON, copied to `hilo.trained_on`
    metrics: dict[str, Any] = field(default_factory=dict)  # copied to `hilo.metrics`

    def build(self) -> Wayformer:
        """The model in eval mode with these weights (strict: every key must match)."""
        model = build_model(self.variant, self.config)
        model.load_state_dict(self.state_dict, strict=True)
        return model.eval()


def save_checkpoint(path: Path, model: Wayformer, trained_on: str, metrics: dict[str, Any]) -> None:
    """Write `model` (variant, config, weights) with its provenance to `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format": FORMAT,
            "variant": model.variant,
            "config": model.cfg.to_dict(),
            "state_dict": model.state_dict(),
            "trained_on": trained_on,
            "metrics": metrics,
        },
        path,
    )


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint written by `save_checkpoint`; `CheckpointError` on anything else."""
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a corrupt file
        raise CheckpointError(f"cannot read checkpoint {path}: {err}") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint")
    return Checkpoint(
        variant=data["variant"],
        config=WayformerConfig.from_dict(data["config"]),
        state_dict=data["state_dict"],
        trained_on=data.get("trained_on", UNTRAINED),
        metrics=data.get("metrics", {}),
    )


def provenance(model: Wayformer, seed: int | None, checkpoint: Path | None) -> str:
    """JSON for the ONNX `doc_string`: how to rebuild the torch model of an export."""
    return json.dumps(
        {
            "format": PROVENANCE_FORMAT,
            "variant": model.variant,
            "config": model.cfg.to_dict(),
            "seed": seed,
            "checkpoint": None if checkpoint is None else str(checkpoint),
        },
        sort_keys=True,
    )


def model_from_provenance(doc_string: str) -> Wayformer:
    """Rebuild the torch model of an untrained (seeded) export from its doc_string."""
    try:
        data = json.loads(doc_string)
    except json.JSONDecodeError as err:
        raise CheckpointError("ONNX doc_string is not hilo_models provenance JSON") from err
    if not isinstance(data, dict) or data.get("format") != PROVENANCE_FORMAT:
        raise CheckpointError("ONNX doc_string is not hilo_models provenance")
    if data.get("seed") is None:
        raise CheckpointError(
            f"model was exported from checkpoint {data.get('checkpoint')}; pass --checkpoint"
        )
    cfg = WayformerConfig.from_dict(data["config"])
    return build_model(data["variant"], cfg, seed=int(data["seed"]))
