"""Weight-space interpolation of two checkpoints of one model:
`python -m hilo_models.interpolate --from A.pt --to B.pt --alpha 0.5 --out C.pt`.

C = (1 - alpha) * A + alpha * B, tensor by tensor. Fine-tuning a model (A) on new data gives B;
the weights between the two keep much of what B learned and much of what A knew (as WiSE-FT,
Wortsman et al. 2022, found for fine-tuned image models). Both must be the same variant and
architecture; tensors that are not floating point (counters, indices) must be equal and are
kept. The result is an ordinary checkpoint, exported and evaluated as any other.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from .checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint


class InterpolateError(ValueError):
    """The two checkpoints cannot be interpolated; the message says why."""


def interpolate(a: Checkpoint, b: Checkpoint, alpha: float) -> Checkpoint:
    """The checkpoint (1 - alpha) * a + alpha * b (weights), with a's variant and config."""
    if not 0.0 <= alpha <= 1.0:
        raise InterpolateError(f"alpha must lie in [0, 1], got {alpha}")
    if a.variant != b.variant:
        raise InterpolateError(f"variants differ: {a.variant} and {b.variant}")
    if a.config != b.config:
        raise InterpolateError("architectures differ (the checkpoints' configs are not equal)")
    if a.state_dict.keys() != b.state_dict.keys():
        extra = sorted(a.state_dict.keys() ^ b.state_dict.keys())
        raise InterpolateError(f"weights differ in name: {extra[:5]}")
    mixed: dict[str, torch.Tensor] = {}
    for name, ta in a.state_dict.items():
        tb = b.state_dict[name]
        if ta.shape != tb.shape:
            raise InterpolateError(f"{name}: shapes differ, {tuple(ta.shape)} and {tuple(tb.shape)}")
        if ta.is_floating_point():
            mixed[name] = torch.lerp(ta, tb.to(ta.dtype), alpha)
        elif torch.equal(ta, tb):
            mixed[name] = ta.clone()
        else:
            raise InterpolateError(f"{name}: a tensor of {ta.dtype} differs and cannot be interpolated")
    trained_on = json.dumps({"interpolation": {"alpha": alpha, "from": a.trained_on, "to": b.trained_on}})
    return Checkpoint(variant=a.variant, config=a.config, state_dict=mixed, trained_on=trained_on,
                      metrics={})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="a", required=True, type=Path, help="checkpoint A (alpha 0)")
    p.add_argument("--to", dest="b", required=True, type=Path, help="checkpoint B (alpha 1)")
    p.add_argument("--alpha", required=True, type=float, help="share of B, in [0, 1]")
    p.add_argument("--out", required=True, type=Path, help="checkpoint to write")
    args = p.parse_args(argv)
    try:
        mixed = interpolate(load_checkpoint(args.a), load_checkpoint(args.b), args.alpha)
    except (CheckpointError, InterpolateError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    save_checkpoint(args.out, mixed.build(), mixed.trained_on, mixed.metrics)
    print(f"wrote {args.out}: {1 - args.alpha:g} x {args.a} + {args.alpha:g} x {args.b}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
