"""Checks at the runtime's two inner boundaries: the frame handed to ``Runtime.step``, and
what the stages hand back.

A driving stack may build its frames itself rather than with ``frames.build_frame``, so
:func:`check_frame` checks every frame before anything touches the cache or onnxruntime.
A fault raises ``FrameError(field, fault)`` naming the field (``agents.anchors.log_w``,
``map.points``, ``ego.pose.yaw``, ...), the slot and the value; the runtime is then
unchanged and the next frame continues the stream. What is checked, against the
runtime's config:

- types: a ``Frame`` of ``AgentSet``, ``MapSet`` and ``EgoState``; every array a numpy array;
  ``scene_id`` a str; ``timestamp`` a finite real number (the frame loop refuses one that
  does not increase: :mod:`.rollout`);
- shapes and dtypes: agents ``anchors [S, 11]`` float32, ``cls [S]`` int64, ``track_id [S]``
  int64, ``score [S]`` float32, ``mask [S]`` bool; map ``points [S, Q, 2]`` float32 with Q the
  config's points per polyline, ``cls``/``score``/``mask [S]``; ego ``pose [3]`` float64
  (map-frame coordinates need it), ``velocity``/``acceleration [2]`` and ``size [3]``
  float32 or float64, ``yaw_rate`` and ``center_offset`` real numbers, ``command`` an integer;
- occupied slots (mask True): finite values; centres and map points within
  ``MAX_POSITION`` of the ego; box sides (exp of the log sizes) within
  [``MIN_SIZE``, ``MAX_SIZE``]; (sin, cos) of the yaw a unit vector within
  ``SINCOS_TOLERANCE``; speed at most ``MAX_SPEED``; score in [0, 1]; class in range;
  track ids -1 (no track, any number of times) or >= 0 and then unique;
- the ego: finite; pose within ``MAX_POSE_XY`` of the map origin, yaw within [-2 pi, 2 pi]
  (beyond that it is likely in degrees; inside, angles enter only through sin/cos and
  wrapped differences, so no change is needed); speed, acceleration and yaw rate within
  ``MAX_SPEED``, ``MAX_ACCELERATION``, ``MAX_YAW_RATE``; box sides within the size bounds;
  ``|center_offset| <= MAX_CENTER_OFFSET``; command one of the three (``spec.COMMANDS``).

The bounds are plausibility bounds, several times beyond anything in the shipped scenes
(ego-frame positions there stay within 50 m, ego accelerations reach 150 m/s^2 in
converter artefacts, yaw rates 6 rad/s); they keep garbage from reaching the graphs.

Documented handlings (counted in the ``StepResult``, never silent; the caller's frame is
never modified: the runtime works on a copy):

- **overflow**: more slots than the config's capacity. The occupied slots with the highest
  scores are kept (ties: lower slot first), in their original order
  (``frames.resize_frame`` then cuts); the rest are dropped and counted in
  ``StepResult.dropped``, and ``StepResult.input_slots`` maps each result slot to the
  input's slot. A frame sorted by score, as ``build_frame`` writes it, keeps its first slots.
- **fewer slots** than the capacity: empty slots are appended (``handled["agents.padded"]``
  counts them); result slot i is the input's slot i.
- **unoccupied slots**: their contents are never read; they are reset to the frame
  builder's padding (zeros, class 0, track id -1, score 0) and the slots whose contents
  differed are counted (``handled["agents.padding_reset"]``), since stale values there
  could otherwise reach the attention (a NaN key poisons a row even when masked) and the
  track-id association of the cache.

:func:`check_rollout` and :func:`check_selection` refuse non-finite stage outputs, forecasts
and plans with :class:`RuntimeFault` naming the stage and the output, so a returned plan is
never NaN.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass, field

import numpy as np

from .config import ModelConfig
from .contracts import CONTRACTS
from .errors import FrameError, RuntimeFault
from .frames import AgentSet, EgoState, Frame, MapSet, resize_frame
from .spec import AGENT_ANCHOR_FIELDS, ANCHOR_LOG_SIZE, ANCHOR_SIN_COS, ANCHOR_VXY, ANCHOR_XYZ, COMMANDS

MAX_POSITION = 1000.0  # m: agent centres (x, y, z) and map points, ego frame
MAX_POSE_XY = 1.0e7  # m: the ego pose in the map frame (UTM-sized coordinates fit)
MAX_HEADING = 2 * np.pi  # rad: the ego pose's yaw
MIN_SIZE, MAX_SIZE = 0.01, 100.0  # m: every box side (agents: exp of the log sizes; the ego)
MAX_SPEED = 100.0  # m/s: agent (vx, vy) and |vz|, the ego's speed
MAX_ACCELERATION = 1000.0  # m/s^2: the ego
MAX_YAW_RATE = 50.0  # rad/s: the ego
MAX_CENTER_OFFSET = 10.0  # m: ego reference point to box centre
SINCOS_TOLERANCE = 0.01  # | ||(sin, cos)|| - 1 | of an agent's yaw

_LOG_MIN, _LOG_MAX = float(np.log(MIN_SIZE)), float(np.log(MAX_SIZE))
_FIELD = range(len(AGENT_ANCHOR_FIELDS))  # a field's column; a spec slice of it: the columns of a group
_VZ = AGENT_ANCHOR_FIELDS.index("vz")
_F32, _F64, _I64, _BOOL = np.dtype(np.float32), np.dtype(np.float64), np.dtype(np.int64), np.dtype(bool)


@dataclass
class CheckedFrame:
    """A frame as the runtime runs it: a copy at the config's capacities, padding canonical."""

    frame: Frame
    dropped: dict[str, int]  # "agents", "map": occupied slots cut for capacity (lowest scores)
    handled: dict[str, int] = field(default_factory=dict)  # every other handling applied, with its count
    input_slots: dict[str, np.ndarray] = field(default_factory=dict)  # set that was cut -> input slot per slot


# --------------------------------------------------------------------------------------
# the frame


def check_frame(frame: Frame, cfg: ModelConfig) -> CheckedFrame:
    """Check ``frame`` against ``cfg`` (see the module docstring); a ``FrameError`` on any fault."""
    if not isinstance(frame, Frame):
        raise FrameError("frame", f"is {type(frame).__name__}, expected runtime.frames.Frame")
    for name, cls in (("agents", AgentSet), ("map", MapSet), ("ego", EgoState)):
        if not isinstance(getattr(frame, name), cls):
            raise FrameError(name, f"is {type(getattr(frame, name)).__name__}, expected {cls.__name__}")
    if not isinstance(frame.scene_id, str):
        raise FrameError("scene_id", f"is {type(frame.scene_id).__name__}, expected str")
    timestamp = _real(frame.timestamp, "timestamp")
    agents = _check_agents(frame.agents, cfg)
    map_set = _check_map(frame.map, cfg)
    ego = _check_ego(frame.ego, cfg)

    handled: dict[str, int] = {}
    agents, agent_slots = _fit(agents, cfg.num_agents, "agents", handled)
    map_set, map_slots = _fit(map_set, cfg.num_map, "map", handled)
    staged = Frame(scene_id=frame.scene_id, step=frame.step, timestamp=timestamp, agents=agents, map=map_set,
                   ego=ego, gt=None, perception=frame.perception)
    out = resize_frame(staged, cfg.num_agents, cfg.num_map)
    dropped = {"agents": int(out.agents.dropped), "map": int(out.map.dropped)}
    for name, n in dropped.items():
        if n:
            handled[f"{name}.dropped"] = n
    slots = {k: v for k, v in (("agents", agent_slots), ("map", map_slots)) if v is not None}
    return CheckedFrame(out, dropped, handled, slots)


def _real(value, field: str, hi: float | None = None) -> float:
    """A finite real scalar (python or numpy; not bool), optionally with ``|value| <= hi``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise FrameError(field, f"is {type(value).__name__}, expected a real number")
    v = float(value)
    if not np.isfinite(v):
        raise FrameError(field, f"non-finite value {v}")
    if hi is not None and abs(v) > hi:
        raise FrameError(field, f"{v:.6g} outside [-{hi:g}, {hi:g}]")
    return v


def _array(value, field: str, dtypes: tuple[np.dtype, ...], shape: tuple, dims: dict[str, int]) -> np.ndarray:
    """``value`` as a numpy array of one of ``dtypes`` and ``shape`` (ints, or names bound on first use)."""
    if not isinstance(value, np.ndarray):
        raise FrameError(field, f"is {type(value).__name__}, expected a numpy array")
    if value.dtype not in dtypes:
        raise FrameError(field, f"dtype {value.dtype.str if value.dtype.byteorder == '>' else value.dtype}, "
                         f"expected {' or '.join(str(d) for d in dtypes)}")
    want = [dims.get(d, None) if isinstance(d, str) else d for d in shape]
    ok = value.ndim == len(shape) and all(w is None or w == s for w, s in zip(want, value.shape))
    if not ok:
        names = ", ".join(str(d) if isinstance(d, int) or d not in dims else f"{d}={dims[d]}" for d in shape)
        raise FrameError(field, f"shape {list(value.shape)}, expected [{names}]")
    for d, s in zip(shape, value.shape):
        if isinstance(d, str):
            dims.setdefault(d, s)
    return value


def _first(bad: np.ndarray, field: str, values: np.ndarray, what: str) -> None:
    """Raise naming the first occupied slot where ``bad [S]`` holds."""
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        v = values[i]
        shown = np.array2string(np.asarray(v), precision=4) if np.ndim(v) else f"{float(v):.6g}"
        raise FrameError(field, f"{shown} in occupied slot {i}: {what}")


def _check_agents(a: AgentSet, cfg: ModelConfig) -> AgentSet:
    dims: dict[str, int] = {}
    anchors = _array(a.anchors, "agents.anchors", (_F32,), ("S", len(AGENT_ANCHOR_FIELDS)), dims)
    cls = _array(a.cls, "agents.cls", (_I64,), ("S",), dims)
    track = _array(a.track_id, "agents.track_id", (_I64,), ("S",), dims)
    score = _array(a.score, "agents.score", (_F32,), ("S",), dims)
    mask = _array(a.mask, "agents.mask", (_BOOL,), ("S",), dims)
    occ = mask
    finite = np.isfinite(anchors)
    for j, name in enumerate(AGENT_ANCHOR_FIELDS):
        _first(occ & ~finite[:, j], f"agents.anchors.{name}", anchors[:, j], "non-finite value")
    for j in _FIELD[ANCHOR_XYZ]:
        _first(occ & (np.abs(anchors[:, j]) > MAX_POSITION), f"agents.anchors.{AGENT_ANCHOR_FIELDS[j]}",
               anchors[:, j], f"outside [-{MAX_POSITION:g}, {MAX_POSITION:g}] m of the ego")
    for j in _FIELD[ANCHOR_LOG_SIZE]:
        outside = (anchors[:, j] < _LOG_MIN) | (anchors[:, j] > _LOG_MAX)
        _first(occ & outside, f"agents.anchors.{AGENT_ANCHOR_FIELDS[j]}", anchors[:, j],
               f"log size outside [ln {MIN_SIZE:g}, ln {MAX_SIZE:g}] (box sides must lie in "
               f"[{MIN_SIZE:g}, {MAX_SIZE:g}] m; zero or negative sizes have no log)")
    sin_cos, vxy = anchors[:, ANCHOR_SIN_COS], anchors[:, ANCHOR_VXY]
    norm = np.hypot(*sin_cos.astype(np.float64).T)
    _first(occ & (np.abs(norm - 1.0) > SINCOS_TOLERANCE), "agents.anchors.sin_yaw,cos_yaw", sin_cos,
           f"(sin, cos) of the yaw has norm off 1 by more than {SINCOS_TOLERANCE:g}")
    speed = np.hypot(*vxy.astype(np.float64).T)
    _first(occ & (speed > MAX_SPEED), "agents.anchors.vx,vy", vxy, f"speed above {MAX_SPEED:g} m/s")
    _first(occ & (np.abs(anchors[:, _VZ]) > MAX_SPEED), "agents.anchors.vz", anchors[:, _VZ],
           f"outside [-{MAX_SPEED:g}, {MAX_SPEED:g}] m/s")
    _first(occ & ~((score >= 0) & (score <= 1)), "agents.score", score, "must be a confidence in [0, 1]")
    n_cls = cfg.num_agent_classes
    _first(occ & ((cls < 0) | (cls >= n_cls)), "agents.cls", cls, f"class outside [0, {n_cls - 1}]")
    _first(occ & (track < -1), "agents.track_id", track, "must be -1 (no track) or >= 0")
    ids = track[occ & (track >= 0)]
    if len(ids) != len(np.unique(ids)):
        values, counts = np.unique(ids, return_counts=True)
        dup = int(values[counts > 1][0])
        where = np.flatnonzero(occ & (track == dup)).tolist()
        raise FrameError("agents.track_id", f"track id {dup} in occupied slots {where}: each track may fill one "
                         "slot (-1 marks detections without a track)")
    return AgentSet(anchors, cls, track, score, mask)


def _check_map(m: MapSet, cfg: ModelConfig) -> MapSet:
    dims: dict[str, int] = {}
    points = _array(m.points, "map.points", (_F32,), ("S", cfg.map_points, 2), dims)
    cls = _array(m.cls, "map.cls", (_I64,), ("S",), dims)
    score = _array(m.score, "map.score", (_F32,), ("S",), dims)
    mask = _array(m.mask, "map.mask", (_BOOL,), ("S",), dims)
    occ = mask
    for bad, what in ((~np.isfinite(points), "non-finite value"),
                      (np.abs(points) > MAX_POSITION, f"outside [-{MAX_POSITION:g}, {MAX_POSITION:g}] m of the ego")):
        bad = bad.any(axis=-1) & occ[:, None]  # [S, Q]
        if bad.any():
            i, q = (int(k) for k in np.argwhere(bad)[0])
            raise FrameError("map.points", f"point {q} {np.array2string(points[i, q], precision=4)} of occupied "
                             f"slot {i}: {what}")
    _first(occ & ~((score >= 0) & (score <= 1)), "map.score", score, "must be a confidence in [0, 1]")
    n_cls = cfg.num_map_classes
    _first(occ & ((cls < 0) | (cls >= n_cls)), "map.cls", cls, f"class outside [0, {n_cls - 1}]")
    return MapSet(points, cls, score, mask)


def _vector(value, field: str, n: int, dtypes: tuple[np.dtype, ...], names: tuple[str, ...]) -> np.ndarray:
    v = _array(value, field, dtypes, (n,), {})
    bad = ~np.isfinite(v)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise FrameError(f"{field}.{names[j]}", f"non-finite value {v[j]}")
    return v.astype(np.float64)


def _check_ego(e: EgoState, cfg: ModelConfig) -> EgoState:
    floats = (_F32, _F64)
    pose = _vector(e.pose, "ego.pose", 3, (_F64,), ("x", "y", "yaw"))
    for j, name in enumerate(("x", "y")):
        if abs(pose[j]) > MAX_POSE_XY:
            raise FrameError(f"ego.pose.{name}", f"{pose[j]:.6g} m outside [-{MAX_POSE_XY:g}, {MAX_POSE_XY:g}] m")
    if abs(pose[2]) > MAX_HEADING:
        raise FrameError("ego.pose.yaw", f"{pose[2]:.6g} rad outside [-2 pi, 2 pi]: radians expected (degrees?)")
    velocity = _vector(e.velocity, "ego.velocity", 2, floats, ("vx", "vy"))
    if np.hypot(*velocity) > MAX_SPEED:
        raise FrameError("ego.velocity", f"speed {np.hypot(*velocity):.6g} m/s above {MAX_SPEED:g} m/s")
    acceleration = _vector(e.acceleration, "ego.acceleration", 2, floats, ("ax", "ay"))
    if np.hypot(*acceleration) > MAX_ACCELERATION:
        raise FrameError("ego.acceleration", f"{np.hypot(*acceleration):.6g} m/s^2 above {MAX_ACCELERATION:g} m/s^2")
    yaw_rate = _real(e.yaw_rate, "ego.yaw_rate", hi=MAX_YAW_RATE)
    size = _vector(e.size, "ego.size", 3, floats, ("length", "width", "height"))
    bad = (size < MIN_SIZE) | (size > MAX_SIZE)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise FrameError(f"ego.size.{('length', 'width', 'height')[j]}", f"{size[j]:.6g} m outside "
                         f"[{MIN_SIZE:g}, {MAX_SIZE:g}] m")
    offset = _real(e.center_offset, "ego.center_offset", hi=MAX_CENTER_OFFSET)
    command = e.command
    if isinstance(command, (bool, np.bool_)) or not isinstance(command, numbers.Integral):
        raise FrameError("ego.command", f"is {type(command).__name__}, expected an integer index into {COMMANDS}")
    if not 0 <= int(command) < cfg.num_commands:
        raise FrameError("ego.command", f"{int(command)} outside [0, {cfg.num_commands - 1}] "
                         f"({', '.join(f'{i}: {c}' for i, c in enumerate(COMMANDS))})")
    return EgoState(pose=pose.copy(), velocity=velocity, acceleration=acceleration, yaw_rate=yaw_rate,
                    command=int(command), size=size, center_offset=offset)


def _fit(s, capacity: int, name: str, handled: dict[str, int]):
    """A canonical copy of a checked set, reordered so that cutting to ``capacity`` keeps the best.

    Returns the set (still of its own length; ``resize_frame`` cuts or pads it) and, when
    slots will be cut, the input slot of each kept slot.
    """
    occ = s.mask
    free = ~occ
    vals = {k: v for k, v in vars(s).items() if isinstance(v, np.ndarray)}
    geometry = vals.pop("anchors", None) if "anchors" in vals else vals.pop("points")
    flat = geometry.reshape(len(occ), int(np.prod(geometry.shape[1:])))  # explicit width: S may be 0
    stale = (flat != 0).any(axis=1) | (vals["cls"] != 0) | (vals["score"] != 0)
    if "track_id" in vals:
        stale |= vals["track_id"] != -1
    n_stale = int((free & stale).sum())
    if n_stale:
        handled[f"{name}.padding_reset"] = n_stale
    out = {}
    for k, v in vars(s).items():
        if not isinstance(v, np.ndarray):
            continue
        pad = -1 if k == "track_id" else 0
        c = np.array(v, order="C", copy=True)
        c[free] = pad
        if k == "mask":
            c[free] = False
        out[k] = c
    n = len(occ)
    kept = None
    if n > capacity:
        order = np.lexsort((np.arange(n), -out["score"].astype(np.float64), free))  # occupied, best score, slot
        kept = np.sort(order[:capacity])
        rest = np.setdiff1d(np.arange(n), kept, assume_unique=True)
        out = {k: v[np.concatenate([kept, rest])] for k, v in out.items()}
    elif n < capacity:
        handled[f"{name}.padded"] = capacity - n
    return type(s)(**out, dropped=0), kept


# --------------------------------------------------------------------------------------
# what the stages and the selection hand back

def _rollout_stage(name: str) -> str:
    """The stage of an output in a rollout step (dreamer outputs merged with FMP outputs; FMP's win)."""
    if name == "features" or name in CONTRACTS["future_planner"].output_names:
        return "future_planner"  # "features": the step's feature stack, from FMP outputs
    return "dreamer_step" if name in CONTRACTS["dreamer_step"].output_names else "rollout"


def _finite(stage: str, name: str, value) -> None:
    v = np.asarray(value)
    if v.dtype.kind == "f" and not np.isfinite(v).all():
        bad = ~np.isfinite(v)
        raise RuntimeFault(stage, name, f"{int(bad.sum())} non-finite value(s) of {v.size}, first at index "
                           f"{tuple(int(i) for i in np.argwhere(bad)[0])}")


def check_rollout(rollout) -> None:
    """Refuse non-finite stage outputs or forecasts (``RuntimeFault`` naming the stage and the output).

    Run before the trajectory selection, so that fcl never sees a non-finite box.
    """
    for name, v in rollout.base.items():
        _finite("baseline_head", name, v)
    for j, step in enumerate(rollout.future):
        for name, v in step.items():
            _finite(f"{_rollout_stage(name)} (rollout step {j + 1})", name, v)
    for name, v in rollout.refined_motion.items():
        _finite("motion_refiner", name, v)
    for name, v in rollout.refined_plan.items():
        _finite("planning_refiner", name, v)
    for name in ("future_pose", "forecast_agent_anchor", "forecast_map_points"):
        _finite("rollout", name, getattr(rollout, name))


def check_selection(selection) -> None:
    """Refuse a non-finite candidate, adjustment or selected plan (``RuntimeFault``)."""
    for cand in selection.candidates.values():
        _finite("selection", f"candidates.{cand.name}.trajectory", cand.trajectory)
        _finite("selection", f"candidates.{cand.name}.sav", cand.sav)
        _finite("selection", f"candidates.{cand.name}.scl", cand.scl)
    _finite("selection", "adjusted", selection.adjusted)
