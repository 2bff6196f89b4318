"""A checkpoint read back from an ONNX export: the weights it was exported from."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from hilo_models.checkpoint import load_checkpoint
from hilo_models.export import export_model
from hilo_models.parity import DEFAULT_TOL, run_parity
from hilo_models.recover import RecoverError, main as recover_main, recover
from hilo_models.wayformer import build_model

SHIPPED = Path(__file__).resolve().parents[1] / "onnx" / "wayformer-command.onnx"
UNUSED = {"map_enc.point.bias"}  # replaced by point_bias_raw in the forward pass: not in the graph


@pytest.fixture(scope="module")
def trained_like(tmp_path_factory):
    """A command model with every weight moved off its initial value (as training leaves them:
    no two tensors equal), and its export."""
    model = build_model("command", seed=0)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model, export_model(model, tmp_path_factory.mktemp("recover") / "command.onnx")


def test_an_export_is_recovered_to_the_weights_it_was_exported_from(trained_like):
    original, path = trained_like
    model, metadata = recover(path)
    assert metadata["hilo.variant"] == "command"
    want = original.state_dict()
    got = model.state_dict()
    assert got.keys() == want.keys()
    worst = {k: float((got[k].double() - want[k].double()).abs().max()) for k in want if k not in UNUSED}
    assert max(worst.values()) < 1e-6, sorted(worst.items(), key=lambda kv: -kv[1])[:3]


def test_the_shipped_model_is_recovered_into_a_checkpoint_that_matches_it(tmp_path):
    out = tmp_path / "shipped.pt"
    assert recover_main(["--onnx", str(SHIPPED), "--out", str(out)]) == 0
    ckpt = load_checkpoint(out)
    assert ckpt.variant == "command" and ckpt.metrics["heldout"]
    results = run_parity(SHIPPED, ckpt.build(), synthetic_batches=(1, 64))
    assert max(r.torch_vs_ort for r in results) <= DEFAULT_TOL


def test_a_file_that_is_not_an_export_is_refused_by_name(tmp_path, capsys):
    bad = tmp_path / "notes.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(RecoverError, match="notes.onnx"):
        recover(bad)
    assert recover_main(["--onnx", str(bad), "--out", str(tmp_path / "x.pt")]) == 2
    assert "notes.onnx" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_weights_that_do_not_reproduce_the_file_are_refused(trained_like, monkeypatch):
    import hilo_models.recover as r

    # A solver that gets a folded weight wrong must not produce a checkpoint.
    monkeypatch.setattr(r, "_solve", lambda p, *a: p * 0.5)
    with pytest.raises(RecoverError, match="do not reproduce"):
        r.recover(trained_like[1])


def test_an_untrained_export_with_shared_tensors_is_refused_with_the_reason(onnx_paths):
    with pytest.raises(RecoverError, match="shares one tensor"):
        recover(onnx_paths["command"])
