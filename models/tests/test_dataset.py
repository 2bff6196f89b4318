"""Loading, validating, splitting and batching recorded data (hilo.dataset.v1)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dataset_double import write_dataset
from hilo_models import dataset, schema
from hilo_models.dataset import CommandMix, DatasetError


@pytest.fixture(scope="module")
def data(synthetic_dataset):
    return [dataset.load_dataset(synthetic_dataset)]


def test_a_dataset_loads_with_its_manifest_summary(data, synthetic_dataset):
    (d,) = data
    manifest = json.loads((synthetic_dataset / "manifest.json").read_text())
    assert d.rows == manifest["rows"] and len(d.shards) == 2
    assert d.summary()["scenes"] == 10 and d.summary()["scenario"] == "synthetic"


def test_a_batch_rebases_nbr_idx_to_the_concatenated_scenes(data):
    scenes = dataset.all_scenes(data)
    picked = [scenes[7], scenes[2], scenes[4]]  # shards 1 and 0, out of order
    batch = dataset.make_batch(data, picked)
    n = len(batch["step"])
    assert n == sum(dataset.scene_rows(data, r) for r in picked)
    idx = batch["nbr_idx"]
    assert idx.min() >= 0 and idx.max() < n
    # each neighbour row is the same agent the shard-global index named, in the same scene
    for ref, start in zip(picked, np.flatnonzero(np.diff(batch["scene_index"], prepend=-1))):
        shard = data[0].shards[ref.shard]
        lo, hi = shard.scene_offsets[ref.scene], shard.scene_offsets[ref.scene + 1]
        expected = shard.arrays["agent_id"][shard.arrays["nbr_idx"][lo:hi]]
        got = batch["agent_id"][idx[start:start + hi - lo]]
        np.testing.assert_array_equal(got, expected)
        assert (batch["scene_index"][idx[start:start + hi - lo]] == batch["scene_index"][start]).all()


def test_neighbour_futures_are_the_logged_poses_in_the_agents_frame(data):
    batch = dataset.make_batch(data, dataset.all_scenes(data)[:2])
    i, k = np.argwhere(batch["nbr_fut_valid"][:, :, -1] > 0)[0]
    j = batch["nbr_idx"][i, k]
    def world(row, xy):  # agent-frame point of `row` -> world
        x0, y0, h0 = batch["origin"][row]
        c, s = np.cos(h0), np.sin(h0)
        return np.array([x0 + c * xy[0] - s * xy[1], y0 + s * xy[0] + c * xy[1]])
    for step in (0, schema.T_F - 1):
        np.testing.assert_allclose(world(i, batch["nbr_fut"][i, k, step, :2]),
                                   world(j, batch["fut_pose"][j, step, :2]), atol=1e-3)
    assert batch["nbr_size"][i, k].tolist() == pytest.approx(batch["agent_attr"][j, :2].tolist())
    own = batch["nbr_idx"] == np.arange(len(batch["nbr_idx"]))[:, None]
    assert (batch["nbr_fut_valid"][own] == 0).all()  # padding slots never count


def test_the_split_holds_out_the_last_scenes_with_a_gap(data):
    train, val = dataset.split_scenes(data, 0.1)
    assert val == [dataset.all_scenes(data)[-1]]
    assert not set(train) & set(val)
    def step_of(ref):
        shard = data[0].shards[ref.shard]
        return shard.arrays["step"][shard.scene_offsets[ref.scene]]

    assert all(step_of(r) <= step_of(val[0]) - (schema.T_H + schema.T_F) for r in train)


def test_packing_is_deterministic_and_keeps_whole_scenes(data):
    scenes = dataset.all_scenes(data)
    a = dataset.pack_batches(data, scenes, 50, np.random.default_rng(5))
    b = dataset.pack_batches(data, scenes, 50, np.random.default_rng(5))
    assert a == b and sorted(r for batch in a for r in batch) == sorted(scenes)
    assert a != dataset.pack_batches(data, scenes, 50, np.random.default_rng(6))
    assert all(sum(dataset.scene_rows(data, r) for r in batch[:-1]) < 50 for batch in a)


def test_command_mix_draws_each_source_and_falls_back_without_hindsight(data):
    batch = dataset.make_batch(data, dataset.all_scenes(data))
    original = {k: batch[k].copy() for k in ("cmd_maneuver", "cmd_attr", "hs_attr", "hs_maneuver")}
    src = dataset.mix_commands(batch, CommandMix(0.5, 0.3, 0.2), np.random.default_rng(0))
    hs_ok = original["hs_attr"][:, 1] > 0
    assert not (src[~hs_ok] == 0).any()  # no hindsight command where there is none
    assert (batch["cmd_attr"][src == 2] == 0).all()
    np.testing.assert_array_equal(batch["cmd_maneuver"][src == 0], original["hs_maneuver"][src == 0])
    np.testing.assert_array_equal(batch["cmd_maneuver"][src == 1], original["cmd_maneuver"][src == 1])
    share = np.bincount(src, minlength=3) / len(src)
    assert share[2] == pytest.approx(0.2, abs=0.06) and share[0] > 0.3


def test_rows_with_logged_futures_draw_from_their_own_command_mix(data):
    batch = dataset.make_batch(data, dataset.all_scenes(data))
    logged = np.arange(len(batch["cmd_maneuver"])) % 2 == 0
    src = dataset.mix_commands(batch, CommandMix(0.0, 1.0, 0.0), np.random.default_rng(0),
                               (CommandMix(0.0, 0.0, 1.0), logged))
    assert (src[logged] == 2).all() and (src[~logged] == 1).all()
    assert (batch["cmd_attr"][logged] == 0).all()


def test_command_mix_must_sum_to_one():
    with pytest.raises(ValueError, match="sum to 1"):
        CommandMix(0.5, 0.5, 0.5)


def _copy(src, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda d: (d / "manifest.json").unlink(), "missing file .*manifest.json"),
        (lambda d: (d / "manifest.json").write_text(json.dumps({"format": "other"})), "format 'other'"),
        (lambda d: _edit_json(d / "shards/shard_00000/meta.json", schema="hilo.features.v0"), "schema"),
        (lambda d: _edit_json(d / "manifest.json", dt=0.2), "dt"),
        (lambda d: (d / "shards/shard_00001/fut_pose.npy").unlink(), "missing file .*fut_pose"),
        (lambda d: _resave(d, "fut_valid", lambda a: a[:, :5]), "shape"),
        (lambda d: _resave(d, "origin", lambda a: a.astype(np.float32)), "dtype"),
        (lambda d: _resave(d, "agent_id", lambda a: a[:-1]), "rows"),
        (lambda d: _resave(d, "nbr_idx", lambda a: a + 1000), "outside its own scene"),
        (lambda d: _resave(d, "hs_maneuver", lambda a: a + 9), "code outside"),
        (lambda d: _resave(d, "fut_pose", lambda a: a * np.nan), "NaN"),
        (lambda d: _resave(d, "scene_offsets", lambda a: a[::-1].copy()), "start at 0"),
        (lambda d: _edit_json(d / "shards/shard_00000/meta.json", rows=3), "rows = 3"),
    ],
)
def test_broken_datasets_are_reported_clearly(synthetic_dataset, tmp_path, breakage, message):
    root = _copy(synthetic_dataset, tmp_path)
    breakage(root)
    with pytest.raises(DatasetError, match=message):
        dataset.load_dataset(root)


def test_a_missing_folder_is_reported(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        dataset.load_dataset(tmp_path / "nope")


def _edit_json(path, **changes):
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


def _resave(root, name, change):
    path = root / "shards/shard_00000" / f"{name}.npy"
    np.save(path, change(np.load(path)))


def test_several_datasets_split_each_on_its_own(tmp_path):
    a = dataset.load_dataset(write_dataset(tmp_path / "a", shards=1, scenes_per_shard=10, seed=1))
    b = dataset.load_dataset(write_dataset(tmp_path / "b", shards=1, scenes_per_shard=10, seed=2))
    train, val = dataset.split_scenes([a, b], 0.1)
    assert [r.dataset for r in val] == [0, 1]
    assert {r.dataset for r in train} == {0, 1}


def test_a_batch_flags_the_rows_whose_future_is_the_experts_rollout(tmp_path):
    logged = write_dataset(tmp_path / "logged", shards=1, scenes_per_shard=2, seed=1)
    expert = write_dataset(tmp_path / "expert", shards=1, scenes_per_shard=2, seed=2)
    manifest = json.loads((expert / "manifest.json").read_text())
    (expert / "manifest.json").write_text(json.dumps({**manifest, "label": "expert"}))
    data = [dataset.load_dataset(logged), dataset.load_dataset(expert)]
    a, b = (dataset.all_scenes([d])[0] for d in data)
    b = dataset.SceneRef(1, b.shard, b.scene)
    batch = dataset.make_batch(data, [b, a])
    flag = batch["expert_label"]
    assert flag.dtype == np.float32 and flag.shape == batch["step"].shape
    assert flag.tolist() == [1.0 if i == 0 else 0.0 for i in batch["scene_index"]]
