"""The training losses of the three stages (torch, batched, masked).

- Motion (SparseDrive): winner-take-all over the K modes. The best mode of an agent is the
  one with the smallest mean displacement over the valid future steps; L1 on that mode's
  trajectory and cross-entropy of the mode probabilities towards it.
- Planning: the same over the plan modes of the ground-truth command only, plus L1 on the
  predicted ego status. Options of the planning refiner (stage 3; off by default): L1 on the
  mode it selects (the plan inference uses, ``plan_selected_reg``), and a classification
  target that is, by the share ``plan_distill``, the baseline head's mode probabilities
  instead of the best mode (distillation). With them its refined plan collided more on
  nuScenes than without (checkpoints/README.md, run28 against run32). A third term, on by
  default, ``plan_safety_cls`` (``loop.refiner_losses``), teaches the mode scores the safety cost:
  the expected SCL of the command's modes under their probabilities (the SCL itself only
  moves the selected mode's trajectory, never which mode is selected).
- Forecasting (world model): agents supervised by track identity, map elements by matched
  polylines (targets aligned to the slots by ``data.frame_record``): focal loss on the
  confidence of every occupied slot, weighted L1 on the matched anchors, the Chamfer
  distance to the matched polylines (the distance the map AP thresholds; independent of the
  point order and spacing). A forecast's confidence target is its quality: the share of
  the AP's distance thresholds it meets (agents: centre distance, ``forecast_quality``; map
  elements: Chamfer distance, in ``map_forecast_loss``), 0 where the instance is no longer
  perceived (quality focal loss), since the AP ranks forecasts by confidence: a sure but
  misplaced forecast costs as much as a miss.

All positions are compared in the current ego frame (predictions of the predicted ego
frames are carried back with the rollout's own ego poses, as the runtime does).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sparseworld.evaluation.detection import DIST_THRESHOLDS
from sparseworld.evaluation.mapping import CHAMFER_THRESHOLDS
from sparseworld.runtime.spec import AGENT_CLASSES, ANCHOR_COS, ANCHOR_SIN, ANCHOR_SIN_COS, ANCHOR_VXY, ANCHOR_XY

from ..gia import with_fields

_P_EPS = 1e-6
PEDESTRIAN = AGENT_CLASSES.index("PEDESTRIAN")

# L1 weights of the 11 anchor fields [x, y, z, log l, log w, log h, sin, cos, vx, vy, vz]
ANCHOR_WEIGHTS = (1.0, 1.0, 0.2, 0.5, 0.5, 0.2, 0.5, 0.5, 0.5, 0.5, 0.0)


@dataclass(frozen=True)
class LossWeights:
    motion_reg: float = 1.0
    motion_cls: float = 0.5
    plan_reg: float = 1.0
    plan_cls: float = 0.5
    plan_selected_reg: float = 0.0  # stage 3: L1 on the planning refiner's selected mode
    plan_distill: float = 0.0  # stage 3: share of the baseline head's scores in the classification target
    plan_status: float = 0.5
    agent_reg: float = 1.0
    agent_cls: float = 2.0
    map_reg: float = 1.0
    map_cls: float = 2.0
    future_plan_reg: float = 0.5
    future_plan_cls: float = 0.25
    scl: float = 0.3
    plan_safety_cls: float = 5.0  # stage 3: the planning refiner's expected SCL over its command's modes
    motion_pedestrian: float = 1.0  # weight of a pedestrian's rows in the motion losses (others 1)


# weights whose default is on but that training records written before them lack: those runs
# trained with these values (the term off)
OFF_IN_OLDER_RECORDS = {"plan_safety_cls": 0.0}


def _mean(total: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """``total / count``, 0 where nothing counts (a weighted count may be below 1)."""
    return total / torch.where(count > 0, count, 1).to(total.dtype)


def winner_take_all(trajs: torch.Tensor, probs: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                    row_weight: torch.Tensor | None = None):
    """L1 of the best mode and cross-entropy towards it.

    ``trajs [..., K, T, 2]``, ``probs [..., K]``, ``target [..., T, 2]``, ``mask [..., T]``;
    ``row_weight [...]`` weighs each row in both means (default 1). Rows without a valid step
    are left out. Returns (reg, cls, best [...]).
    """
    m = mask.to(trajs.dtype)
    steps = m.sum(-1)  # [...]
    disp = torch.linalg.vector_norm(trajs - target[..., None, :, :], dim=-1)  # [..., K, T]
    ade = (disp * m[..., None, :]).sum(-1) / steps[..., None].clamp_min(1)  # [..., K]
    best = ade.detach().argmin(-1)  # [...]
    pick = best[..., None, None, None].expand(*best.shape, 1, *trajs.shape[-2:])
    best_traj = torch.gather(trajs, -3, pick)[..., 0, :, :]  # [..., T, 2]
    rows = (steps > 0).to(trajs.dtype)
    if row_weight is not None:
        m, rows = m * row_weight[..., None], rows * row_weight
    reg = trajectory_l1(best_traj, target, m)
    p_best = torch.gather(probs, -1, best[..., None])[..., 0]
    cls = _mean((-torch.log(p_best.clamp_min(_P_EPS)) * rows).sum(), rows.sum())
    return reg, cls, best


def motion_loss(motion, motion_score, future, future_mask, agent_mask, agent_class=None, pedestrian: float = 1.0):
    """Agent motion ``[B, A, K, T, 2]`` against the recorded futures ``[B, A, T, 2]`` (masks ``[B, A, T]``);
    with ``agent_class [B, A]``, a pedestrian's rows weigh ``pedestrian``."""
    mask = future_mask & agent_mask[..., None]
    weight = None if agent_class is None else torch.where(agent_class == PEDESTRIAN, pedestrian, 1.0).to(motion.dtype)
    reg, cls, _ = winner_take_all(motion, motion_score, future, mask, weight)
    return reg, cls


def command_plans(plan: torch.Tensor, score: torch.Tensor, command: torch.Tensor):
    """The modes of the given command: ``[B, Kp, P, 2]``, ``[B, Kp]``."""
    b = torch.arange(plan.shape[0])
    return plan[b, command], score[b, command]


def plan_loss(plan, plan_score, command, ego_future, ego_future_mask, teacher=None, share: float = 0.0):
    """Plans ``[B, C, Kp, P, 2]``: winner-take-all over the modes of the ground-truth command.

    ``teacher [B, C, Kp]`` (the baseline head's scores, for the planning refiner): the
    classification target is ``share`` of the teacher's probabilities of the command's modes
    plus ``1 - share`` of the best mode (cross-entropy to that mixture).
    """
    trajs, probs = command_plans(plan, plan_score, command)
    reg, cls, _ = winner_take_all(trajs, probs, ego_future, ego_future_mask)
    if teacher is not None and share > 0:
        _, target = command_plans(plan, teacher.detach(), command)
        rows = ego_future_mask.any(-1).to(probs.dtype)
        soft = -(target * torch.log(probs.clamp_min(_P_EPS))).sum(-1)  # [B]
        cls = (1 - share) * cls + share * _mean((soft * rows).sum(), rows.sum())
    return reg, cls


def selected_mode(probs: torch.Tensor) -> torch.Tensor:
    """The mode inference selects ``[B]`` from the command's mode probabilities ``[B, Kp]``: the most likely."""
    return probs.detach().argmax(-1)


def selected_plan(plan: torch.Tensor, plan_score: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
    """The plan inference uses ``[B, P, 2]``: the selected mode of the given command."""
    trajs, probs = command_plans(plan, plan_score, command)
    return trajs[torch.arange(trajs.shape[0]), selected_mode(probs)]


def trajectory_l1(traj: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L1 of trajectories ``[..., T, 2]`` against ``target``, the mean over the valid steps
    ``mask [..., T]`` (boolean, or a weight per step)."""
    m = mask.to(traj.dtype)
    return _mean(((traj - target).abs().sum(-1) * m).sum(), m.sum())


def status_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 of the predicted ego status ``[B, 3]`` (vx, vy, yaw rate)."""
    return (pred - target).abs().sum(-1).mean()


def focal_loss(prob: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Sigmoid focal loss computed from probabilities, mean over ``mask``. ``target`` in [0, 1]:
    a soft target is the quality focal loss (GFL: binary cross-entropy times ``|target - prob|
    ** gamma``); for 0 / 1 targets that is the focal loss with alpha 0.5, doubled."""
    p = prob.clamp(_P_EPS, 1 - _P_EPS)
    t = target.to(p.dtype)
    loss = -(t * torch.log(p) + (1 - t) * torch.log1p(-p)) * (t - p).abs() ** gamma
    m = mask.to(p.dtype)
    return _mean((loss * m).sum(), m.sum())


def thresholds_met(dist: torch.Tensor, found: torch.Tensor, thresholds: tuple[float, ...]) -> torch.Tensor:
    """The share of ``thresholds`` the distances ``dist [...]`` fall below where ``found``, else 0;
    no gradient."""
    met = torch.stack([dist.detach() < th for th in thresholds], -1).to(dist.dtype).mean(-1)
    return met * found.to(dist.dtype)


def forecast_quality(centre: torch.Tensor, target: torch.Tensor, found: torch.Tensor) -> torch.Tensor:
    """The confidence target of forecast agents ``[B, A]``: for an agent still perceived, the
    share of the agent mAP's centre-distance thresholds its forecast centre meets (what the
    score must rank for the AP), else 0; no gradient."""
    return thresholds_met(torch.sqrt(((centre - target) ** 2).sum(-1)), found, DIST_THRESHOLDS)


def agent_forecast_loss(anchor, score, target, found, valid):
    """Forecast agents ``[B, A, 11]`` (current ego frame) and confidences ``[B, A]`` of one horizon."""
    w = anchor.new_tensor(ANCHOR_WEIGHTS)
    pos = found & valid
    reg = _mean(((anchor - target).abs() * w).sum(-1)[pos].sum(), pos.sum())
    cls = focal_loss(score, forecast_quality(anchor[..., ANCHOR_XY], target[..., ANCHOR_XY], pos), valid)
    return reg, cls


def chamfer(points: torch.Tensor, target: torch.Tensor, scored: torch.Tensor | None = None) -> torch.Tensor:
    """Chamfer distance ``[...]`` of point sets ``[..., Q, 2]``: the mean of both directed mean
    nearest-point distances (the distance the map AP thresholds). ``scored [..., Q]``: the
    predicted points inside the region the target was cut to (the evaluation crops the
    prediction there too); the others do not count towards the prediction's direction
    (all count where none is inside)."""
    d = torch.sqrt(((points[..., :, None, :] - target[..., None, :, :]) ** 2).sum(-1) + 1e-12)  # [..., Q, Q]
    to_target = d.min(-1).values  # [..., Q]
    if scored is None:
        forward = to_target.mean(-1)
    else:
        w = scored.to(d.dtype)
        n = w.sum(-1)
        forward = torch.where(n > 0, (to_target * w).sum(-1) / n.clamp_min(1), to_target.mean(-1))
    return 0.5 * (forward + d.min(-2).values.mean(-1))


def map_forecast_loss(points, score, target, found, valid, bounds, pose):
    """Forecast polylines ``[B, M, Q, 2]`` (current ego frame) and confidences ``[B, M]`` of one horizon:
    Chamfer distance to the matched polyline (the prediction's points outside the map patch
    ``bounds`` at the true ego pose ``pose [B, 3]`` left out, as the evaluation crops them),
    quality focal loss on the confidence towards the share of the map AP's Chamfer thresholds
    that distance meets."""
    pos = found & valid
    local = local_points(points, pose)
    x_min, x_max, y_min, y_max = bounds
    scored = (local[..., 0] >= x_min) & (local[..., 0] <= x_max) & (local[..., 1] >= y_min) & (local[..., 1] <= y_max)
    dist = chamfer(points, target, scored)  # [B, M]
    reg = _mean(dist[pos].sum(), pos.sum())
    cls = focal_loss(score, thresholds_met(dist, pos, CHAMFER_THRESHOLDS), valid)
    return reg, cls


# --------------------------------------------------------------------------------------
# frames (torch twins of runtime.geometry for batched poses; poses carry no gradient)


def _rot(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def carry_anchors(anchor: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Anchors ``[B, A, 11]`` of the frame of ``pose [B, 3]`` expressed in its parent frame."""
    c, s = torch.cos(pose[:, None, 2]), torch.sin(pose[:, None, 2])  # [B, 1]
    a_sin, a_cos = anchor[..., ANCHOR_SIN], anchor[..., ANCHOR_COS]
    yaw = torch.stack([s * a_cos + c * a_sin, c * a_cos - s * a_sin], -1)  # sin, cos of (yaw + pose yaw)
    return with_fields(anchor, (ANCHOR_XY, _rot(anchor[..., ANCHOR_XY], c, s) + pose[:, None, 0:2]),
                       (ANCHOR_SIN_COS, yaw), (ANCHOR_VXY, _rot(anchor[..., ANCHOR_VXY], c, s)))


def carry_points(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Points ``[B, ..., 2]`` of the frame of ``pose [B, 3]`` expressed in its parent frame."""
    shape = (pose.shape[0],) + (1,) * (points.dim() - 2)
    c, s = torch.cos(pose[:, 2]).reshape(shape), torch.sin(pose[:, 2]).reshape(shape)
    return _rot(points, c, s) + pose[:, 0:2].reshape(*shape, 2)


def local_points(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Points ``[B, ..., 2]`` of the parent frame expressed in the frame of ``pose [B, 3]``."""
    shape = (pose.shape[0],) + (1,) * (points.dim() - 2)
    c, s = torch.cos(pose[:, 2]).reshape(shape), torch.sin(pose[:, 2]).reshape(shape)
    return _rot(points - pose[:, 0:2].reshape(*shape, 2), c, -s)
