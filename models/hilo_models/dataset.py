"""Recorded training data `hilo.dataset.v1` (docs/dataset.md): loading, validation, batching.

A dataset folder holds `manifest.json` and `shards/shard_NNNNN/<name>.npy` (+ `meta.json`).
Shards are loaded whole into RAM (`np.load`). Every problem is a `DatasetError` naming the
file and what is wrong.

Batches are made of **whole scenes**: `nbr_idx` points at rows of the same scene (indices
into the shard), so a batch concatenates a few scenes and re-bases `nbr_idx` to the batch.
Besides the model inputs and targets, `make_batch` derives for each (row i, neighbour slot
k) the neighbour's logged future in row i's frame (`nbr_fut`, from the float64 `origin` of
both rows), for the collision loss.

Train/validation split (`split_scenes`): per dataset, scenes in recording order (shard,
then scene); the last `val_fraction` of them (at least one) are validation. Training
scenes whose step is closer than T_H + T_F steps to the first validation scene are
dropped, so no logged pose is both a training target and a validation input or target.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import schema

FORMAT = "hilo.dataset.v1"  # "format" of manifest.json and meta.json
MANIFEST = "manifest.json"
SHARD_META = "meta.json"
SCENE_OFFSETS = "scene_offsets"
INPUT_SPECS = schema.COMMAND_INPUTS  # the model inputs, exactly as fed at run time
TARGET_SPECS = (
    schema.TensorSpec("hs_maneuver", schema.I64, ()),  # (N,) hindsight manoeuvre
    schema.TensorSpec("hs_waypoints", schema.F32, (schema.W, 2)),  # (N, W, 2) hindsight W_ref
    schema.TensorSpec("hs_attr", schema.F32, (2,)),  # (N, 2) hindsight target speed, valid
    schema.TensorSpec("fut_pose", schema.F32, (schema.T_F, 4)),  # (N, T_F, 4) x, y, heading, speed
    schema.TensorSpec("fut_valid", schema.F32, (schema.T_F,)),  # (N, T_F) 1 = present
    schema.TensorSpec("fut_controls", schema.F32, (schema.T_F, 2)),  # (N, T_F, 2) acc, steer
    schema.TensorSpec("origin", np.dtype(np.float64), (3,)),  # (N, 3) world x, y, heading
    schema.TensorSpec("agent_id", schema.I64, ()),  # (N,)
    schema.TensorSpec("step", schema.I64, ()),  # (N,)
)
ROW_SPECS = INPUT_SPECS + TARGET_SPECS
COMMAND_NAMES = ("cmd_maneuver", "cmd_waypoints", "cmd_attr")
HINDSIGHT_NAMES = ("hs_maneuver", "hs_waypoints", "hs_attr")
COMMAND_SOURCES = ("hindsight", "runtime", "none")  # where the command inputs of a row come from
NBR_LENGTH = schema.NBR_FEATURES.index("length")
WIDTH_INDEX = schema.ATTR_FEATURES.index("width")


class DatasetError(ValueError):
    """A dataset folder, manifest, shard or array is missing, unreadable or breaks the format."""


@dataclass(frozen=True)
class Shard:
    """The arrays of one shard, in RAM."""

    path: Path  # shards/shard_NNNNN
    meta: dict  # meta.json
    arrays: dict[str, np.ndarray]  # name -> (N, ...) native-order C array
    scene_offsets: np.ndarray  # (S + 1,) int64

    @property
    def rows(self) -> int:
        return int(self.scene_offsets[-1])

    @property
    def scenes(self) -> int:
        return len(self.scene_offsets) - 1


@dataclass(frozen=True)
class Dataset:
    """One recorded dataset folder."""

    path: Path  # folder with manifest.json
    manifest: dict  # manifest.json
    shards: tuple[Shard, ...]

    @property
    def rows(self) -> int:
        return sum(s.rows for s in self.shards)

    @property
    def logged(self) -> bool:
        """Whether the futures are as logged (SUMO's drivers), not the expert's rollouts."""
        return self.manifest.get("label", "logged") == "logged"

    def summary(self) -> dict:
        """What `hilo.trained_on` records about this dataset."""
        m = self.manifest
        return {
            "name": self.path.name,
            "scenario": m.get("scenario"),
            "seed": m.get("seed"),
            "steps": m.get("steps"),
            "record_every": m.get("record_every"),
            "scenes": sum(s.scenes for s in self.shards),
            "rows": self.rows,
            "driver": m.get("driver", "sumo"),  # who drove: SUMO's drivers, or hilod's model
            "label": "logged" if self.logged else m["label"],  # the futures: as logged, or the
            #   expert's rollout
        }


@dataclass(frozen=True, order=True)
class SceneRef:
    """Scene `scene` of shard `shard` of dataset `dataset` (indices into a dataset list)."""

    dataset: int
    shard: int
    scene: int


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"cannot read {path}: {err}") from err
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: not a JSON object")
    return data


def _check_ids(path: Path, data: dict) -> None:
    if data.get("format") != FORMAT:
        raise DatasetError(f"{path}: format {data.get('format')!r}, expected {FORMAT!r}")
    if data.get("schema") != schema.SCHEMA_ID:
        raise DatasetError(f"{path}: schema {data.get('schema')!r}, expected {schema.SCHEMA_ID!r}")
    if "dt" in data and not math.isclose(float(data["dt"]), schema.DT, abs_tol=1e-6):  # f32 0.1 is ok
        raise DatasetError(f"{path}: dt {data['dt']}, expected {schema.DT}")
    if "t_future" in data and int(data["t_future"]) != schema.T_F:
        raise DatasetError(f"{path}: t_future {data['t_future']}, expected {schema.T_F}")


def _load_array(path: Path, spec: schema.TensorSpec, rows: int | None) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises ValueError/OSError/EOFError for corrupt files
        raise DatasetError(f"cannot read {path}: {err}") from err
    if arr.dtype.kind != spec.dtype.kind or arr.dtype.itemsize != spec.dtype.itemsize:
        raise DatasetError(f"{path}: dtype {arr.dtype}, expected {spec.dtype}")
    if arr.ndim != 1 + len(spec.shape) or tuple(arr.shape[1:]) != spec.shape:
        raise DatasetError(f"{path}: shape {arr.shape}, expected {('N', *spec.shape)}")
    if rows is not None and arr.shape[0] != rows:
        raise DatasetError(f"{path}: {arr.shape[0]} rows, scene_offsets say {rows}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise DatasetError(f"{path}: contains NaN or inf")
    return np.ascontiguousarray(arr.astype(spec.dtype, copy=False))


def load_shard(path: Path) -> Shard:
    """Load and validate one shard folder (meta.json, every array of docs/dataset.md)."""
    if not path.is_dir():
        raise DatasetError(f"shard {path} does not exist or is not a folder")
    meta = _read_json(path / SHARD_META)
    _check_ids(path / SHARD_META, meta)
    offsets_path = path / f"{SCENE_OFFSETS}.npy"
    offsets = _load_array(offsets_path, schema.TensorSpec(SCENE_OFFSETS, schema.I64, ()), None)
    if len(offsets) < 2 or offsets[0] != 0 or (np.diff(offsets) <= 0).any():
        raise DatasetError(f"{offsets_path}: must start at 0 and strictly increase (no empty scene)")
    rows = int(offsets[-1])
    for key, have in (("rows", rows), ("scenes", len(offsets) - 1)):
        if key in meta and int(meta[key]) != have:
            raise DatasetError(f"{path / SHARD_META}: {key} = {meta[key]}, the arrays have {have}")
    arrays = {s.name: _load_array(path / f"{s.name}.npy", s, rows) for s in ROW_SPECS}
    scene_of_row = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))  # (N,)
    lo = offsets[scene_of_row][:, None]  # (N, 1) first row of the row's scene
    hi = offsets[scene_of_row + 1][:, None]
    idx = arrays["nbr_idx"]
    if ((idx < lo) | (idx >= hi)).any():
        bad = int(np.argwhere((idx < lo) | (idx >= hi))[0, 0])
        raise DatasetError(f"{path / 'nbr_idx.npy'}: row {bad} points outside its own scene")
    for name in ("cmd_maneuver", "hs_maneuver"):
        code = arrays[name]
        if code.min() < 0 or code.max() >= schema.N_MAN:
            raise DatasetError(f"{path / (name + '.npy')}: code outside [0, {schema.N_MAN})")
    return Shard(path, meta, arrays, offsets)


def load_dataset(path: Path) -> Dataset:
    """Load and validate a dataset folder: manifest.json and every shard it lists."""
    if not path.is_dir():
        raise DatasetError(f"dataset {path} does not exist or is not a folder")
    manifest = _read_json(path / MANIFEST)
    _check_ids(path / MANIFEST, manifest)
    entries = manifest.get("shards")
    if not isinstance(entries, list) or not entries:
        raise DatasetError(f"{path / MANIFEST}: no shards listed")
    shards = []
    for entry in entries:
        shard = load_shard(path / entry["path"])
        for key, have in (("rows", shard.rows), ("scenes", shard.scenes)):
            if key in entry and int(entry[key]) != have:
                raise DatasetError(
                    f"{path / MANIFEST}: {entry['path']} {key} = {entry[key]}, shard has {have}"
                )
        shards.append(shard)
    return Dataset(path, manifest, tuple(shards))


def load_datasets(paths: Sequence[Path]) -> list[Dataset]:
    """`load_dataset` of each folder, in order."""
    return [load_dataset(Path(p)) for p in paths]


def all_scenes(datasets: Sequence[Dataset]) -> list[SceneRef]:
    """Every scene, in recording order."""
    return [
        SceneRef(d, s, j)
        for d, ds in enumerate(datasets)
        for s, shard in enumerate(ds.shards)
        for j in range(shard.scenes)
    ]


def scene_rows(datasets: Sequence[Dataset], ref: SceneRef) -> int:
    """Number of rows of a scene."""
    off = datasets[ref.dataset].shards[ref.shard].scene_offsets
    return int(off[ref.scene + 1] - off[ref.scene])


def _scene_step(datasets: Sequence[Dataset], ref: SceneRef) -> int:
    shard = datasets[ref.dataset].shards[ref.shard]
    return int(shard.arrays["step"][shard.scene_offsets[ref.scene]])


def split_scenes(
    datasets: Sequence[Dataset], val_fraction: float
) -> tuple[list[SceneRef], list[SceneRef]]:
    """(train, validation) scenes; see the module docstring."""
    train: list[SceneRef] = []
    val: list[SceneRef] = []
    gap = schema.T_H + schema.T_F  # steps that must separate training from validation scenes
    for d in range(len(datasets)):
        scenes = [r for r in all_scenes(datasets) if r.dataset == d]
        n_val = 0 if val_fraction <= 0 else min(len(scenes) - 1, max(1, round(val_fraction * len(scenes))))
        if n_val == 0:
            train += scenes
            continue
        cut = len(scenes) - n_val
        first_val = _scene_step(datasets, scenes[cut])
        train += [r for r in scenes[:cut] if _scene_step(datasets, r) <= first_val - gap]
        val += scenes[cut:]
    return train, val


def pack_batches(
    datasets: Sequence[Dataset], scenes: Sequence[SceneRef], rows_per_batch: int,
    rng: np.random.Generator | None = None,
) -> list[list[SceneRef]]:
    """Scenes grouped into batches of about `rows_per_batch` rows (a batch is closed as soon
    as it reaches that many; one larger scene makes a batch of its own). With `rng` the scene
    order is shuffled first (deterministic for a seeded generator)."""
    order = list(scenes)
    if rng is not None:
        order = [order[i] for i in rng.permutation(len(order))]
    batches: list[list[SceneRef]] = []
    current: list[SceneRef] = []
    rows = 0
    for ref in order:
        current.append(ref)
        rows += scene_rows(datasets, ref)
        if rows >= rows_per_batch:
            batches.append(current)
            current, rows = [], 0
    if current:
        batches.append(current)
    return batches


def neighbour_futures(
    origin: np.ndarray, nbr_idx: np.ndarray, nbr_valid: np.ndarray, fut_pose: np.ndarray,
    fut_valid: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each neighbour's logged future in the agent's frame.

    origin (B, 3) float64 world x, y, heading of each row's frame; nbr_idx (B, K) rows of
    this batch; nbr_valid (B, K); fut_pose (B, T_F, 4) in each row's own frame;
    fut_valid (B, T_F). Returns nbr_fut (B, K, T_F, 3) x, y, heading in the agent's frame
    and nbr_fut_valid (B, K, T_F) (neighbour slot valid and neighbour present at step k).
    """
    oi = origin[:, None, :]  # (B, 1, 3)
    oj = origin[nbr_idx]  # (B, K, 3)
    c, s = np.cos(oi[..., 2]), np.sin(oi[..., 2])  # (B, 1)
    wx, wy = oj[..., 0] - oi[..., 0], oj[..., 1] - oi[..., 1]  # (B, K) world offset, float64
    dx = (c * wx + s * wy).astype(np.float32)  # (B, K) j's origin in i's frame
    dy = (-s * wx + c * wy).astype(np.float32)
    dth = (oj[..., 2] - oi[..., 2]).astype(np.float32)  # (B, K)
    pj = fut_pose[nbr_idx]  # (B, K, T_F, 4) in j's frame
    cd, sd = np.cos(dth)[..., None], np.sin(dth)[..., None]  # (B, K, 1)
    x = dx[..., None] + cd * pj[..., 0] - sd * pj[..., 1]  # (B, K, T_F)
    y = dy[..., None] + sd * pj[..., 0] + cd * pj[..., 1]
    heading = dth[..., None] + pj[..., 2]
    nbr_fut = np.stack([x, y, heading], axis=-1).astype(np.float32)  # (B, K, T_F, 3)
    valid = (nbr_valid > 0)[..., None] & (fut_valid[nbr_idx] > 0)  # (B, K, T_F)
    self_slot = nbr_idx == np.arange(len(nbr_idx))[:, None]  # (B, K) padding points at itself
    valid &= ~self_slot[..., None]
    return nbr_fut, valid.astype(np.float32)


def make_batch(datasets: Sequence[Dataset], scenes: Sequence[SceneRef]) -> dict[str, np.ndarray]:
    """The rows of `scenes` concatenated: every array of the format (nbr_idx re-based to the
    batch) plus nbr_fut (B, K, T_F, 3), nbr_fut_valid (B, K, T_F), nbr_size (B, K, 2)
    (length, width of each neighbour), scene_index (B,) (position of the row's scene in
    `scenes`) and expert_label (B,) (1.0 where the future is the expert's rollout, whose controls
    realise it exactly; 0.0 where it is as logged)."""
    parts: dict[str, list[np.ndarray]] = {s.name: [] for s in ROW_SPECS}
    scene_index = []
    expert = []
    base = 0
    for n, ref in enumerate(scenes):
        shard = datasets[ref.dataset].shards[ref.shard]
        lo, hi = int(shard.scene_offsets[ref.scene]), int(shard.scene_offsets[ref.scene + 1])
        for name in parts:
            part = shard.arrays[name][lo:hi]
            parts[name].append(part - lo + base if name == "nbr_idx" else part)
        scene_index.append(np.full(hi - lo, n, np.int64))
        expert.append(np.full(hi - lo, 0.0 if datasets[ref.dataset].logged else 1.0, np.float32))
        base += hi - lo
    batch = {name: np.concatenate(p) for name, p in parts.items()}
    nbr_valid = batch["nbr_feat"][:, :, schema.NBR_VALID]  # (B, K)
    batch["nbr_fut"], batch["nbr_fut_valid"] = neighbour_futures(
        batch["origin"], batch["nbr_idx"], nbr_valid, batch["fut_pose"], batch["fut_valid"]
    )
    nbr_attr = batch["agent_attr"][batch["nbr_idx"]]  # (B, K, 4)
    batch["nbr_size"] = np.stack(
        [batch["nbr_feat"][:, :, NBR_LENGTH], nbr_attr[:, :, WIDTH_INDEX]], axis=-1
    ).astype(np.float32)  # (B, K, 2)
    batch["scene_index"] = np.concatenate(scene_index)
    batch["expert_label"] = np.concatenate(expert)
    return batch


@dataclass(frozen=True)
class CommandMix:
    """Probabilities of each command source per training row (they must sum to 1).

    hindsight: the logged future's own command (hs_*), the best-informed one, where
    hs_attr is valid (else the run-time command is used); runtime: what the rule-based
    policy chose at run time (cmd_*), which is what the model is fed at serving;
    none: no command (cmd_attr valid = 0, all zeros), the model's own guess.
    """

    hindsight: float = 0.25  # share of rows fed their hindsight command
    runtime: float = 0.6  # share of rows fed the run-time rule-based command (what serving feeds:
    #   with 0.3, the held-out ADE with run-time commands was worse than the passive model's)
    none: float = 0.15  # share of rows fed no command

    def __post_init__(self) -> None:
        p = (self.hindsight, self.runtime, self.none)
        if min(p) < 0 or not math.isclose(sum(p), 1.0, abs_tol=1e-6):
            raise ValueError(f"command mix {p} must be non-negative and sum to 1")

    @property
    def probabilities(self) -> tuple[float, float, float]:
        return (self.hindsight, self.runtime, self.none)


def commands_from(batch: dict[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
    """cmd_maneuver, cmd_waypoints, cmd_attr of every row taken from one `source` of
    COMMAND_SOURCES (hindsight rows without a valid hindsight command get none)."""
    if source == "runtime":
        return {n: batch[n] for n in COMMAND_NAMES}
    b = len(batch["cmd_maneuver"])
    none = {
        "cmd_maneuver": np.zeros(b, np.int64),
        "cmd_waypoints": np.zeros((b, schema.W, 2), np.float32),
        "cmd_attr": np.zeros((b, 2), np.float32),
    }
    if source == "none":
        return none
    if source == "hindsight":
        ok = batch["hs_attr"][:, schema.CMD_VALID] > 0  # (B,)
        return {
            c: np.where(ok.reshape(-1, *([1] * (batch[h].ndim - 1))), batch[h], none[c])
            for c, h in zip(COMMAND_NAMES, HINDSIGHT_NAMES)
        }
    raise ValueError(f"unknown command source {source!r}; expected one of {COMMAND_SOURCES}")


def mix_commands(batch: dict[str, np.ndarray], mix: CommandMix, rng: np.random.Generator,
                 logged: tuple[CommandMix, np.ndarray] | None = None) -> np.ndarray:
    """Replace the batch's cmd_* in place by a per-row draw from `mix` (rows flagged in
    `logged`'s mask (B,) draw from its own mix instead); returns the source index per row (B,)
    into COMMAND_SOURCES (hindsight drawn without a valid hindsight command falls back to the
    run-time command)."""
    b = len(batch["cmd_maneuver"])
    src = rng.choice(3, size=b, p=mix.probabilities)  # (B,)
    if logged is not None:
        logged_mix, rows = logged
        src = np.where(rows, rng.choice(3, size=b, p=logged_mix.probabilities), src)
    hs_ok = batch["hs_attr"][:, schema.CMD_VALID] > 0
    src = np.where((src == 0) & ~hs_ok, 1, src)
    options = [commands_from(batch, s) for s in COMMAND_SOURCES]
    for name in COMMAND_NAMES:
        shape = (-1, *([1] * (batch[name].ndim - 1)))
        out = options[2][name].copy()
        for k in (0, 1):
            out = np.where((src == k).reshape(shape), options[k][name], out)
        batch[name] = out.astype(batch[name].dtype)
    return src


def iterate_scenes(
    datasets: Sequence[Dataset], scenes: Sequence[SceneRef]
) -> Iterator[dict[str, np.ndarray]]:
    """`make_batch` of each scene on its own, in order."""
    for ref in scenes:
        yield make_batch(datasets, [ref])
