"""Reference predictors that need no model: copy & paste, projection, constant velocity.

Each takes a :class:`Frame` (and the frame builder's settings, for the map patch) and
returns a :class:`Prediction` (current ego frame, see ``runtime/predictions.py``); ``t`` is
the frame's time, ``T_h`` the TRUE ego pose at ``t + h`` (``frame.gt.ego_future``), which
the references use by definition.

- ``copy-paste``: the 0 s instances reused at every future time as the ego sees them, i.e.
  at the same place relative to the ego: carried along by ``T_h``. No motion, no plan.
- ``projection``: the 0 s instances held still in the world while the ego moves (the paper's
  projection): the same current-frame coordinates, map elements cut to the ego's map
  patch at ``t + h``. Equal to copy & paste when the ego stands still. No motion, no plan.
- ``const-vel``: projection plus each agent's own velocity (GIA before learning), the
  constant-velocity motion of every agent (one mode) and a constant-velocity ego plan
  (the ``selected`` candidate).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from sparseworld.runtime.errors import FrameError
from sparseworld.runtime.frames import AgentSet, Frame, FrameConfig, MapSet, stack_sets
from sparseworld.runtime.geometry import to_local, to_parent, transform_anchors
from sparseworld.runtime.polylines import clip_polylines, resample_pieces
from sparseworld.runtime.predictions import MotionForecast, Prediction, decode_boxes, plan_from
from sparseworld.runtime.spec import AGENT_ANCHOR_FIELDS, FORECAST_STEPS, KEYFRAME_DT, MOTION_STEPS, PLAN_STEPS

Predictor = Callable[[Frame], Prediction]

_XY = [AGENT_ANCHOR_FIELDS.index("x"), AGENT_ANCHOR_FIELDS.index("y")]
_PATCH_TOLERANCE = 1e-3  # m: a polyline this close to the patch edge counts as inside (float32 ends)


def copy_paste(frame: Frame, cfg: FrameConfig = FrameConfig()) -> Prediction:
    poses = _future_poses(frame)
    agents = [_moved_agents(frame.agents, lambda anchors, h: transform_anchors(anchors, poses[h]), h)
              for h in range(FORECAST_STEPS)]
    maps = [_moved_map(frame.map, poses[h]) for h in range(FORECAST_STEPS)]
    return Prediction(frame.agents, stack_sets(agents), frame.map, stack_sets(maps))


def projection(frame: Frame, cfg: FrameConfig = FrameConfig()) -> Prediction:
    return Prediction(frame.agents, stack_sets([frame.agents] * FORECAST_STEPS), frame.map,
                      _projected_map(frame, cfg))


def constant_velocity(frame: Frame, cfg: FrameConfig = FrameConfig()) -> Prediction:
    def advance(anchors: np.ndarray, h: int) -> np.ndarray:
        out = anchors.astype(np.float64)
        out[:, _XY] += decode_boxes(anchors).velocity * KEYFRAME_DT * (h + 1)
        return out

    agents = [_moved_agents(frame.agents, advance, h) for h in range(FORECAST_STEPS)]
    box = decode_boxes(frame.agents.anchors)
    t_motion = KEYFRAME_DT * np.arange(1, MOTION_STEPS + 1)
    trajs = box.center[:, None, None] + box.velocity[:, None, None] * t_motion[None, None, :, None]  # [S, 1, 12, 2]
    trajs[~frame.agents.mask] = 0.0
    motion = MotionForecast(trajs.astype(np.float32), frame.agents.mask[:, None].astype(np.float32))
    t_plan = KEYFRAME_DT * np.arange(1, PLAN_STEPS + 1)
    plan = plan_from(selected=frame.ego.velocity[None] * t_plan[:, None])
    return Prediction(frame.agents, stack_sets(agents), frame.map, _projected_map(frame, cfg), motion, plan)


REFERENCES: dict[str, Callable[[Frame, FrameConfig], Prediction]] = {
    "copy-paste": copy_paste, "projection": projection, "const-vel": constant_velocity}


# --------------------------------------------------------------------------------------


def _future_poses(frame: Frame) -> np.ndarray:
    """True ego poses ``[H, 3]`` at the forecast horizons, in the current ego frame."""
    if frame.gt is None:
        raise FrameError("gt", f"scene {frame.scene_id} step {frame.step}: the reference predictors use the true "
                               "ego future; build the frame with FrameConfig(ground_truth=True)")
    return frame.gt.ego_future[:FORECAST_STEPS]


def _moved_agents(a: AgentSet, move: Callable[[np.ndarray, int], np.ndarray], h: int) -> AgentSet:
    anchors = a.anchors.copy()
    anchors[a.mask] = move(a.anchors[a.mask], h)
    return AgentSet(anchors, a.cls, a.track_id, a.score, a.mask, a.dropped)


def _moved_map(m: MapSet, pose: np.ndarray) -> MapSet:
    points = m.points.copy()
    points[m.mask] = to_parent(m.points[m.mask], pose)
    return MapSet(points, m.cls, m.score, m.mask, m.dropped)


def _projected_map(frame: Frame, cfg: FrameConfig) -> MapSet:
    poses = _future_poses(frame)
    return stack_sets([_map_in_patch(frame.map, poses[h], cfg.map_range) for h in range(FORECAST_STEPS)])


def _map_in_patch(m: MapSet, pose: np.ndarray, bounds: tuple[float, float, float, float]) -> MapSet:
    """Map elements (current frame) as the ego at ``pose`` would see them: those leaving its
    patch cut to it and resampled (several pieces if they leave and re-enter), the rest as they are."""
    slots = np.flatnonzero(m.mask)
    n = m.points.shape[1]
    local = to_local(m.points[slots], pose)  # [K, n, 2]
    x_min, x_max, y_min, y_max = bounds
    tol = _PATCH_TOLERANCE
    inside = ((local[..., 0] >= x_min - tol) & (local[..., 0] <= x_max + tol)
              & (local[..., 1] >= y_min - tol) & (local[..., 1] <= y_max + tol)).all(axis=1)
    cut = np.flatnonzero(~inside)
    start, end, piece, source = clip_polylines(local[cut].reshape(-1, 2), np.arange(len(cut) + 1) * n, bounds)
    pieces, length = resample_pieces(start, end, piece, n)
    keep = length > 0
    src = np.concatenate([slots[inside], slots[cut][source[keep]]])
    pts = np.concatenate([m.points[slots[inside]], to_parent(pieces[keep], pose).astype(np.float32)])
    order = np.argsort(src, kind="stable")[:len(m.mask)]  # slot order = score order; pieces follow their element
    k = len(order)
    points = np.zeros_like(m.points)
    cls, score, mask = np.zeros_like(m.cls), np.zeros_like(m.score), np.zeros_like(m.mask)
    points[:k], cls[:k], score[:k], mask[:k] = pts[order], m.cls[src[order]], m.score[src[order]], True
    return MapSet(points, cls, score, mask, m.dropped + len(src) - k)
