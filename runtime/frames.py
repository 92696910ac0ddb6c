"""Ego-frame observations (the sparse scene representation) built from a scene and a step.

A :class:`Frame` is what the models and the runtime consume every 0.5 s keyframe: agents
as 11-d anchors in fixed slots, map elements as 20-point polylines in fixed slots, the ego
state and command, and (for training and evaluation) the ground truth of the future.
Everything is in the ego frame of the frame's step (see :mod:`.spec` for the axes); the
ego pose itself stays float64 in the scene's map frame.

Overflow is never silent: detections beyond the slot capacity (lowest scores first) are
counted in ``AgentSet.dropped`` / ``MapSet.dropped``.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass, field, fields

import numpy as np

from .errors import FrameError
from .geometry import relative_pose, rotate, to_local, to_parent, transform_anchors, wrap_angle
from .noise import Detections, NoiseConfig, detect_agents, detect_map
from .polylines import clip_polylines, resample_pieces
from .scenes import MAP_FEATURE_CATEGORIES, Scene
from .spec import (AGENT_ANCHOR_DIM, COMMAND_LATERAL_THRESHOLD, COMMANDS, FORECAST_STEPS, KEYFRAME_DT,
                   MAP_CLASSES, MAP_POINTS, MOTION_STEPS, NUM_AGENT_SLOTS, NUM_MAP_SLOTS, PLAN_STEPS)

# Scene map categories that become sparse map elements, and their MAP_CLASSES index.
_MAP_CLASS_OF_CATEGORY = np.array([MAP_CLASSES.index(c) if c in MAP_CLASSES else -1 for c in MAP_FEATURE_CATEGORIES])


@dataclass(frozen=True)
class FrameConfig:
    """Perception ranges (ego frame, metres: x_min, x_max, y_min, y_max) and capacities.

    Defaults: agents within +-50 m in x and y (nuScenes detection range); map within
    +-30 m longitudinal by +-15 m lateral (MapTR's BEV patch).
    """

    agent_range: tuple[float, float, float, float] = (-50.0, 50.0, -50.0, 50.0)
    map_range: tuple[float, float, float, float] = (-30.0, 30.0, -15.0, 15.0)
    num_agent_slots: int = NUM_AGENT_SLOTS
    num_map_slots: int = NUM_MAP_SLOTS
    map_points: int = MAP_POINTS
    keyframe_dt: float = KEYFRAME_DT
    ground_truth: bool = True

    def __post_init__(self):
        for name in ("num_agent_slots", "num_map_slots", "map_points"):
            v = getattr(self, name)
            low = 2 if name == "map_points" else 1
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
                raise FrameError(f"frame_config.{name}", f"must be an integer >= {low}, got {v!r}")
        if not (isinstance(self.keyframe_dt, numbers.Real) and np.isfinite(self.keyframe_dt) and self.keyframe_dt > 0):
            raise FrameError("frame_config.keyframe_dt",
                             f"must be a positive number of seconds, got {self.keyframe_dt!r}")
        for name in ("agent_range", "map_range"):
            r = np.asarray(getattr(self, name), dtype=np.float64)
            if r.shape != (4,) or not np.isfinite(r).all() or not (r[0] < r[1] and r[2] < r[3]):
                raise FrameError(f"frame_config.{name}", f"must be finite (x_min, x_max, y_min, y_max) with min < max, "
                                 f"got {getattr(self, name)!r}")


@dataclass
class AgentSet:
    """Agents in fixed slots, sorted by score (highest first); padded slots have mask False."""

    anchors: np.ndarray  # [S, 11] float32, SparseDrive layout, ego frame
    cls: np.ndarray  # [S] int64 index into AGENT_CLASSES
    track_id: np.ndarray  # [S] int64 row of the scene track; -1 for padding and false positives
    score: np.ndarray  # [S] float32
    mask: np.ndarray  # [S] bool
    dropped: int = 0  # detections beyond capacity (counted, lowest scores)

    @property
    def count(self) -> int:
        return int(self.mask.sum())


@dataclass
class MapSet:
    """Map elements in fixed slots; padded slots have mask False."""

    points: np.ndarray  # [S, n, 2] float32, ego frame
    cls: np.ndarray  # [S] int64 index into MAP_CLASSES
    score: np.ndarray  # [S] float32
    mask: np.ndarray  # [S] bool
    dropped: int = 0

    @property
    def count(self) -> int:
        return int(self.mask.sum())


@dataclass
class EgoState:
    """The ego at the frame's step."""

    pose: np.ndarray  # [3] float64: x, y, yaw of the ego reference point in the map frame
    velocity: np.ndarray  # [2] float64 m/s, ego frame
    acceleration: np.ndarray  # [2] float64 m/s^2, ego frame
    yaw_rate: float  # rad/s
    command: int  # index into COMMANDS
    size: np.ndarray  # [3] length, width, height
    center_offset: float  # box centre = reference point + center_offset along x


@dataclass
class GroundTruth:
    """Recorded truth for training and evaluation, in the current ego frame."""

    agents: AgentSet  # noise-free agents now
    agent_future: np.ndarray  # [S, 12, 2] float32 future centres of each slot of Frame.agents
    agent_future_mask: np.ndarray  # [S, 12] bool
    ego_future: np.ndarray  # [6, 3] float64 x, y, yaw of the ego every 0.5 s
    ego_future_mask: np.ndarray  # [6] bool
    future_agents: AgentSet  # stacked [H, S, ...]: agents around the future ego, in this frame
    future_map: MapSet  # stacked [H, S, ...]
    future_valid: np.ndarray  # [H] bool: the ego exists at that horizon


@dataclass
class PerceptionReport:
    """What the perception stand-in did to this frame (all counted, nothing silent)."""

    missed_agents: int = 0
    false_positives: int = 0
    missed_map: int = 0


@dataclass
class Frame:
    """One keyframe observation."""

    scene_id: str
    step: int  # index into the scene's time steps
    timestamp: float  # seconds
    agents: AgentSet
    map: MapSet
    ego: EgoState
    gt: GroundTruth | None = None
    perception: PerceptionReport = field(default_factory=PerceptionReport)


def keyframe_stride(scene: Scene, cfg: FrameConfig = FrameConfig()) -> int:
    """Source steps per keyframe (5 for 10 Hz sources at 2 Hz)."""
    ratio = cfg.keyframe_dt / scene.sample_rate
    stride = int(round(ratio))
    if stride < 1 or abs(ratio - stride) > 1e-6:
        raise FrameError("sample_rate", f"scene {scene.scene_id}: sample rate {scene.sample_rate} s does not "
                         f"divide the keyframe interval {cfg.keyframe_dt} s")
    return stride


def keyframe_steps(scene: Scene, cfg: FrameConfig = FrameConfig(), offset: int = 0) -> np.ndarray:
    """Source steps of the keyframes starting at ``offset`` (0 .. stride-1) where the ego exists."""
    stride = keyframe_stride(scene, cfg)
    if not 0 <= offset < stride:
        raise FrameError("offset", f"must be in [0, {stride - 1}], got {offset}")
    steps = np.arange(offset, scene.num_steps, stride)
    return steps[scene.valid[scene.sdc_index, steps]]


def build_frame(scene: Scene, step: int, cfg: FrameConfig = FrameConfig(),
                noise: NoiseConfig = NoiseConfig()) -> Frame:
    """The observation at source step ``step`` (ego frame), with ground truth if configured."""
    if isinstance(step, bool) or not isinstance(step, numbers.Integral):
        raise FrameError("step", f"scene {scene.scene_id}: must be an integer, got {type(step).__name__} {step!r}")
    if not 0 <= step < scene.num_steps:
        raise FrameError("step", f"scene {scene.scene_id}: step {step} outside [0, {scene.num_steps - 1}]")
    if not scene.valid[scene.sdc_index, step]:
        raise FrameError("step", f"scene {scene.scene_id}: the ego is not valid at step {step}")
    stride = keyframe_stride(scene, cfg)
    pose = ego_pose(scene, step)
    rng = noise.rng(scene.scene_id, step)
    truth = _truth_agents(scene, step, pose, cfg.agent_range)
    det, missed, n_fp = detect_agents(truth, noise, rng, cfg.agent_range)
    agents, order = _agent_slots(det, cfg.num_agent_slots)
    map_pts, map_cls = _map_elements(scene, pose, cfg)
    noisy_pts, map_score, map_kept = detect_map(map_pts, noise, rng)
    map_set = _map_slots(noisy_pts[map_kept], map_cls[map_kept], map_score[map_kept], cfg.num_map_slots)
    gt = None
    if cfg.ground_truth:
        gt = _ground_truth(scene, step, stride, pose, cfg, truth, det.track[order])
    return Frame(scene_id=scene.scene_id, step=int(step), timestamp=float(scene.ts[step]), agents=agents,
                 map=map_set, ego=_ego_state(scene, step, stride, pose), gt=gt,
                 perception=PerceptionReport(missed, n_fp, int((~map_kept).sum())))


def ego_pose(scene: Scene, step: int) -> np.ndarray:
    """Pose [3] of the ego reference point in the map frame (float64)."""
    i = scene.sdc_index
    return np.array([*scene.position[i, step, :2], scene.heading[i, step]], dtype=np.float64)


# --------------------------------------------------------------------------------------
# agents


def _truth_agents(scene: Scene, step: int, pose: np.ndarray, bounds) -> Detections:
    """Recorded boxes of every track (except the ego) valid at ``step`` with its centre in range."""
    others = np.flatnonzero(scene.valid[:, step])
    others = others[others != scene.sdc_index]
    center = scene.position[others, step].copy()
    center[:, :2] = to_local(center[:, :2], pose)
    center[:, 2] -= scene.position[scene.sdc_index, step, 2]
    x_min, x_max, y_min, y_max = bounds
    inside = (center[:, 0] >= x_min) & (center[:, 0] <= x_max) & (center[:, 1] >= y_min) & (center[:, 1] <= y_max)
    rows = others[inside]
    return Detections(
        center=center[inside], size=scene.size[rows, step],
        yaw=wrap_angle(scene.heading[rows, step] - pose[2]),
        velocity=rotate(scene.velocity[rows, step], -pose[2]),
        cls=scene.track_class[rows], track=rows.astype(np.int64), score=np.ones(len(rows)),
    )


def _agent_slots(det: Detections, capacity: int) -> tuple[AgentSet, np.ndarray]:
    """Fill fixed slots by score (ties: nearer first). Returns the set and the chosen rows."""
    dist = np.linalg.norm(det.center[:, :2], axis=1)
    order = np.lexsort((dist, -det.score))[:capacity]
    k = len(order)
    anchors = np.zeros((capacity, AGENT_ANCHOR_DIM), dtype=np.float32)
    d = det.select(order)
    anchors[:k] = np.concatenate([d.center, np.log(d.size), np.sin(d.yaw)[:, None], np.cos(d.yaw)[:, None],
                                  d.velocity, np.zeros((k, 1))], axis=1)
    cls = np.zeros(capacity, dtype=np.int64)
    track = np.full(capacity, -1, dtype=np.int64)
    score = np.zeros(capacity, dtype=np.float32)
    mask = np.zeros(capacity, dtype=bool)
    cls[:k], track[:k], score[:k], mask[:k] = d.cls, d.track, d.score, True
    return AgentSet(anchors, cls, track, score, mask, dropped=len(det.score) - k), order


# --------------------------------------------------------------------------------------
# map


def _map_elements(scene: Scene, pose: np.ndarray, cfg: FrameConfig) -> tuple[np.ndarray, np.ndarray]:
    """Map elements of the sparse classes clipped to the map range and resampled: ([P, n, 2], [P])."""
    cls_of_feature = _MAP_CLASS_OF_CATEGORY[scene.map_category]
    x_min, x_max, y_min, y_max = cfg.map_range
    reach = np.hypot(max(abs(x_min), abs(x_max)), max(abs(y_min), abs(y_max)))
    near = np.hypot(*(scene.map_points - pose[:2]).T) <= reach  # cheap pre-filter, per point
    line_of_point = np.repeat(np.arange(len(cls_of_feature)), np.diff(scene.map_offsets))
    hit = np.zeros(len(cls_of_feature), dtype=bool)
    hit[line_of_point[near]] = True
    # A segment may cross the range with both ends far away: keep lines with a long segment too.
    hit |= _has_long_segment(scene, reach)
    chosen = np.flatnonzero(hit & (cls_of_feature >= 0))
    if len(chosen) == 0:
        return np.zeros((0, cfg.map_points, 2)), np.zeros(0, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(np.diff(scene.map_offsets)[chosen])])
    local = to_local(scene.map_points[np.isin(line_of_point, chosen)], pose)
    start, end, piece, source = clip_polylines(local, offsets, cfg.map_range)
    points, length = resample_pieces(start, end, piece, cfg.map_points)
    keep = length > 0
    return points[keep], cls_of_feature[chosen][source][keep]


_PATCH_TOLERANCE = 1e-3  # m: a polyline this close to the patch edge counts as inside (float32 ends)


def map_in_patch(m: MapSet, pose: np.ndarray, bounds: tuple[float, float, float, float]) -> MapSet:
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


def _has_long_segment(scene: Scene, reach: float) -> np.ndarray:
    """Per map feature: does it have a segment longer than ``reach`` (may cross the range)?"""
    seg = np.linalg.norm(np.diff(scene.map_points, axis=0), axis=1)
    line_of_point = np.repeat(np.arange(len(scene.map_category)), np.diff(scene.map_offsets))
    same = line_of_point[1:] == line_of_point[:-1]
    long = np.zeros(len(scene.map_category), dtype=bool)
    long[line_of_point[:-1][same & (seg > reach)]] = True
    return long


def _map_slots(points: np.ndarray, cls: np.ndarray, score: np.ndarray, capacity: int) -> MapSet:
    dist = np.linalg.norm(points, axis=-1).min(axis=-1) if len(points) else np.zeros(0)
    order = np.lexsort((dist, -score))[:capacity]
    k = len(order)
    out_pts = np.zeros((capacity, points.shape[1], 2), dtype=np.float32)
    out_cls = np.zeros(capacity, dtype=np.int64)
    out_score = np.zeros(capacity, dtype=np.float32)
    mask = np.zeros(capacity, dtype=bool)
    out_pts[:k], out_cls[:k], out_score[:k], mask[:k] = points[order], cls[order], score[order], True
    return MapSet(out_pts, out_cls, out_score, mask, dropped=len(points) - k)


# --------------------------------------------------------------------------------------
# ego and ground truth


def _ego_state(scene: Scene, step: int, stride: int, pose: np.ndarray) -> EgoState:
    i, T = scene.sdc_index, scene.num_steps
    lo, hi = max(step - 1, 0), min(step + 1, T - 1)
    if not scene.valid[i, lo]:
        lo = step
    if not scene.valid[i, hi]:
        hi = step
    dt = scene.ts[hi] - scene.ts[lo]
    yaw_rate = float(wrap_angle(scene.heading[i, hi] - scene.heading[i, lo]) / dt) if dt > 0 else 0.0
    accel = (scene.velocity[i, hi] - scene.velocity[i, lo]) / dt if dt > 0 else np.zeros(2)
    future, mask = _ego_future(scene, step, stride, pose, PLAN_STEPS)
    return EgoState(pose=pose, velocity=rotate(scene.velocity[i, step], -pose[2]),
                    acceleration=rotate(accel, -pose[2]), yaw_rate=yaw_rate,
                    command=driving_command(future[:, :2], mask), size=scene.size[i, step].copy(),
                    center_offset=scene.ego_center_offset)


def driving_command(ego_future_xy: np.ndarray, mask: np.ndarray) -> int:
    """VAD's command from the ego's future: its last known lateral offset beyond +-2 m turns."""
    if not mask.any():
        return COMMANDS.index("straight")
    lateral = ego_future_xy[np.flatnonzero(mask)[-1], 1]
    if lateral >= COMMAND_LATERAL_THRESHOLD:
        return COMMANDS.index("left")
    if lateral <= -COMMAND_LATERAL_THRESHOLD:
        return COMMANDS.index("right")
    return COMMANDS.index("straight")


def _future_steps(scene: Scene, step: int, stride: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    steps = step + stride * np.arange(1, horizon + 1)
    inside = steps < scene.num_steps
    return np.where(inside, steps, 0), inside


def _ego_future(scene: Scene, step: int, stride: int, pose: np.ndarray, horizon: int):
    steps, inside = _future_steps(scene, step, stride, horizon)
    i = scene.sdc_index
    mask = inside & scene.valid[i, steps]
    out = np.zeros((horizon, 3))
    out[:, :2] = to_local(scene.position[i, steps, :2], pose)
    out[:, 2] = wrap_angle(scene.heading[i, steps] - pose[2])
    out[~mask] = 0.0
    return out, mask


def _ground_truth(scene: Scene, step: int, stride: int, pose: np.ndarray, cfg: FrameConfig,
                  truth: Detections, slot_tracks: np.ndarray) -> GroundTruth:
    truth_set, _ = _agent_slots(truth, cfg.num_agent_slots)
    # Future centres of each detected slot's track (false positives and padding: masked).
    S = cfg.num_agent_slots
    tracks = np.full(S, -1, dtype=np.int64)
    tracks[:len(slot_tracks)] = slot_tracks
    steps, inside = _future_steps(scene, step, stride, MOTION_STEPS)
    rows = np.maximum(tracks, 0)
    fut_mask = (tracks[:, None] >= 0) & inside[None, :] & scene.valid[rows[:, None], steps[None, :]]
    fut = to_local(scene.position[rows[:, None], steps[None, :], :2], pose).astype(np.float32)
    fut[~fut_mask] = 0.0
    ego_future, ego_mask = _ego_future(scene, step, stride, pose, PLAN_STEPS)
    # Agents and map the ego would perceive at each forecast horizon, in this frame.
    f_steps, f_inside = _future_steps(scene, step, stride, FORECAST_STEPS)
    f_valid = f_inside & scene.valid[scene.sdc_index, f_steps]
    agent_sets, map_sets = [], []
    for h in range(FORECAST_STEPS):
        if not f_valid[h]:
            agent_sets.append(_agent_slots(_empty_detections(), S)[0])
            map_sets.append(_map_slots(np.zeros((0, cfg.map_points, 2)), np.zeros(0, np.int64), np.zeros(0),
                                       cfg.num_map_slots))
            continue
        f_pose = ego_pose(scene, int(f_steps[h]))
        rel = relative_pose(pose, f_pose)  # future ego frame expressed in this frame
        aset, _ = _agent_slots(_truth_agents(scene, int(f_steps[h]), f_pose, cfg.agent_range), S)
        aset.anchors[aset.mask] = transform_anchors(aset.anchors[aset.mask], rel).astype(np.float32)
        pts, cls = _map_elements(scene, f_pose, cfg)
        mset = _map_slots(pts, cls, np.ones(len(pts)), cfg.num_map_slots)
        mset.points[mset.mask] = to_parent(mset.points[mset.mask], rel).astype(np.float32)
        agent_sets.append(aset)
        map_sets.append(mset)
    return GroundTruth(agents=truth_set, agent_future=fut, agent_future_mask=fut_mask, ego_future=ego_future,
                       ego_future_mask=ego_mask, future_agents=stack_sets(agent_sets),
                       future_map=stack_sets(map_sets), future_valid=f_valid)


def _empty_detections() -> Detections:
    return Detections(np.zeros((0, 3)), np.ones((0, 3)), np.zeros(0), np.zeros((0, 2)),
                      np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))


def stack_sets(sets: list):
    """Stack AgentSets (or MapSets) along a new leading axis; ``dropped`` becomes an array."""
    cls = type(sets[0])
    return cls(**{f.name: np.stack([getattr(s, f.name) for s in sets]) for f in fields(cls)})


def _resize(s, capacity: int):
    """A slot set cut or padded to ``capacity`` slots (slots are sorted by score: the best stay)."""
    n = s.mask.shape[-1]
    kept = int(s.mask[capacity:].sum()) if n > capacity else 0
    out = {}
    for f in fields(type(s)):
        v = getattr(s, f.name)
        if f.name == "dropped":
            continue
        if n >= capacity:
            out[f.name] = v[:capacity].copy()
        else:
            pad = np.full((capacity - n, *v.shape[1:]), -1 if f.name == "track_id" else 0, dtype=v.dtype)
            out[f.name] = np.concatenate([v, pad])
    return type(s)(**out, dropped=s.dropped + kept)


def resize_frame(frame: Frame, num_agents: int, num_map: int) -> Frame:
    """The frame with its agent and map slots cut or padded to other capacities (drops counted).

    Ground truth is slot-aligned with the original capacities, so it is not carried over.
    """
    return Frame(scene_id=frame.scene_id, step=frame.step, timestamp=frame.timestamp,
                 agents=_resize(frame.agents, num_agents), map=_resize(frame.map, num_map), ego=frame.ego,
                 gt=None, perception=frame.perception)
