"""Read a model's torch weights back from its ONNX export:
`python -m hilo_models.recover --onnx MODEL.onnx --out MODEL.pt`.

Checkpoints are build outputs and are not committed; the shipped ONNX models are. Fine-tuning a
shipped model starts from its weights, so they are recovered from the ONNX file. The export
constant-folds some weights with constants of the architecture (the fixed input scales, the
head masks of latent attention), so an initializer is not always a parameter as it was. A
parameter kept as it was is an initializer of its own name; every other one is found by probing: the architecture named in the file's provenance is exported once
with random values in every parameter, then twice more per parameter with that parameter moved at
random. The initializers that change are a function of it alone, affine element by element
(possibly transposed, or as side-by-side blocks that sum to it: the layout in which both moves give the
same slopes); solving that function on the shipped initializers gives the parameter. A
parameter that reaches no initializer does not reach the output either and keeps its initial
value. The recovered model is exported again and every
initializer compared with the file's: a recovery that does not reproduce the file is refused.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from google.protobuf.message import DecodeError
from onnx import numpy_helper

from .checkpoint import save_checkpoint
from .config import WayformerConfig
from .export import export_model
from .wayformer import Wayformer, build_model

TOL = 1e-5  # largest |re-export - file| accepted, relative to the tensor's largest magnitude


class RecoverError(ValueError):
    """The file is not an export of this code's architecture, or its weights cannot be solved for."""


def _tensors(proto: onnx.ModelProto) -> dict[str, np.ndarray]:
    """Every initializer and Constant node value of a graph, by name."""
    out = {i.name: numpy_helper.to_array(i).astype(np.float64) for i in proto.graph.initializer}
    for node in proto.graph.node:
        if node.op_type == "Constant":
            for a in node.attribute:
                if a.name == "value":
                    out["constant:" + node.output[0]] = numpy_helper.to_array(a.t).astype(np.float64)
    return out


class _Prober:
    """Exports one architecture with given weights and reads back its tensors."""

    def __init__(self, model: Wayformer, folder: Path) -> None:
        self.model, self.path = model, folder / "probe.onnx"

    def tensors(self, state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        self.model.load_state_dict(state)
        export_model(self.model, self.path)
        return _tensors(onnx.load(str(self.path)))


def _solve(p: np.ndarray, deltas: tuple[np.ndarray, np.ndarray], at_p: np.ndarray,
           moved: tuple[np.ndarray, np.ndarray], shipped: np.ndarray) -> np.ndarray | None:
    """The parameter value whose tensor is `shipped`, given the tensor at the probe `p` (`at_p`)
    and at `p + deltas[i]` (`moved[i]`): affine in the parameter element by element, in the
    parameter's layout, transposed, or as blocks side by side that sum to it. A layout fits when
    both random moves give the same slopes; None if none does."""
    layouts = []
    if at_p.size == p.size:
        layouts.append(lambda t: t.reshape(p.shape))
        if p.ndim == 2:
            layouts.append(lambda t: t.reshape(p.shape[::-1]).T)
    elif p.ndim == 2 and at_p.ndim == 2 and at_p.shape[0] == p.shape[0] and at_p.shape[1] % p.shape[1] == 0:
        layouts.append(lambda t: t.reshape(p.shape[0], -1, p.shape[1]).sum(axis=1))
    for view in layouts:
        slopes = [(view(m) - view(at_p)) / d for m, d in zip(moved, deltas)]
        if np.all(np.abs(slopes[0]) > 1e-9) and np.allclose(slopes[0], slopes[1], rtol=1e-4, atol=1e-9):
            return p + (view(shipped) - view(at_p)) / slopes[0]
    return None


def recover(onnx_path: Path) -> tuple[Wayformer, dict]:
    """The model whose export `onnx_path` is, and its `hilo.*` metadata; RecoverError otherwise."""
    try:
        proto = onnx.load(str(onnx_path))
        provenance = json.loads(proto.doc_string)
        variant, config = provenance["variant"], WayformerConfig.from_dict(provenance["config"])
    except (OSError, ValueError, KeyError, TypeError, DecodeError) as err:
        raise RecoverError(f"{onnx_path}: not an export with a provenance record ({err})") from err
    metadata = {p.key: p.value for p in proto.metadata_props}
    shipped = _tensors(proto)
    model = build_model(variant, config).eval()
    initial = model.state_dict()
    g = torch.Generator().manual_seed(0)
    probe = {k: torch.rand(v.shape, generator=g).to(v.dtype) + 1.0 if v.is_floating_point() else v
             for k, v in initial.items()}
    with tempfile.TemporaryDirectory() as tmp:
        prober = _Prober(model, Path(tmp))
        at_probe = prober.tensors(probe)
        if set(at_probe) != set(shipped):
            raise RecoverError(f"{onnx_path}: its tensors are not those of this code's {variant} model "
                               f"with distinct weights (an exporter shares one tensor among "
                               f"parameters of equal values, as an untrained model's layer norms "
                               f"are): {sorted(set(at_probe) ^ set(shipped))[:5]}")
        state = {}
        for k, v in initial.items():
            if not v.is_floating_point():
                state[k] = v
                continue
            if k in shipped and shipped[k].shape == tuple(v.shape):
                state[k] = torch.from_numpy(shipped[k]).to(v.dtype)  # kept as it was, by name
                continue
            # Two random moves, as the parameter's own dtype represents them.
            shifted = [probe[k] + torch.rand(v.shape, generator=g).to(v.dtype) + 0.5 for _ in range(2)]
            deltas = tuple(m.double() - probe[k].double() for m in shifted)
            moved = tuple(prober.tensors({**probe, k: m}) for m in shifted)
            changed = [n for n in at_probe if not np.array_equal(at_probe[n], moved[0][n])]
            if not changed:
                state[k] = v  # reaches no tensor of the graph, nor the output
                continue
            p = probe[k].double().numpy()
            d = tuple(x.numpy() for x in deltas)
            x = next((x for n in changed
                      if (x := _solve(p, d, at_probe[n], (moved[0][n], moved[1][n]), shipped[n])) is not None),
                     None)
            if x is None:
                raise RecoverError(f"{onnx_path}: cannot solve for `{k}` {tuple(v.shape)} from "
                                   f"{[(n, at_probe[n].shape) for n in changed]}")
            state[k] = torch.from_numpy(np.ascontiguousarray(x)).to(v.dtype).reshape(v.shape)
        again = prober.tensors(state)
    for name, want in shipped.items():
        scale = max(1.0, float(np.max(np.abs(want)))) if want.size else 1.0
        if want.size and float(np.max(np.abs(again[name] - want))) > TOL * scale:
            raise RecoverError(f"{onnx_path}: the recovered weights do not reproduce `{name}`")
    model.load_state_dict(state)
    return model.eval(), metadata


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hilo_models.recover", description=__doc__.split("\n")[0])
    p.add_argument("--onnx", required=True, type=Path, help="an ONNX model exported by hilo_models.export")
    p.add_argument("--out", required=True, type=Path, help="checkpoint to write (hilo_models.checkpoint.v1)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        model, metadata = recover(args.onnx)
    except RecoverError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    metrics = json.loads(metadata.get("hilo.metrics", "{}"))
    save_checkpoint(args.out, model, metadata.get("hilo.trained_on", ""), metrics)
    print(f"recovered the {model.variant} model of {args.onnx} into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
