"""Training (tiny recipe) and the shipping pipeline: checkpoint -> export with metadata ->
open-loop evaluation -> model card -> parity on dataset shards."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import onnx
import pytest
import torch

from hilo_models import card, evaluate, export, parity, train
from hilo_models.checkpoint import load_checkpoint
from hilo_models.model_inputs import load_inputs


@pytest.fixture(scope="module")
def trained(training_dataset, tmp_path_factory):
    """`train --config tiny` of the command variant on the synthetic training dataset."""
    out = tmp_path_factory.mktemp("train")
    ckpt = out / "command.pt"
    assert train.main(["--variant", "command", "--data", str(training_dataset), "--out", str(ckpt),
                       "--config", "tiny", "--no-progress"]) == 0
    return ckpt


@pytest.fixture(scope="module")
def exported(trained):
    path = trained.with_name("command.onnx")
    assert export.main(["--variant", "command", "--checkpoint", str(trained), "--out", str(path)]) == 0
    return path


def test_tiny_training_lowers_the_loss(trained):
    history = json.loads(trained.with_name("command.history.json").read_text())
    totals = [s["total"] for s in history["steps"]]
    assert len(totals) == train.CONFIGS["tiny"].steps
    assert np.mean(totals[-20:]) < 0.8 * np.mean(totals[:10])
    epochs = history["epochs"]
    assert epochs[-1]["ade_runtime"] < epochs[0]["ade_runtime"]
    assert epochs[-1]["ade_hindsight"] < epochs[-1]["ade_none"]  # the command is used
    for png in ("command-loss.png", "command-metrics.png"):
        assert (trained.parent / png).stat().st_size > 1000


def test_training_is_reproducible(training_dataset):
    cfg = dataclasses.replace(train.CONFIGS["tiny"], steps=6, rows_per_batch=128)
    a, _, ma = train.train("passive", [training_dataset], cfg, seed=1, progress=False)
    b, _, mb = train.train("passive", [training_dataset], cfg, seed=1, progress=False)
    c, _, _ = train.train("passive", [training_dataset], cfg, seed=2, progress=False)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa) and ma == mb
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_fine_tuning_starts_from_the_checkpoint_and_refuses_another_architecture(training_dataset, trained,
                                                                                 tmp_path):
    start = load_checkpoint(trained)
    cfg = dataclasses.replace(train.CONFIGS["tiny"], steps=3, rows_per_batch=128)
    tuned, history, metrics = train.train("command", [training_dataset], cfg, progress=False, init=trained)
    assert metrics["train"]["init"] == str(trained)
    # Three small steps move the weights, but they stay near the checkpoint's, far from a fresh init.
    fresh = train.initial_model("command", cfg, 0, None).state_dict()
    near = sum(float((tuned.state_dict()[k] - v).abs().sum()) for k, v in start.state_dict.items())
    far = sum(float((fresh[k] - v).abs().sum()) for k, v in start.state_dict.items())
    assert 0 < near < 0.5 * far
    wide = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, d_model=64))
    with pytest.raises(train.DatasetError, match="architecture"):
        train.train("command", [training_dataset], wide, progress=False, init=trained)
    with pytest.raises(train.DatasetError, match="a command model, not passive"):
        train.train("passive", [training_dataset], cfg, progress=False, init=trained)
    assert train.main(["--variant", "command", "--data", str(training_dataset), "--out",
                       str(tmp_path / "x.pt"), "--config", "tiny", "--init", str(tmp_path / "none.pt"),
                       "--no-progress"]) == 2


def test_the_checkpoint_records_data_and_metrics(trained):
    ckpt = load_checkpoint(trained)
    data = json.loads(ckpt.trained_on)
    assert data["config"] == "tiny" and data["datasets"][0]["name"] == "synthetic-s3"
    assert data["datasets"][0]["rows"] > 2000 and data["datasets"][0]["seed"] == 3
    assert ckpt.metrics["train"]["steps"] == train.CONFIGS["tiny"].steps
    assert {"ade_runtime", "fde_runtime", "rows"} <= set(ckpt.metrics["validation"])


def test_export_fills_trained_on_and_metrics(trained, exported):
    meta = {p.key: p.value for p in onnx.load(str(exported)).metadata_props}
    assert len(meta) == 9 and meta["hilo.kind"] == "motion" and meta["hilo.variant"] == "command"
    assert json.loads(meta["hilo.trained_on"]) == json.loads(load_checkpoint(trained).trained_on)
    assert json.loads(meta["hilo.metrics"])["validation"]["ade_runtime"] > 0


def test_evaluation_scores_models_baselines_and_replay(training_dataset, exported, tmp_path):
    passive = tmp_path / "passive.onnx"
    assert export.main(["--variant", "passive", "--out", str(passive)]) == 0  # untrained
    out = tmp_path / "eval.json"
    assert evaluate.main(["--data", str(training_dataset), "--model", f"command={exported}",
                          "--model", f"passive={passive}", "--commands", "runtime,hindsight,none",
                          "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    results = {(r["model"], r["commands"]): r for r in report["results"]}
    assert set(results) == {
        ("command", "runtime"), ("command", "hindsight"), ("command", "none"), ("passive", "ignored"),
        ("constant_velocity", None), ("replay_fut_controls", None),
    }
    assert report["rows"] > 1000 and all(r["rows"] == report["rows"] for r in report["results"])
    assert results[("replay_fut_controls", None)]["ade"] < 1e-3
    assert results[("command", "hindsight")]["ade"] < results[("constant_velocity", None)]["ade"]
    assert results[("command", "runtime")]["fde"] > results[("command", "runtime")]["ade"]

    final = tmp_path / "command.onnx"
    assert export.main(["--variant", "command", "--checkpoint", str(exported.with_suffix(".pt")),
                        "--out", str(final), "--metrics-json", str(out)]) == 0
    metrics = json.loads({p.key: p.value for p in onnx.load(str(final)).metadata_props}["hilo.metrics"])
    held = metrics["heldout"]
    assert {r["model"] for r in held["results"]} == {"command", "constant_velocity", "replay_fut_controls"}
    assert "validation" in metrics and "train" in metrics

    md = tmp_path / "command.md"
    assert card.main(["--onnx", str(final), "--out", str(md), "--latency", "--iters", "5"]) == 0
    text = md.read_text()
    for needle in ("# command", "## Training data", "synthetic-s3", "## Metrics", "hindsight",
                   "86,696 parameters", "B = 300", "## Limitations", "## Reproduce", "--config tiny"):
        assert needle in text, needle


def test_the_card_of_an_untrained_model_says_so(tmp_path):
    path = tmp_path / "u.onnx"
    assert export.main(["--variant", "passive", "--out", str(path)]) == 0
    assert card.main(["--onnx", str(path)]) == 0
    text = path.with_suffix(".md").read_text()
    assert "untrained" in text and "passive Wayformer" in text


def test_evaluate_rejects_unknown_command_sources(training_dataset, exported, capsys):
    args = ["--data", str(training_dataset), "--onnx", str(exported), "--commands", "oracle"]
    assert evaluate.main(args) == 2
    assert "unknown command source" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["shard", "dataset"])
def test_parity_of_a_checkpoint_export_on_dataset_scenes(training_dataset, trained, exported, where):
    inputs = training_dataset / "shards/shard_00001" if where == "shard" else training_dataset
    model = parity.rebuild_torch_model(exported, trained, None)
    results = parity.run_parity(exported, model, inputs, max_scenes=6)
    assert len(results) == 6 and all(r.batch >= 80 for r in results)
    assert max(r.torch_vs_ort for r in results) <= parity.DEFAULT_TOL
    assert parity.main(["--onnx", str(exported), "--checkpoint", str(trained), "--inputs", str(inputs),
                        "--max-scenes", "2"]) == 0


def test_dataset_scenes_as_model_inputs_have_scene_local_indices(training_dataset):
    steps = load_inputs(training_dataset / "shards/shard_00000", "passive")
    assert len(steps) == 8 and all("cmd_maneuver" not in s.inputs for s in steps)
    for s in steps:
        assert 0 <= s.inputs["nbr_idx"].min() and s.inputs["nbr_idx"].max() < s.batch
        assert s.name.startswith("shard_00000/scene_")


def test_parity_on_the_recorded_dataset(recorded_dataset, tmp_path):
    """A checkpoint-exported model (perturbed weights) on real recorded scenes, <= 1e-4."""
    from hilo_models.checkpoint import save_checkpoint
    from hilo_models.wayformer import build_model

    for variant in ("command", "passive"):
        model = build_model(variant, seed=5)
        with torch.no_grad():  # move away from the near-zero initial head: a trained-like output
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.05)
        ckpt = tmp_path / f"{variant}.pt"
        save_checkpoint(ckpt, model, "perturbed", {})
        onnx_path = export.export_model(load_checkpoint(ckpt).build(), tmp_path / f"{variant}.onnx",
                                        checkpoint=ckpt)
        shard = sorted((recorded_dataset / "shards").iterdir())[0]
        results = parity.run_parity(onnx_path, parity.rebuild_torch_model(onnx_path, ckpt, None), shard,
                                    max_scenes=40)
        worst = max(results, key=lambda r: r.torch_vs_ort)
        assert worst.torch_vs_ort <= parity.DEFAULT_TOL, f"{variant}: {worst.label} {worst.torch_vs_ort:.2e}"


def test_tiny_training_on_the_recorded_dataset(recorded_dataset, tmp_path):
    """The CI recipe on real data: the loss falls, the export beats constant velocity on the
    validation scenes, and torch and onnxruntime agree on a real shard."""
    ckpt, onnx_path, report = tmp_path / "command.pt", tmp_path / "command.onnx", tmp_path / "val.json"
    assert train.main(["--variant", "command", "--data", str(recorded_dataset), "--out", str(ckpt),
                       "--config", "tiny", "--no-progress"]) == 0
    totals = [s["total"] for s in json.loads((tmp_path / "command.history.json").read_text())["steps"]]
    assert np.mean(totals[-20:]) < 0.8 * np.mean(totals[:10])
    assert export.main(["--variant", "command", "--checkpoint", str(ckpt), "--out", str(onnx_path)]) == 0
    assert evaluate.main(["--data", str(recorded_dataset), "--onnx", str(onnx_path), "--split", "val",
                          "--json", str(report)]) == 0
    ade = {r["model"]: r["ade"] for r in json.loads(report.read_text())["results"]}
    assert ade["command"] < ade["constant_velocity"], ade
    shard = sorted((recorded_dataset / "shards").iterdir())[-1]
    results = parity.run_parity(onnx_path, parity.rebuild_torch_model(onnx_path, ckpt, None), shard)
    assert max(r.torch_vs_ort for r in results) <= parity.DEFAULT_TOL


def test_logged_scenes_are_repeated_to_keep_their_share_of_the_rows(tmp_path):
    from hilo_models.dataset import Dataset, SceneRef, Shard

    def dataset(label, rows_per_scene):
        offsets = np.cumsum([0, *rows_per_scene])
        shard = Shard(tmp_path, {}, {}, offsets)
        return Dataset(tmp_path, {"label": label} if label else {}, (shard,))

    datasets = [dataset(None, [10, 10]), dataset("expert", [30, 30, 40])]  # 20 logged, 100 expert rows
    scenes = [SceneRef(0, 0, 0), SceneRef(0, 0, 1), SceneRef(1, 0, 0), SceneRef(1, 0, 1), SceneRef(1, 0, 2)]
    balanced, repeat = train.balance_logged(datasets, scenes, 0.5)
    assert repeat == 5 and len(balanced) == 5 + 2 * 4
    logged = sum(10 for r in balanced if r.dataset == 0)
    assert logged == 100  # as many logged rows as expert ones
    assert train.balance_logged(datasets, scenes, None) == (scenes, 1)
    assert train.balance_logged(datasets, scenes[:2], 0.5) == (scenes[:2], 1)  # nothing to balance
    assert train.balance_logged(datasets, scenes, 0.1)[1] == 1  # already above the share


def test_rows_with_logged_futures_get_their_own_command_mix_only_beside_expert_rows(tmp_path):
    from hilo_models.dataset import CommandMix, Dataset, SceneRef, Shard

    def dataset(label):
        shard = Shard(tmp_path, {}, {}, np.array([0, 2, 5]))
        return Dataset(tmp_path, {"label": label} if label else {}, (shard,))

    mixed = [dataset(None), dataset("expert")]
    scenes = [SceneRef(1, 0, 0), SceneRef(0, 0, 1)]  # 2 expert rows, then 3 logged ones
    batch = {"scene_index": np.array([0, 0, 1, 1, 1])}
    own = CommandMix(hindsight=0.7, runtime=0.15, none=0.15)
    cfg = dataclasses.replace(train.CONFIGS["tiny"], logged_commands=own)
    mix, rows = train.logged_rows(mixed, scenes, batch, cfg)
    assert mix == own and rows.tolist() == [False, False, True, True, True]
    assert train.logged_rows([dataset(None)], [SceneRef(0, 0, 1)], batch, cfg) is None
    assert train.logged_rows(mixed, scenes, batch, train.CONFIGS["tiny"]) is None
