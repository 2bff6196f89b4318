"""Train the command-conditioned or passive Wayformer on recorded data (hilo.dataset.v1).

    python -m hilo_models.train --variant command|passive --data DIR [DIR ...] --out CKPT.pt
        [--config default|finetune|tiny] [--init CKPT.pt] [--steps N] [--startup-weight W]
        [--changepoint-weight W]
        [--logged-share S] [--logged-commands H,R,N]
        [--seed 0] [--threads N] [--plots DIR] [--no-progress]

Imitation of the logged futures with L_low = L_traj + λs·L_smooth + λc·L_coll (+ λu·L_ctrl;
see losses.py), AdamW with linear warm-up and cosine decay, gradient clipping. The run
length is a fixed number of optimisation steps (not wall time), batches are whole scenes
(dataset.py), and everything random is seeded: with the same data, config, seed and thread
count, a re-run writes the same weights. The command variant sees, per row, the hindsight,
the run-time or no command (`CommandMix`); the passive variant ignores commands.

`--init` starts from a checkpoint's weights instead of a fresh initialisation (its variant and
architecture must match): the co-training rounds (scripts/cotrain.py) fine-tune the previous
round's model on the aggregated data. `--startup-weight` weights rows that move off from rest
(losses.py). `--logged-share S` repeats the scenes whose futures are logged (SUMO's drivers) until
they are at least a share S of the training rows, however many expert-labelled rows the rounds
have added. `--logged-commands H,R,N` gives those rows their own command mix (hindsight, run-time,
none) when expert-labelled rows are in the data too.

After each epoch (one pass over the training scenes; the last one may be cut short by the
step budget) the validation scenes are scored: ADE/FDE (m) over the 2 s horizon on rows
whose future is fully valid, with the run-time commands (what serving feeds) and, for the
command variant, also hindsight and no commands. Writes CKPT.pt (checkpoint.py format,
`hilo.trained_on` and `hilo.metrics` inside), CKPT.history.json (per-step losses,
per-epoch metrics, throughput) and CKPT-loss.png, CKPT-metrics.png (in --plots DIR, else
beside the checkpoint).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import schema
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import WayformerConfig
from .dataset import (
    CommandMix, Dataset, DatasetError, SceneRef, commands_from, load_datasets, make_batch,
    mix_commands, pack_batches, scene_rows, split_scenes,
)
from .history_dropout import drop_history
from .kinematics import rollout, rollout_inputs
from .losses import TERMS, LossConfig, displacement_errors, low_level_loss
from .wayformer import Wayformer, build_model, count_parameters

EPOCH_BOOKKEEPING = ("epoch", "step", "val_seconds", "train_seconds")  # history keys not metrics
TENSOR_KEYS = (  # batch arrays the model and the loss read
    *schema.input_names("command"), "fut_pose", "fut_valid", "fut_controls", "nbr_fut",
    "nbr_fut_valid", "nbr_size", "expert_label",
)


@dataclass(frozen=True)
class TrainConfig:
    """One training recipe (the model architecture is `model`)."""

    steps: int  # optimisation steps of the whole run (fixes the run length, not wall time)
    rows_per_batch: int  # a batch closes once its whole scenes hold at least this many rows
    lr: float = 3e-3  # peak AdamW learning rate (val ADE after 2000 steps: 0.236 m; 2e-3: 0.242 m)
    min_lr_ratio: float = 0.05  # cosine decay ends at lr * this
    warmup_steps: int = 100  # linear warm-up from 0 to lr
    weight_decay: float = 0.01  # AdamW decoupled weight decay on matrices (not biases, norms, embeddings)
    betas: tuple[float, float] = (0.9, 0.99)  # AdamW moments
    grad_clip: float = 1.0  # max global gradient norm
    val_fraction: float = 0.1  # last share of each dataset's scenes held out for validation
    val_max_rows: int = 20_000  # validation rows scored per epoch at most (evenly spaced scenes)
    threads: int = 1  # torch intra-op threads (part of what makes a run reproducible). One: on the
    #   2-core machine a second thread gains little for this small model and collapses (5-7x
    #   slower, measured) when another process competes for a core; train the two variants
    #   side by side instead, one core each
    logged_share: float | None = None  # least share of training rows with logged futures (None:
    #   as the data comes); the logged scenes are repeated to reach it
    commands: CommandMix = field(default_factory=CommandMix)  # command sources (command variant)
    logged_commands: CommandMix | None = None  # command sources of the rows with logged futures
    #   when the data also holds the expert's (None: `commands`). SUMO's drivers keep speeds of
    #   their own below the run-time target speed (the lane's limit); fed the run-time command,
    #   their rows teach the model to hold such a speed where the expert's rows, fed the same
    #   command, accelerate to it. Their hindsight command names the speed they kept. Measured
    #   at hindsight 0.7, run-time 0.15, none 0.15: held-out ADE 0.310 m after one round and no
    #   faster closed loop, so no recipe sets it
    history_dropout: float = 0.0  # share of training rows whose ego past is blanked
    #   (`history_dropout.drop_history`; 0 = off)
    loss: LossConfig = field(default_factory=LossConfig)  # weights of L_low
    model: WayformerConfig = field(default_factory=WayformerConfig)  # architecture

    def to_dict(self) -> dict:
        return asdict(self)


CONFIGS = {
    # ~400k rows: ~8 epochs (3.1M rows); sized by the measured ~3.5-4.5k rows/s (forward,
    # backward, losses; 1 thread): ~15 min per variant, both side by side in about that.
    "default": TrainConfig(steps=6000, rows_per_batch=512, warmup_steps=150),
    # A co-training round: the previous round's weights on the aggregated data, a shorter run
    # with a lower peak rate (no fresh start to escape from).
    "finetune": TrainConfig(steps=2000, rows_per_batch=512, lr=1e-3, warmup_steps=50),
    # CI: a few thousand rows, ~1 minute; the loss must fall.
    "tiny": TrainConfig(steps=120, rows_per_batch=256, warmup_steps=10, val_max_rows=2_000),
}


def to_tensors(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The arrays the model and the loss read, as torch tensors (no copy)."""
    return {k: torch.from_numpy(batch[k]) for k in TENSOR_KEYS}


def model_inputs(model: Wayformer, t: dict[str, torch.Tensor]) -> list[torch.Tensor]:
    return [t[n] for n in schema.input_names(model.variant)]


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of cfg.lr at optimiser step `step` (0-based): warm-up, then cosine."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "emb" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "emb" not in n)]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, foreach=True)


def setup_determinism(threads: int) -> None:
    """Fixed thread count and deterministic kernels (CPU)."""
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    torch.backends.mha.set_fastpath_enabled(False)


def validation_scenes(
    datasets: Sequence[Dataset], scenes: Sequence[SceneRef], max_rows: int
) -> list[SceneRef]:
    """Evenly spaced validation scenes holding at most about `max_rows` rows."""
    total = sum(scene_rows(datasets, r) for r in scenes)
    if total <= max_rows:
        return list(scenes)
    every = math.ceil(total / max_rows)
    return list(scenes[::every])


@torch.no_grad()
def evaluate_batches(model: Wayformer, datasets: Sequence[Dataset], batches: Sequence[list[SceneRef]],
                     loss_cfg: LossConfig, sources: Sequence[str]) -> dict[str, float]:
    """ADE/FDE per command source (keys ade_<source>, fde_<source>), the loss terms with the
    first source (val_<term>) and rows (fully valid futures scored)."""
    model.eval()
    sums: dict[str, float] = {}
    n_loss = 0
    rows = 0
    for scenes in batches:
        batch = make_batch(datasets, scenes)
        for i, source in enumerate(sources):
            batch.update(commands_from(batch, source))
            t = to_tensors(batch)
            controls = model(*model_inputs(model, t))
            speed0, length = rollout_inputs(t["agent_hist"], t["agent_attr"])
            poses = rollout(controls, speed0, length)
            ade, fde, full = displacement_errors(poses[..., :2], t["fut_pose"], t["fut_valid"])
            sums[f"ade_{source}"] = sums.get(f"ade_{source}", 0.0) + float(ade[full].sum())
            sums[f"fde_{source}"] = sums.get(f"fde_{source}", 0.0) + float(fde[full].sum())
            if i == 0:
                rows += int(full.sum())
                for k, v in low_level_loss(controls, t, loss_cfg).items().items():
                    sums[f"val_{k}"] = sums.get(f"val_{k}", 0.0) + v
                n_loss += 1
    out = {k: v / max(rows, 1) if k.startswith(("ade", "fde")) else v / max(n_loss, 1)
           for k, v in sums.items()}
    out["rows"] = rows
    return out


def balance_logged(datasets: Sequence[Dataset], scenes: list[SceneRef], share: float | None
                   ) -> tuple[list[SceneRef], int]:
    """`scenes` with those of logged-future datasets repeated until they hold at least `share` of
    the rows (never fewer scenes than given); and the repeat count (1: unchanged)."""
    if share is None:
        return scenes, 1
    logged = [r for r in scenes if datasets[r.dataset].logged]
    rows_logged = sum(scene_rows(datasets, r) for r in logged)
    rows_other = sum(scene_rows(datasets, r) for r in scenes) - rows_logged
    if rows_logged == 0 or rows_other == 0:
        return scenes, 1
    repeat = max(1, math.ceil(share * rows_other / ((1.0 - share) * rows_logged)))
    return scenes + logged * (repeat - 1), repeat


def logged_rows(datasets: Sequence[Dataset], scenes: Sequence[SceneRef], batch: dict[str, np.ndarray],
                cfg: TrainConfig) -> tuple[CommandMix, np.ndarray] | None:
    """`cfg.logged_commands` and the mask (B,) of the batch's rows with logged futures, when the
    recipe mixes their commands apart and the data also holds expert-labelled rows."""
    if cfg.logged_commands is None or all(d.logged for d in datasets):
        return None
    logged = np.array([datasets[r.dataset].logged for r in scenes])
    return cfg.logged_commands, logged[batch["scene_index"]]


def initial_model(variant: str, cfg: TrainConfig, seed: int, init: Path | None) -> Wayformer:
    """A fresh model (seeded), or the weights of checkpoint `init` (same variant and
    architecture as `cfg.model`, else DatasetError naming what differs)."""
    if init is None:
        return build_model(variant, cfg.model, seed=seed)
    ckpt = load_checkpoint(init)
    if ckpt.variant != variant:
        raise DatasetError(f"--init {init}: a {ckpt.variant} model, not {variant}")
    if ckpt.config != cfg.model:
        raise DatasetError(f"--init {init}: architecture {ckpt.config.to_dict()} is not the "
                           f"recipe's {cfg.model.to_dict()}")
    return ckpt.build()


def train(variant: str, data: Sequence[Path], cfg: TrainConfig, seed: int = 0,
          progress: bool = True, init: Path | None = None) -> tuple[Wayformer, dict, dict]:
    """Run training (from checkpoint `init` when given); returns (model in eval mode, history,
    checkpoint metrics)."""
    setup_determinism(cfg.threads)
    datasets = load_datasets(data)
    train_scenes, val_scenes = split_scenes(datasets, cfg.val_fraction)
    if not train_scenes:
        raise DatasetError("no training scenes (the datasets are too small to split)")
    val_batches = pack_batches(datasets, validation_scenes(datasets, val_scenes, cfg.val_max_rows),
                               cfg.rows_per_batch)
    train_scenes, logged_repeat = balance_logged(datasets, train_scenes, cfg.logged_share)
    sources = ("runtime", "hindsight", "none") if variant == "command" else ("runtime",)

    torch.manual_seed(seed)
    model = initial_model(variant, cfg, seed, init).train()
    opt = make_optimizer(model, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))
    rng = np.random.default_rng(seed)

    history: dict = {"variant": variant, "config": cfg.to_dict(), "seed": seed,
                     "init": str(init) if init else None, "logged_repeat": logged_repeat,
                     "loss_terms": list(TERMS), "steps": [], "epochs": []}
    train_rows = sum(scene_rows(datasets, r) for r in train_scenes)
    print(f"{variant}: {count_parameters(model)} parameters; {len(train_scenes)} training scenes "
          f"({train_rows} rows), {len(val_scenes)} validation scenes; {cfg.steps} steps of "
          f"~{cfg.rows_per_batch} rows", file=sys.stderr)
    step, epoch, rows_seen, train_time = 0, 0, 0, 0.0
    bar = tqdm(total=cfg.steps, desc=f"train {variant}", disable=not progress, unit="step", mininterval=2.0)
    while step < cfg.steps:
        for scenes in pack_batches(datasets, train_scenes, cfg.rows_per_batch, rng):
            start = time.perf_counter()
            batch = make_batch(datasets, scenes)
            if variant == "command":
                mix_commands(batch, cfg.commands, rng, logged_rows(datasets, scenes, batch, cfg))
            if cfg.history_dropout:
                drop_history(batch, cfg.history_dropout, rng)
            t = to_tensors(batch)
            model.train()
            controls = model(*model_inputs(model, t))
            terms = low_level_loss(controls, t, cfg.loss)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
            opt.step()
            sched.step()
            train_time += time.perf_counter() - start
            rows_seen += len(batch["step"])
            history["steps"].append({"step": step, "epoch": epoch, "lr": opt.param_groups[0]["lr"],
                                     "grad_norm": grad_norm, **terms.items()})
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{terms.items()['total']:.3f}", rows_s=f"{rows_seen / train_time:.0f}",
                            refresh=False)  # no extra write per step (logs stay small)
            if step >= cfg.steps:
                break
        epoch += 1
        if val_batches:
            start = time.perf_counter()
            val = evaluate_batches(model, datasets, val_batches, cfg.loss, sources)
            timing = {"val_seconds": time.perf_counter() - start, "train_seconds": train_time}
            history["epochs"].append({"epoch": epoch, "step": step, **val, **timing})
            tqdm.write(f"epoch {epoch} step {step}: val ADE {val['ade_runtime']:.3f} m "
                       f"FDE {val['fde_runtime']:.3f} m (runtime commands)", file=sys.stderr)
    bar.close()
    model.eval()
    history["throughput_rows_per_s"] = rows_seen / max(train_time, 1e-9)
    history["train_seconds"] = train_time
    history["datasets"] = [d.summary() for d in datasets]
    history["split"] = {"train_scenes": len(train_scenes), "train_rows": train_rows,
                        "val_scenes": len(val_scenes),
                        "val_rows_scored": history["epochs"][-1]["rows"] if history["epochs"] else 0}
    return model, history, checkpoint_metrics(history, cfg)


def _final_losses(history: dict, last: int = 50) -> dict[str, float]:
    tail = history["steps"][-last:]
    return {k: float(np.mean([s[k] for s in tail])) for k in TERMS}


def checkpoint_metrics(history: dict, cfg: TrainConfig) -> dict:
    """What `hilo.metrics` records: validation metrics, steps, final losses, hyper-parameters
    (deterministic: no timings)."""
    val = history["epochs"][-1] if history["epochs"] else {}
    return {
        "validation": {k: v for k, v in val.items() if k not in EPOCH_BOOKKEEPING},
        "train": {
            "steps": len(history["steps"]),
            "init": history.get("init"),
            "logged_share": cfg.logged_share, "logged_repeat": history.get("logged_repeat"),
            "epochs": history["epochs"][-1]["epoch"] if history["epochs"] else 0,
            "seed": history["seed"],
            "final_losses": _final_losses(history),
            "lr": cfg.lr, "rows_per_batch": cfg.rows_per_batch, "weight_decay": cfg.weight_decay,
            "grad_clip": cfg.grad_clip, "warmup_steps": cfg.warmup_steps,
            "commands": asdict(cfg.commands),
            "logged_commands": asdict(cfg.logged_commands) if cfg.logged_commands else None,
            "loss": cfg.loss.to_dict(),
            "split": history["split"],
        },
    }


def trained_on(history: dict, config_name: str) -> str:
    """JSON for `hilo.trained_on`: the datasets' manifest summaries and the recipe name."""
    return json.dumps({"datasets": history["datasets"], "config": config_name}, sort_keys=True)


def save_plots(history: dict, folder: Path, stem: str) -> list[Path]:
    """Loss curves (per step, smoothed) and validation metric curves (per epoch) as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    steps = np.array([s["step"] for s in history["steps"]])
    fig, axes = plt.subplots(1, len(TERMS), figsize=(4 * len(TERMS), 3.5))
    window = max(1, len(steps) // 50)
    for ax, key in zip(axes, TERMS):
        y = np.array([s[key] for s in history["steps"]])
        ax.plot(steps, y, alpha=0.3, lw=0.8)
        if window > 1:
            ax.plot(steps[window - 1:], np.convolve(y, np.ones(window) / window, "valid"), lw=1.5)
        val = [e.get(f"val_{key}") for e in history["epochs"]]
        if history["epochs"]:
            ax.plot([e["step"] for e in history["epochs"]], val, "o-", label="validation")
            ax.legend()
        ax.set_title(f"L_{key}" if key != "total" else "L_low")
        ax.set_xlabel("step")
    fig.suptitle(f"{history['variant']}: training losses")
    fig.tight_layout()
    loss_png = folder / f"{stem}-loss.png"
    fig.savefig(loss_png, dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, metric in zip(axes, ("ade", "fde")):
        keys = history["epochs"][0] if history["epochs"] else {}
        for key in sorted(k for k in keys if k.startswith(metric)):
            ax.plot([e["epoch"] for e in history["epochs"]], [e[key] for e in history["epochs"]], "o-",
                    label=key.split("_", 1)[1] + " commands")
        ax.set_title(f"validation {metric.upper()} (m)")
        ax.set_xlabel("epoch")
        ax.legend()
    fig.tight_layout()
    metric_png = folder / f"{stem}-metrics.png"
    fig.savefig(metric_png, dpi=90)
    plt.close(fig)
    return [loss_png, metric_png]


def parse_mix(text: str) -> CommandMix:
    """`H,R,N` as a CommandMix (argparse type)."""
    try:
        h, r, n = (float(x) for x in text.split(","))
        return CommandMix(hindsight=h, runtime=r, none=n)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a command mix H,R,N: {err}") from None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hilo_models.train", description=__doc__.split("\n")[0])
    p.add_argument("--variant", required=True, choices=schema.VARIANTS)
    p.add_argument("--data", required=True, nargs="+", type=Path, help="recorded dataset folder(s)")
    p.add_argument("--out", required=True, type=Path, help="checkpoint to write (CKPT.pt)")
    p.add_argument("--config", default="default", choices=sorted(CONFIGS), help="training recipe")
    p.add_argument("--init", type=Path, help="start from this checkpoint's weights (fine-tuning)")
    p.add_argument("--steps", type=int, help="optimisation steps (default: the recipe's)")
    p.add_argument("--startup-weight", type=float,
                   help="extra weight of rows that move off from rest (default: the recipe's, 0)")
    p.add_argument("--changepoint-weight", type=float,
                   help="extra weight of rows whose target departs from the present acceleration "
                        "(default: the recipe's, 0)")
    p.add_argument("--exec-weight", type=float,
                   help="weight of L_exec, the first (executed) control step against the target's "
                        "(default: the recipe's)")
    p.add_argument("--exec-accel", type=float,
                   help="weight of the acceleration error within L_exec, the lateral one's being 1 "
                        "(default: the recipe's, 0)")
    p.add_argument("--logged-share", type=float,
                   help="least share of training rows with logged futures (SUMO's drivers); their "
                        "scenes are repeated to reach it")
    p.add_argument("--logged-commands", type=parse_mix, metavar="H,R,N",
                   help="command mix (hindsight, run-time, none) of the rows with logged futures "
                        "when the data also holds expert-labelled rows (default: the recipe's)")
    p.add_argument("--history-dropout", type=float, metavar="SHARE",
                   help="share of training rows that see only the agent's present, not its past "
                        "(default: the recipe's, 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of init, shuffling and command mix")
    p.add_argument("--threads", type=int, help="torch threads (default: the config's, 1)")
    p.add_argument("--plots", type=Path, help="folder for the PNG curves (default: beside --out)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    cfg = CONFIGS[args.config]
    if args.threads is not None:
        cfg = dataclasses.replace(cfg, threads=args.threads)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, steps=args.steps, warmup_steps=min(cfg.warmup_steps, args.steps))
    if args.logged_share is not None:
        if not 0.0 < args.logged_share < 1.0:
            print(f"error: --logged-share {args.logged_share} is not in (0, 1)", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, logged_share=args.logged_share)
    if args.logged_commands is not None:
        cfg = dataclasses.replace(cfg, logged_commands=args.logged_commands)
    if args.history_dropout is not None:
        if not 0.0 <= args.history_dropout <= 1.0:
            print(f"error: --history-dropout {args.history_dropout} is not in [0, 1]", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, history_dropout=args.history_dropout)
    if args.startup_weight is not None:
        cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, startup_weight=args.startup_weight))
    if args.changepoint_weight is not None:
        cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss,
                                                                changepoint_weight=args.changepoint_weight))
    if args.exec_weight is not None:
        cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, exec_weight=args.exec_weight))
    if args.exec_accel is not None:
        cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, exec_accel=args.exec_accel))
    try:
        model, history, metrics = train(args.variant, args.data, cfg, args.seed, not args.no_progress,
                                        args.init)
    except (DatasetError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    history["config_name"] = args.config
    save_checkpoint(args.out, model, trained_on(history, args.config), metrics)
    stem = args.out.name.removesuffix(".pt")
    hist_path = args.out.with_name(f"{stem}.history.json")
    hist_path.write_text(json.dumps(history, indent=1))
    pngs = save_plots(history, args.plots or args.out.parent, stem)
    ade, fde = (metrics["validation"].get(f"{m}_runtime", float("nan")) for m in ("ade", "fde"))
    print(f"wrote {args.out}, {hist_path.name}, {', '.join(p.name for p in pngs)}; "
          f"{len(history['steps'])} steps in {history['train_seconds']:.0f} s "
          f"({history['throughput_rows_per_s']:.0f} rows/s); val ADE {ade:.3f} m FDE {fde:.3f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
