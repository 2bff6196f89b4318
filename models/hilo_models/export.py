"""Export a Wayformer to ONNX with the contract's metadata.

    python -m hilo_models.export --variant command|passive --out PATH.onnx
        [--checkpoint CKPT.pt [--metrics-json EVAL.json]] [--seed 0] [--save-state STATE.pt]
    python -m hilo_models.export --variant bad-schema|bad-schema-id|bad-signature --out X.onnx

Without --checkpoint the model is the seeded, untrained one (`hilo.trained_on =
untrained`); its ONNX doc_string records variant, config and seed, from which
`parity` rebuilds the same torch weights. --save-state also writes the torch
weights as a checkpoint (a build output: keep it under build/ or out/).

From a checkpoint written by `train`, `hilo.trained_on` is its JSON summary of the
datasets' manifests and `hilo.metrics` its JSON metrics (validation ADE/FDE, training
steps, final losses, hyper-parameters). --metrics-json adds held-out results under
`hilo.metrics["heldout"]`: an `evaluate --json` report is reduced to the results of this
variant and the reference baselines (plus its data summary); any other JSON object is
stored as it is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import schema
from .checkpoint import CheckpointError, load_checkpoint, provenance, save_checkpoint
from .metadata import UNTRAINED, model_metadata
from .mismatched import MISMATCH_KINDS, export_mismatched
from .onnx_io import ExportError, annotate_and_save, pin_signature, trace_to_onnx
from .config import WayformerConfig
from .wayformer import Wayformer, build_model


def export_model(
    model: Wayformer,
    out: Path,
    trained_on: str = UNTRAINED,
    metrics: dict | None = None,
    seed: int | None = None,
    checkpoint: Path | None = None,
) -> Path:
    """Trace `model` to `out` (atomically), annotate it, run the ONNX checker."""
    out.parent.mkdir(parents=True, exist_ok=True)
    raw = out.with_name(out.name + ".raw.tmp")
    try:
        proto = trace_to_onnx(model, model.variant, raw)
    finally:
        raw.unlink(missing_ok=True)
    pin_signature(proto, schema.inputs_for(model.variant))
    metadata = model_metadata(model.variant, trained_on=trained_on, metrics=metrics)
    annotate_and_save(proto, out, metadata, provenance(model, seed, checkpoint))
    return out


def heldout_metrics(report: dict, variant: str) -> dict:
    """The part of an `evaluate` report (or any JSON object) kept in `hilo.metrics`."""
    if not isinstance(report.get("results"), list):
        return report
    keep = [
        {k: v for k, v in r.items() if k != "onnx"}
        for r in report["results"]
        if r.get("variant") in (variant, None)
    ]
    keys = ("name", "scenario", "seed", "rows", "scenes")
    data = [{k: d.get(k) for k in keys} for d in report.get("data", [])]
    return {"data": data, "split": report.get("split"), "rows": report.get("rows"), "results": keep}


def _read_metrics_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"cannot read --metrics-json {path}: {err}") from err
    if not isinstance(data, dict):
        raise CheckpointError(f"--metrics-json {path}: not a JSON object")
    return data


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hilo_models.export", description=__doc__.split("\n")[0])
    p.add_argument(
        "--variant",
        required=True,
        choices=[*schema.VARIANTS, *MISMATCH_KINDS],
        help="model variant; bad-* write deliberately non-conforming test models",
    )
    p.add_argument("--out", required=True, type=Path, help="output .onnx path")
    p.add_argument("--checkpoint", type=Path, help="torch checkpoint (hilo_models.checkpoint.v1)")
    p.add_argument("--seed", type=int, default=0, help="init seed of an untrained export (default 0)")
    p.add_argument("--metrics-json", type=Path,
                   help="held-out results (evaluate --json) to add to hilo.metrics")
    p.add_argument("--save-state", type=Path, help="also write the torch weights as a checkpoint")
    p.add_argument("--size", action="append", default=[], metavar="FIELD=INT",
                   help="untrained export only: override a WayformerConfig size field, e.g. "
                        "d_model=160 (repeatable; the budget benchmarks' deliberately slow model)")
    return p


def _sized_config(overrides: list[str]) -> WayformerConfig | None:
    """The default config with integer fields overridden (`FIELD=INT`), or None without any."""
    if not overrides:
        return None
    data = WayformerConfig().to_dict()
    for item in overrides:
        name, _, value = item.partition("=")
        if name not in data or not isinstance(data[name], int):
            raise ExportError(f"--size {item!r}: not an integer field of WayformerConfig")
        try:
            data[name] = int(value)
        except ValueError as err:
            raise ExportError(f"--size {item!r}: {value!r} is not an integer") from err
    return WayformerConfig.from_dict(data)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.variant in MISMATCH_KINDS:
        export_mismatched(args.out, args.variant)
        print(f"wrote deliberately mismatched model ({args.variant}) to {args.out}")
        return 0
    try:
        if args.checkpoint is not None and args.size:
            raise ExportError("--size applies to untrained exports only (a checkpoint has its own)")
        if args.checkpoint is not None:
            ckpt = load_checkpoint(args.checkpoint)
            if ckpt.variant != args.variant:
                print(f"error: checkpoint is a {ckpt.variant} model, not {args.variant}", file=sys.stderr)
                return 2
            model, trained_on, metrics, seed = ckpt.build(), ckpt.trained_on, dict(ckpt.metrics), None
        else:
            model = build_model(args.variant, _sized_config(args.size), seed=args.seed)
            trained_on, metrics, seed = UNTRAINED, {}, args.seed
        if args.metrics_json is not None:
            metrics["heldout"] = heldout_metrics(_read_metrics_json(args.metrics_json), args.variant)
        export_model(model, args.out, trained_on, metrics, seed=seed, checkpoint=args.checkpoint)
        if args.save_state is not None:
            save_checkpoint(args.save_state, model, trained_on, metrics)
    except (CheckpointError, ExportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    origin = UNTRAINED if trained_on == UNTRAINED else f"trained, from {args.checkpoint}"
    print(f"wrote {args.variant} model ({origin}) to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
