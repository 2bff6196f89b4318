"""Torch -> ONNX export of a Wayformer, and ONNX Runtime sessions configured as the daemon's."""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from . import schema
from .synthetic import synthetic_inputs

OPSET = 17  # ONNX opset of every export (LayerNormalization is native from 17)
PRODUCER_NAME = "hilo_models"  # ModelProto.producer_name
TRACE_BATCH = 3  # batch size of the dummy inputs used for tracing (any B works after export)


class ExportError(RuntimeError):
    """The exported graph failed the ONNX checker or does not have the contract's signature."""


def trace_to_onnx(model: torch.nn.Module, variant: str, path: Path) -> onnx.ModelProto:
    """Trace `model` with the variant's inputs and return the ONNX model (not yet annotated).

    Axis 0 of every input and of `controls` is the dynamic axis "B"; all else fixed.
    """
    torch.backends.mha.set_fastpath_enabled(False)  # the fast path exports an unsupported op
    specs = schema.inputs_for(variant)
    names = [s.name for s in specs]
    dummy = synthetic_inputs(TRACE_BATCH, variant, seed=1)
    args = tuple(torch.from_numpy(dummy[n]) for n in names)
    dynamic = {n: {0: schema.BATCH_AXIS} for n in [*names, schema.OUTPUT.name]}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer and deprecation chatter
        torch.onnx.export(
            model.eval(),
            args,
            str(path),
            dynamo=False,
            input_names=names,
            output_names=[schema.OUTPUT.name],
            dynamic_axes=dynamic,
            opset_version=OPSET,
            do_constant_folding=True,
        )
    return onnx.load(str(path))


_ONNX_DTYPE = {schema.F32: onnx.TensorProto.FLOAT, schema.I64: onnx.TensorProto.INT64}


def pin_signature(proto: onnx.ModelProto, specs: Sequence[schema.TensorSpec]) -> None:
    """Check the graph's inputs and output against `specs` + `controls` and pin their shapes:
    dim 0 is the symbolic "B", every other dim a fixed value (the tracer may leave output
    dims symbolic). Raises ExportError on a name or dtype mismatch."""
    graph = proto.graph
    want = [*specs, schema.OUTPUT]
    have = [*graph.input, *graph.output]
    if [v.name for v in have] != [s.name for s in want]:
        raise ExportError(f"graph signature {[v.name for v in have]} != {[s.name for s in want]}")
    for value, spec in zip(have, want):
        tensor_type = value.type.tensor_type
        if tensor_type.elem_type != _ONNX_DTYPE[spec.dtype]:
            raise ExportError(f"{spec.name}: ONNX elem_type {tensor_type.elem_type}, want {spec.dtype}")
        shape = tensor_type.shape
        del shape.dim[:]
        shape.dim.add().dim_param = schema.BATCH_AXIS
        for size in spec.shape:
            shape.dim.add().dim_value = size


def annotate_and_save(
    proto: onnx.ModelProto, path: Path, metadata: dict[str, str], doc_string: str
) -> None:
    """Set metadata_props, producer and doc_string, run the checker, write `path` atomically."""
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = PRODUCER_NAME
    proto.producer_version = "1"
    proto.doc_string = doc_string
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as err:
        raise ExportError(f"exported model fails the ONNX checker: {err}") from err
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    onnx.save(proto, str(tmp))
    os.replace(tmp, path)  # a watcher never sees a half-written model


def ort_session(path: Path, threads: int = 2, spinning: bool = False) -> ort.InferenceSession:
    """A CPU session set up as the daemon's: `threads` intra-op threads, one inter-op thread,
    full graph optimisation, no memory pattern (batch sizes vary), spinning off by default."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.enable_mem_pattern = False
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def run_session(sess: ort.InferenceSession, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """Run with the session's own input names taken from `inputs`; returns `controls`."""
    feed = {i.name: inputs[i.name] for i in sess.get_inputs()}
    return sess.run([schema.OUTPUT.name], feed)[0]
