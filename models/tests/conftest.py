"""Shared fixtures: seeded untrained exports of both variants, built once per test session;
synthetic recorded datasets (tests/dataset_double.py) and the real one named by HILO_DATASET."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dataset_double import write_dataset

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


DATASET_ENV = "HILO_DATASET"  # a recorded dataset folder (data/<name>, with manifest.json)


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    """A small synthetic hilo.dataset.v1 folder: 2 shards x 5 scenes of 12-30 agents."""
    return write_dataset(tmp_path_factory.mktemp("data") / "synthetic-s0")


@pytest.fixture(scope="session")
def training_dataset(tmp_path_factory) -> Path:
    """A larger synthetic dataset (~3k rows) for the training tests."""
    return write_dataset(tmp_path_factory.mktemp("data") / "synthetic-s3", shards=3,
                         scenes_per_shard=8, seed=3, agents=(80, 160))


@pytest.fixture(scope="session")
def recorded_dataset() -> Path:
    """The real recorded dataset named by HILO_DATASET: skip if unset, fail if set but missing."""
    value = os.environ.get(DATASET_ENV)
    if value is None:
        pytest.skip(f"{DATASET_ENV} is not set (name a recorded dataset folder, e.g. data/grid-s1)")
    root = Path(value)
    if not (root / "manifest.json").is_file():
        pytest.fail(f"{DATASET_ENV}={root} has no manifest.json: record one with hilo-sumo record")
    return root
