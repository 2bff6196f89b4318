"""The terms of L_low and the displacement metrics on hand-made cases."""

from __future__ import annotations

import pytest
import torch

from hilo_models import schema
from hilo_models.kinematics import rollout
from hilo_models.losses import (
    LossConfig, changepoint_rows, collision_loss, control_loss, displacement_errors, executed_step_loss,
    footprint_discs, logged_accel, low_level_loss, row_weights, smoothness_loss, startup_rows, trajectory_loss,
)

CFG = LossConfig()
T = schema.T_F


def straight(b: int, speed: float) -> torch.Tensor:
    """Poses (B, T, 4) of driving straight along +x at `speed` from the origin."""
    x = speed * schema.DT * torch.arange(1, T + 1, dtype=torch.float32)
    poses = torch.zeros(b, T, 4)
    poses[..., 0], poses[..., 3] = x, speed
    return poses


def neighbour_at(dx: float, dy: float, heading: float = 0.0, speed: float = 10.0):
    """One neighbour slot (K = 1) whose logged future runs parallel, offset by (dx, dy)."""
    fut = torch.zeros(1, 1, T, 3)
    fut[0, 0, :, 0] = dx + straight(1, speed)[0, :, 0]
    fut[0, 0, :, 1] = dy
    fut[0, 0, :, 2] = heading
    return fut, torch.ones(1, 1, T), torch.tensor([[[4.5, 1.8]]])


def coll(poses, fut, valid, size) -> float:
    return float(collision_loss(poses, torch.tensor([4.5]), torch.tensor([1.8]), fut, valid, size, CFG))


def test_collision_loss_is_zero_when_far_apart():
    assert coll(straight(1, 10.0), *neighbour_at(30.0, 0.0)) == 0.0  # 30 m ahead in the lane
    assert coll(straight(1, 10.0), *neighbour_at(0.0, 3.5)) == 0.0  # next lane, side by side


def test_collision_loss_is_positive_when_overlapping_and_grows_with_overlap():
    slight = coll(straight(1, 10.0), *neighbour_at(0.0, 1.5))
    deep = coll(straight(1, 10.0), *neighbour_at(0.0, 0.5))
    assert 0.0 < slight < deep
    # side by side at 1.5 m: each of the 3 aligned disc pairs overlaps by 1.8 - 1.5 = 0.3 m, others less
    assert slight >= 3 * 0.3 - 1e-4


def test_collision_loss_ignores_invalid_steps_and_slots():
    fut, valid, size = neighbour_at(0.0, 0.5)
    assert coll(straight(1, 10.0), fut, torch.zeros_like(valid), size) == 0.0


def test_collision_gradient_pushes_the_agent_away():
    controls = torch.zeros(1, T, 2, requires_grad=True)
    poses = rollout(controls, torch.tensor([10.0]), torch.tensor([4.5]))
    fut, valid, size = neighbour_at(0.0, 1.2)  # overlapping on the left
    collision_loss(poses, torch.tensor([4.5]), torch.tensor([1.8]), fut, valid, size, CFG).backward()
    assert controls.grad[0, :, 1].sum() > 0  # descending the loss steers right (negative steer)


def test_footprint_discs_lie_behind_the_front_bumper():
    discs = footprint_discs(torch.zeros(1, 2), torch.zeros(1), torch.tensor([6.0]), 3)
    assert discs[0, :, 0].tolist() == pytest.approx([-1.0, -3.0, -5.0]) and (discs[0, :, 1] == 0).all()


def test_smoothness_is_zero_for_constant_controls_that_continue_the_acceleration_now():
    controls = torch.tensor([1.5, 0.1]).expand(3, T, 2)
    assert float(smoothness_loss(controls, torch.full((3,), 1.5), CFG)) == 0.0
    assert float(smoothness_loss(controls, torch.zeros(3), CFG)) > 0.0  # 1.5 m/s² jump at step 0


def test_smoothness_scales_jerk_and_steering_rate():
    controls = torch.zeros(1, T, 2)
    controls[0, 1:, 1] = 0.05  # one steering step of 0.5 rad/s = steer_rate_scale
    expected = 1.0 / (T - 1)
    assert float(smoothness_loss(controls, torch.zeros(1), CFG)) == pytest.approx(expected, rel=1e-5)


def test_trajectory_loss_is_the_mean_distance_over_valid_steps():
    logged = straight(2, 10.0)
    pred = logged.clone()
    pred[0, :, 1] += 2.0  # 2 m to the left on row 0
    valid = torch.ones(2, T)
    valid[1] = 0.0  # row 1 does not count
    assert float(trajectory_loss(pred, logged, valid, CFG)) == pytest.approx(2.0, abs=1e-3)
    assert float(trajectory_loss(logged, logged, valid, CFG)) == pytest.approx(CFG.dist_eps, abs=1e-6)


def test_control_loss_is_zero_at_the_logged_controls():
    u = torch.randn(4, T, 2) * 0.1
    assert float(control_loss(u, u, torch.ones(4, T), CFG)) == 0.0
    assert float(control_loss(u + 1.0, u, torch.ones(4, T), CFG)) > 0.0


def test_displacement_errors_count_only_rows_with_a_full_future():
    logged = straight(2, 10.0)
    pred = logged[..., :2].clone()
    pred[:, -1, 0] += 2.0  # last step 2 m ahead
    valid = torch.ones(2, T)
    valid[1, -1] = 0.0
    ade, fde, full = displacement_errors(pred, logged, valid)
    assert full.tolist() == [True, False]
    assert float(ade[0]) == pytest.approx(2.0 / T) and float(fde[0]) == pytest.approx(2.0)


def test_logged_acceleration_is_the_speed_change_clamped_to_the_limits():
    fut = torch.zeros(1, T, 4)
    fut[0, :, 3] = torch.tensor([10.2, 10.4] + [1.0] * (T - 2))  # +2, +2, then a 9.4 m/s drop
    accel = logged_accel(torch.tensor([10.0]), fut)
    assert accel[0, :3].tolist() == pytest.approx([2.0, 2.0, -9.0], abs=1e-4)
    assert accel[0, 3:].abs().max() < 1e-4


def test_start_up_rows_are_at_rest_now_and_move_off_in_the_target_future():
    fut = torch.cat([straight(1, 0.0), straight(1, 2.0), straight(1, 2.0), straight(1, 0.5)])
    valid = torch.ones(4, T)
    valid[2, :] = 0.0  # moving, but the future is not there
    speed0 = torch.tensor([0.0, 0.1, 0.0, 0.0])
    assert startup_rows(speed0, fut, valid, CFG).tolist() == [False, True, False, False]
    moving_now = torch.tensor([5.0, 5.0, 5.0, 5.0])
    assert not startup_rows(moving_now, fut, valid, CFG).any()


def test_start_up_weight_makes_a_start_up_row_count_more_in_the_trajectory_loss():
    target = torch.cat([straight(1, 0.0), straight(1, 2.0)])  # row 1 moves off from rest
    pred = torch.zeros(2, T, 4)  # both predicted to stay: row 0 is right, row 1 wrong
    valid = torch.ones(2, T)
    speed0 = torch.zeros(2)
    plain = float(trajectory_loss(pred, target, valid, CFG))
    cfg = LossConfig(startup_weight=4.0)
    w = row_weights(speed0, torch.zeros(2), target, valid, cfg)
    assert w.tolist() == [1.0, 5.0]
    weighted = float(trajectory_loss(pred, target, valid * w[:, None], cfg))
    assert weighted > plain  # the wrong start-up row is now 5 of the 6 shares
    assert row_weights(speed0, torch.zeros(2), target, valid, CFG).tolist() == [1.0, 1.0]


def test_changepoint_rows_depart_from_the_acceleration_now():
    cruise = straight(1, 10.0)  # holds 10 m/s
    speed_up = straight(1, 10.0)
    speed_up[0, :, 3] = 10.0 + 1.0 * (torch.arange(T) + 1) * schema.DT  # +1 m/s² from now on
    fut = torch.cat([cruise, speed_up, speed_up, cruise])
    speed0 = torch.full((4,), 10.0)
    accel_now = torch.tensor([0.0, 0.0, 1.0, 0.0])  # row 2 already accelerates so
    valid = torch.ones(4, T)
    valid[3, 0] = 0.0  # no known first second
    assert changepoint_rows(speed0, accel_now, fut, valid, CFG).tolist() == [False, True, False, False]
    braking_now = torch.tensor([-2.0, 0.0, 0.0, 0.0])  # row 0 lets go of a brake: a changepoint
    assert changepoint_rows(speed0, braking_now, fut, valid, CFG)[0]


def test_changepoint_weight_does_not_add_to_a_start_up_row():
    target = torch.cat([straight(1, 0.0), straight(1, 2.0)])  # row 1 moves off from rest
    cfg = LossConfig(startup_weight=4.0, changepoint_weight=2.0)
    w = row_weights(torch.zeros(2), torch.zeros(2), target, torch.ones(2, T), cfg)
    assert w.tolist() == [1.0, 5.0]


def test_executed_step_loss_sees_a_steer_put_off_to_later_steps():
    target = torch.zeros(1, T, 2)
    target[0, :, 1] = 0.02  # steers now and on: a lane change begun at once
    later = target.clone()
    later[0, 0, 1] = 0.0  # the same plan, its first (executed) step straight ahead
    speed0, length, weight = torch.tensor([14.0]), torch.tensor([4.5]), torch.ones(1)
    assert float(executed_step_loss(target, target, speed0, length, weight, CFG)) == 0.0
    put_off = float(executed_step_loss(later, target, speed0, length, weight, CFG))
    # 0.02 rad at 14 m/s on a 2.7 m wheelbase is 1.45 m/s² of lateral acceleration left out
    assert put_off == pytest.approx(1.45 - 0.5, abs=0.01)
    # the steps after the first do not count
    assert float(executed_step_loss(target + torch.tensor([0.0, 0.1]) * (torch.arange(T) > 0)[None, :, None],
                                    target, speed0, length, weight, CFG)) == 0.0


def test_executed_step_loss_counts_steering_by_the_speed_driven_and_acceleration_when_asked():
    target = torch.zeros(2, T, 2)
    pred = target.clone()
    pred[:, 0, 1] = 0.05
    length, weight = torch.full((2,), 4.5), torch.ones(2)
    at_rest = float(executed_step_loss(pred[:1], target[:1], torch.zeros(1), length[:1], weight[:1], CFG))
    moving = float(executed_step_loss(pred[1:], target[1:], torch.full((1,), 10.0), length[1:], weight[1:], CFG))
    assert at_rest == 0.0 and moving > 0.5
    pred[:, 0, 0] = 1.0  # 1 m/s² too much: not counted by default, Huber 0.5 × exec_accel when asked
    assert float(executed_step_loss(pred[:1], target[:1], torch.zeros(1), length[:1], weight[:1], CFG)) == 0.0
    with_accel = LossConfig(exec_accel=0.5)
    assert float(executed_step_loss(pred[:1], target[:1], torch.zeros(1), length[:1], weight[:1], with_accel)) == (
        pytest.approx(0.25))


def test_executed_step_loss_counts_only_rows_with_the_experts_future():
    b = 2
    hist = torch.zeros(b, schema.T_H, len(schema.HIST_FEATURES))
    hist[:, :, schema.HIST_FEATURES.index("speed")] = 14.0
    attr = torch.zeros(b, len(schema.ATTR_FEATURES))
    attr[:, schema.ATTR_FEATURES.index("length")] = 4.5
    attr[:, schema.ATTR_FEATURES.index("width")] = 1.8
    fut_controls = torch.zeros(b, T, 2)
    fut_controls[..., 1] = 0.02
    batch = {"agent_hist": hist, "agent_attr": attr, "fut_pose": straight(b, 14.0), "fut_valid": torch.ones(b, T),
             "fut_controls": fut_controls, "nbr_fut": torch.zeros(b, 1, T, 3),
             "nbr_fut_valid": torch.zeros(b, 1, T), "nbr_size": torch.ones(b, 1, 2)}
    straight_on = torch.zeros(b, T, 2)  # both put the steering off; only row 0's target is the expert's
    expert = float(low_level_loss(straight_on, {**batch, "expert_label": torch.tensor([1.0, 0.0])}, CFG).exec)
    neither = float(low_level_loss(straight_on, {**batch, "expert_label": torch.zeros(b)}, CFG).exec)
    assert expert == pytest.approx(1.45 - 0.5, abs=0.01) and neither == 0.0
