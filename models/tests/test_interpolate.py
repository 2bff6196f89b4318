"""Weight-space interpolation between two checkpoints of one model."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hilo_models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hilo_models.interpolate import InterpolateError, interpolate, main as interpolate_main
from hilo_models.wayformer import build_model


def checkpoint(seed: int, variant: str = "command") -> Checkpoint:
    model = build_model(variant, seed=seed)
    return Checkpoint(variant=variant, config=model.cfg, state_dict=model.state_dict(),
                      trained_on=f"seed {seed}")


def test_the_ends_are_the_two_checkpoints_and_the_middle_is_their_mean():
    a, b = checkpoint(0), checkpoint(1)
    for alpha, want in ((0.0, a.state_dict), (1.0, b.state_dict)):
        got = interpolate(a, b, alpha).state_dict
        for name, t in want.items():
            assert torch.allclose(got[name], t, atol=1e-7), (alpha, name)
    mid = interpolate(a, b, 0.5).state_dict
    name = next(n for n, t in a.state_dict.items() if t.is_floating_point() and t.numel() > 1)
    assert not torch.equal(a.state_dict[name], b.state_dict[name])
    assert torch.allclose(mid[name], (a.state_dict[name] + b.state_dict[name]) / 2, atol=1e-7)


def test_the_result_is_a_checkpoint_that_builds_and_names_both_parents(tmp_path):
    paths = []
    for seed in (0, 1):
        c = checkpoint(seed)
        paths.append(tmp_path / f"s{seed}.pt")
        save_checkpoint(paths[-1], c.build(), c.trained_on, {})
    out = tmp_path / "mixed.pt"
    assert interpolate_main(["--from", str(paths[0]), "--to", str(paths[1]), "--alpha", "0.25",
                             "--out", str(out)]) == 0
    mixed = load_checkpoint(out)
    assert "seed 0" in mixed.trained_on and "seed 1" in mixed.trained_on and "0.25" in mixed.trained_on
    mixed.build()  # strict: every weight present


def test_mismatched_checkpoints_are_refused_by_what_differs():
    a = checkpoint(0)
    with pytest.raises(InterpolateError, match="variants differ"):
        interpolate(a, checkpoint(0, "passive"), 0.5)
    narrow = build_model("command", dataclasses.replace(a.config, d_model=a.config.d_model // 2), seed=0)
    with pytest.raises(InterpolateError, match="architectures differ"):
        interpolate(a, Checkpoint("command", narrow.cfg, narrow.state_dict()), 0.5)
    with pytest.raises(InterpolateError, match="alpha"):
        interpolate(a, checkpoint(1), 1.5)


def test_a_missing_checkpoint_is_an_error_exit(tmp_path, capsys):
    code = interpolate_main(["--from", str(tmp_path / "no.pt"), "--to", str(tmp_path / "no.pt"),
                             "--alpha", "0.5", "--out", str(tmp_path / "out.pt")])
    assert code == 2
    assert "does not exist" in capsys.readouterr().err
