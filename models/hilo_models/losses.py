"""The low-level training objective L_low = L_traj + λs·L_smooth + λc·L_coll (+ λu·L_ctrl
+ λe·L_exec), and the open-loop displacement metrics.

Every term takes the predicted controls through the bicycle model (`kinematics.rollout`)
from each agent's frame origin, so the loss sees what the bridge would execute:

- **L_traj** (m): over valid future steps (`fut_valid`), the mean Euclidean distance
  between the integrated positions and the logged `fut_pose` x, y, plus
  `heading_weight` (m per rad) times the mean absolute wrapped heading error. The
  distance is sqrt(d² + ε²) so that its gradient is defined at d = 0.
- **L_smooth** (dimensionless): mean over the T_F steps of the squared change of
  consecutive controls, acceleration as jerk divided by `jerk_scale` (m/s³) and steering
  as a rate divided by `steer_rate_scale` (rad/s); the first step is compared with the
  agent's acceleration now (`agent_hist` accel; steering now is not observed), which is
  the step-to-step change the receding-horizon execution of controls[:, 0] produces.
  Not masked: it regularises the whole output.
- **L_coll** (m): each vehicle is `n_discs` discs of radius width/2 along its length,
  behind the front bumper reference. For each row, valid neighbour slot (nbr_feat valid,
  not the row itself) and future step where the neighbour is present, the hinge
  relu(r_i + r_j + margin − ‖c_i − c_j‖) is summed over disc pairs between the agent's
  *predicted* discs and the neighbour's *logged* discs (in the agent's frame, from both
  rows' `origin`); L_coll is the mean over rows and steps of that sum (so it is the mean
  total overlap per agent-step). Gradients flow only into the agent's own prediction.
- **L_ctrl** (dimensionless, an addition to the paper's objective, weight λu): Huber of
  the difference to the logged controls on valid steps, acceleration / `accel_scale` and
  steering / `steer_scale`. The acceleration target is SUMO's own, from the logged speeds
  (Δv/dt, the first step from the speed now), not `fut_controls`' acceleration: those
  track the logged *positions* exactly, and since SUMO moves a vehicle by v_{k+1}·dt while
  the bicycle model moves it by the mean speed, exact tracking rings (measured on grid-s1:
  first-step accel 2x SUMO's, 5x the step-to-step change). The steering target is
  `fut_controls`' (smooth). It keeps a gradient where L_traj has none (braking at
  standstill is clipped to speed 0 by the bicycle model).
- **L_exec** (dimensionless, an addition, weight λe): the first control step, the only one
  the daemon executes before it plans again, against the expert's, on the rows whose future is
  the expert's rollout (`expert_label`): their controls realise it exactly, where the steering
  that reproduces SUMO's logged positions zig-zags from step to step. Huber of the
  lateral-acceleration error (v0²·sin(steer)/wheelbase, so that a steering error counts by what
  it does at the speed driven), plus `exec_accel` (0 by default) times that of the acceleration
  error, both / `accel_scale`, weighted like L_ctrl's first step. (The expert reaches its safe
  speed within one step: a model held to its first acceleration brakes and speeds up as hard,
  and more often.) L_traj alone leaves the first step nearly free: a plan that steers later in
  its 2 s reaches nearly the same positions, and re-planned every step it never steers (a lane
  change put off step after step).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from . import schema
from .kinematics import (
    MAX_ACCEL, MIN_ACCEL, WIDTH_INDEX, clamp_controls, rollout, rollout_inputs, wheelbase, wrap_angle,
)

ACCEL_INDEX = schema.HIST_FEATURES.index("accel")


@dataclass(frozen=True)
class LossConfig:
    """Weights and scales of L_low."""

    smooth_weight: float = 0.05  # λs
    coll_weight: float = 0.5  # λc
    control_weight: float = 0.1  # λu of L_ctrl (0 = the paper's objective exactly)
    heading_weight: float = 1.0  # m per rad of mean absolute heading error, inside L_traj
    jerk_scale: float = 10.0  # m/s³ of jerk counted as 1 in L_smooth (1 m/s² change per step)
    steer_rate_scale: float = 0.5  # rad/s of steering rate counted as 1 in L_smooth
    accel_scale: float = 1.0  # m/s² of acceleration error counted as 1 in L_ctrl
    steer_scale: float = 0.05  # rad of steering error counted as 1 in L_ctrl
    n_discs: int = 3  # discs per vehicle footprint in L_coll
    coll_margin: float = 0.0  # m added to the sum of radii in L_coll
    dist_eps: float = 0.01  # m, ε of the smoothed distance in L_traj
    startup_weight: float = 0.0  # extra weight of start-up rows in L_traj and L_ctrl (0 = off)
    rest_speed: float = 0.3  # m/s: below this a row's agent is at rest now
    startup_speed: float = 1.0  # m/s: a resting row whose target future exceeds this moves off
    changepoint_weight: float = 0.0  # extra weight of changepoint rows in L_traj and L_ctrl (0 = off)
    changepoint_accel: float = 0.5  # m/s²: a target whose first second departs this far from the
    # acceleration now is a changepoint
    changepoint_horizon: int = 10  # future steps over which the target's acceleration is taken
    exec_weight: float = 0.0  # λe of L_exec (0 = off)
    exec_accel: float = 0.0  # weight of the acceleration error in L_exec (the lateral one's is 1)

    def to_dict(self) -> dict:
        return asdict(self)


TERMS = ("total", "traj", "smooth", "coll", "ctrl", "exec")  # the fields of LossTerms


@dataclass(frozen=True)
class LossTerms:
    """The terms of one batch (scalars); `total` is what is minimised."""

    total: torch.Tensor
    traj: torch.Tensor
    smooth: torch.Tensor
    coll: torch.Tensor
    ctrl: torch.Tensor
    exec: torch.Tensor

    def items(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in TERMS}


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def startup_rows(speed0: torch.Tensor, fut_pose: torch.Tensor, fut_valid: torch.Tensor,
                 cfg: LossConfig) -> torch.Tensor:
    """(B,) bool: at rest now (speed0 (B,) below rest_speed) and moving off in the target
    future (fut_pose (B, T_F, 4) speed above startup_speed at a valid step)."""
    moves_off = ((fut_pose[..., 3] > cfg.startup_speed) & (fut_valid > 0)).any(dim=1)
    return (speed0 < cfg.rest_speed) & moves_off


def changepoint_rows(speed0: torch.Tensor, accel_now: torch.Tensor, fut_pose: torch.Tensor,
                     fut_valid: torch.Tensor, cfg: LossConfig, dt: float = schema.DT) -> torch.Tensor:
    """(B,) bool: the target future's mean acceleration over its first `changepoint_horizon`
    steps departs from the acceleration now (accel_now (B,) m/s²) by more than
    `changepoint_accel`: the target speeds up, brakes or lets go where continuing the present
    motion would not. Rows whose horizon is not fully valid are not changepoints."""
    h = min(cfg.changepoint_horizon, fut_pose.shape[1])
    mean_accel = (fut_pose[:, h - 1, 3] - speed0) / (h * dt)  # (B,)
    known = fut_valid[:, :h].min(dim=1).values > 0  # (B,)
    return known & ((mean_accel - accel_now).abs() > cfg.changepoint_accel)


def row_weights(speed0: torch.Tensor, accel_now: torch.Tensor, fut_pose: torch.Tensor,
                fut_valid: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """(B,) weight of each row in L_traj and L_ctrl: 1, plus startup_weight for start-ups, or
    plus changepoint_weight for the other changepoints."""
    startup = startup_rows(speed0, fut_pose, fut_valid, cfg)
    change = changepoint_rows(speed0, accel_now, fut_pose, fut_valid, cfg) & ~startup
    dtype = fut_pose.dtype
    return 1.0 + cfg.startup_weight * startup.to(dtype) + cfg.changepoint_weight * change.to(dtype)


def trajectory_loss(poses: torch.Tensor, fut_pose: torch.Tensor, fut_valid: torch.Tensor,
                    cfg: LossConfig) -> torch.Tensor:
    """poses (B, T_F, 4) integrated; fut_pose (B, T_F, 4) logged; fut_valid (B, T_F) 1 = present,
    or a per-step weight (valid times the row's weight). Scalar, m."""
    d2 = (poses[..., :2] - fut_pose[..., :2]).square().sum(-1)  # (B, T_F)
    dist = torch.sqrt(d2 + cfg.dist_eps**2)
    heading = wrap_angle(poses[..., 2] - fut_pose[..., 2]).abs()  # (B, T_F)
    return _masked_mean(dist + cfg.heading_weight * heading, fut_valid)


def smoothness_loss(controls: torch.Tensor, accel_now: torch.Tensor, cfg: LossConfig,
                    dt: float = schema.DT) -> torch.Tensor:
    """controls (B, T_F, 2); accel_now (B,) m/s². Scalar (see module docstring)."""
    accel = torch.cat([accel_now[:, None], controls[..., 0]], dim=1)  # (B, T_F + 1)
    jerk = torch.diff(accel, dim=1) / (dt * cfg.jerk_scale)  # (B, T_F)
    steer_rate = torch.diff(controls[..., 1], dim=1) / (dt * cfg.steer_rate_scale)  # (B, T_F - 1)
    return jerk.square().mean() + steer_rate.square().mean()


def footprint_discs(xy: torch.Tensor, heading: torch.Tensor, length: torch.Tensor,
                    n_discs: int) -> torch.Tensor:
    """Disc centres (..., n_discs, 2) of vehicles whose front bumper is at xy (..., 2) with
    `heading` (...) and `length` (...): at (m + 0.5)·length/n behind the bumper."""
    frac = (torch.arange(n_discs, dtype=xy.dtype, device=xy.device) + 0.5) / n_discs  # (n,)
    back = length[..., None] * frac  # (..., n)
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)  # (..., 2)
    return xy[..., None, :] - back[..., None] * direction[..., None, :]  # (..., n, 2)


def collision_loss(poses: torch.Tensor, length: torch.Tensor, width: torch.Tensor,
                   nbr_fut: torch.Tensor, nbr_fut_valid: torch.Tensor, nbr_size: torch.Tensor,
                   cfg: LossConfig) -> torch.Tensor:
    """poses (B, T_F, 4) predicted; length, width (B,); nbr_fut (B, K, T_F, 3) logged
    neighbour x, y, heading in the agent frame; nbr_fut_valid (B, K, T_F); nbr_size
    (B, K, 2) length, width. Scalar, m (see module docstring)."""
    n = cfg.n_discs
    b, t = poses.shape[:2]
    own = footprint_discs(poses[..., :2], poses[..., 2], length[:, None].expand(b, t), n)  # (B, T, n, 2)
    k = nbr_fut.shape[1]
    nbr_len = nbr_size[..., 0][..., None].expand(b, k, t)  # (B, K, T)
    other = footprint_discs(nbr_fut[..., :2], nbr_fut[..., 2], nbr_len, n)  # (B, K, T, n, 2)
    diff = own[:, None, :, :, None, :] - other[:, :, :, None, :, :]  # (B, K, T, n, n, 2)
    dist = torch.sqrt(diff.square().sum(-1) + 1e-6)  # (B, K, T, n, n)
    radii = 0.5 * (width[:, None, None] + nbr_size[..., 1][..., None])  # (B, K, 1) r_i + r_j
    overlap = torch.relu(radii[..., None, None] + cfg.coll_margin - dist)  # (B, K, T, n, n)
    per_step = (overlap.sum((-1, -2)) * nbr_fut_valid).sum(1)  # (B, T)
    return per_step.mean()


def logged_accel(speed0: torch.Tensor, fut_pose: torch.Tensor, dt: float = schema.DT) -> torch.Tensor:
    """SUMO's acceleration per future step (B, T_F) from the speed now (B,) and the logged
    speeds fut_pose[..., 3], clamped to the control limits."""
    speed = torch.cat([speed0[:, None], fut_pose[..., 3]], dim=1)  # (B, T_F + 1)
    return torch.clamp(torch.diff(speed, dim=1) / dt, MIN_ACCEL, MAX_ACCEL)


def control_loss(controls: torch.Tensor, target: torch.Tensor, fut_valid: torch.Tensor,
                 cfg: LossConfig) -> torch.Tensor:
    """controls, target (B, T_F, 2) accel, steer; fut_valid (B, T_F) validity or weight.
    Scalar (Huber, scaled)."""
    scale = controls.new_tensor([cfg.accel_scale, cfg.steer_scale])
    err = torch.nn.functional.huber_loss(controls / scale, target / scale, reduction="none")
    return _masked_mean(err.sum(-1), fut_valid)


def executed_step_loss(controls: torch.Tensor, target: torch.Tensor, speed0: torch.Tensor,
                       length: torch.Tensor, weight: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """controls, target (B, T_F, 2) accel, steer; speed0, length (B,); weight (B,) of each
    row's first step. Scalar: Huber of the first step's lateral-acceleration error plus
    `exec_accel` times that of its acceleration error, / accel_scale (see module docstring)."""
    lateral = speed0.clamp(min=0.0).square() / wheelbase(length)  # (B,) m/s² per unit sin(steer)
    first = clamp_controls(controls[:, 0])
    want = clamp_controls(target[:, 0])
    pred = torch.stack([first[:, 0], lateral * torch.sin(first[:, 1])], dim=-1)  # (B, 2)
    goal = torch.stack([want[:, 0], lateral * torch.sin(want[:, 1])], dim=-1)
    err = torch.nn.functional.huber_loss(pred / cfg.accel_scale, goal / cfg.accel_scale, reduction="none")
    return _masked_mean(cfg.exec_accel * err[:, 0] + err[:, 1], weight)


def low_level_loss(controls: torch.Tensor, batch: dict[str, torch.Tensor], cfg: LossConfig) -> LossTerms:
    """L_low of predicted controls (B, T_F, 2) on a batch of `dataset.make_batch` tensors."""
    speed0, length = rollout_inputs(batch["agent_hist"], batch["agent_attr"])
    poses = rollout(controls, speed0, length)  # (B, T_F, 4)
    accel_now = batch["agent_hist"][:, -1, ACCEL_INDEX]
    weight = batch["fut_valid"]
    if cfg.startup_weight or cfg.changepoint_weight:
        weight = weight * row_weights(speed0, accel_now, batch["fut_pose"], batch["fut_valid"], cfg)[:, None]
    traj = trajectory_loss(poses, batch["fut_pose"], weight, cfg)
    smooth = smoothness_loss(controls, accel_now, cfg)
    coll = collision_loss(poses, length, batch["agent_attr"][:, WIDTH_INDEX], batch["nbr_fut"],
                          batch["nbr_fut_valid"], batch["nbr_size"], cfg)
    target = torch.stack([logged_accel(speed0, batch["fut_pose"]), batch["fut_controls"][..., 1]], dim=-1)
    ctrl = control_loss(controls, target, weight, cfg)
    exec_ = executed_step_loss(controls, target, speed0, length, weight[:, 0] * batch["expert_label"], cfg)
    total = (traj + cfg.smooth_weight * smooth + cfg.coll_weight * coll + cfg.control_weight * ctrl
             + cfg.exec_weight * exec_)
    return LossTerms(total, traj, smooth, coll, ctrl, exec_)


def displacement_errors(xy: torch.Tensor, fut_pose: torch.Tensor, fut_valid: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-row ADE and FDE (m) of positions xy (B, T_F, 2) against fut_pose (B, T_F, 4),
    and the mask (B,) of rows whose future is fully valid (only those count)."""
    dist = torch.linalg.vector_norm(xy - fut_pose[..., :2], dim=-1)  # (B, T_F)
    full = fut_valid.min(dim=1).values > 0  # (B,)
    return dist.mean(1), dist[:, -1], full
