"""ONNX `metadata_props` of a hilo motion model, exactly the keys of docs/features.md."""

from __future__ import annotations

import json
from typing import Any

from . import schema

METADATA_KEYS = (
    "hilo.kind",
    "hilo.schema",
    "hilo.variant",
    "hilo.t_hist",
    "hilo.t_future",
    "hilo.dt",
    "hilo.maneuvers",
    "hilo.trained_on",
    "hilo.metrics",
)
UNTRAINED = "untrained"  # `hilo.trained_on` of a seeded, untrained export


def model_metadata(
    variant: str, trained_on: str = UNTRAINED, metrics: dict[str, Any] | None = None
) -> dict[str, str]:
    """The metadata_props (key -> string value) for a model of `variant`."""
    schema.inputs_for(variant)  # validates the variant name
    return {
        "hilo.kind": schema.KIND,
        "hilo.schema": schema.SCHEMA_ID,
        "hilo.variant": variant,
        "hilo.t_hist": str(schema.T_H),
        "hilo.t_future": str(schema.T_F),
        "hilo.dt": repr(schema.DT),
        "hilo.maneuvers": ",".join(schema.MANEUVERS),
        "hilo.trained_on": trained_on,
        "hilo.metrics": json.dumps(metrics or {}, sort_keys=True),
    }
