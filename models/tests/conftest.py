"""Shared fixtures: seeded untrained exports of both variants, built once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from hilo_models.export import export_model
from hilo_models.onnx_io import ort_session
from hilo_models.wayformer import Wayformer, build_model


@pytest.fixture(scope="session")
def models() -> dict[str, Wayformer]:
    """variant -> seeded (seed 0) untrained torch model in eval mode."""
    return {v: build_model(v, seed=0) for v in ("command", "passive")}


@pytest.fixture(scope="session")
def onnx_paths(models, tmp_path_factory) -> dict[str, Path]:
    """variant -> path of the ONNX export of `models[variant]`."""
    out = tmp_path_factory.mktemp("onnx")
    return {v: export_model(m, out / f"{v}.onnx", seed=0) for v, m in models.items()}


@pytest.fixture(scope="session")
def sessions(onnx_paths):
    """variant -> onnxruntime session (2 intra-op threads) of the export."""
    return {v: ort_session(p, threads=2) for v, p in onnx_paths.items()}
