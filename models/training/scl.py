"""The Safety-Critical Loss, differentiable in torch (the training twin of ``runtime/safety.py``).

SAV (the safety adjustment vector) of a plan step t, for the ego box at the plan's point
tau_t and the agent boxes k of that step (``runtime/safety.py`` computes the same with
numpy + python-fcl for Adaptive Trajectory Selection; ``tests/test_scl.py`` checks that
both agree to 1e-4):

- ego heading psi_t as the box-collision protocol's (``runtime.safety.plan_headings``,
  SparseDrive's get_yaw): atan2 of the central difference tau_{t+1} - tau_{t-1} (tau_0 = the
  origin; a backward difference at the last step), 0 along a plan whose last point lies within
  ``STATIONARY_PLAN`` of its first;
  ego box centre = tau_t + center_offset * (cos psi_t, sin psi_t), size (length, width);
- d_k = signed distance of the two rectangles: the distance between their closest points
  when disjoint, minus the penetration depth (minimum translation distance) when they
  overlap; n_k = the unit vector from the agent towards the ego (closest points when
  disjoint, the minimum-translation direction that pushes the ego out when overlapping);
- v_t = sum over the agents with d_k < theta of (theta - d_k) n_k;
- L_scl = sum_t ||v_t|| / #{t : ||v_t|| > 0}, zero when no step needs adjusting.

Everything is batched over leading dimensions and differentiable with respect to the
ego trajectory (positions and, through the headings, their differences where these are at
least ``MIN_HEADING_STEP`` long: a shorter one's direction is a constant of the loss).
"""
from __future__ import annotations

import torch

from sparseworld.runtime.safety import MIN_HEADING_STEP, STATIONARY_PLAN  # the twins share the heading rules
from sparseworld.runtime.spec import ANCHOR_COS, ANCHOR_LOG_SIZE, ANCHOR_SIN, ANCHOR_VXY, ANCHOR_XY
from sparseworld.runtime.safety import THETA as DEFAULT_THETA  # m: the safety margin

_EPS = 1e-12
_PRUNE_SLACK = 1e-3  # m: rounding room of the pruning bound in near_agents


def trajectory_headings(traj: torch.Tensor, start: torch.Tensor | None = None,
                        start_yaw: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Headings ``[..., P]`` of a trajectory ``[..., P, 2]``: the direction from the previous point
    (``start [..., 2]``, default the origin, before the first); a step shorter than
    ``MIN_HEADING_STEP`` keeps the previous heading (``start_yaw`` before the first move)."""
    prev_pt = torch.zeros_like(traj[..., 0, :]) if start is None else start.to(traj.dtype).expand_as(traj[..., 0, :])
    prev_yaw = torch.as_tensor(start_yaw, dtype=traj.dtype).expand_as(traj[..., 0, 0])
    out = []
    for t in range(traj.shape[-2]):
        step = traj[..., t, :] - prev_pt
        length = torch.sqrt((step * step).sum(-1) + _EPS)
        moving = length >= MIN_HEADING_STEP
        # atan2 of a safe vector where the step is too short (its value is discarded there)
        safe = torch.where(moving[..., None], step, torch.ones_like(step))
        prev_yaw = torch.where(moving, torch.atan2(safe[..., 1], safe[..., 0]), prev_yaw)
        out.append(prev_yaw)
        prev_pt = traj[..., t, :]
    return torch.stack(out, -1)


def plan_headings(traj: torch.Tensor) -> torch.Tensor:
    """The ego's headings ``[..., P]`` along plans ``[..., P, 2]`` (``runtime.safety.plan_headings``)."""
    path = torch.cat([torch.zeros_like(traj[..., :1, :]), traj], -2)  # [..., P + 1, 2]
    d = torch.cat([path[..., 2:, :] - path[..., :-2, :], path[..., -1:, :] - path[..., -2:-1, :]], -2)
    steady = (d * d).sum(-1, keepdim=True) >= MIN_HEADING_STEP ** 2  # atan2's gradient grows as 1 / |d|
    d = torch.where(steady, d, d.detach())
    yaw = torch.atan2(d[..., 1], d[..., 0])
    still = (traj[..., -1, :] - traj[..., 0, :]).norm(dim=-1) < STATIONARY_PLAN
    return torch.where(still[..., None], torch.zeros_like(yaw), yaw)


def box_corners(center: torch.Tensor, yaw: torch.Tensor, length: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Corners ``[..., 4, 2]`` (counter-clockwise) of boxes ``center [..., 2]``, ``yaw [...]``."""
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]  # [..., 1]
    u = center.new_tensor([1.0, -1.0, -1.0, 1.0]) * (length[..., None] / 2)  # [..., 4] along the heading
    v = center.new_tensor([1.0, 1.0, -1.0, -1.0]) * (width[..., None] / 2)  # [..., 4] across
    return torch.stack([center[..., None, 0] + c * u - s * v, center[..., None, 1] + s * u + c * v], -1)


def _closest_on_segments(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Closest points on segments ``a -> b [..., 1, E, 2]`` to points ``p [..., V, 1, 2]``: ``[..., V, E, 2]``."""
    ab = b - a
    t = ((p - a) * ab).sum(-1) / ((ab * ab).sum(-1) + _EPS)
    return a + t.clamp(0.0, 1.0)[..., None] * ab


def signed_distance(ego: torch.Tensor, agent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance ``[...]`` and unit direction ``[..., 2]`` (agent -> ego) of rectangles given as
    corners ``[..., 4, 2]`` (counter-clockwise). Negative distance: penetration depth."""
    # --- disjoint: the closest pair among vertex-edge pairs of both polygons
    ego_edges = (ego[..., None, :, :], torch.roll(ego, -1, dims=-2)[..., None, :, :])  # [..., 1, 4, 2] each
    agent_edges = (agent[..., None, :, :], torch.roll(agent, -1, dims=-2)[..., None, :, :])
    q_agent = _closest_on_segments(ego[..., :, None, :], *agent_edges)  # [..., 4 ego vertices, 4 agent edges, 2]
    q_ego = _closest_on_segments(agent[..., :, None, :], *ego_edges)  # [..., 4 agent vertices, 4 ego edges, 2]
    vec = torch.cat([(ego[..., :, None, :] - q_agent).flatten(-3, -2),
                     (q_ego - agent[..., :, None, :]).flatten(-3, -2)], -2)  # [..., 32, 2] agent point -> ego point
    dist = torch.sqrt((vec * vec).sum(-1) + _EPS)  # [..., 32]
    best = dist.argmin(-1, keepdim=True)
    d_out = torch.gather(dist, -1, best)[..., 0]
    v_out = torch.gather(vec, -2, best[..., None].expand(*best.shape, 2))[..., 0, :]
    n_out = v_out / d_out[..., None]
    # --- overlapping: separating-axis test over the 4 edge normals; the smallest overlap is the MTV
    def axes(corners):
        e = corners[..., 1:3, :] - corners[..., 0:2, :]  # two adjacent edges [..., 2, 2]
        e = e / torch.sqrt((e * e).sum(-1, keepdim=True) + _EPS)
        return torch.stack([-e[..., 1], e[..., 0]], -1)  # their normals

    ax = torch.cat([axes(ego), axes(agent)], -2)  # [..., 4 axes, 2]
    pe = torch.einsum("...vd,...ad->...av", ego, ax)  # [..., 4 axes, 4 vertices]
    pa = torch.einsum("...vd,...ad->...av", agent, ax)
    push_plus = pa.amax(-1) - pe.amin(-1)  # move the ego along +axis by this much to separate
    push_minus = pe.amax(-1) - pa.amin(-1)  # ... or along -axis by this much
    overlap = torch.minimum(push_plus, push_minus)  # [..., 4]
    inside = (overlap > 0).all(-1)
    depth, which = overlap.min(-1)
    sign = torch.where(push_plus <= push_minus, 1.0, -1.0).to(ego.dtype)  # [..., 4]
    mtv_dir = torch.gather(ax * sign[..., None], -2, which[..., None, None].expand(*which.shape, 1, 2))[..., 0, :]
    d = torch.where(inside, -depth, d_out)
    n = torch.where(inside[..., None], mtv_dir, n_out)
    return d, n


def sav_vectors(ego_xy: torch.Tensor, ego_size, center_offset, agent_boxes: torch.Tensor,
                agent_mask: torch.Tensor, theta: float = DEFAULT_THETA) -> torch.Tensor:
    """Safety adjustment vectors ``[..., P, 2]`` of ego trajectories ``ego_xy [..., P, 2]``.

    ``ego_size``: (length, width), a pair or a tensor ``[..., 2]`` (per trajectory);
    ``center_offset``: metres from the reference point to the box centre, scalar or ``[...]``;
    ``agent_boxes [..., P, K, 5]`` as (x, y, yaw, length, width) per plan step; ``agent_mask [..., P, K]``.
    """
    lead = ego_xy.shape[:-2]
    size = torch.as_tensor(ego_size, dtype=ego_xy.dtype).expand(*lead, 2)
    offset = torch.as_tensor(center_offset, dtype=ego_xy.dtype).expand(lead)
    yaw = plan_headings(ego_xy)  # [..., P]
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    centre = ego_xy + offset[..., None, None] * heading  # [..., P, 2]
    agent_boxes, agent_mask = near_agents(centre, size, agent_boxes, agent_mask, theta)
    ego = box_corners(centre, yaw, size[..., None, 0].expand_as(yaw), size[..., None, 1].expand_as(yaw))
    k = agent_boxes.shape[-2]
    ego = ego[..., None, :, :].expand(*ego.shape[:-2], k, 4, 2)  # [..., P, K, 4, 2]
    agent = box_corners(agent_boxes[..., 0:2], agent_boxes[..., 2], agent_boxes[..., 3], agent_boxes[..., 4])
    d, n = signed_distance(ego, agent.to(ego.dtype))  # [..., P, K], [..., P, K, 2]
    active = agent_mask & (d < theta)
    push = torch.where(active, theta - d, torch.zeros_like(d))
    return (push[..., None] * n).sum(-2)


def near_agents(centre: torch.Tensor, ego_size: torch.Tensor, agent_boxes: torch.Tensor, agent_mask: torch.Tensor,
                theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The agents that may come within ``theta`` of the ego at some step: boxes ``[..., P, N, 5]`` and
    mask ``[..., P, N]`` (N <= K, the same N for every trajectory). An agent is left out only where
    at every step its centre is farther from the ego box's than ``theta`` plus both boxes'
    circumradii, so its push is zero there: the SAVs and their gradients are unchanged.
    ``centre [..., P, 2]``: the ego box centres; ``ego_size [..., 2]``."""
    agent_mask = agent_mask.expand(agent_boxes.shape[:-1])
    with torch.no_grad():
        reach = 0.5 * torch.linalg.vector_norm(ego_size, dim=-1)[..., None, None] + theta + _PRUNE_SLACK
        agent_reach = 0.5 * torch.linalg.vector_norm(agent_boxes[..., 3:5], dim=-1)  # [..., P, K]
        gap = torch.linalg.vector_norm(agent_boxes[..., 0:2] - centre[..., None, :], dim=-1)  # [..., P, K]
        near = (agent_mask & (gap < reach + agent_reach)).any(-2)  # [..., K]
        n = max(int(near.sum(-1).max()), 1)
        order = torch.sort((~near).to(torch.uint8), dim=-1, stable=True).indices[..., :n]  # the near ones first
        keep = torch.gather(near, -1, order)  # [..., N]
    p = agent_boxes.shape[-3]
    index = order[..., None, :].expand(*order.shape[:-1], p, n)  # [..., P, N]
    boxes = torch.gather(agent_boxes, -2, index[..., None].expand(*index.shape, agent_boxes.shape[-1]))
    return boxes, torch.gather(agent_mask, -1, index) & keep[..., None, :]


def safety_critical_loss(vectors: torch.Tensor) -> torch.Tensor:
    """L_scl ``[...]`` of SAVs ``[..., P, 2]``: sum of the norms over the steps that need adjusting,
    divided by their number (0 where none does)."""
    sq = (vectors * vectors).sum(-1)
    nonzero = sq > 0
    norm = torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq))), torch.zeros_like(sq))
    return norm.sum(-1) / nonzero.sum(-1).clamp_min(1).to(norm.dtype)


# --------------------------------------------------------------------------------------
# the agent boxes the loss is computed against during training


def forecast_boxes(current_anchor: torch.Tensor, forecast_anchor: torch.Tensor, plan_steps: int,
                   dt: float) -> torch.Tensor:
    """Agent boxes ``[B, P, A, 5]`` (x, y, yaw, length, width; current ego frame) from the world model.

    Plan step t (1-based) uses the forecast of rollout step t (``forecast_anchor [B, f, A, 11]``,
    carried into the current ego frame) while t <= f, and beyond it the last forecast advanced
    by its own velocity. ``current_anchor [B, A, 11]`` gives the box sizes (the current frame's).
    """
    f = forecast_anchor.shape[1]
    size = torch.exp(current_anchor[..., ANCHOR_LOG_SIZE][..., :2])  # [B, A, 2] length, width
    steps = []
    for t in range(1, plan_steps + 1):
        a = forecast_anchor[:, min(t, f) - 1]  # [B, A, 11]
        xy = a[..., ANCHOR_XY] + a[..., ANCHOR_VXY] * (max(t - f, 0) * dt)
        yaw = torch.atan2(a[..., ANCHOR_SIN], a[..., ANCHOR_COS])
        steps.append(torch.cat([xy, yaw[..., None], size], -1))
    return torch.stack(steps, 1)


def motion_boxes(motion: torch.Tensor, motion_score: torch.Tensor, anchor: torch.Tensor,
                 plan_steps: int) -> torch.Tensor:
    """Agent boxes ``[B, P, A, 5]`` along each agent's best motion mode (as ``runtime.selection.forecast_boxes``):
    ``motion [B, A, K, T, 2]``, ``motion_score [B, A, K]``, ``anchor [B, A, 11]``; heading along the motion."""
    best = motion_score.argmax(-1)  # [B, A]
    pick = best[..., None, None, None].expand(*best.shape, 1, *motion.shape[-2:])
    path = torch.gather(motion, 2, pick)[:, :, 0, :plan_steps]  # [B, A, P, 2]
    heading = torch.atan2(anchor[..., ANCHOR_SIN], anchor[..., ANCHOR_COS])
    yaw = trajectory_headings(path, anchor[..., ANCHOR_XY], heading)  # [B, A, P]
    size = torch.exp(anchor[..., None, ANCHOR_LOG_SIZE][..., :2]).expand(*path.shape[:-1], 2)  # [B, A, P, 2]
    return torch.cat([path, yaw[..., None], size], -1).transpose(1, 2)


def mode_costs(trajs: torch.Tensor, ego_size: torch.Tensor, center_offset: torch.Tensor,
               forecasts: tuple[torch.Tensor, ...], agent_mask: torch.Tensor,
               theta: float = DEFAULT_THETA) -> torch.Tensor:
    """L_scl ``[B, K]`` of every mode of plans ``trajs [B, K, P, 2]``, the worse over the obstacle
    ``forecasts`` (each ``[B, P, A, 5]``, detached here; ``agent_mask [B, P, A]``); ``ego_size [B, 2]``,
    ``center_offset [B]``."""
    k = trajs.shape[1]
    mask = agent_mask[:, None].expand(-1, k, -1, -1)
    return torch.stack([
        safety_critical_loss(sav_vectors(trajs, ego_size[:, None], center_offset[:, None],
                                         boxes.detach()[:, None].expand(-1, k, -1, -1, -1), mask, theta))
        for boxes in forecasts]).amax(0)
