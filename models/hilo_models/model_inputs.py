"""Load model inputs: the daemon's dumped inputs, DIR/step_<session>_<step>/<input_name>.npy, or the
scenes of recorded training data (a `hilo.dataset.v1` shard or dataset folder).

Written by `hilod --dump-inputs DIR` (docs/features.md, "Dumped inputs"):
one folder per dumped batched run, one little-endian C-order .npy per input
tensor, plus `controls.npy` with what the daemon's model returned. A dataset shard
(`shards/shard_NNNNN`, docs/dataset.md) has the same input names for many scenes with
shard-global `nbr_idx`; each scene becomes one step with `nbr_idx` re-based to it (a
dataset folder: every scene of every shard). Every problem is an `InputsError`
naming the file and what is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import schema
from .dataset import Dataset, DatasetError, SceneRef, load_dataset, load_shard, make_batch

STEP_DIR = re.compile(r"^step_(?P<session>.+)_(?P<step>\d+)$")  # step_<session>_<step>
CONTROLS_FILE = "controls.npy"  # the model output the daemon recorded with the inputs


class InputsError(ValueError):
    """A recorded-input folder or file is missing, unreadable or breaks the schema."""


@dataclass(frozen=True)
class InputBatch:
    """The inputs of one recorded batched run."""

    path: Path  # the step_<session>_<step> folder
    session: str  # <session> part of the folder name
    step: int  # <step> part of the folder name
    inputs: dict[str, np.ndarray]  # input name -> array (B, ...) of the contract's dtype
    controls: np.ndarray | None  # recorded model output (B, T_F, 2), if the file is there
    label: str = ""  # how reports name it (default: the folder name)

    @property
    def name(self) -> str:
        """The label, or the folder name."""
        return self.label or self.path.name

    @property
    def batch(self) -> int:
        """B of this run."""
        return next(iter(self.inputs.values())).shape[0]


def find_steps(root: Path) -> list[Path]:
    """The step_<session>_<step> folders under `root`, sorted by (session, step)."""
    if not root.is_dir():
        raise InputsError(f"dumped-inputs folder {root} does not exist or is not a folder")
    steps = [p for p in root.iterdir() if p.is_dir() and STEP_DIR.match(p.name)]
    if not steps:
        raise InputsError(f"no step_<session>_<step>/ folders in {root}")

    def key(p: Path) -> tuple[str, int]:
        m = STEP_DIR.match(p.name)
        assert m is not None
        return m["session"], int(m["step"])

    return sorted(steps, key=key)


def _load_array(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputsError(f"missing file {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises ValueError/OSError/EOFError for corrupt files
        raise InputsError(f"cannot read {path}: {err}") from err
    if not isinstance(arr, np.ndarray):
        raise InputsError(f"{path} holds no single array")
    return arr


def _check(path: Path, arr: np.ndarray, spec: schema.TensorSpec) -> np.ndarray:
    """Dtype (any byte order), rank and non-batch dims; returns a native-order C array."""
    if arr.dtype.kind != spec.dtype.kind or arr.dtype.itemsize != spec.dtype.itemsize:
        raise InputsError(f"{path}: dtype {arr.dtype}, expected {spec.dtype}")
    if arr.ndim != 1 + len(spec.shape) or tuple(arr.shape[1:]) != spec.shape:
        want = ("B", *spec.shape)
        raise InputsError(f"{path}: shape {arr.shape}, expected {want}")
    return np.ascontiguousarray(arr.astype(spec.dtype, copy=False))


def load_step(path: Path, specs: tuple[schema.TensorSpec, ...]) -> InputBatch:
    """Load and validate the inputs `specs` (and controls.npy if present) of one step folder."""
    m = STEP_DIR.match(path.name)
    if m is None:
        raise InputsError(f"{path} is not named step_<session>_<step>")
    inputs: dict[str, np.ndarray] = {}
    for spec in specs:
        file = path / f"{spec.name}.npy"
        inputs[spec.name] = _check(file, _load_array(file), spec)
    batches = {name: a.shape[0] for name, a in inputs.items()}
    if len(set(batches.values())) != 1:
        raise InputsError(f"{path}: inputs disagree on the batch size: {batches}")
    b = next(iter(batches.values()))
    if b == 0:
        raise InputsError(f"{path}: empty batch")
    for name, arr in inputs.items():
        if arr.dtype == schema.F32 and not np.isfinite(arr).all():
            raise InputsError(f"{path / (name + '.npy')}: contains NaN or inf")
    idx = inputs["nbr_idx"]
    if idx.min() < 0 or idx.max() >= b:
        raise InputsError(f"{path / 'nbr_idx.npy'}: row index outside [0, {b})")
    if "cmd_maneuver" in inputs:
        code = inputs["cmd_maneuver"]
        if code.min() < 0 or code.max() >= schema.N_MAN:
            raise InputsError(f"{path / 'cmd_maneuver.npy'}: code outside [0, {schema.N_MAN})")
    controls = None
    if (path / CONTROLS_FILE).exists():
        controls = _check(path / CONTROLS_FILE, _load_array(path / CONTROLS_FILE), schema.OUTPUT)
        if controls.shape[0] != b:
            raise InputsError(f"{path / CONTROLS_FILE}: batch {controls.shape[0]}, inputs have {b}")
    return InputBatch(path, m["session"], int(m["step"]), inputs, controls)


def is_dataset_folder(root: Path) -> bool:
    """Whether `root` is a hilo.dataset.v1 shard (meta.json + scene_offsets.npy) or dataset
    (manifest.json) rather than a folder of step_<session>_<step>/ folders."""
    return (root / "manifest.json").is_file() or (root / "scene_offsets.npy").is_file()


def load_dataset_scenes(root: Path, variant: str, max_scenes: int | None = None) -> list[InputBatch]:
    """The scenes of a shard or dataset folder as steps (inputs of `variant`, nbr_idx re-based)."""
    try:
        if (root / "manifest.json").is_file():
            data = load_dataset(root)
        else:
            data = Dataset(root, {}, (load_shard(root),))
    except DatasetError as err:
        raise InputsError(str(err)) from err
    steps = []
    for s, shard in enumerate(data.shards):
        for j in range(shard.scenes):
            if max_scenes is not None and len(steps) >= max_scenes:
                return steps
            batch = make_batch([data], [SceneRef(0, s, j)])
            inputs = {name: batch[name] for name in schema.input_names(variant)}
            steps.append(InputBatch(shard.path, str(shard.meta.get("session", "")), int(batch["step"][0]),
                                      inputs, None, label=f"{shard.path.name}/scene_{j}"))
    return steps


def load_inputs(root: Path, variant: str, max_scenes: int | None = None) -> list[InputBatch]:
    """Every step under `root` with the inputs of `variant` (the passive variant ignores cmd_*);
    for a dataset shard or folder, its scenes (at most `max_scenes`)."""
    if is_dataset_folder(root):
        return load_dataset_scenes(root, variant, max_scenes)
    specs = schema.inputs_for(variant)
    return [load_step(p, specs) for p in find_steps(root)]
