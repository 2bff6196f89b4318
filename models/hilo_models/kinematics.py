"""Differentiable torch port of the kinematic bicycle model of `wire/src/kinematics.rs`.

The model is part of the contract: the bridge applies controls with it and training
targets (`fut_controls`) are inverted through it. Reference point is the front bumper
centre; front-axle form `x' = v cos(θ+δ)`, `y' = v sin(θ+δ)`, `θ' = v sin(δ)/wb`, `v' = a`,
with wheelbase wb = max(0.6·length, 1 m). Each step clamps the control to
accel [-9, 4] m/s², steer [-0.6, 0.6] rad, integrates speed first (clipped at 0: no
reversing), then moves with the interval's mean speed along the mid-interval heading
plus the steering angle. Headings are not wrapped here (the agent frame starts at 0 and
2 s of driving stay far from ±π; callers compare wrapped differences).
"""

from __future__ import annotations

import torch

from . import schema

MAX_ACCEL = 4.0  # m/s², hilo_wire::kinematics::MAX_ACCEL
MIN_ACCEL = -9.0  # m/s², strongest braking (negative)
MAX_STEER = 0.6  # rad, largest front-wheel angle
SPEED_INDEX = schema.HIST_FEATURES.index("speed")  # speed now = agent_hist[:, -1, SPEED_INDEX]
LENGTH_INDEX = schema.ATTR_FEATURES.index("length")  # vehicle length = agent_attr[:, LENGTH_INDEX]
WIDTH_INDEX = schema.ATTR_FEATURES.index("width")  # vehicle width = agent_attr[:, WIDTH_INDEX]


def wheelbase(length: torch.Tensor) -> torch.Tensor:
    """Wheelbase (m) of vehicles of `length` (m), any shape: max(0.6·length, 1)."""
    return torch.clamp(0.6 * length, min=1.0)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to [-π, π) (differentiable almost everywhere)."""
    return torch.remainder(a + torch.pi, 2.0 * torch.pi) - torch.pi


def clamp_controls(controls: torch.Tensor) -> torch.Tensor:
    """(..., 2) accel, steer clamped to the physical limits."""
    accel = torch.clamp(controls[..., 0], MIN_ACCEL, MAX_ACCEL)
    steer = torch.clamp(controls[..., 1], -MAX_STEER, MAX_STEER)
    return torch.stack([accel, steer], dim=-1)


def rollout(
    controls: torch.Tensor, speed0: torch.Tensor, length: torch.Tensor, dt: float = schema.DT
) -> torch.Tensor:
    """Integrate control sequences from the agent-frame origin (x = y = heading = 0).

    controls: (B, T, 2) accel m/s², steer rad; speed0: (B,) m/s; length: (B,) m.
    Returns poses (B, T, 4): x, y, heading (rad, unwrapped), speed after each step k = 1..T.
    """
    u = clamp_controls(controls)  # (B, T, 2)
    accel, steer = u[..., 0], u[..., 1]  # (B, T)
    inv_wb = 1.0 / wheelbase(length)  # (B,)
    sin_steer = torch.sin(steer)  # (B, T)
    x = torch.zeros_like(speed0)  # (B,)
    y = torch.zeros_like(speed0)
    heading = torch.zeros_like(speed0)
    speed = torch.clamp(speed0, min=0.0)
    poses = []
    for k in range(controls.shape[1]):
        v1 = torch.clamp(speed + accel[:, k] * dt, min=0.0)  # (B,)
        v_mean = 0.5 * (speed + v1)
        turn = v_mean * sin_steer[:, k] * inv_wb * dt  # (B,) heading change of the step
        direction = heading + 0.5 * turn + steer[:, k]
        x = x + v_mean * torch.cos(direction) * dt
        y = y + v_mean * torch.sin(direction) * dt
        heading = heading + turn
        speed = v1
        poses.append(torch.stack([x, y, heading, speed], dim=-1))  # (B, 4)
    return torch.stack(poses, dim=1)  # (B, T, 4)


def rollout_inputs(agent_hist: torch.Tensor, agent_attr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(speed0 (B,), length (B,)) of the rows, from agent_hist (B, T_H, 8) and agent_attr (B, 4)."""
    return agent_hist[:, -1, SPEED_INDEX], agent_attr[:, LENGTH_INDEX]
