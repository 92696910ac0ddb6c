"""Safe loading and validation of ScenarioNet scene files.

A ScenarioNet scene is one pickled dict. Pickles can run code, so scenes are read with a
restricted unpickler that reconstructs numpy arrays and plain builtins only. The dict is
then validated and normalised into a :class:`Scene` of flat float64 arrays. Converters
differ in small ways; the accepted variations are normalised and recorded in
``Scene.notes`` (never silently): polylines as lists of tuples or ``[N, 2]``, sizes as
``[T]`` or ``[T, 1]``, planar positions (z = 0), 3-D velocities (the vertical one ignored),
tracks without velocities (finite differences of the positions) or heights (1.5 m),
velocities with zeros at track ends, headings in degrees, ego length/width swapped, and
MetaDrive's catch-all types (tracks ``UNSET``, as ScenarioNet's Waymo converter writes them,
and ``TRAFFIC_OBJECT``, read as ``OTHER``; map ``UNKNOWN``, an unknown road line or edge,
read as a boundary as MetaDrive's ``is_road_boundary_line`` does). Content the model has no
input for (stop signs, speed bumps, driveways, traffic-light states) is skipped and counted
in the notes too. Anything else that is malformed raises :class:`SceneError` naming the
scene, the field and the fault.
"""
from __future__ import annotations

import io
import pickle
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SceneError
from .spec import AGENT_CLASSES, NUSCENES_REAR_AXLE_TO_CENTER

# Globals a scene pickle may name: numpy array reconstruction and a few plain builtins.
_SAFE_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
}

_NUMPY2 = np.lib.NumpyVersion(np.__version__) >= "2.0.0"

# Map feature categories kept from a scene, and how ScenarioNet types map onto them.
MAP_FEATURE_CATEGORIES = ("lane", "divider", "ped_crossing", "boundary")
_LANE_TYPES = ("LANE_",)
_DIVIDER_TYPES = ("ROAD_LINE_", "UNKNOWN_LINE")
_BOUNDARY_TYPES = ("ROAD_EDGE_",)
_CROSSWALK_TYPES = ("CROSSWALK",)
# Point-like or area features the sparse map does not use (counted, not kept).
_IGNORED_MAP_TYPES = ("STOP_SIGN", "SPEED_BUMP", "DRIVEWAY")
# MetaDrive's catch-all types (metadrive.type.MetaDriveType), read as one of ours and counted in the notes
_TRACK_TYPE_ALIASES = {"UNSET": "OTHER", "TRAFFIC_OBJECT": "OTHER"}
_MAP_TYPE_ALIASES = {"UNKNOWN": "boundary"}  # MetaDrive's BOUNDARY_UNKNOWN -> a category of ours

_REQUIRED_TOP = ("metadata", "tracks", "map_features")
_MAX_SPEED = 70.0  # m/s; faster than this at a valid step is a fault
_VELOCITY_FIX_MIN_SPEED = 0.5  # m/s; a zero velocity while moving faster is a converter artefact
DEFAULT_HEIGHT = 1.5  # m; the box height of a track without state.height


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, label: str):
        super().__init__(io.BytesIO(data))
        self._label = label

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _SAFE_GLOBALS:
            raise SceneError(self._label, "pickle",
                             f"refused global {module}.{name}: scene files may contain only "
                             "numpy arrays and plain builtins")
        if module.startswith("numpy.core.") and _NUMPY2:  # numpy 2 renamed numpy.core
            module = module.replace("numpy.core.", "numpy._core.")
        return super().find_class(module, name)


def read_pickle(path: str | Path) -> dict:
    """Unpickle a scene file with the restricted unpickler (no code can run)."""
    path = Path(path)
    label = path.name
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SceneError(label, "file", f"cannot read: {exc.strerror or exc}") from exc
    try:
        obj = _RestrictedUnpickler(data, label).load()
    except SceneError:
        raise
    except Exception as exc:  # truncated or not a pickle at all
        raise SceneError(label, "pickle", f"not a readable pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict):
        raise SceneError(label, "pickle", f"top level is {type(obj).__name__}, expected dict")
    return obj


def write_scene(scene: dict, path: str | Path) -> None:
    """Write a ScenarioNet scene dict as the shipped files are written (pickle protocol 4)."""
    Path(path).write_bytes(pickle.dumps(scene, protocol=4))


@dataclass(frozen=True)
class Scene:
    """A validated scene: tracks as dense ``[N, T]`` arrays, map as concatenated polylines.

    Geometry is float64 in the scene's planar map frame (right-handed, z up, headings
    counter-clockwise from +x in radians, wrapped to [-pi, pi]).
    """

    scene_id: str
    dataset: str
    file: str
    ts: np.ndarray  # [T] float64, seconds from 0
    sample_rate: float  # seconds per step
    track_ids: tuple[str, ...]  # [N]
    track_class: np.ndarray  # [N] int64 index into AGENT_CLASSES
    position: np.ndarray  # [N, T, 3] float64: box centres, except the ego (its reference point)
    heading: np.ndarray  # [N, T] float64
    velocity: np.ndarray  # [N, T, 2] float64, m/s, map frame
    size: np.ndarray  # [N, T, 3] float64: length (along heading), width, height
    valid: np.ndarray  # [N, T] bool
    sdc_index: int  # row of the ego track
    ego_center_offset: float  # metres from the ego reference point to its box centre, along heading
    map_category: np.ndarray  # [M] int64 index into MAP_FEATURE_CATEGORIES
    map_points: np.ndarray  # [P, 2] float64, the polylines concatenated
    map_offsets: np.ndarray  # [M + 1] int64: polyline i is map_points[map_offsets[i]:map_offsets[i+1]]
    notes: tuple[str, ...]  # normalisations applied on load, content skipped

    @property
    def num_steps(self) -> int:
        return int(self.ts.shape[0])

    @property
    def duration(self) -> float:
        return float(self.ts[-1] - self.ts[0])

    def polyline(self, i: int) -> np.ndarray:
        """Points [K, 2] of map feature ``i``."""
        return self.map_points[self.map_offsets[i]:self.map_offsets[i + 1]]


def load_scene(path: str | Path) -> Scene:
    """Read, validate and normalise one ScenarioNet scene file."""
    path = Path(path)
    return parse_scene(read_pickle(path), path.name)


def scene_files(folder: str | Path) -> list[Path]:
    """The scene files (``*.pkl``) of a folder, sorted, or a single ``*.pkl`` file; an error if
    there are none."""
    folder = Path(folder)
    if folder.is_file() and folder.suffix == ".pkl":
        return [folder]
    if not folder.is_dir():
        raise SceneError(str(folder), "folder", "does not exist or is neither a folder nor a *.pkl file")
    files = sorted(folder.glob("*.pkl"))
    if not files:
        inner = sorted({f.parent.name for f in folder.glob("*/*.pkl")})
        raise SceneError(str(folder), "folder", "holds no scene files (*.pkl)" + (
            f"; its subfolders {', '.join(inner)} do: name them" if inner else ""))
    return files


# --------------------------------------------------------------------------------------
# validation


class _Checker:
    """Collects the scene label so that every fault names scene and field."""

    def __init__(self, label: str):
        self.label = label
        self.notes: list[str] = []
        self._counts: Counter[str] = Counter()

    def count(self, what: str) -> None:
        """One more of ``what`` (e.g. a track without some field); :meth:`flush_counts` notes them."""
        self._counts[what] += 1

    def flush_counts(self) -> None:
        self.notes += [f"{n} {what}" for what, n in self._counts.items()]
        self._counts.clear()

    def fail(self, field: str, fault: str) -> SceneError:
        return SceneError(self.label, field, fault)

    def array(self, value: Any, field: str, dtype=np.float64) -> np.ndarray:
        if np.iscomplexobj(value):
            raise self.fail(field, "complex values (expected real numbers)")
        try:
            arr = np.asarray(value, dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise self.fail(field, f"not numeric ({type(value).__name__}: {exc})") from exc
        return arr

    def per_step(self, value: Any, field: str, T: int, widths: tuple[int, ...] = ()) -> np.ndarray:
        """Coerce a per-step field to ``[T]`` (no ``widths``; ``[T, 1]`` accepted) or ``[T, w]``
        for one of ``widths``."""
        arr = self.array(value, field)
        if not widths:
            if arr.ndim == 2 and arr.shape[1] == 1:
                arr = arr[:, 0]
            if arr.ndim != 1 or arr.shape[0] != T:
                raise self.fail(field, f"shape {arr.shape}, expected [{T}] or [{T}, 1] (T={T})")
            return arr
        if arr.ndim != 2 or arr.shape[0] != T or arr.shape[1] not in widths:
            raise self.fail(field, f"shape {arr.shape}, expected [{T}, {' or '.join(map(str, widths))}] (T={T})")
        return arr


def parse_scene(raw: dict, file: str = "<memory>") -> Scene:
    """Validate and normalise a raw ScenarioNet dict (see module docstring)."""
    meta = raw.get("metadata")
    scene_id = raw.get("id", meta.get("scenario_id") if isinstance(meta, dict) else None)
    ck = _Checker(f"'{scene_id}' ({file})" if scene_id is not None else file)
    for key in _REQUIRED_TOP:
        if key not in raw:
            raise ck.fail(key, "missing top-level key")
    if not isinstance(meta, dict):
        raise ck.fail("metadata", f"is {type(meta).__name__}, expected dict")
    if not isinstance(raw["tracks"], dict) or not raw["tracks"]:
        raise ck.fail("tracks", "must be a non-empty dict of tracks")
    if not isinstance(raw["map_features"], dict):
        raise ck.fail("map_features", f"is {type(raw['map_features']).__name__}, expected dict")

    ts, sample_rate = _parse_time(raw, meta, ck)
    T = ts.shape[0]
    sdc_id = meta.get("sdc_id")
    if sdc_id is None:
        raise ck.fail("metadata.sdc_id", "missing: the ego (sdc) track must be named")
    sdc_id = str(sdc_id)
    tracks = {str(k): v for k, v in raw["tracks"].items()}
    if len(tracks) != len(raw["tracks"]):
        raise ck.fail("tracks", "track ids collide when read as strings (e.g. 7 and '7')")
    if sdc_id not in tracks:
        raise ck.fail("metadata.sdc_id", f"ego track '{sdc_id}' is not among the tracks")

    ids = tuple(tracks)
    cols = [_parse_track(tid, tracks[tid], T, ck) for tid in ids]
    ck.flush_counts()
    _note_aliases(ck, "tracks", [str(t.get("type")) for t in tracks.values()], _TRACK_TYPE_ALIASES)
    track_class = np.array([c[0] for c in cols], dtype=np.int64)
    position = np.stack([c[1] for c in cols])
    heading = np.stack([c[2] for c in cols])
    velocity = np.stack([c[3] for c in cols])
    size = np.stack([c[4] for c in cols])
    valid = np.stack([c[5] for c in cols])
    sdc_index = ids.index(sdc_id)
    if AGENT_CLASSES[track_class[sdc_index]] != "VEHICLE":
        raise ck.fail(f"tracks['{sdc_id}'].type", "the ego (sdc) track must be a VEHICLE")
    if not valid[sdc_index].any():
        raise ck.fail(f"tracks['{sdc_id}'].state.valid", "the ego is never valid")

    heading = _normalise_headings(heading, valid, ck)
    velocity = _repair_velocities(position, velocity, valid, ts, ck)
    speed = np.linalg.norm(velocity, axis=-1)
    if (speed[valid] > _MAX_SPEED).any():
        n, t = np.argwhere(valid & (speed > _MAX_SPEED))[0]
        derived = "" if "velocity" in tracks[ids[n]]["state"] else " (finite differences of its positions: the " \
            "track has no velocity)"
        raise ck.fail(f"tracks['{ids[n]}'].state.velocity", f"speed {speed[n, t]:.1f} m/s at step {t} "
                      f"exceeds {_MAX_SPEED:.0f} m/s{derived}")
    if (size[valid] <= 0).any():
        n, t = np.argwhere(valid & (size <= 0).any(-1))[0]
        raise ck.fail(f"tracks['{ids[n]}'].state.size", f"non-positive box size {size[n, t].tolist()} at step {t}")
    ego_size = size[sdc_index][valid[sdc_index]]
    if np.median(ego_size[:, 0]) < np.median(ego_size[:, 1]):
        size[sdc_index, :, :2] = size[sdc_index, :, 1::-1]
        ck.notes.append(f"ego length and width were swapped (length {np.median(ego_size[:, 0]):.2f} m "
                        f"< width {np.median(ego_size[:, 1]):.2f} m): swapped back")

    ego_meta = tracks[sdc_id].get("metadata", {}) or {}
    if not isinstance(ego_meta, dict):
        raise ck.fail(f"tracks['{sdc_id}'].metadata", f"is {type(ego_meta).__name__}, expected dict")
    dataset = str(meta.get("dataset", "unknown"))
    rear_axle = "rear axle" in str(ego_meta.get("position_reference", "")) or dataset == "nuscenes"
    map_category, map_points, map_offsets = _parse_map(raw["map_features"], ck)
    states = raw.get("dynamic_map_states")
    if states is not None and not isinstance(states, dict):
        raise ck.fail("dynamic_map_states", f"is {type(states).__name__}, expected dict")
    if states:
        ck.notes.append(f"{len(states)} dynamic map states (traffic lights) not used: the model has no input for them")
    return Scene(
        scene_id=str(scene_id), dataset=dataset, file=file, ts=ts, sample_rate=sample_rate,
        track_ids=ids, track_class=track_class, position=position, heading=heading,
        velocity=velocity, size=size, valid=valid, sdc_index=sdc_index,
        ego_center_offset=NUSCENES_REAR_AXLE_TO_CENTER if rear_axle else 0.0,
        map_category=map_category, map_points=map_points, map_offsets=map_offsets,
        notes=tuple(ck.notes),
    )


def _number(value: Any, field: str, ck: _Checker, kind=float):
    """``kind(value)`` for a scalar field, or a SceneError naming it."""
    if value is None:
        return None
    try:
        return kind(value)
    except (TypeError, ValueError) as exc:
        raise ck.fail(field, f"not a number ({type(value).__name__}: {value!r})") from exc


def _parse_time(raw: dict, meta: dict, ck: _Checker) -> tuple[np.ndarray, float]:
    T = _number(raw.get("length"), "length", ck, int)
    if "ts" in meta:
        ts = ck.array(meta["ts"], "metadata.ts")
        if ts.ndim != 1:
            raise ck.fail("metadata.ts", f"shape {ts.shape}, expected [T]")
    elif "sample_rate" in meta and T is not None:
        ts = np.arange(T) * _number(meta["sample_rate"], "metadata.sample_rate", ck)
        ck.notes.append("metadata.ts missing: derived from sample_rate")
    else:
        raise ck.fail("metadata.ts", "missing (and no sample_rate and length to derive it)")
    if T is not None and T != ts.shape[0]:
        raise ck.fail("length", f"is {T} but metadata.ts has {ts.shape[0]} steps")
    if ts.shape[0] < 1:
        raise ck.fail("metadata.ts", "has no steps")
    if not np.isfinite(ts).all():
        raise ck.fail("metadata.ts", "contains non-finite values")
    if ts.shape[0] > 1 and (np.diff(ts) <= 0).any():
        t = int(np.argmax(np.diff(ts) <= 0))
        raise ck.fail("metadata.ts", f"not strictly increasing at step {t + 1} ({ts[t]} -> {ts[t + 1]})")
    rate = _number(meta.get("sample_rate"), "metadata.sample_rate", ck)
    spacing = float(np.median(np.diff(ts))) if ts.shape[0] > 1 else None
    rate = rate if rate is not None else (spacing or 0.1)
    if not rate > 0:
        raise ck.fail("metadata.sample_rate", f"must be positive, got {rate}")
    if spacing is not None and abs(spacing - rate) > 1e-3:
        raise ck.fail("metadata.sample_rate", f"{rate} s disagrees with the spacing of metadata.ts ({spacing:.4f} s)")
    return ts - ts[0], rate


def _parse_track(tid: str, track: Any, T: int, ck: _Checker):
    where = f"tracks['{tid}']"
    if not isinstance(track, dict) or not isinstance(track.get("state"), dict):
        raise ck.fail(where, "must be a dict with a 'state' dict")
    ttype = str(track.get("type", "OTHER"))
    ttype = _TRACK_TYPE_ALIASES.get(ttype, ttype)
    if ttype not in AGENT_CLASSES:
        raise ck.fail(f"{where}.type", f"unknown type '{ttype}' (expected one of {', '.join(AGENT_CLASSES)})")
    st = track["state"]
    for key in ("position", "heading", "valid", "length", "width"):
        if key not in st:
            raise ck.fail(f"{where}.state.{key}", "missing")
    valid_raw = ck.per_step(st["valid"], f"{where}.state.valid", T)
    if not np.isin(valid_raw, (0.0, 1.0)).all():
        raise ck.fail(f"{where}.state.valid", "values must be 0/1")
    valid = valid_raw.astype(bool)
    position = ck.per_step(st["position"], f"{where}.state.position", T, (3, 2))
    if position.shape[1] == 2:
        position = np.concatenate([position, np.zeros((T, 1))], axis=1)
        ck.count("tracks with planar positions: z = 0")
    heading = ck.per_step(st["heading"], f"{where}.state.heading", T)
    if "velocity" in st:
        velocity = ck.per_step(st["velocity"], f"{where}.state.velocity", T, (2, 3))
        if velocity.shape[1] == 3:
            velocity = velocity[:, :2]
            ck.count("tracks with 3-D velocities: the vertical one ignored")
    else:
        velocity = np.full((T, 2), np.nan)  # derived from the positions (_repair_velocities)
        ck.count("tracks without state.velocity: finite differences of their positions")
    if "height" in st:
        height = ck.per_step(st["height"], f"{where}.state.height", T)
    else:
        height = np.full(T, DEFAULT_HEIGHT)
        ck.count(f"tracks without state.height: {DEFAULT_HEIGHT} m")
    size = np.stack([ck.per_step(st["length"], f"{where}.state.length", T),
                     ck.per_step(st["width"], f"{where}.state.width", T), height], axis=-1)
    given = [("position", position), ("heading", heading), ("size", size)] + \
        ([("velocity", velocity)] if "velocity" in st else [])
    for name, arr in given:
        bad = ~np.isfinite(arr[valid])
        if bad.any():
            raise ck.fail(f"{where}.state.{name}", f"non-finite value at valid step "
                          f"{int(np.flatnonzero(valid)[np.argwhere(bad)[0][0]])}")
    if not valid.any():
        raise ck.fail(f"{where}.state.valid", "track is never valid")
    # values at invalid steps are meaningless: zero them so nothing downstream reads them.
    for arr in (position, heading, velocity, size):
        arr[~valid] = 0.0
    return AGENT_CLASSES.index(ttype), position, heading, velocity, size, valid


def _note_aliases(ck: _Checker, what: str, types: list[str], aliases: dict[str, str]) -> None:
    """One note per catch-all type read as another: ``3 tracks of type UNSET read as OTHER``."""
    for alias, meant in aliases.items():
        if n := types.count(alias):
            ck.notes.append(f"{n} {what} of type {alias} read as {meant}")


def _normalise_headings(heading: np.ndarray, valid: np.ndarray, ck: _Checker) -> np.ndarray:
    """Detect headings stored in degrees (any beyond 2*pi), then wrap all to [-pi, pi]."""
    peak = float(np.abs(heading[valid]).max())
    if peak > 2 * np.pi + 1e-3:
        if peak > 360.0 + 1e-3:
            raise ck.fail("tracks.state.heading", f"value {peak:.1f} is neither radians nor degrees")
        heading = np.deg2rad(heading)
        ck.notes.append(f"headings were in degrees (max |heading| {peak:.1f}): converted to radians")
    wrapped = (heading + np.pi) % (2 * np.pi) - np.pi
    return np.where(valid, wrapped, 0.0)


def _repair_velocities(position: np.ndarray, velocity: np.ndarray, valid: np.ndarray,
                       ts: np.ndarray, ck: _Checker) -> np.ndarray:
    """Velocities from finite differences of the positions where the scene has none (NaN rows:
    tracks without ``state.velocity``; 0 where a track is valid at one step only) and in place
    of zero velocities at the ends of moving tracks (a converter artefact)."""
    xy = position[..., :2]
    dt = np.diff(ts)  # [T-1]
    step_ok = valid[:, 1:] & valid[:, :-1]  # [N, T-1]
    fwd = np.where(step_ok[..., None], np.diff(xy, axis=1) / dt[None, :, None], np.nan)  # [N, T-1, 2]
    nan = np.full_like(fwd[:, :1], np.nan)
    after, before = np.concatenate([fwd, nan], axis=1), np.concatenate([nan, fwd], axis=1)
    fd = np.where(np.isnan(after), before, np.where(np.isnan(before), after, 0.5 * (after + before)))
    velocity = velocity.copy()
    missing = np.isnan(velocity).any(-1)
    velocity[missing] = np.nan_to_num(fd[missing])
    pad = np.zeros_like(valid[:, :1])
    track_end = valid & ~(np.concatenate([pad, valid[:, :-1]], 1) & np.concatenate([valid[:, 1:], pad], 1))
    moving = np.linalg.norm(np.nan_to_num(fd), axis=-1) > _VELOCITY_FIX_MIN_SPEED
    zero = track_end & (velocity == 0).all(-1) & moving & ~missing
    if zero.any():
        velocity[zero] = fd[zero]
        ck.notes.append(f"{int(zero.sum())} zero velocities at track ends replaced by finite differences")
    return velocity


def _category(ftype: str) -> int | None:
    """Index into MAP_FEATURE_CATEGORIES, or None for features the sparse map ignores."""
    if ftype in _MAP_TYPE_ALIASES:
        return MAP_FEATURE_CATEGORIES.index(_MAP_TYPE_ALIASES[ftype])
    for cat, prefixes in (("lane", _LANE_TYPES), ("divider", _DIVIDER_TYPES),
                          ("boundary", _BOUNDARY_TYPES), ("ped_crossing", _CROSSWALK_TYPES)):
        if ftype.startswith(prefixes):
            return MAP_FEATURE_CATEGORIES.index(cat)
    return None


def _parse_map(features: dict, ck: _Checker):
    cats, lines, ignored, as_lists = [], [], Counter(), 0
    for fid, feat in features.items():
        where = f"map_features['{fid}']"
        if not isinstance(feat, dict) or "type" not in feat:
            raise ck.fail(where, "must be a dict with a 'type'")
        cat = _category(str(feat["type"]))
        if cat is None:
            if not str(feat["type"]).startswith(_IGNORED_MAP_TYPES):
                raise ck.fail(f"{where}.type", f"unknown map feature type '{feat['type']}'")
            ignored[str(feat["type"])] += 1
            continue
        key = "polyline" if "polyline" in feat else "polygon"
        if key not in feat:
            raise ck.fail(where, "has neither 'polyline' nor 'polygon'")
        raw = feat[key]
        as_lists += not isinstance(raw, np.ndarray)
        pts = ck.array(raw, f"{where}.{key}")
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ck.fail(f"{where}.{key}", f"shape {pts.shape}, expected [N, 2] or [N, 3]")
        if pts.shape[0] < 2:
            raise ck.fail(f"{where}.{key}", f"has {pts.shape[0]} point(s), a polyline needs at least 2")
        if not np.isfinite(pts).all():
            raise ck.fail(f"{where}.{key}", "contains non-finite values")
        if key == "polygon" and not np.array_equal(pts[0], pts[-1]):
            pts = np.concatenate([pts, pts[:1]])  # the outline of a polygon is closed
        cats.append(cat)
        lines.append(pts[:, :2])
    if as_lists:
        ck.notes.append(f"{as_lists} map polylines stored as lists: converted to arrays")
    _note_aliases(ck, "map features", [str(f["type"]) for f in features.values()], _MAP_TYPE_ALIASES)
    offsets = np.zeros(len(lines) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(p) for p in lines])
    points = np.concatenate(lines) if lines else np.zeros((0, 2))
    if ignored:
        ck.notes.append("map features the sparse map does not use, skipped: "
                        + ", ".join(f"{n} {t}" for t, n in sorted(ignored.items())))
    return np.array(cats, dtype=np.int64), points, offsets
