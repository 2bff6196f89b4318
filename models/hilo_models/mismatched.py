"""Deliberately non-conforming exports, for the daemon's tests that it refuses them.

Each writes a small, valid ONNX model that breaks the contract of
docs/features.md in a known way:

- `bad-schema`: `hilo.schema = hilo.features.v0` and the input `cmd_attr` is missing.
- `bad-schema-id`: only `hilo.schema` is wrong (`hilo.features.v0`); inputs, output and
  every other metadata key are as a command model's.
- `bad-signature`: metadata exactly right, but `cmd_attr` is missing and `nbr_feat`
  has 7 features instead of 8.
"""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import torch

from . import schema
from .metadata import model_metadata
from .onnx_io import OPSET, annotate_and_save, pin_signature

WRONG_SCHEMA_ID = "hilo.features.v0"  # the `hilo.schema` of the bad-schema models
MISMATCH_KINDS = ("bad-schema", "bad-schema-id", "bad-signature")


class _ZeroControls(torch.nn.Module):
    """Returns zero controls (B, T_F, 2) shaped from the first input; uses every input."""

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        first = inputs[0]  # (B, T_H, 8)
        total = sum(x.float().reshape(x.shape[0], -1).sum(1) for x in inputs)  # (B,)
        zero = (total * 0.0).reshape(-1, 1, 1)  # (B, 1, 1)
        return first[:, :1, :1].expand(-1, schema.T_F, 2) * 0.0 + zero  # (B, T_F, 2)


def _specs(kind: str) -> list[schema.TensorSpec]:
    specs = [s for s in schema.COMMAND_INPUTS]
    if kind in ("bad-schema", "bad-signature"):
        specs = [s for s in specs if s.name != "cmd_attr"]
    if kind == "bad-signature":
        specs = [
            schema.TensorSpec(s.name, s.dtype, (schema.K, 7)) if s.name == "nbr_feat" else s
            for s in specs
        ]
    return specs


def export_mismatched(out: Path, kind: str = "bad-schema") -> Path:
    """Write a non-conforming model of `kind` (one of MISMATCH_KINDS) to `out`."""
    if kind not in MISMATCH_KINDS:
        raise ValueError(f"unknown mismatch kind {kind!r}; expected one of {MISMATCH_KINDS}")
    specs = _specs(kind)
    names = [s.name for s in specs]
    args = tuple(
        torch.zeros(s.full_shape(2), dtype=torch.int64 if s.dtype == schema.I64 else torch.float32)
        for s in specs
    )
    dynamic = {n: {0: schema.BATCH_AXIS} for n in [*names, schema.OUTPUT.name]}
    tmp = out.with_name(out.name + ".raw.tmp")
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        _ZeroControls(),
        args,
        str(tmp),
        dynamo=False,
        input_names=names,
        output_names=[schema.OUTPUT.name],
        dynamic_axes=dynamic,
        opset_version=OPSET,
    )
    proto = onnx.load(str(tmp))
    tmp.unlink()
    pin_signature(proto, specs)
    metadata = model_metadata("command", trained_on="deliberately mismatched test model")
    if kind in ("bad-schema", "bad-schema-id"):
        metadata["hilo.schema"] = WRONG_SCHEMA_ID
    doc = json.dumps({"format": "hilo_models.mismatched.v1", "kind": kind})
    annotate_and_save(proto, out, metadata, doc)
    return out
