"""Safety geometry with python-fcl: collisions, Safety Adjustment Vectors (SAV), the SCL value.

Boxes are ``(x, y, yaw, length, width)`` rows in the ego frame (float64). They become fcl
boxes that are tall prisms, so that penetration is always resolved in the ground plane.

SAV of one ego trajectory (``tau [P, 2]`` of the ego reference point) against agent
boxes ``[P, K, 5]``: at step t the ego box sits at ``tau_t`` plus ``center_offset`` along
its heading ``psi_t`` (:func:`plan_headings`, the heading the evaluation's box-collision
protocol gives a plan, so ATS checks the boxes that protocol scores). For every agent box, ``d_k`` is the
signed distance (fcl distance when disjoint; minus the penetration depth of fcl's
collision query with contacts when overlapping, which for two boxes is the exact minimum
translation) and ``n_k`` the unit vector pushing the ego away (disjoint: from the agent's
nearest point to the ego's; overlapping: against the contact normal). fcl's signed-distance
query is not used for overlaps: its EPA witness points vary with the process's heap state
(by ~1e-13 m where faces are parallel), which made identical runtimes differ bitwise.
Then ``v_t = sum_{k: d_k < theta} (theta - d_k) n_k`` — the first-order minimum
perturbation that puts the ego at least theta from every agent — and
``SCL = sum_t ||v_t|| / #{t : v_t != 0}`` (0 when no step needs adjusting). The PyTorch
twin used in training (``models/training/scl.py``) implements the same definition.
"""
from __future__ import annotations

import math

import fcl
import numpy as np

THETA = 0.5  # metres of clearance the adjustment asks for
MIN_HEADING_STEP = 0.2  # metres: shorter steps keep the previous heading
STATIONARY_PLAN = 0.5  # metres: a plan ending this close to its first point heads straight on (yaw 0)
_PRISM_HEIGHT = 100.0


def trajectory_headings(traj: np.ndarray, start: np.ndarray | None = None,
                        start_yaw: np.ndarray | float = 0.0, min_step: float = MIN_HEADING_STEP,
                        valid: np.ndarray | None = None) -> np.ndarray:
    """Heading at each waypoint of ``traj [..., P, 2]``: the direction from the previous waypoint
    (``start``, default the origin, before the first); a step shorter than ``min_step`` keeps
    the previous heading (``start_yaw`` before the first move). ``valid [..., P]``: waypoints
    that exist; a step to or from one that does not keeps the previous heading too."""
    traj = np.asarray(traj, dtype=np.float64)
    steps = traj.copy()
    steps[..., 1:, :] -= traj[..., :-1, :]
    if start is not None:
        steps[..., 0, :] -= start
    sx, sy = steps[..., 0], steps[..., 1]
    moving = sx * sx + sy * sy >= min_step ** 2
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        moving &= valid
        moving[..., 1:] &= valid[..., :-1]
    raw = np.arctan2(sy, sx)
    last = np.where(moving, np.arange(traj.shape[-2]), -1)  # the last moving step so far
    np.maximum.accumulate(last, axis=-1, out=last)
    flat = raw.reshape(-1, raw.shape[-1])
    carried = flat[np.arange(len(flat))[:, None], np.maximum(last, 0).reshape(flat.shape)].reshape(raw.shape)
    return np.where(last >= 0, carried, np.asarray(start_yaw, np.float64)[..., None])


def plan_headings(traj: np.ndarray) -> np.ndarray:
    """The ego's heading at each waypoint of plans ``traj [..., P, 2]`` that start after the
    origin, as SparseDrive's ``get_yaw`` (the box-collision protocol): the direction of the
    central difference (the origin before the first waypoint, a backward difference at the
    last); 0 along a plan whose last point lies within ``STATIONARY_PLAN`` of its first.
    A plan that creeps backwards therefore heads backwards, its box turned about the
    reference point."""
    traj = np.asarray(traj, dtype=np.float64)
    path = np.concatenate([np.zeros_like(traj[..., :1, :]), traj], axis=-2)  # [..., P + 1, 2]
    d = np.concatenate([path[..., 2:, :] - path[..., :-2, :], path[..., -1:, :] - path[..., -2:-1, :]], axis=-2)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    still = np.linalg.norm(traj[..., -1, :] - traj[..., 0, :], axis=-1) < STATIONARY_PLAN
    return np.where(still[..., None], 0.0, yaw)


def ego_boxes(traj: np.ndarray, size: tuple[float, float], center_offset: float) -> np.ndarray:
    """Ego boxes ``[..., P, 5]`` along plans ``[..., P, 2]`` of its reference point (:func:`plan_headings`)."""
    traj = np.asarray(traj, dtype=np.float64)
    out = np.empty(traj.shape[:-1] + (5,))
    out[..., 2] = yaw = plan_headings(traj)
    out[..., 0] = traj[..., 0] + center_offset * np.cos(yaw)
    out[..., 1] = traj[..., 1] + center_offset * np.sin(yaw)
    out[..., 3:] = size
    return out


def _place(obj: fcl.CollisionObject, box: np.ndarray, t: np.ndarray, q: np.ndarray) -> None:
    """Move ``obj`` to box row ``box``: its centre and its yaw as a quaternion about z, written
    into ``t [3]`` and ``q [4]`` (reused by a pool: cheaper than a new ``fcl.Transform``)."""
    half = 0.5 * float(box[2])
    t[0], t[1], q[0], q[3] = box[0], box[1], math.cos(half), math.sin(half)
    obj.setTranslation(t)
    obj.setQuatRotation(q)


def box_object(box: np.ndarray) -> fcl.CollisionObject:
    """A new fcl object for one box row ``(x, y, yaw, length, width)``."""
    obj = fcl.CollisionObject(fcl.Box(box[3], box[4], _PRISM_HEIGHT), fcl.Transform())
    _place(obj, box, np.zeros(3), np.zeros(4))
    return obj


class BoxPool:
    """fcl box objects reused from frame to frame.

    python-fcl 0.7 leaks 32 bytes for every CollisionObject it frees (its destructor calls
    free() instead of delete), about 50 objects a frame here; a runtime therefore keeps its
    objects and resizes and moves them. ``reset()`` at the start of a frame makes all of them
    available again (objects handed out before must not be used after that).
    """

    def __init__(self):
        self._items: list[tuple[fcl.Box, fcl.CollisionObject]] = []
        self._used = 0
        self._translation, self._quaternion = np.zeros(3), np.zeros(4)  # reused by every placement

    def reset(self) -> None:
        self._used = 0

    def get(self, box: np.ndarray) -> fcl.CollisionObject:
        if self._used == len(self._items):
            geom = fcl.Box(1.0, 1.0, _PRISM_HEIGHT)
            self._items.append((geom, fcl.CollisionObject(geom, fcl.Transform())))
        geom, obj = self._items[self._used]
        self._used += 1
        geom.side = (float(box[3]), float(box[4]), _PRISM_HEIGHT)
        geom.computeLocalAABB()
        _place(obj, box, self._translation, self._quaternion)
        return obj


def _make(pool: BoxPool | None):
    return pool.get if pool is not None else box_object


_DISTANCE = fcl.DistanceRequest(enable_nearest_points=True)
_CONTACT = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)
_COLLIDE = fcl.CollisionRequest()


def _overlaps(ego: fcl.CollisionObject, agent: fcl.CollisionObject) -> bool:
    """fcl's plain collision query: the one answer to "do these boxes overlap" (touching counts)."""
    return fcl.collide(ego, agent, _COLLIDE, fcl.CollisionResult()) > 0


def signed_distance(ego: fcl.CollisionObject, agent: fcl.CollisionObject,
                    may_overlap: bool = True) -> tuple[float, np.ndarray]:
    """``(d, n)``: signed distance and the unit push direction of the ego (see module docstring);
    ``may_overlap=False`` (the boxes are known apart) skips the collision query.

    Boxes that just touch have no nearest-point direction: the push then runs from the
    agent's centre to the ego's.
    """
    d, nx, ny, _ = _signed_query(ego, agent, may_overlap)
    return d, np.array([nx, ny])


def _signed_query(ego: fcl.CollisionObject, agent: fcl.CollisionObject,
                  may_overlap: bool) -> tuple[float, float, float, bool]:
    """:func:`signed_distance` as scalars ``(d, nx, ny, overlapping)``, ``overlapping`` the answer
    of :func:`_overlaps` (the one :func:`collisions` asks; False when skipped)."""
    contact = fcl.CollisionResult()
    penetrating = may_overlap and fcl.collide(ego, agent, _CONTACT, contact) > 0
    # boxes that just touch: the query with contacts can find no contact where the plain one
    # counts a collision (never the other way round), so the plain one decides those
    overlapping = penetrating or (may_overlap and _overlaps(ego, agent))
    if penetrating:
        c = contact.contacts[0]  # normal: from the ego towards the agent
        d, (px, py, _) = -float(c.penetration_depth), -c.normal
    else:
        res = fcl.DistanceResult()
        d = float(fcl.distance(ego, agent, _DISTANCE, res))
        (ex, ey, _), (ax, ay, _) = res.nearest_points  # scalar math: a dozen of these per frame
        px, py = ex - ax, ey - ay
    if math.hypot(px, py) < 1e-9:
        (ex, ey, _), (ax, ay, _) = ego.getTranslation(), agent.getTranslation()
        px, py = ex - ax, ey - ay
    norm = math.hypot(px, py)
    return (d, px / norm, py / norm, overlapping) if norm > 1e-12 else (d, 1.0, 0.0, overlapping)


class EgoObjects:
    """fcl objects of ego boxes ``[P, 5]``, each made when first needed (most steps have no agent
    near enough to need one)."""

    def __init__(self, boxes: np.ndarray, pool: BoxPool | None = None):
        self.boxes = boxes
        self._make = _make(pool)
        self._objects: dict[int, fcl.CollisionObject] = {}

    def __getitem__(self, t: int) -> fcl.CollisionObject:
        obj = self._objects.get(t)
        if obj is None:
            obj = self._objects[t] = self._make(self.boxes[t])
        return obj


_NEAR_SLACK = 1e-6  # m: boxes that touch to rounding count as near (fcl decides)
_REFINE_BELOW = 1.0  # m: bounding circles closer than this get the separating-axis gap


def separation(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """``[C, P, K]``: a lower bound of the distance between ego box ``ego[c, t]`` and agent box
    ``agents[t, k]`` (ego ``[C, P, 5]`` or ``[P, 5]``; agents ``[P, K, 5]``) that is <= 0 exactly
    when they overlap, to screen the pairs fcl has to measure: the largest gap between the
    boxes' projections onto their four axes (separating axes) where their bounding circles
    come within ``_REFINE_BELOW``, the gap between the circles elsewhere (most pairs: far apart)."""
    e = ego.reshape(-1, *ego.shape[-2:])  # [C, P, 5]
    dx, dy = agents[None, ..., 0] - e[..., None, 0], agents[None, ..., 1] - e[..., None, 1]  # [C, P, K]
    sep = np.sqrt(dx * dx + dy * dy)  # (np.hypot is several times slower)
    sep -= 0.5 * np.sqrt(e[..., 3] ** 2 + e[..., 4] ** 2)[..., None]
    sep -= 0.5 * np.sqrt(agents[..., 3] ** 2 + agents[..., 4] ** 2)
    c, t, k = np.nonzero(sep < _REFINE_BELOW)
    sep[c, t, k] = _axis_gap(e[c, t], agents[t, k], dx[c, t, k], dy[c, t, k])
    return sep


def _axis_gap(e: np.ndarray, a: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Separating-axis gap of box rows ``e`` and ``a`` (``[n, 5]``; centre offset ``dx, dy``)."""
    el, ew, al, aw = 0.5 * e[:, 3], 0.5 * e[:, 4], 0.5 * a[:, 3], 0.5 * a[:, 4]
    ce, se, ca, sa = np.cos(e[:, 2]), np.sin(e[:, 2]), np.cos(a[:, 2]), np.sin(a[:, 2])
    c, s = np.abs(ce * ca + se * sa), np.abs(se * ca - ce * sa)  # |cos|, |sin| of the relative yaw
    gaps = (np.abs(dx * ce + dy * se) - el - al * c - aw * s,
            np.abs(dy * ce - dx * se) - ew - al * s - aw * c,
            np.abs(dx * ca + dy * sa) - al - el * c - ew * s,
            np.abs(dy * ca - dx * sa) - aw - el * s - ew * c)
    return np.maximum(np.maximum(gaps[0], gaps[1]), np.maximum(gaps[2], gaps[3]))


def separations(ego: np.ndarray, forecasts: list["Obstacles"]) -> list[np.ndarray]:
    """:func:`separation` of ego boxes ``[C, P, 5]`` from the boxes of each forecast (``[C, P, K_f]``
    each), computed in one call over all of them (numpy's per-call overhead dominates here)."""
    sep = separation(ego, np.concatenate([f.boxes for f in forecasts], axis=1))
    return np.split(sep, np.cumsum([f.boxes.shape[1] for f in forecasts])[:-1], axis=2)


def near_each(sep: np.ndarray, mask: np.ndarray, margin: float) -> np.ndarray:
    """``[C, P, K]``: per ego trajectory, the agent boxes whose :func:`separation` ``sep`` may be
    within ``margin`` of the ego box at that step. No pair closer than ``margin`` is left out."""
    return mask & (sep < margin + _NEAR_SLACK)


class Obstacles:
    """Agent boxes ``[P, K, 5]`` of one forecast; their fcl objects are made once, when first needed
    (from ``pool`` if given)."""

    def __init__(self, boxes: np.ndarray, mask: np.ndarray, pool: BoxPool | None = None):
        self.boxes, self.mask = np.asarray(boxes, np.float64), np.asarray(mask, bool)
        self._objects: dict[tuple[int, int], fcl.CollisionObject] = {}
        self._make = _make(pool)

    def object(self, t: int, k: int) -> fcl.CollisionObject:
        obj = self._objects.get((t, k))
        if obj is None:
            obj = self._objects[(t, k)] = self._make(self.boxes[t, k])
        return obj

    def assess(self, ego: np.ndarray, theta: float = THETA, ego_objects: list[EgoObjects] | None = None,
               sep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Safety Adjustment Vectors ``[C, P, 2]`` of the C trajectories of ego boxes ``[C, P, 5]``
        (``[P, 2]`` of ``[P, 5]``; see the module docstring) and ``[C, P]`` (``[P]``): does the ego
        box overlap one of the boxes (fcl's collision query, which the SAV makes of every pair the
        separation screen cannot rule out; needs ``theta > 0``). ``ego_objects``: their fcl objects,
        one :class:`EgoObjects` per trajectory, ``sep``: ``[C, P, K]`` separations, if made already."""
        if not theta > 0:
            raise ValueError(f"theta must be > 0 m, got {theta}")
        egos = ego.reshape(-1, *ego.shape[-2:])
        objs = [EgoObjects(e) for e in egos] if ego_objects is None else ego_objects
        sep = separation(egos, self.boxes) if sep is None else sep
        out = np.zeros(egos.shape[:2] + (2,))
        hit = np.zeros(egos.shape[:2], bool)
        for c, t, k in np.argwhere(near_each(sep, self.mask, theta)).tolist():
            d, nx, ny, overlapping = _signed_query(objs[c][t], self.object(t, k), sep[c, t, k] <= _NEAR_SLACK)
            hit[c, t] |= overlapping
            if d < theta:
                out[c, t, 0] += (theta - d) * nx
                out[c, t, 1] += (theta - d) * ny
        return out.reshape(ego.shape[:-1] + (2,)), hit.reshape(ego.shape[:-1])


def collisions(forecasts: list[Obstacles], egos: np.ndarray, ego_objects: list[EgoObjects]) -> np.ndarray:
    """``[C, P]``: does ego box ``egos[c, t]`` overlap an agent box of any forecast at step t? fcl's
    collision query decides every pair the separation screen leaves, until a step's first hit. No
    broadphase manager: the screen already is one, and building a manager per step cost more than
    the few queries."""
    egos = egos.reshape(-1, *egos.shape[-2:])
    hit = np.zeros(egos.shape[:2], bool)
    for f, sep in zip(forecasts, separations(egos, forecasts)):
        for c, t, k in np.argwhere(near_each(sep, f.mask, 0.0)).tolist():
            if not hit[c, t]:
                hit[c, t] = _overlaps(ego_objects[c][t], f.object(t, k))
    return hit


def sav_vectors(ego_xy: np.ndarray, ego_size: tuple[float, float], center_offset: float, agent_boxes: np.ndarray,
                agent_mask: np.ndarray, theta: float = THETA) -> np.ndarray:
    """Safety Adjustment Vectors ``[P, 2]`` of an ego trajectory against agent boxes ``[P, K, 5]``."""
    return Obstacles(agent_boxes, agent_mask).assess(ego_boxes(ego_xy, ego_size, center_offset), theta)[0]


def scl(vectors: np.ndarray) -> float | np.ndarray:
    """Safety-Critical Loss value: mean norm of the non-zero adjustment vectors ``[..., P, 2]``
    (0 if none); a float for one trajectory, an array over the leading axes for several."""
    norms = np.linalg.norm(vectors, axis=-1)
    active = (norms > 0).sum(axis=-1)
    value = np.where(active > 0, norms.sum(axis=-1) / np.maximum(active, 1), 0.0)
    return float(value) if value.ndim == 0 else value
