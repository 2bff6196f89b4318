"""The torch bicycle model against hand-computed steps, the numpy mirror and recorded data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dataset_double import bicycle_step
from hilo_models import dataset, kinematics


def one_step(accel: float, steer: float, speed: float, length: float) -> torch.Tensor:
    controls = torch.tensor([[[accel, steer]]], dtype=torch.float32)
    return kinematics.rollout(controls, torch.tensor([speed]), torch.tensor([length]))[0, 0]


def test_straight_acceleration_moves_along_the_heading():
    x, y, h, v = one_step(2.0, 0.0, 10.0, 4.5).tolist()
    assert v == pytest.approx(10.2, abs=1e-5)
    assert x == pytest.approx(1.01, abs=1e-5)  # mean speed 10.1 m/s for 0.1 s
    assert y == 0.0 and h == 0.0


def test_a_left_steer_step_matches_the_hand_computation():
    wb = 0.6 * 4.5  # 2.7 m
    turn = 8.0 * math.sin(0.2) / wb * 0.1  # heading change
    direction = 0.5 * turn + 0.2  # mid heading + steering angle
    x, y, h, v = one_step(0.0, 0.2, 8.0, 4.5).tolist()
    assert h == pytest.approx(turn, abs=1e-6) and v == pytest.approx(8.0)
    assert x == pytest.approx(0.8 * math.cos(direction), abs=1e-6)
    assert y == pytest.approx(0.8 * math.sin(direction), abs=1e-6)


def test_braking_stops_and_never_reverses():
    x, y, h, v = one_step(-9.0, 0.0, 0.3, 4.5).tolist()
    assert v == 0.0 and x == pytest.approx(0.5 * 0.3 * 0.1, abs=1e-6)


def test_controls_are_clamped_to_the_limits():
    assert one_step(20.0, 0.0, 5.0, 4.5)[3] == pytest.approx(5.4)  # 4 m/s² at most
    assert one_step(0.0, 3.0, 5.0, 4.5)[2] == pytest.approx(one_step(0.0, 0.6, 5.0, 4.5)[2])


def test_short_vehicles_have_a_one_metre_wheelbase():
    assert kinematics.wheelbase(torch.tensor([1.0, 5.0])).tolist() == pytest.approx([1.0, 3.0])


def test_rollout_matches_the_numpy_mirror_over_many_steps():
    rng = np.random.default_rng(0)
    b, t = 16, 20
    controls = np.stack([rng.uniform(-10, 5, (b, t)), rng.uniform(-0.8, 0.8, (b, t))], -1)
    speed0, length = rng.uniform(0, 15, b), rng.uniform(0.5, 12, b)
    poses = kinematics.rollout(torch.tensor(controls, dtype=torch.float64), torch.tensor(speed0),
                               torch.tensor(length))
    x = y = h = np.zeros(b)
    v = speed0
    for k in range(t):
        wb = np.maximum(0.6 * length, 1)
        x, y, h, v = bicycle_step(x, y, h, v, controls[:, k, 0], controls[:, k, 1], wb)
        np.testing.assert_allclose(poses[:, k].numpy(), np.stack([x, y, h, v], -1), atol=1e-9)


def test_rollout_is_differentiable():
    controls = torch.full((2, 20, 2), 0.1, requires_grad=True)
    poses = kinematics.rollout(controls, torch.tensor([5.0, 8.0]), torch.tensor([4.5, 12.0]))
    poses[:, -1, :2].sum().backward()
    assert torch.isfinite(controls.grad).all() and controls.grad.abs().sum() > 0


def test_replayed_recorded_controls_reproduce_the_logged_positions(recorded_dataset):
    """Integrating fut_controls of real rows from the agent frame gives back fut_pose x, y.

    The recorder's controls track the logged positions from the integrated pose
    (`hilo_wire::kinematics::track`), so positions match except where a control saturates
    at its limits; speeds are not tracked (SUMO moves by v_{k+1}·dt, the model by the mean
    speed), so they are not compared.
    """
    data = dataset.load_dataset(recorded_dataset)
    scenes = dataset.all_scenes([data])
    batch = dataset.make_batch([data], scenes[:: max(1, len(scenes) // 100)])
    t = {k: torch.from_numpy(batch[k]) for k in ("agent_hist", "agent_attr", "fut_controls")}
    start = kinematics.rollout_inputs(t["agent_hist"], t["agent_attr"])
    poses = kinematics.rollout(t["fut_controls"], *start)
    valid = batch["fut_valid"] > 0
    err = np.linalg.norm(poses[..., :2].numpy() - batch["fut_pose"][..., :2], axis=-1)[valid]
    p50, p90, p99 = np.percentile(err, [50, 90, 99])
    assert p50 < 0.02 and p90 < 0.1 and p99 < 1.0, (p50, p90, p99)
