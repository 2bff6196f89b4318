"""Torch vs onnxruntime parity (<= 1e-4) on synthetic and on dumped inputs."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from hilo_models import schema
from hilo_models.parity import DEFAULT_TOL, main as parity_main, rebuild_torch_model, run_parity
from hilo_models.model_inputs import InputsError, find_steps, load_inputs
from hilo_models.synthetic import synthetic_inputs

DUMPED_ENV = "HILO_DUMPED_INPUTS"  # set by the Makefile to the daemon's dumped inputs


def write_step(root: Path, name: str, inputs: dict[str, np.ndarray]) -> Path:
    step = root / name
    step.mkdir(parents=True)
    for key, arr in inputs.items():
        np.save(step / f"{key}.npy", arr)
    return step


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_parity_on_synthetic_inputs(onnx_paths, models, variant):
    results = run_parity(onnx_paths[variant], models[variant], synthetic_batches=(1, 7, 300))
    assert [r.batch for r in results] == [1, 7, 300]
    assert max(r.torch_vs_ort for r in results) <= DEFAULT_TOL


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_parity_on_padded_inputs(onnx_paths, models, variant, tmp_path):
    x = {s.name: np.zeros(s.full_shape(3), s.dtype) for s in schema.inputs_for(variant)}
    x["nbr_idx"] = np.repeat(np.arange(3)[:, None], schema.K, axis=1).astype(np.int64)
    write_step(tmp_path, "step_0_1", x)
    (r,) = run_parity(onnx_paths[variant], models[variant], inputs_dir=tmp_path)
    assert r.torch_vs_ort <= DEFAULT_TOL


def test_parity_on_a_written_recording_with_controls(onnx_paths, models, sessions, tmp_path):
    from hilo_models.onnx_io import run_session

    for i, b in enumerate((2, 9)):
        x = synthetic_inputs(b, "command", seed=i)
        x["controls"] = run_session(sessions["command"], x)
        write_step(tmp_path, f"step_s{i}_{10 + i}", x)
    results = run_parity(onnx_paths["command"], models["command"], inputs_dir=tmp_path)
    assert [r.label for r in results] == ["step_s0_10", "step_s1_11"]
    assert all(r.torch_vs_ort <= DEFAULT_TOL and r.ort_vs_recorded == 0.0 for r in results)


def test_parity_cli_rebuilds_from_the_onnx_file_alone(onnx_paths, capsys):
    assert parity_main(["--onnx", str(onnx_paths["passive"]), "--synthetic", "4"]) == 0
    assert "PASS" in capsys.readouterr().out


def test_parity_cli_fails_for_the_wrong_seed(onnx_paths, capsys):
    assert parity_main(["--onnx", str(onnx_paths["passive"]), "--seed", "1", "--synthetic", "4"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_rebuilding_from_seed_uses_the_variant_of_the_onnx_file(onnx_paths):
    assert rebuild_torch_model(onnx_paths["command"], None, 0).variant == "command"


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda d: (d / "map_attr.npy").unlink(), "missing file"),
        (lambda d: np.save(d / "nbr_feat.npy", np.zeros((3, schema.K, 7), np.float32)), "shape"),
        (lambda d: np.save(d / "nbr_idx.npy", np.zeros((3, schema.K), np.int32)), "dtype"),
        (lambda d: np.save(d / "agent_attr.npy", np.zeros((4, 4), np.float32)), "batch size"),
        (lambda d: np.save(d / "nbr_idx.npy", np.full((3, schema.K), 3, np.int64)), "row index"),
        (lambda d: (d / "agent_hist.npy").write_bytes(b"not npy"), "cannot read"),
        (lambda d: np.save(d / "map_pts.npy", np.full((3, schema.M, schema.L, 4), np.nan, "f4")), "NaN"),
    ],
)
def test_broken_recordings_are_reported_clearly(tmp_path, breakage, message):
    step = write_step(tmp_path, "step_0_0", synthetic_inputs(3, "passive"))
    breakage(step)
    with pytest.raises(InputsError, match=message):
        load_inputs(tmp_path, "passive")


def test_a_folder_without_steps_is_an_error(tmp_path):
    with pytest.raises(InputsError, match="no step_"):
        find_steps(tmp_path)
    with pytest.raises(InputsError, match="does not exist"):
        find_steps(tmp_path / "nope")


def test_big_endian_files_are_accepted(tmp_path):
    x = synthetic_inputs(2, "passive")
    x["agent_hist"] = x["agent_hist"].astype(">f4")
    write_step(tmp_path, "step_a_1", x)
    (step,) = load_inputs(tmp_path, "passive")
    assert step.inputs["agent_hist"].dtype == np.float32 and step.session == "a" and step.step == 1


def test_parity_on_dumped_inputs(onnx_paths, models):
    """The daemon's own dumped inputs (HILO_DUMPED_INPUTS, set by the Makefile)."""
    value = os.environ.get(DUMPED_ENV)
    if value is None:
        pytest.skip(f"{DUMPED_ENV} is not set (the Makefile sets it to hilod's dumped inputs)")
    root = Path(value)
    if not root.is_dir():
        pytest.fail(f"{DUMPED_ENV}={root} does not exist: dump inputs with hilod --dump-inputs")
    try:
        steps = find_steps(root)
    except InputsError as err:
        pytest.fail(f"{DUMPED_ENV}={root}: {err}")
    variants = ["passive"] + (["command"] if (steps[0] / "cmd_maneuver.npy").exists() else [])
    for variant in variants:
        results = run_parity(onnx_paths[variant], models[variant], inputs_dir=root)
        worst = max(results, key=lambda r: r.torch_vs_ort)
        assert worst.torch_vs_ort <= DEFAULT_TOL, (
            f"{variant}: {worst.label} max |torch - onnxruntime| = {worst.torch_vs_ort:.2e}"
        )
