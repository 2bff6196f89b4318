"""Open-loop evaluation of exported ONNX models on recorded data (hilo.dataset.v1).

    python -m hilo_models.evaluate --data DIR [DIR ...] --onnx MODEL.onnx
        [--commands runtime|hindsight|none[,...]] [--split all|val] [--json OUT.json]
    python -m hilo_models.evaluate --data DIR --model command=A.onnx --model passive=B.onnx
        --commands runtime,hindsight,none --json OUT.json

Runs each ONNX file through onnxruntime (the shipped artifact; 1 intra-op thread, as the
daemon) scene by scene, integrates the controls with the bicycle model
(`kinematics.rollout`) and reports ADE and FDE (m) over the 2 s horizon on the rows whose
future is fully valid. Passive models ignore --commands (one result, commands "ignored").
Two references are scored on the same rows: the constant-velocity baseline (speed now,
straight ahead) and replaying the logged `fut_controls` (should be ~0: a check of the
data and the kinematics). --split val scores only the validation scenes of train.py's
split (last 10% of each dataset); the default scores every scene (a held-out recording).

JSON: {"data": [...], "split", "scenes", "rows", "results": [{"model", "variant",
"commands", "ade", "fde", "onnx"?}, ...]}.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import onnx
import torch

from . import schema
from .dataset import (
    COMMAND_SOURCES, DatasetError, all_scenes, commands_from, load_datasets, make_batch, split_scenes,
)
from .kinematics import rollout, rollout_inputs
from .losses import displacement_errors
from .onnx_io import ort_session

CONSTANT_VELOCITY = "constant_velocity"  # model name of the constant-velocity baseline
REPLAY = "replay_fut_controls"  # model name of the replayed logged controls


@dataclass
class Accumulator:
    """Sums of per-row ADE and FDE over fully valid rows."""

    ade: float = 0.0
    fde: float = 0.0
    rows: int = 0

    def add(self, xy: torch.Tensor, t: dict[str, torch.Tensor]) -> None:
        ade, fde, full = displacement_errors(xy, t["fut_pose"], t["fut_valid"])
        self.ade += float(ade[full].double().sum())
        self.fde += float(fde[full].double().sum())
        self.rows += int(full.sum())

    def result(self) -> dict:
        n = max(self.rows, 1)
        return {"ade": self.ade / n, "fde": self.fde / n, "rows": self.rows}


def onnx_variant(path: Path) -> str:
    proto = onnx.load(str(path), load_external_data=False)
    meta = {p.key: p.value for p in proto.metadata_props}
    variant = meta.get("hilo.variant")
    if variant not in schema.VARIANTS:
        raise ValueError(f"{path}: hilo.variant={variant!r}, not one of {schema.VARIANTS}")
    return variant


def _integrate(controls: np.ndarray | torch.Tensor, t: dict[str, torch.Tensor]) -> torch.Tensor:
    speed0, length = rollout_inputs(t["agent_hist"], t["agent_attr"])
    return rollout(torch.as_tensor(controls), speed0, length)[..., :2]  # (B, T_F, 2)


def constant_velocity(t: dict[str, torch.Tensor]) -> torch.Tensor:
    """Positions (B, T_F, 2) of driving straight on at the speed now (agent frame)."""
    speed0, _ = rollout_inputs(t["agent_hist"], t["agent_attr"])
    time = schema.DT * torch.arange(1, schema.T_F + 1, dtype=torch.float32)  # (T_F,)
    x = speed0.clamp(min=0)[:, None] * time[None, :]  # (B, T_F)
    return torch.stack([x, torch.zeros_like(x)], dim=-1)


def evaluate(data: list[Path], models: dict[str, Path], sources: list[str], split: str = "all",
             threads: int = 1) -> dict:
    """Score `models` (name -> ONNX path) with each command source; see the module docstring."""
    datasets = load_datasets(data)
    scenes = all_scenes(datasets) if split == "all" else split_scenes(datasets, 0.1)[1]
    runs = []  # (name, variant, source or None, session)
    for name, path in models.items():
        variant = onnx_variant(path)
        sess = ort_session(path, threads=threads)
        for source in sources if variant == "command" else [None]:
            runs.append((name, variant, source, sess, path))
    acc = {i: Accumulator() for i in range(len(runs))}
    cv, replay = Accumulator(), Accumulator()
    with torch.no_grad():
        for ref in scenes:
            batch = make_batch(datasets, [ref])
            t = {k: torch.from_numpy(batch[k]) for k in ("agent_hist", "agent_attr", "fut_pose",
                                                         "fut_valid", "fut_controls")}
            cv.add(constant_velocity(t), t)
            replay.add(_integrate(t["fut_controls"], t), t)
            for i, (_, variant, source, sess, _) in enumerate(runs):
                feed = {n: batch[n] for n in schema.input_names(variant)}
                if source is not None:
                    feed.update(commands_from(batch, source))
                controls = sess.run([schema.OUTPUT.name], feed)[0]
                acc[i].add(_integrate(controls, t), t)
    results = [
        {"model": name, "variant": variant, "commands": source or "ignored", "onnx": str(path),
         **acc[i].result()}
        for i, (name, variant, source, _, path) in enumerate(runs)
    ]
    results.append({"model": CONSTANT_VELOCITY, "variant": None, "commands": None, **cv.result()})
    results.append({"model": REPLAY, "variant": None, "commands": None, **replay.result()})
    return {
        "data": [d.summary() for d in datasets],
        "split": split,
        "scenes": len(scenes),
        "rows": cv.rows,
        "horizon_s": schema.T_F * schema.DT,
        "results": results,
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hilo_models.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, nargs="+", type=Path, help="recorded dataset folder(s)")
    p.add_argument("--onnx", type=Path, action="append", default=[], help="model to score (repeatable)")
    p.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                   help="named model to score (repeatable)")
    p.add_argument("--commands", default="runtime",
                   help=f"command source(s) for command models, comma-separated from {COMMAND_SOURCES}")
    p.add_argument("--split", choices=("all", "val"), default="all", help="scenes to score")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--json", type=Path, help="write the results here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    models: dict[str, Path] = {}
    for path in args.onnx:
        models[path.stem] = path
    for spec in args.model:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            print(f"error: --model wants NAME=PATH, got {spec!r}", file=sys.stderr)
            return 2
        models[name] = Path(path)
    if not models:
        print("error: give --onnx or --model", file=sys.stderr)
        return 2
    sources = [s for s in args.commands.split(",") if s]
    bad = [s for s in sources if s not in COMMAND_SOURCES]
    if bad or not sources:
        print(f"error: unknown command source(s) {bad}; expected {COMMAND_SOURCES}", file=sys.stderr)
        return 2
    for name, path in models.items():
        if not path.is_file():
            print(f"error: model {name}: {path} does not exist", file=sys.stderr)
            return 2
    torch.set_num_threads(1)  # the rollouts are small; leave the other core alone
    try:
        report = evaluate(args.data, models, sources, args.split, args.threads)
    except (DatasetError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{report['rows']} rows with a complete {report['horizon_s']:.1f} s future, "
          f"{report['scenes']} scenes ({args.split})")
    print(f"{'model':24s} {'commands':10s} {'ADE m':>8s} {'FDE m':>8s}")
    for r in report["results"]:
        print(f"{r['model']:24s} {str(r['commands'] or '-'):10s} {r['ade']:8.3f} {r['fde']:8.3f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
