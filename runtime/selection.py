"""Adaptive Trajectory Selection (ATS): pick the safest ego plan and apply its adjustment.

Candidates: the baseline head's plan (``base``), the ego path of the rollout (``future``:
the predicted ego positions of the f steps, continued by the last FMP plan), and the
planning refiner's plan (``refined``). Obstacles: every agent slot with a score of at
least ``MIN_OBSTACLE_SCORE``, moved along its best motion mode, once with the baseline
motion and once with the refined motion (oriented boxes with the agent's size; heading
along its motion). For each candidate:

- SAV and SCL (``runtime/safety.py``) under each forecast; the candidate keeps the worse
  (higher-SCL) of the two, with its adjustment vectors;
- collision: does the ego box overlap an obstacle at any step, under either forecast
  (python-fcl's collision query, which the SAV asks of every pair the separation screen cannot
  rule out as overlapping).

Rule: the collision-free candidate with the lowest SCL; ties go to ``refined``, then
``base``, then ``future``, and SCLs within ``SCL_TIE`` of the lowest are ties (``base``
and ``future`` share their first waypoint, so where only that step needs adjusting their
SCLs are equal but for float rounding, which would otherwise decide). If every candidate
collides, the lowest-SCL candidate is taken
the same way and ``all_collide`` says so. The selected plan plus its adjustment vectors
is the adjusted plan, checked again for collisions (``adjusted_collides``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .safety import (THETA, BoxPool, EgoObjects, Obstacles, collisions, ego_boxes, scl, separations,
                     trajectory_headings)
from .spec import ANCHOR_LOG_SIZE, ANCHOR_SIN_COS, ANCHOR_XY

CANDIDATES = ("base", "future", "refined")
TIE_ORDER = ("refined", "base", "future")
MIN_OBSTACLE_SCORE = 0.3
SCL_TIE = 1e-6  # m


@dataclass
class CandidateReport:
    name: str
    trajectory: np.ndarray  # [P, 2] ego reference point, current ego frame
    collides: bool
    collision_steps: np.ndarray  # [P] bool, under either forecast
    scl: float
    sav: np.ndarray  # [P, 2] adjustment vectors of the worse forecast


@dataclass
class Selection:
    candidates: dict[str, CandidateReport]
    selected: str
    adjusted: np.ndarray  # [P, 2] the selected plan plus its adjustment vectors
    all_collide: bool
    adjusted_collides: bool


def forecast_boxes(motions: list[tuple[np.ndarray, np.ndarray]], anchors: np.ndarray, score: np.ndarray,
                   mask: np.ndarray, steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per motion forecast ``(motion [A, K, T, 2], motion_score [A, K])``: obstacle boxes
    ``[P, n, 5]`` and mask ``[P, n]`` from the best motion mode of each of the ``n`` agent slots
    that hold an obstacle (occupied, score at least MIN_OBSTACLE_SCORE)."""
    keep = np.flatnonzero(mask & (score >= MIN_OBSTACLE_SCORE))
    a = anchors[keep].astype(np.float64)
    boxes = np.empty((len(motions), steps, len(keep), 5))  # [F, P, n, 5]
    for f, (motion, score_) in enumerate(motions):
        boxes[f, :, :, :2] = motion[keep, score_[keep].argmax(-1), :steps].transpose(1, 0, 2)
    sin, cos = a[:, ANCHOR_SIN_COS].T
    yaw = trajectory_headings(boxes[..., :2].transpose(0, 2, 1, 3), a[:, ANCHOR_XY], np.arctan2(sin, cos))
    boxes[..., 2] = yaw.transpose(0, 2, 1)
    boxes[..., 3:] = np.exp(a[:, ANCHOR_LOG_SIZE][:, :2])  # length, width
    occupied = np.ones((steps, len(keep)), bool)
    return [(b, occupied) for b in boxes]


def select_trajectory(candidates: dict[str, np.ndarray], forecasts: list[tuple[np.ndarray, np.ndarray]],
                      ego_size: tuple[float, float], center_offset: float, theta: float = THETA,
                      pool: BoxPool | None = None) -> Selection:
    """Run ATS over ``candidates`` (name -> [P, 2]) against ``forecasts`` [(boxes, mask), ...].

    ``pool``: fcl objects to reuse (a runtime passes its own; it is reset here)."""
    if pool is not None:
        pool.reset()
    names = list(CANDIDATES)
    trajs = np.stack([np.asarray(candidates[n], dtype=np.float64) for n in names])  # [3, P, 2]
    egos = ego_boxes(trajs, ego_size, center_offset)  # [3, P, 5]
    objects = [EgoObjects(e, pool) for e in egos]
    obstacles = [Obstacles(b, m, pool) for b, m in forecasts]
    seps = separations(egos, obstacles)  # [3, P, K] per forecast: screens fcl's queries
    assessed = [obs.assess(egos, theta, objects, sep) for obs, sep in zip(obstacles, seps)]
    savs = np.stack([sav for sav, _ in assessed])  # [F, 3, P, 2]
    steps = np.logical_or.reduce([hit for _, hit in assessed])  # [3, P]: collides under either forecast
    scls = scl(savs)  # [F, 3]
    worst = scls.argmax(axis=0)  # per candidate the forecast with the higher SCL (the first on ties)
    reports = {name: CandidateReport(name, trajs[i], bool(steps[i].any()), steps[i], float(scls[worst[i], i]),
                                     savs[worst[i], i]) for i, name in enumerate(names)}
    free = [n for n in TIE_ORDER if not reports[n].collides]
    eligible = free or list(TIE_ORDER)
    lowest = min(reports[n].scl for n in eligible)
    selected = next(n for n in TIE_ORDER if n in eligible and reports[n].scl <= lowest + SCL_TIE)
    adjusted = reports[selected].trajectory + reports[selected].sav
    if reports[selected].sav.any():
        adjusted_ego = ego_boxes(adjusted, ego_size, center_offset)
        after = collisions(obstacles, adjusted_ego, [EgoObjects(adjusted_ego, pool)])[0]
    else:  # no adjustment: the adjusted plan is the selected one, already checked
        after = reports[selected].collision_steps
    return Selection(reports, selected, adjusted, all_collide=not free, adjusted_collides=bool(after.any()))
