"""Behaviour of the torch model: shapes, bounds, padding, neighbour gathering, conditioning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hilo_models import schema
from hilo_models.config import WayformerConfig
from hilo_models.synthetic import synthetic_inputs
from hilo_models.wayformer import MissingCommandError, build_model, count_parameters


def run(model, inputs: dict[str, np.ndarray]) -> torch.Tensor:
    args = [torch.from_numpy(inputs[n]) for n in schema.input_names(model.variant)]
    with torch.no_grad():
        return model(*args)


def padded_inputs(batch: int, variant: str) -> dict[str, np.ndarray]:
    """Everything padding: zero features, all valid flags 0, neighbours pointing at self."""
    out = {s.name: np.zeros(s.full_shape(batch), s.dtype) for s in schema.inputs_for(variant)}
    out["nbr_idx"] = np.repeat(np.arange(batch)[:, None], schema.K, axis=1).astype(np.int64)
    return out


@pytest.mark.parametrize("variant", ["command", "passive"])
@pytest.mark.parametrize("batch", [1, 5])
def test_controls_have_the_contract_shape_and_dtype(models, variant, batch):
    out = run(models[variant], synthetic_inputs(batch, variant))
    assert out.shape == (batch, schema.T_F, 2)
    assert out.dtype == torch.float32


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_controls_stay_within_the_configured_bounds(variant):
    cfg = WayformerConfig(head_init_std=5.0)  # saturate the tanh
    out = run(build_model(variant, cfg), synthetic_inputs(64, variant))
    assert out[..., 0].min() >= cfg.accel_min and out[..., 0].max() <= cfg.accel_max
    assert out[..., 1].abs().max() <= cfg.steer_max


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_bounds_are_reached_when_saturated(sign):
    model = build_model("passive")
    with torch.no_grad():
        model.head.linear.bias.fill_(sign * 100.0)
    out = run(model, synthetic_inputs(3, "passive"))
    cfg = model.cfg
    accel = cfg.accel_max if sign > 0 else cfg.accel_min
    assert torch.allclose(out[..., 0], torch.full_like(out[..., 0], accel))
    assert torch.allclose(out[..., 1], torch.full_like(out[..., 1], sign * cfg.steer_max))


def test_untrained_model_about_coasts(models):
    out = run(models["command"], synthetic_inputs(32, "command"))
    assert out[..., 0].abs().max() < 1.0 and out[..., 1].abs().max() < 0.1


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_fully_padded_scene_gives_finite_controls(models, variant):
    out = run(models[variant], padded_inputs(4, variant))
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("variant", ["command", "passive"])
def test_padded_neighbours_and_map_give_finite_controls(models, variant):
    x = synthetic_inputs(6, variant)
    x["nbr_feat"][:] = 0.0
    x["nbr_idx"] = np.repeat(np.arange(6)[:, None], schema.K, axis=1).astype(np.int64)
    x["map_pts"][:] = 0.0
    x["map_attr"][:] = 0.0
    assert torch.isfinite(run(models[variant], x)).all()


def test_extreme_but_finite_inputs_give_finite_controls(models):
    x = synthetic_inputs(4, "command")
    for name in ("agent_hist", "nbr_feat", "map_pts", "cmd_waypoints"):
        x[name] = x[name] * 1e4
    assert torch.isfinite(run(models["command"], x)).all()


def two_agents_one_neighbour() -> dict[str, np.ndarray]:
    """Agent 0 sees agent 1 as a valid neighbour; agent 1's neighbours are all padding."""
    x = synthetic_inputs(3, "command", seed=3)
    x["nbr_idx"][:] = np.arange(3)[:, None]
    x["nbr_feat"][:] = 0.0
    x["nbr_idx"][0, 0] = 1
    x["nbr_feat"][0, 0] = [8.0, 0.0, 1.0, 0.0, 5.0, 0.0, 4.5, 1.0]
    return x


def test_neighbour_token_is_gathered_from_the_neighbours_row(models):
    x = two_agents_one_neighbour()
    before = run(models["command"], x)
    x["agent_hist"][1, :, 4] += 6.0  # agent 1 drives faster
    after = run(models["command"], x)
    assert (after[0] - before[0]).abs().max() > 1e-5  # agent 0 sees it through the gather
    assert torch.equal(after[2], before[2])  # agent 2 has no neighbours: unaffected


def test_padded_neighbours_are_masked_out(models):
    x = two_agents_one_neighbour()
    before = run(models["command"], x)
    x["agent_hist"][0, :, 4] += 6.0  # changes agent 0, which only agent 0 "sees" (as padding)
    x["agent_hist"][2, :, 4] += 6.0
    after = run(models["command"], x)
    assert torch.allclose(after[1], before[1], atol=1e-6)  # agent 1 saw nobody


def test_masked_map_polylines_are_ignored(models):
    x = synthetic_inputs(4, "command", seed=5)
    x["map_attr"][:, -1, schema.MAP_VALID] = 0.0
    before = run(models["command"], x)
    x["map_pts"][:, -1] = np.random.default_rng(0).normal(size=x["map_pts"][:, -1].shape)
    x["map_attr"][:, -1, :-1] = 1.0
    after = run(models["command"], x)
    assert torch.allclose(after, before, atol=1e-6)


def test_out_of_range_neighbour_rows_fall_back_to_self(models):
    x = synthetic_inputs(4, "passive")
    x["nbr_idx"][0, 0] = 99
    x["nbr_idx"][1, 1] = -7
    assert torch.isfinite(run(models["passive"], x)).all()


@pytest.mark.parametrize("field", ["cmd_maneuver", "cmd_waypoints", "cmd_attr"])
def test_the_command_conditions_the_controls(models, field):
    x = synthetic_inputs(8, "command", seed=7)
    before = run(models["command"], x)
    if field == "cmd_maneuver":
        x[field] = (x[field] + 3) % schema.N_MAN
    elif field == "cmd_waypoints":
        x[field][:, :, 1] += 3.0  # lane change to the left
    else:
        x[field][:, 0] += 5.0  # faster target speed
    after = run(models["command"], x)
    assert ((after - before).abs().amax(dim=(1, 2)) > 1e-4).all()  # every agent's rollout moves


def test_an_invalid_command_is_ignored(models):
    x = synthetic_inputs(8, "command", seed=7)
    x["cmd_attr"][:, schema.CMD_VALID] = 0.0
    before = run(models["command"], x)
    x["cmd_maneuver"] = (x["cmd_maneuver"] + 1) % schema.N_MAN
    x["cmd_waypoints"] = x["cmd_waypoints"] * 2.0
    after = run(models["command"], x)
    assert torch.allclose(after, before, atol=1e-6)


def test_agents_do_not_affect_each_other_except_as_neighbours(models):
    x = synthetic_inputs(5, "passive", seed=9)
    x["nbr_idx"][:] = np.arange(5)[:, None]
    x["nbr_feat"][:] = 0.0
    alone = run(models["passive"], {k: v[2:3].copy() for k, v in x.items()} | {
        "nbr_idx": np.zeros((1, schema.K), np.int64)})
    assert torch.allclose(run(models["passive"], x)[2], alone[0], atol=1e-5)


def test_command_variant_needs_its_command_inputs(models):
    x = synthetic_inputs(2, "command")
    args = [torch.from_numpy(x[n]) for n in schema.input_names("passive")]
    with pytest.raises(MissingCommandError):
        models["command"](*args)


def test_same_seed_same_weights_other_seed_other_weights():
    a, b, c = build_model("command", seed=4), build_model("command", seed=4), build_model("command", seed=5)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)


def test_building_a_model_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    build_model("passive", seed=9)
    assert torch.equal(torch.rand(3), expected)


def test_passive_and_command_share_their_encoder_and_decoder_code(models):
    c, p = models["command"], models["passive"]
    for name in ("agent_enc", "nbr_enc", "map_enc", "scene_enc", "decoder", "head"):
        assert type(getattr(c, name)) is type(getattr(p, name))
    assert p.intention_enc is None and c.intention_enc is not None
    assert count_parameters(c) > count_parameters(p)
