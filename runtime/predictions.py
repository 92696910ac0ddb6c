"""The per-frame prediction: what every predictor returns and the evaluation consumes.

One :class:`Prediction` per keyframe, for the eager models, the exported runtime and the
reference methods alike. Fixed shapes (the frame's slot capacities) with masks, numpy
only. **Every position is in the CURRENT ego frame** of the frame the prediction was made
for (x forward, y left; :mod:`.spec`), exactly like :class:`.frames.GroundTruth`:

- ``agents`` (:class:`AgentSet`, ``[S]``): the detections at 0 s. ``track_id`` carries the
  predictor's instance id (-1: none); the metrics do not use it.
- ``future_agents`` (:class:`AgentSet` stacked ``[H, S]``, H = 4): the forecast boxes at
  0.5, 1.0, 1.5 and 2.0 s: where each agent will be at ``t + h``, expressed in the ego
  frame of ``t`` (a model that forecasts in the future ego frame carries its boxes back
  with the ego poses it used). Yaw and velocity (over ground) use the same axes.
- ``map`` / ``future_map`` (:class:`MapSet` ``[S]`` / stacked ``[H, S]``): polylines of
  ``MAP_POINTS`` points, the future ones cut to the patch the ego perceives at ``t + h``.
- ``motion`` (:class:`MotionForecast` or None): per slot of ``agents``, ``K`` modes of future
  centres every 0.5 s for 6 s, ``[S, K, 12, 2]``, and mode scores ``[S, K]``.
- ``base_motion`` (:class:`MotionForecast` or None): for models that refine their motion,
  the baseline head's motion before refinement (``motion`` is then the refined one); the
  evaluation scores both.
- ``plan`` (:class:`EgoPlan` or None): the ego plan candidates ``PLAN_CANDIDATES``, each the
  position of the ego reference point every 0.5 s for 3 s, ``[4, 6, 2]``, and which of them
  the predictor produced, ``[4]``.

:func:`check_prediction` verifies shapes, dtypes and finiteness and names the field at fault.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .errors import SparseWorldError
from .frames import AgentSet, MapSet
from .spec import (AGENT_ANCHOR_DIM, ANCHOR_LOG_SIZE, ANCHOR_SIN_COS, ANCHOR_VXY, ANCHOR_XY, FORECAST_STEPS,
                   KEYFRAME_DT, MOTION_STEPS, PLAN_STEPS)

# The ego plan candidates of the model, in this order: the baseline head's plan, the future
# plan (the rollout's predicted ego positions, continued by the last Future Motion Planner
# plan: runtime.future_trajectory), the refined plan, and the one Adaptive Trajectory
# Selection picks.
PLAN_CANDIDATES = ("base", "future", "refined", "selected")

# Seconds of each forecast horizon: the current frame, then the FORECAST_STEPS future ones.
FORECAST_HORIZONS = tuple(KEYFRAME_DT * h for h in range(FORECAST_STEPS + 1))


class PredictionError(SparseWorldError):
    """A prediction does not have the documented layout (field, shape and fix in the message)."""


@dataclass
class MotionForecast:
    """Multi-modal future centres of the agents of ``Prediction.agents`` (same slots)."""

    trajs: np.ndarray  # [S, K, 12, 2] float32, current ego frame, every 0.5 s from t + 0.5 s
    scores: np.ndarray  # [S, K] float32 mode confidences


@dataclass
class EgoPlan:
    """Ego plan candidates, one row per name of PLAN_CANDIDATES."""

    trajs: np.ndarray  # [4, 6, 2] float32, ego reference point, current ego frame, from t + 0.5 s
    mask: np.ndarray  # [4] bool: the predictor produced this candidate

    def get(self, name: str) -> np.ndarray | None:
        """The ``[6, 2]`` plan of candidate ``name``, or None if it was not produced."""
        i = PLAN_CANDIDATES.index(name)
        return self.trajs[i] if self.mask[i] else None


@dataclass
class Prediction:
    """Everything a predictor says about one keyframe (see the module docstring for frames)."""

    agents: AgentSet  # [S] now
    future_agents: AgentSet  # stacked [H, S]
    map: MapSet  # [S] now
    future_map: MapSet  # stacked [H, S]
    motion: MotionForecast | None = None
    plan: EgoPlan | None = None
    base_motion: MotionForecast | None = None


def unstack(stacked, i: int):
    """Element ``i`` of an AgentSet / MapSet stacked along a leading axis (``frames.stack_sets``)."""
    cls = type(stacked)
    return cls(**{f.name: getattr(stacked, f.name)[i] for f in fields(cls)})


def at_horizon(now, future, h: int):
    """The set at forecast horizon index ``h`` (0: ``now``; h >= 1: ``future[h - 1]``)."""
    return now if h == 0 else unstack(future, h - 1)


@dataclass
class Boxes:
    """Agent anchors decoded into BEV boxes (float64)."""

    center: np.ndarray  # [..., 2] x, y
    size: np.ndarray  # [..., 3] length, width, height
    yaw: np.ndarray  # [...]
    velocity: np.ndarray  # [..., 2]


def decode_boxes(anchors: np.ndarray) -> Boxes:
    """SparseDrive 11-d anchors ``[..., 11]`` -> centre, size, yaw, velocity."""
    a = np.asarray(anchors, dtype=np.float64)
    sin_cos = a[..., ANCHOR_SIN_COS]
    return Boxes(a[..., ANCHOR_XY].copy(), np.exp(a[..., ANCHOR_LOG_SIZE]),
                 np.arctan2(sin_cos[..., 0], sin_cos[..., 1]), a[..., ANCHOR_VXY].copy())


def plan_from(**candidates: np.ndarray) -> EgoPlan:
    """An EgoPlan from ``name=[6, 2] array`` keyword arguments (names from PLAN_CANDIDATES)."""
    unknown = sorted(set(candidates) - set(PLAN_CANDIDATES))
    if unknown:
        raise PredictionError(f"prediction.plan: unknown candidates {unknown}; use {list(PLAN_CANDIDATES)}")
    trajs = np.zeros((len(PLAN_CANDIDATES), PLAN_STEPS, 2), dtype=np.float32)
    mask = np.zeros(len(PLAN_CANDIDATES), dtype=bool)
    for name, traj in candidates.items():
        i = PLAN_CANDIDATES.index(name)
        trajs[i], mask[i] = traj, True
    return EgoPlan(trajs, mask)


# --------------------------------------------------------------------------------------
# checking


def check_prediction(pred: Prediction) -> None:
    """Raise PredictionError naming the first field whose shape, dtype or values are wrong."""
    s = _check_agents("agents", pred.agents, ())
    _check_agents("future_agents", pred.future_agents, (FORECAST_STEPS,))
    _check_map("map", pred.map, ())
    _check_map("future_map", pred.future_map, (FORECAST_STEPS,))
    for name in ("motion", "base_motion"):
        motion = getattr(pred, name)
        if motion is not None:
            _expect(f"{name}.scores", motion.scores, (s, None), "f")
            k = motion.scores.shape[1]
            _expect(f"{name}.trajs", motion.trajs, (s, k, MOTION_STEPS, 2), "f", valid=pred.agents.mask)
    if pred.plan is not None:
        _expect("plan.mask", pred.plan.mask, (len(PLAN_CANDIDATES),), "b")
        _expect("plan.trajs", pred.plan.trajs, (len(PLAN_CANDIDATES), PLAN_STEPS, 2), "f", valid=pred.plan.mask)


def _check_agents(name: str, a: AgentSet, lead: tuple[int, ...]) -> int:
    s = _slots(name, a.mask, lead)
    _expect(f"{name}.anchors", a.anchors, (*lead, s, AGENT_ANCHOR_DIM), "f", valid=a.mask)
    for f, kind in (("cls", "i"), ("track_id", "i"), ("score", "f")):
        _expect(f"{name}.{f}", getattr(a, f), (*lead, s), kind)
    return s


def _check_map(name: str, m: MapSet, lead: tuple[int, ...]) -> None:
    s = _slots(name, m.mask, lead)
    _expect(f"{name}.points", m.points, (*lead, s, None, 2), "f", valid=m.mask)
    _expect(f"{name}.cls", m.cls, (*lead, s), "i")
    _expect(f"{name}.score", m.score, (*lead, s), "f")


def _slots(name: str, mask: np.ndarray, lead: tuple[int, ...]) -> int:
    mask = np.asarray(mask)
    if mask.ndim != len(lead) + 1 or mask.shape[:len(lead)] != lead:
        raise PredictionError(f"prediction.{name}.mask: shape {mask.shape}, expected {(*lead, 'S')}"
                              + (f" (stack the {lead[0]} horizons with frames.stack_sets)" if lead else ""))
    return mask.shape[-1]


def _expect(name: str, x: np.ndarray, shape: tuple[int | None, ...], kind: str,
            valid: np.ndarray | None = None) -> None:
    """Shape (None: any size), dtype kind ('f', 'i', 'b') and finite values where ``valid``."""
    x = np.asarray(x)
    if x.ndim != len(shape) or any(w is not None and w != n for w, n in zip(shape, x.shape)):
        want = tuple("any" if w is None else w for w in shape)
        raise PredictionError(f"prediction.{name}: shape {x.shape}, expected {want}")
    if x.dtype.kind != kind and not (kind == "i" and x.dtype.kind == "u"):
        want = {"f": "a float", "i": "an integer", "b": "a bool"}[kind]
        raise PredictionError(f"prediction.{name}: dtype {x.dtype}, expected {want} array")
    if valid is not None and not np.isfinite(x[np.asarray(valid, dtype=bool)]).all():
        raise PredictionError(f"prediction.{name}: non-finite values in valid slots")
