"""Torch vs ONNX Runtime parity of an exported model, on recorded or synthetic inputs.

    python -m hilo_models.parity --onnx PATH.onnx [--checkpoint CKPT.pt | --seed N]
        [--inputs DIR [--max-scenes N]] [--synthetic 1,7,300] [--tol 1e-4]

The torch model is rebuilt from --checkpoint, or from --seed (variant from the
ONNX metadata, config from its doc_string), or, with neither, from the
provenance the export wrote into the ONNX doc_string (untrained exports only).
--inputs DIR holds the daemon's dumped inputs (step_<session>_<step>/*.npy), or is a
recorded-data shard (shards/shard_NNNNN) or dataset folder, whose scenes are checked one
by one (at most --max-scenes); without it, seeded synthetic batches are used. Exit
status 0 iff every batch's max |torch - onnxruntime| <= tol.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from . import schema
from .checkpoint import CheckpointError, load_checkpoint, model_from_provenance
from .config import WayformerConfig
from .onnx_io import ort_session, run_session
from .model_inputs import InputsError, load_inputs
from .synthetic import synthetic_inputs
from .wayformer import Wayformer, build_model

DEFAULT_TOL = 1e-4  # max abs difference allowed between torch and onnxruntime controls


class ParityError(RuntimeError):
    """The torch model cannot be rebuilt for this ONNX file."""


@dataclass(frozen=True)
class ParityResult:
    """Max abs differences of one batch."""

    label: str  # step folder name or "synthetic B=…"
    batch: int  # B
    torch_vs_ort: float  # max |torch - onnxruntime|
    ort_vs_recorded: float | None  # max |onnxruntime - recorded controls.npy|, if recorded


def onnx_variant(proto: onnx.ModelProto) -> str:
    """`hilo.variant` of an exported model."""
    meta = {p.key: p.value for p in proto.metadata_props}
    variant = meta.get("hilo.variant")
    if variant not in schema.VARIANTS:
        raise ParityError(f"ONNX model has hilo.variant={variant!r}, not one of {schema.VARIANTS}")
    return variant


def rebuild_torch_model(onnx_path: Path, checkpoint: Path | None, seed: int | None) -> Wayformer:
    """The torch model an ONNX file was exported from (see module docstring)."""
    proto = onnx.load(str(onnx_path), load_external_data=False)
    variant = onnx_variant(proto)
    if checkpoint is not None:
        model = load_checkpoint(checkpoint).build()
    elif seed is not None:
        try:
            cfg = WayformerConfig.from_dict(json.loads(proto.doc_string)["config"])
        except (json.JSONDecodeError, KeyError, TypeError):
            cfg = WayformerConfig()
        model = build_model(variant, cfg, seed=seed)
    else:
        model = model_from_provenance(proto.doc_string)
    if model.variant != variant:
        raise ParityError(f"torch model is {model.variant}, ONNX model is {variant}")
    return model


def torch_controls(model: Wayformer, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """Run the torch model on numpy inputs; returns controls (B, T_F, 2)."""
    args = [torch.from_numpy(inputs[name]) for name in schema.input_names(model.variant)]
    with torch.no_grad():
        return model(*args).numpy()


def compare(model: Wayformer, sess, inputs: dict[str, np.ndarray], label: str,
            recorded: np.ndarray | None = None) -> ParityResult:
    """Run both on `inputs` and measure the differences."""
    ours = run_session(sess, inputs)
    ref = torch_controls(model, inputs)
    rec = None if recorded is None else float(np.abs(ours - recorded).max())
    return ParityResult(label, ref.shape[0], float(np.abs(ours - ref).max()), rec)


def run_parity(
    onnx_path: Path,
    model: Wayformer,
    inputs_dir: Path | None = None,
    synthetic_batches: tuple[int, ...] = (1, 7, 300),
    threads: int = 2,
    max_scenes: int | None = None,
) -> list[ParityResult]:
    """Parity on every recorded step (or dataset scene) under `inputs_dir`, or on synthetic batches."""
    sess = ort_session(onnx_path, threads=threads)
    if inputs_dir is not None:
        return [
            compare(model, sess, step.inputs, step.name, step.controls)
            for step in load_inputs(inputs_dir, model.variant, max_scenes)
        ]
    return [
        compare(model, sess, synthetic_inputs(b, model.variant, seed=b), f"synthetic B={b}")
        for b in synthetic_batches
    ]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hilo_models.parity", description=__doc__.split("\n")[0])
    p.add_argument("--onnx", required=True, type=Path, help="exported model")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", type=Path, help="torch checkpoint the model was exported from")
    src.add_argument("--seed", type=int, help="init seed of an untrained export")
    src.add_argument("--checkpoint-or-seed", dest="checkpoint_or_seed",
                     help="an integer seed or a checkpoint path")
    p.add_argument("--inputs", type=Path,
                   help="dumped inputs DIR (step_<session>_<step>/*.npy), or a dataset shard/folder")
    p.add_argument("--max-scenes", type=int, help="scenes of a dataset shard/folder to check at most")
    p.add_argument("--synthetic", default="1,7,300", help="batch sizes without --inputs")
    p.add_argument("--tol", type=float, default=DEFAULT_TOL, help="max abs difference allowed")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    checkpoint, seed = args.checkpoint, args.seed
    if args.checkpoint_or_seed is not None:
        try:
            seed = int(args.checkpoint_or_seed)
        except ValueError:
            checkpoint = Path(args.checkpoint_or_seed)
    try:
        model = rebuild_torch_model(args.onnx, checkpoint, seed)
        batches = tuple(int(b) for b in args.synthetic.split(",") if b)
        results = run_parity(args.onnx, model, args.inputs, batches, args.threads, args.max_scenes)
    except (ParityError, CheckpointError, InputsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    worst = 0.0
    for r in results:
        rec = "" if r.ort_vs_recorded is None else f"  ort-vs-recorded {r.ort_vs_recorded:.2e}"
        print(f"{r.label:40s} B={r.batch:5d}  torch-vs-ort {r.torch_vs_ort:.2e}{rec}")
        worst = max(worst, r.torch_vs_ort)
    ok = worst <= args.tol
    print(f"{'PASS' if ok else 'FAIL'}: max |torch - onnxruntime| = {worst:.2e} (tol {args.tol:.0e}) "
          f"over {len(results)} batch(es)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
