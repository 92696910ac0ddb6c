"""Reference predictors that need no model: copy & paste, projection, constant velocity.

Each takes a :class:`Frame` and returns a :class:`Prediction` (current ego frame, see
``runtime/predictions.py``); ``t`` is the frame's time, ``T_h`` the TRUE ego pose at ``t + h``
(``frame.gt.ego_future``), which the references use by definition.

- ``copy-paste``: the 0 s instances reused at every future time as the ego sees them, i.e.
  at the same place relative to the ego: carried along by ``T_h``. No motion, no plan.
- ``projection``: the 0 s instances held still in the world while the ego moves (the paper's
  projection): the same current-frame coordinates (the evaluation crops every method's
  map to the true ego's patch at ``t + h``). Equal to copy & paste when the ego stands
  still. No motion, no plan.
- ``const-vel``: projection plus each agent's own velocity (GIA before learning), the
  constant-velocity motion of every agent (one mode) and a constant-velocity ego plan
  (the ``selected`` candidate).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from sparseworld.runtime.errors import FrameError
from sparseworld.runtime.frames import AgentSet, Frame, MapSet, stack_sets
from sparseworld.runtime.geometry import to_parent, transform_anchors
from sparseworld.runtime.predictions import MotionForecast, Prediction, decode_boxes, plan_from
from sparseworld.runtime.spec import ANCHOR_XY, FORECAST_STEPS, KEYFRAME_DT, MOTION_STEPS, PLAN_STEPS

Predictor = Callable[[Frame], Prediction]

def copy_paste(frame: Frame) -> Prediction:
    poses = _future_poses(frame)
    agents = [_moved_agents(frame.agents, lambda anchors, h: transform_anchors(anchors, poses[h]), h)
              for h in range(FORECAST_STEPS)]
    maps = [_moved_map(frame.map, poses[h]) for h in range(FORECAST_STEPS)]
    return Prediction(frame.agents, stack_sets(agents), frame.map, stack_sets(maps))


def projection(frame: Frame) -> Prediction:
    return Prediction(frame.agents, stack_sets([frame.agents] * FORECAST_STEPS), frame.map, _held_map(frame))


def constant_velocity(frame: Frame) -> Prediction:
    def advance(anchors: np.ndarray, h: int) -> np.ndarray:
        out = anchors.astype(np.float64)
        out[:, ANCHOR_XY] += decode_boxes(anchors).velocity * KEYFRAME_DT * (h + 1)
        return out

    agents = [_moved_agents(frame.agents, advance, h) for h in range(FORECAST_STEPS)]
    box = decode_boxes(frame.agents.anchors)
    t_motion = KEYFRAME_DT * np.arange(1, MOTION_STEPS + 1)
    trajs = box.center[:, None, None] + box.velocity[:, None, None] * t_motion[None, None, :, None]  # [S, 1, 12, 2]
    trajs[~frame.agents.mask] = 0.0
    motion = MotionForecast(trajs.astype(np.float32), frame.agents.mask[:, None].astype(np.float32))
    t_plan = KEYFRAME_DT * np.arange(1, PLAN_STEPS + 1)
    plan = plan_from(selected=frame.ego.velocity[None] * t_plan[:, None])
    return Prediction(frame.agents, stack_sets(agents), frame.map, _held_map(frame), motion, plan)


REFERENCES: dict[str, Predictor] = {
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


def _held_map(frame: Frame) -> MapSet:
    """The 0 s map at every horizon, where it is (the map is static)."""
    return stack_sets([frame.map] * FORECAST_STEPS)


def _moved_map(m: MapSet, pose: np.ndarray) -> MapSet:
    points = m.points.copy()
    points[m.mask] = to_parent(m.points[m.mask], pose)
    return MapSet(points, m.cls, m.score, m.mask, m.dropped)

