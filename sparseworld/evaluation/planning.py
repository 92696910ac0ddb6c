"""Planning metrics: L2 and collision rates at 1, 2 and 3 s, under VAD's and SparseDrive's protocols.

Both follow the public code (VAD ``planner/metric_stp3.py`` with ``compute_planner_metric_stp3``;
SparseDrive ``evaluation/planning/planning_eval.py``): only frames whose ground-truth ego
future is complete (6 x 0.5 s) count; per step, L2 is the distance between planned and
true ego positions and a collision counts only where the ground-truth trajectory, put
through the same test, is collision-free at that step; the value "at k s" is the mean of
the per-step rates (means over frames) over the first 2k steps, "avg" the mean of 1, 2, 3 s.
The ego footprint is 4.084 x 1.85 m (nuScenes' Renault Zoe, as both use).

- VAD (``collision_vad``): a 200 x 200 raster of 0.5 m cells over +-50 m; obstacles are the
  vehicles, cyclists and pedestrians; a step collides when a cell whose centre lies in the
  ego footprint also has its centre in an obstacle box. VAD's footprint does not turn
  with the plan (axis-aligned in the current ego frame); it is tested on the raster's
  cells directly rather than by painting the raster first, which gives the same cells.
- SparseDrive (``collision_box``): oriented boxes, every class; the ego box heads along the
  planned trajectory (SparseDrive's ``get_yaw``: central differences, forward when the plan
  moves less than 0.5 m) and collides when it intersects an obstacle box (separating axes).

Both shift the footprint forward from the trajectory point to the box centre: the public
code adds 0.5 m because its trajectories are of the LiDAR, about 0.5 m behind the box
centre. Our trajectories are of the ego reference point (the rear axle for nuScenes), so
the shift is the frame's ``EgoState.center_offset`` (1.39 m for nuScenes), which places the
footprint where the public code places it.

Obstacles: ``GroundTruth`` has future boxes only to 2 s, so the obstacles are the agents
present now moved along their recorded futures (6 x 0.5 s) with their current size,
heading along their motion (kept while slower than 0.5 m/s); agents that appear later are
not obstacles.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from sparseworld.runtime.frames import GroundTruth
from sparseworld.runtime.predictions import PLAN_CANDIDATES, EgoPlan, decode_boxes
from sparseworld.runtime.safety import plan_headings, trajectory_headings
from sparseworld.runtime.spec import AGENT_CLASSES, KEYFRAME_DT, PLAN_STEPS

from .bootstrap import paired_interval

EGO_LENGTH, EGO_WIDTH = 4.084, 1.85  # VAD / SparseDrive ego footprint
BEV_HALF_RANGE, BEV_RESOLUTION = 50.0, 0.5  # VAD's 200 x 200 raster
RASTER_CLASSES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")  # VAD's vehicle and human categories
HEADING_MIN_STEP = 0.5 * KEYFRAME_DT  # m per step: slower obstacles keep their last heading
SECONDS = (1, 2, 3)
PLAN_METRICS = ("L2", "collision_vad", "collision_box")  # per candidate, in the order of the per-frame rows


@dataclass
class Obstacles:
    """Agent boxes at every plan step, current ego frame."""

    center: np.ndarray  # [T, N, 2]
    yaw: np.ndarray  # [T, N]
    size: np.ndarray  # [N, 2] length, width
    valid: np.ndarray  # [T, N]
    cls: np.ndarray  # [N] index into AGENT_CLASSES


def obstacles(gt: GroundTruth, steps: int = PLAN_STEPS) -> Obstacles:
    """The true agents now along their recorded futures (``gt`` of an oracle frame, whose
    ``agent_future`` follows the slots of ``gt.agents``)."""
    a = gt.agents
    m = np.flatnonzero(a.mask)
    box = decode_boxes(a.anchors[m])
    fut, fmask = gt.agent_future[m, :steps].astype(np.float64), gt.agent_future_mask[m, :steps]
    yaw = trajectory_headings(fut, box.center, box.yaw, HEADING_MIN_STEP, fmask)
    return Obstacles(center=fut.transpose(1, 0, 2), yaw=yaw.T, size=box.size[:, :2], valid=fmask.T, cls=a.cls[m])


def box_corners(center: np.ndarray, yaw: np.ndarray, length, width) -> np.ndarray:
    """Corners ``[..., 4, 2]`` of boxes ``center [..., 2]``, ``yaw [...]`` (sizes broadcast)."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    u = np.array([1.0, -1.0, -1.0, 1.0]) * (np.asarray(length)[..., None] / 2)
    v = np.array([1.0, 1.0, -1.0, -1.0]) * (np.asarray(width)[..., None] / 2)
    return np.stack([center[..., None, 0] + c * u - s * v, center[..., None, 1] + s * u + c * v], axis=-1)


def collide_raster(trajs: np.ndarray, obs: Obstacles, offset: float) -> np.ndarray:
    """VAD's test for ``trajs [C, T, 2]``: ``[C, T]`` bool."""
    res = BEV_RESOLUTION
    n_cells, first = int(round(2 * BEV_HALF_RANGE / res)), -BEV_HALF_RANGE + res / 2  # 200 cells; centre of cell 0

    def cells(lo: np.ndarray, extent: float) -> tuple[np.ndarray, np.ndarray]:
        idx = np.ceil((lo - first) / res)[..., None] + np.arange(int(np.ceil(extent / res)) + 1)
        centre = first + res * idx
        return centre, (centre <= lo[..., None] + extent) & (idx >= 0) & (idx < n_cells)

    cx, okx = cells(trajs[..., 0] + offset - EGO_LENGTH / 2, EGO_LENGTH)  # [C, T, kx]
    cy, oky = cells(trajs[..., 1] - EGO_WIDTH / 2, EGO_WIDTH)  # [C, T, ky]
    dx = cx[..., :, None, None] - obs.center[None, :, None, None, :, 0]  # [C, T, kx, 1, N]
    dy = cy[..., None, :, None] - obs.center[None, :, None, None, :, 1]  # [C, T, 1, ky, N]
    c, s = np.cos(obs.yaw)[None, :, None, None], np.sin(obs.yaw)[None, :, None, None]
    along, across = dx * c + dy * s, -dx * s + dy * c  # [C, T, kx, ky, N]
    counted = obs.valid & np.isin(obs.cls, [AGENT_CLASSES.index(k) for k in RASTER_CLASSES])[None]  # [T, N]
    inside = ((np.abs(along) <= obs.size[:, 0] / 2) & (np.abs(across) <= obs.size[:, 1] / 2)
              & counted[None, :, None, None])
    return (inside.any(axis=-1) & okx[..., :, None] & oky[..., None, :]).any(axis=(2, 3))


def collide_boxes(trajs: np.ndarray, obs: Obstacles, offset: float) -> np.ndarray:
    """SparseDrive's test for ``trajs [C, T, 2]``: ``[C, T]`` bool (separating axis theorem; the ego
    heads as SparseDrive's ``get_yaw``, ``runtime.safety.plan_headings``, which ATS uses too)."""
    yaw = plan_headings(trajs)
    centre = trajs + offset * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    ego = box_corners(centre, yaw, EGO_LENGTH, EGO_WIDTH)  # [C, T, 4, 2]
    other = box_corners(obs.center, obs.yaw, obs.size[:, 0], obs.size[:, 1])  # [T, N, 4, 2]

    def axes(y: np.ndarray) -> np.ndarray:  # [..., 2 axes, 2]
        c, s = np.cos(y), np.sin(y)
        return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], axis=-2)

    shape = (len(trajs), *obs.yaw.shape, 2, 2)  # [C, T, N, 2 axes, 2]
    ax = np.concatenate([np.broadcast_to(axes(yaw)[:, :, None], shape), np.broadcast_to(axes(obs.yaw)[None], shape)],
                        axis=-2)  # [C, T, N, 4, 2]
    pe = np.einsum("ctkd,ctnad->ctnak", ego, ax)  # [C, T, N, 4 axes, 4 corners]
    po = np.einsum("tnkd,ctnad->ctnak", other, ax)
    apart = (pe.max(-1) < po.min(-1)) | (po.max(-1) < pe.min(-1))
    return (~apart.any(-1) & obs.valid[None]).any(-1)


class PlanningAccumulator:
    """Every plan candidate over many frames; ``result()`` per candidate, and every counted
    collision by frame (``collisions``: frame, candidate, the seconds of its colliding steps
    under each protocol)."""

    def __init__(self) -> None:
        # per candidate and frame (index of the frame among those scored): [3, T], PLAN_METRICS
        self._rows: dict[str, dict[int, np.ndarray]] = {c: {} for c in PLAN_CANDIDATES}
        self._gt: list[np.ndarray] = []  # [2, T]: the ground truth's own collisions
        self.collisions: list[dict] = []
        self.skipped = 0  # frames without a complete ego future

    def add(self, plan: EgoPlan, gt: GroundTruth, center_offset: float, frame: str = "") -> None:
        """One frame's plans (``frame``: how the collision log names it)."""
        if not gt.ego_future_mask.all():
            self.skipped += 1
            return
        names = [c for c, m in zip(PLAN_CANDIDATES, plan.mask) if m]
        truth = gt.ego_future[:, :2]
        trajs = np.concatenate([truth[None], plan.trajs[plan.mask].astype(np.float64)])  # [1 + C, T, 2]
        obs = obstacles(gt)
        hits = np.stack([collide_raster(trajs, obs, center_offset), collide_boxes(trajs, obs, center_offset)], 1)
        self._gt.append(hits[0])
        for k, name in enumerate(names, start=1):
            l2 = np.linalg.norm(trajs[k] - truth, axis=-1)
            counted = hits[k] & ~hits[0]
            self._rows[name][len(self._gt) - 1] = np.concatenate([l2[None], counted])
            if counted.any():
                vad, box = ([KEYFRAME_DT * (i + 1) for i in np.flatnonzero(c)] for c in counted)
                self.collisions.append({"frame": frame, "candidate": name, "vad_s": vad, "box_s": box})

    def result(self) -> dict:
        out: dict = {}
        for name, rows in self._rows.items():
            if rows:
                per_step = np.mean(list(rows.values()), axis=0)  # [3, T]
                out[name] = {key: _at_seconds(per_step[i]) for i, key in enumerate(PLAN_METRICS)}
                out[name]["frames"] = len(rows)
                if name != "base" and self._rows["base"]:
                    out[name]["vs_base_interval"] = self._vs_base(name)
        if self._gt:
            gt_steps = np.mean(self._gt, axis=0)
            out["ground_truth"] = {"collision_vad": _at_seconds(gt_steps[0]), "collision_box": _at_seconds(gt_steps[1]),
                                   "frames": len(self._gt)}
        out["skipped_frames"] = self.skipped
        out["collisions"] = self.collisions
        return out

    def _vs_base(self, name: str) -> dict[str, list[float] | None]:
        """Paired bootstrap intervals of (candidate - base) for L2 and both collision rates
        (the averages over 1-3 s), over the frames that have both."""
        both = sorted(self._rows[name].keys() & self._rows["base"].keys())
        pair = np.array([[self._rows[name][f], self._rows["base"][f]] for f in both])  # [F, 2, 3, T]

        def diff(i: int) -> Callable[[np.ndarray], float]:
            return lambda idx: (_at_seconds(pair[idx, 0, i].mean(0))["avg"]
                                - _at_seconds(pair[idx, 1, i].mean(0))["avg"])

        return {key: paired_interval(len(both), diff(i)) for i, key in enumerate(PLAN_METRICS)}


def _at_seconds(per_step: np.ndarray) -> dict[str, float]:
    """VAD's "at k s": the mean of the per-step values over the first 2k steps; and their average."""
    cum = np.cumsum(per_step) / np.arange(1, len(per_step) + 1)
    steps = [int(round(k / KEYFRAME_DT)) - 1 for k in SECONDS]
    out = {f"{k}s": float(cum[i]) for k, i in zip(SECONDS, steps)}
    out["avg"] = float(np.mean(list(out.values())))
    return out
