"""ONNX export: metadata, signature, dynamic batch, checker, provenance, bad models, CLI."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from hilo_models import schema
from hilo_models.checkpoint import model_from_provenance
from hilo_models.export import main as export_main
from hilo_models.metadata import METADATA_KEYS
from hilo_models.mismatched import WRONG_SCHEMA_ID, export_mismatched
from hilo_models.onnx_io import OPSET, PRODUCER_NAME, ort_session, run_session
from hilo_models.synthetic import synthetic_inputs

ELEM = {schema.F32: onnx.TensorProto.FLOAT, schema.I64: onnx.TensorProto.INT64}


def dims(value: onnx.ValueInfoProto) -> list:
    return [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]


def metadata(proto: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in proto.metadata_props}


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_metadata_is_exactly_the_contracts(onnx_paths, variant):
    proto = onnx.load(str(onnx_paths[variant]))
    assert metadata(proto) == {
        "hilo.kind": "motion",
        "hilo.schema": "hilo.features.v1",
        "hilo.variant": variant,
        "hilo.t_hist": "10",
        "hilo.t_future": "20",
        "hilo.dt": "0.1",
        "hilo.maneuvers": "keep,accelerate,yield,stop,change_left,change_right",
        "hilo.trained_on": "untrained",
        "hilo.metrics": "{}",
    }
    assert list(metadata(proto)) == list(METADATA_KEYS)
    assert json.loads(metadata(proto)["hilo.metrics"]) == {}
    assert proto.producer_name == PRODUCER_NAME


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_signature_has_only_a_dynamic_batch_axis(onnx_paths, variant):
    proto = onnx.load(str(onnx_paths[variant]))
    specs = schema.inputs_for(variant)
    assert [i.name for i in proto.graph.input] == [s.name for s in specs]
    for value, spec in zip(proto.graph.input, specs):
        assert value.type.tensor_type.elem_type == ELEM[spec.dtype], spec.name
        assert dims(value) == ["B", *spec.shape], spec.name
    (out,) = proto.graph.output
    assert out.name == "controls" and dims(out) == ["B", schema.T_F, 2]
    assert out.type.tensor_type.elem_type == onnx.TensorProto.FLOAT


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_export_passes_the_checker_with_a_recent_opset(onnx_paths, variant):
    proto = onnx.load(str(onnx_paths[variant]))
    onnx.checker.check_model(proto, full_check=True)
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17 == OPSET


@pytest.mark.parametrize("variant", ["command", "passive"])
@pytest.mark.parametrize("batch", [1, 7, 300])
def test_dynamic_batch_runs_in_onnxruntime(sessions, variant, batch):
    out = run_session(sessions[variant], synthetic_inputs(batch, variant, seed=batch))
    assert out.shape == (batch, schema.T_F, 2) and out.dtype == np.float32
    assert np.isfinite(out).all()


def test_onnxruntime_survives_bad_indices_and_codes(sessions):
    x = synthetic_inputs(5, "command")
    x["nbr_idx"][0, 0], x["nbr_idx"][1, 1] = 5, -1
    x["cmd_maneuver"][2] = 17
    assert np.isfinite(run_session(sessions["command"], x)).all()


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_doc_string_provenance_rebuilds_the_same_model(onnx_paths, models, variant):
    proto = onnx.load(str(onnx_paths[variant]))
    rebuilt = model_from_provenance(proto.doc_string)
    ref = models[variant].state_dict()
    assert all((rebuilt.state_dict()[k] == ref[k]).all() for k in ref)


def test_bad_schema_model_breaks_schema_and_signature(tmp_path):
    proto = onnx.load(str(export_mismatched(tmp_path / "bad.onnx", "bad-schema")))
    assert metadata(proto)["hilo.schema"] == WRONG_SCHEMA_ID
    names = [i.name for i in proto.graph.input]
    assert "cmd_attr" not in names and names == list(schema.input_names("command"))[:-1]
    assert ort_session(tmp_path / "bad.onnx") is not None  # a valid model, just not ours


def test_bad_schema_id_model_has_the_right_signature(tmp_path):
    proto = onnx.load(str(export_mismatched(tmp_path / "id.onnx", "bad-schema-id")))
    assert metadata(proto)["hilo.schema"] == WRONG_SCHEMA_ID
    assert [i.name for i in proto.graph.input] == list(schema.input_names("command"))


def test_bad_signature_model_has_the_right_metadata(tmp_path):
    proto = onnx.load(str(export_mismatched(tmp_path / "sig.onnx", "bad-signature")))
    assert metadata(proto)["hilo.schema"] == schema.SCHEMA_ID
    shapes = {i.name: dims(i) for i in proto.graph.input}
    assert "cmd_attr" not in shapes and shapes["nbr_feat"] == ["B", schema.K, 7]


def test_cli_exports_from_a_checkpoint_with_its_provenance(tmp_path, capsys):
    state = tmp_path / "build" / "passive.pt"
    assert export_main(["--variant", "passive", "--seed", "3", "--out", str(tmp_path / "a.onnx"),
                        "--save-state", str(state)]) == 0
    assert export_main(["--variant", "passive", "--checkpoint", str(state),
                        "--out", str(tmp_path / "b.onnx")]) == 0
    a, b = (onnx.load(str(tmp_path / f)) for f in ("a.onnx", "b.onnx"))
    assert metadata(b)["hilo.trained_on"] == "untrained"
    assert json.loads(b.doc_string)["checkpoint"] == str(state)
    assert json.loads(a.doc_string)["seed"] == 3
    assert export_main(["--variant", "command", "--checkpoint", str(state),
                        "--out", str(tmp_path / "c.onnx")]) == 2  # variant mismatch
    assert "not command" in capsys.readouterr().err


def test_cli_writes_the_bad_schema_model(tmp_path):
    assert export_main(["--variant", "bad-schema", "--out", str(tmp_path / "x.onnx")]) == 0
    assert metadata(onnx.load(str(tmp_path / "x.onnx")))["hilo.schema"] == WRONG_SCHEMA_ID


def test_no_temporary_files_are_left_behind(onnx_paths):
    folder = onnx_paths["command"].parent
    assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_cli_sizes_an_untrained_export_and_refuses_bad_sizes(tmp_path, capsys):
    out = tmp_path / "wide.onnx"
    assert export_main(["--variant", "command", "--size", "d_model=64", "--size", "n_decoder_layers=2",
                        "--out", str(out)]) == 0
    config = json.loads(onnx.load(str(out)).doc_string)["config"]
    assert (config["d_model"], config["n_decoder_layers"]) == (64, 2)
    for bad in ("widthh=3", "d_model=wide", "accel_min=1"):
        assert export_main(["--variant", "command", "--size", bad, "--out", str(tmp_path / "x.onnx")]) == 1
        assert bad in capsys.readouterr().err
