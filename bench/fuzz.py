"""Fuzzing the runtime's inputs: the scene loader, the frame builder and ``Runtime.step``.

:func:`run_fuzz` generates bad inputs from one seed (numpy's generator: the same seed and
artifacts give the same cases and outcomes; ``Runtime.step`` cases run as one stream
through one runtime) and runs each through its target:

- **loader**: raw ScenarioNet dicts (a small synthetic scene and trimmed shipped scenes)
  with one fault each (NaN/inf at valid and invalid steps, wrong shapes and dtypes,
  non-binary validity, zero/negative sizes, headings far outside [-pi, pi] or in degrees,
  huge coordinates, impossible speeds, repeated or backward timestamps, missing keys,
  wrong containers, unknown types, broken polylines, duplicated track ids, 1000 agents,
  150 map features, no agents, no map), written with ``scenes.write_scene``; and corrupted
  pickles (truncated, bit flips, garbage, a non-dict top level, other protocols, and
  pickles whose globals would run a command). Every pickle is loaded with ``load_scene``.
- **builder**: scenes the loader accepted (mutated ones included) and special scenes
  (over 900 agents or 100 map elements in range, none at all) through ``build_frame`` at
  good and bad steps, with 900/100 slots or the runtime's, oracle or camera-like noise,
  and a few broken ``FrameConfig`` / ``NoiseConfig`` values; the frame then goes to
  ``Runtime.step`` (its timestamp moved onto the stream) when artifacts are given.
- **step**: frames built from shipped scenes with one to three faults from different
  groups (agents, map, ego, time): NaN/inf in any field of an occupied or an empty slot,
  values just inside and far outside the documented bounds (``runtime/checks.py``),
  wrong shapes, dtypes and types, classes and commands out of range, duplicated track
  ids, more slots than the capacity (sorted or shuffled), fewer slots, no agents, no map,
  timestamps that repeat, go backwards, are not finite or leave a gap.

Each case carries what must happen: a typed error naming one of the expected fields, a
documented handling with its exact count (``StepResult.handled`` / ``dropped`` /
``input_slots``, or the loader's ``Scene.notes``), plain acceptance, or (for faults
the target cannot detect, such as bit flips in array data) any typed outcome. A
successful step must return finite arrays everywhere. Outcomes:

- ``crashes``: any exception that is not a ``SparseWorldError`` (must be 0);
- ``unexpected``: a typed outcome other than the expected one: a fault accepted silently,
  an error naming another field, a wrong count, a non-finite result, a valid input
  refused, a command run by a pickle (must be 0);
- ``known_gaps``: crashes or silent acceptances of faults in files outside this work,
  listed in :data:`KNOWN_GAPS` with the file and the fix; they are reported, not hidden,
  and turn into ordinary typed errors once fixed.
"""
from __future__ import annotations

import copy
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass, field, fields, is_dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from sparseworld.paths import shipped_scenes
from sparseworld.runtime.errors import SparseWorldError
from sparseworld.runtime.frames import Frame, FrameConfig, build_frame, ego_pose, keyframe_steps
from sparseworld.runtime.geometry import to_local
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.scenes import Scene, load_scene, parse_scene, read_pickle, write_scene
from sparseworld.runtime.spec import AGENT_ANCHOR_FIELDS

# Faults that files outside the reliability work do not yet turn into typed errors.
KNOWN_GAPS: dict[str, tuple[str, str, str]] = {}  # gap -> (where, fault, fix); none known at present


@dataclass
class Expect:
    """What a case must produce."""

    errors: tuple[str, ...] = ()  # a typed error whose field starts with one of these (an error is expected)
    handled: dict[str, int] | None = field(default_factory=dict)  # exact StepResult.handled (None: not checked)
    slots: dict[str, list[int]] | None = None  # exact StepResult.input_slots
    notes: tuple[str, ...] = ()  # loader: substrings that must appear in Scene.notes
    any: bool = False  # any typed outcome is fine (success is still verified against ``handled``)
    reset: bool = False  # the step must report a cache reset (a gap)
    gap: str | None = None  # a KNOWN_GAPS key this case belongs to

    @property
    def error(self) -> bool:
        return bool(self.errors)


def _merge(expects: list[Expect]) -> Expect:
    errors = tuple(e for x in expects for e in x.errors)
    handled: dict[str, int] | None = {}
    for x in expects:
        if x.handled is None or handled is None:
            handled = None
        else:
            handled.update(x.handled)
    slots = {k: v for x in expects if x.slots for k, v in x.slots.items()} or None
    return Expect(errors=errors, handled=handled, slots=slots, any=any(x.any for x in expects),
                  reset=any(x.reset for x in expects), gap=next((x.gap for x in expects if x.gap), None))


class _Skip(Exception):
    """A mutation that does not apply to this base (e.g. no occupied slot)."""


# --------------------------------------------------------------------------------------
# bases


def _synthetic_raw(rng: np.random.Generator, n_agents: int = 4, T: int = 21, dt: float = 0.1,
                   scene_id: str = "fuzz-synthetic") -> dict:
    """A small raw ScenarioNet scene: an ego at 5 m/s, agents around it, a few map features."""
    t = np.arange(T) * dt

    def track(tid, xy, v, yaw, typ, size):
        pos = np.zeros((T, 3))
        pos[:, :2] = np.asarray(xy, float) + np.outer(t, v)
        return {"type": typ, "metadata": {"type": typ, "object_id": tid},
                "state": {"position": pos, "heading": np.full(T, yaw, np.float32),
                          "velocity": np.tile(np.asarray(v, np.float32), (T, 1)), "valid": np.ones(T, np.float32),
                          "length": np.full((T, 1), size[0], np.float32), "width": np.full((T, 1), size[1], np.float32),
                          "height": np.full((T, 1), size[2], np.float32)}}

    tracks = {"ego": track("ego", (0.0, 0.0), (5.0, 0.0), 0.0, "VEHICLE", (4.5, 1.9, 1.6))}
    for i in range(n_agents):
        yaw = float(rng.uniform(-np.pi, np.pi))
        speed = float(rng.uniform(0, 10))
        tracks[f"a{i}"] = track(f"a{i}", rng.uniform(-40, 40, 2), (speed * np.cos(yaw), speed * np.sin(yaw)), yaw,
                                ("VEHICLE", "PEDESTRIAN", "CYCLIST")[i % 3], (4.0, 1.8, 1.5))
    x = np.linspace(-60, 60, 13)
    maps = {"d0": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.stack([x, np.full(13, 2.0)], 1)},
            "b0": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.stack([x, np.full(13, -6.0), np.zeros(13)], 1)},
            "l0": {"type": "LANE_SURFACE_STREET", "polyline": np.stack([x, np.zeros(13)], 1)},
            "c0": {"type": "CROSSWALK", "polygon": np.array([[10, -6], [14, -6], [14, 6], [10, 6.0]])}}
    return {"id": scene_id, "version": "1.0", "length": T, "dynamic_map_states": {},
            "metadata": {"dataset": "synthetic", "scenario_id": scene_id, "id": scene_id, "sdc_id": "ego",
                         "ts": t.copy(), "sample_rate": dt},
            "tracks": tracks, "map_features": maps}


def _trimmed(raw: dict, tracks: int = 15, features: int = 40) -> dict:
    """A shipped scene cut to the ego, ``tracks`` other tracks and ``features`` map features."""
    raw = copy.deepcopy(raw)
    sdc = str(raw["metadata"]["sdc_id"])
    keep = [k for k in raw["tracks"] if str(k) == sdc] + [k for k in raw["tracks"] if str(k) != sdc][:tracks]
    raw["tracks"] = {k: raw["tracks"][k] for k in keep}
    raw["map_features"] = dict(list(raw["map_features"].items())[:features])
    return raw


def _base_raws(rng: np.random.Generator) -> list[dict]:
    raws = [_synthetic_raw(rng)]
    root = shipped_scenes()
    for pattern in ("nuscenes-mini/*.pkl", "ngsim/train/*.pkl"):
        files = sorted(root.glob(pattern))
        if files:
            raws.append(_trimmed(read_pickle(files[0])))
    return raws


def _special_scenes(rng: np.random.Generator) -> list[tuple[str, Scene]]:
    """Scenes for the builder: overflow of agents and map, no agents, no map."""
    out = []
    many = _synthetic_raw(rng, n_agents=0, scene_id="fuzz-many-agents")
    proto = many["tracks"]["ego"]
    for i in range(1000):  # more than the 900 slots, all within range
        tr = copy.deepcopy(proto)
        tr["state"]["position"][:, :2] = rng.uniform(-45, 45, 2)
        tr["state"]["velocity"][:] = 0.0
        tr["metadata"]["object_id"] = f"m{i}"
        many["tracks"][f"m{i}"] = tr
    out.append(("many_agents", parse_scene(many, "many_agents.pkl")))
    lines = _synthetic_raw(rng, scene_id="fuzz-many-map")
    for i in range(150):  # more than the 100 slots, all crossing the map range
        y = -14.0 + 28.0 * i / 150
        lines["map_features"][f"x{i}"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE",
                                          "polyline": np.array([[-60.0, y], [60.0, y]])}
    out.append(("many_map", parse_scene(lines, "many_map.pkl")))
    alone = _synthetic_raw(rng, n_agents=0, scene_id="fuzz-no-agents")
    out.append(("no_agents", parse_scene(alone, "no_agents.pkl")))
    bare = _synthetic_raw(rng, scene_id="fuzz-no-map")
    bare["map_features"] = {}
    out.append(("no_map", parse_scene(bare, "no_map.pkl")))
    root = shipped_scenes()
    for pattern in ("nuscenes-mini/*.pkl", "ngsim/val/*.pkl"):
        files = sorted(root.glob(pattern))
        if files:
            out.append((files[0].parent.name, load_scene(files[0])))
    return out


# --------------------------------------------------------------------------------------
# loader cases


class _Reduce:
    """An object whose unpickling calls ``func(*args)`` (what a malicious scene file does)."""

    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _malicious(marker: Path) -> list[tuple[str, object]]:
    cmd = f"touch {marker}"
    return [("os.system", _Reduce(os.system, (cmd,))),
            ("subprocess.Popen", _Reduce(subprocess.Popen, (["touch", str(marker)],))),
            ("subprocess.check_call", _Reduce(subprocess.check_call, (["touch", str(marker)],))),
            ("builtins.eval", _Reduce(eval, (f"__import__('os').system({cmd!r})",))),
            ("builtins.exec", _Reduce(exec, (f"import os; os.system({cmd!r})",))),
            ("builtins.__import__", _Reduce(__import__, ("os",))),
            ("numpy.load", _Reduce(np.load, (str(marker),)))]


_READ_MAP_TYPES = ("LANE_", "ROAD_LINE_", "UNKNOWN_LINE", "ROAD_EDGE_", "CROSSWALK")


def _valid_steps(track: dict) -> np.ndarray:
    v = np.asarray(track["state"]["valid"], dtype=float).reshape(-1)
    return np.flatnonzero(v > 0)


def _pick_track(raw: dict, rng) -> tuple[object, dict]:
    keys = list(raw["tracks"])
    k = keys[int(rng.integers(len(keys)))]
    return k, raw["tracks"][k]


def _state_keys(track: dict) -> list[str]:
    return [k for k in ("position", "heading", "velocity", "length", "width", "height") if k in track["state"]]


def _set_at(arr, t: int, value, rng) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64 if np.asarray(arr).dtype.kind != "f" else np.asarray(arr).dtype)
    if arr.ndim == 1:
        arr[t] = value
    else:
        arr[t, int(rng.integers(arr.shape[1]))] = value
    return arr


def _loader_case(name: str, raw: dict, rng, marker: Path) -> tuple[dict | bytes, Expect]:
    """Apply loader mutation ``name`` to a copy of ``raw``: the dict (or raw bytes) and the expectation."""
    raw = copy.deepcopy(raw)
    sdc = str(raw["metadata"]["sdc_id"])
    T = len(raw["metadata"]["ts"])
    tid, tr = _pick_track(raw, rng)
    where = f"tracks['{tid}']"
    st = tr["state"]
    valid = _valid_steps(tr)
    bad = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
    if name == "nonfinite_valid":
        key = _state_keys(tr)[int(rng.integers(len(_state_keys(tr))))]
        st[key] = _set_at(st[key], int(rng.choice(valid)), bad, rng)
        return raw, Expect(errors=(f"{where}.state",))
    if name == "nonfinite_invalid":
        if len(valid) < 2:
            raise _Skip
        t = int(rng.choice(valid))
        v = np.asarray(st["valid"], np.float32).copy()
        v.reshape(-1)[t] = 0.0
        st["valid"] = v
        key = _state_keys(tr)[int(rng.integers(len(_state_keys(tr))))]
        st[key] = _set_at(st[key], t, bad, rng)
        return raw, Expect(any=False)
    if name == "wrong_shape":
        key = _state_keys(tr)[int(rng.integers(len(_state_keys(tr))))] if rng.random() < 0.8 else "valid"
        arr = np.asarray(st[key], dtype=float)
        kind = int(rng.integers(4))
        if kind == 0:
            st[key] = arr[:-1]
        elif kind == 1:
            st[key] = np.concatenate([arr, arr[:1]])
        elif kind == 2:
            st[key] = np.zeros((T, 5))
        else:
            st[key] = np.zeros((T, 2, 2))
        return raw, Expect(errors=(f"{where}.state.{key}",))
    if name == "wrong_dtype":
        key = _state_keys(tr)[int(rng.integers(len(_state_keys(tr))))]
        choice = int(rng.integers(4))
        st[key] = [np.full(np.shape(st[key]), "abc"), None, {"x": 1}, ["a"] * T][choice]
        return raw, Expect(errors=(f"{where}.state.{key}",))
    if name == "complex_values":
        key = _state_keys(tr)[int(rng.integers(len(_state_keys(tr))))]
        st[key] = np.asarray(st[key], dtype=float) + 1j
        return raw, Expect(errors=(f"{where}.state.{key}",))
    if name == "valid_not_binary":
        v = np.asarray(st["valid"], np.float64).copy()
        v.reshape(-1)[int(rng.integers(T))] = [2.0, 0.5, np.nan, -1.0][int(rng.integers(4))]
        st["valid"] = v
        return raw, Expect(errors=(f"{where}.state.valid",))
    if name == "size_nonpositive":
        key = ("length", "width", "height")[int(rng.integers(3))]
        if key not in st:
            key = "length"
        st[key] = _set_at(st[key], int(rng.choice(valid)), -float(rng.uniform(0, 5)) * (rng.random() < 0.7), rng)
        return raw, Expect(errors=(f"{where}.state",))
    if name == "heading_far":
        value = float(rng.choice([-1, 1]) * 10 ** rng.uniform(2.6, 8))  # beyond 360: neither radians nor degrees
        st["heading"] = _set_at(st["heading"], int(rng.choice(valid)), value, rng)
        return raw, Expect(errors=("tracks.state.heading",))
    if name == "heading_one_in_degrees":  # one value in (2 pi, 360]: the scene is read as degrees (noted)
        st["heading"] = _set_at(st["heading"], int(rng.choice(valid)), float(rng.uniform(7.0, 359.0)), rng)
        return raw, Expect(notes=("degrees",))
    if name == "heading_degrees":
        peak = 0.0
        for t2 in raw["tracks"].values():
            h = np.rad2deg(np.asarray(t2["state"]["heading"], dtype=float))
            t2["state"]["heading"] = h
            vs = _valid_steps(t2)
            peak = max(peak, float(np.abs(h.reshape(-1)[vs]).max()) if len(vs) else 0.0)
        return raw, Expect(notes=("degrees",)) if peak > 2 * np.pi + 1e-3 else Expect()
    if name == "coord_huge":
        value = float(rng.choice([-1, 1]) * 10 ** rng.uniform(7, 300))
        st["position"] = _set_at(st["position"], int(rng.choice(valid)), value, rng)
        return raw, Expect(any=True)
    if name == "speed_impossible":
        if "velocity" not in st:
            raise _Skip
        vel = np.array(st["velocity"], dtype=np.float64)
        vel[int(rng.choice(valid)), 0] = float(10 ** rng.uniform(1.95, 6))
        st["velocity"] = vel
        return raw, Expect(errors=(f"{where}.state.velocity",))
    if name in ("ts_repeat", "ts_backwards", "ts_nonfinite"):
        ts = np.asarray(raw["metadata"]["ts"], dtype=float).copy()
        t = int(rng.integers(1, T))
        if name == "ts_repeat":
            ts[t] = ts[t - 1]
        else:
            ts[t] = ts[t - 1] - rng.uniform(0.01, 5) if name == "ts_backwards" else bad
        raw["metadata"]["ts"] = ts
        return raw, Expect(errors=("metadata.ts",))
    if name == "ts_wrong_shape":
        raw["metadata"]["ts"] = np.zeros((T, 2)) if rng.random() < 0.5 else np.float64(1.0)
        return raw, Expect(errors=("metadata.ts",))
    if name == "ts_missing":
        del raw["metadata"]["ts"]
        if rng.random() < 0.5:
            raw["metadata"].pop("sample_rate", None)
            return raw, Expect(errors=("metadata.ts",))
        if "length" in raw and "sample_rate" in raw["metadata"]:
            return raw, Expect(notes=("derived from sample_rate",))
        return raw, Expect(errors=("metadata.ts",))
    if name == "length_mismatch":
        raw["length"] = T + int(rng.integers(1, 50)) * int(rng.choice([-1, 1]))
        return raw, Expect(errors=("length", "metadata.ts"))
    if name == "sample_rate_bad":
        raw["metadata"]["sample_rate"] = [0.0, -0.1, np.nan, -np.inf][int(rng.integers(4))]
        return raw, Expect(errors=("metadata.sample_rate",))
    if name == "sample_rate_vs_ts":
        spacing = float(np.median(np.diff(raw["metadata"]["ts"])))
        raw["metadata"]["sample_rate"] = spacing * float(rng.choice([2.5, 5.0, 0.5]))
        return raw, Expect(errors=("metadata.sample_rate",))
    if name == "scalar_types":
        if rng.random() < 0.5:
            raw["length"] = ["abc", [1, 2], {"T": 1}][int(rng.integers(3))]
            return raw, Expect(errors=("length",))
        raw["metadata"]["sample_rate"] = ["abc", [0.1], {"dt": 0.1}][int(rng.integers(3))]
        return raw, Expect(errors=("metadata.sample_rate",))
    if name == "missing_key":
        if rng.random() < 0.4:
            key = ("metadata", "tracks", "map_features")[int(rng.integers(3))]
            del raw[key]
            return raw, Expect(errors=(key,))
        key = ("position", "heading", "valid", "length", "width")[int(rng.integers(5))]
        del st[key]
        return raw, Expect(errors=(f"{where}.state.{key}",))
    if name == "sdc_bad":
        kind = int(rng.integers(4))
        if kind == 0:
            del raw["metadata"]["sdc_id"]
            return raw, Expect(errors=("metadata.sdc_id",))
        if kind == 1:
            raw["metadata"]["sdc_id"] = "nobody"
            return raw, Expect(errors=("metadata.sdc_id",))
        ego = raw["tracks"][next(k for k in raw["tracks"] if str(k) == sdc)]
        if kind == 2:
            ego["type"] = "PEDESTRIAN"
            return raw, Expect(errors=(f"tracks['{sdc}'].type",))
        ego["state"]["valid"] = np.zeros(np.shape(ego["state"]["valid"]), np.float32)
        return raw, Expect(errors=(f"tracks['{sdc}'].state",))
    if name == "ego_metadata_type":
        ego = raw["tracks"][next(k for k in raw["tracks"] if str(k) == sdc)]
        ego["metadata"] = ["x", 1, ("a",)][int(rng.integers(3))]
        return raw, Expect(errors=(f"tracks['{sdc}'].metadata",))
    if name == "type_unknown":
        tr["type"] = ["SPACESHIP", 7, None][int(rng.integers(3))]
        return raw, Expect(errors=(f"{where}.type",))
    if name == "map_fault":
        read = [k for k, f in raw["map_features"].items()  # features of the types the sparse map reads
                if isinstance(f, dict) and str(f.get("type", "")).startswith(_READ_MAP_TYPES)]
        if not read:
            raise _Skip
        fid = read[int(rng.integers(len(read)))]
        feat = raw["map_features"][fid]
        fw = f"map_features['{fid}']"
        key = "polyline" if "polyline" in feat else "polygon"
        kind = int(rng.integers(7))
        if kind == 0:
            pts = np.array(feat[key], dtype=float)
            pts[int(rng.integers(len(pts))), 0] = bad
            feat[key] = pts
            return raw, Expect(errors=(f"{fw}.{key}",))
        if kind == 1:
            feat[key] = np.zeros((1, 2))
            return raw, Expect(errors=(f"{fw}.{key}",))
        if kind == 2:
            feat[key] = np.zeros((5, 4)) if rng.random() < 0.5 else []
            return raw, Expect(errors=(f"{fw}.{key}",))
        if kind == 3:
            feat["type"] = "ROAD_OF_GOLD"
            return raw, Expect(errors=(f"{fw}.type",))
        if kind == 4:
            feat.pop("polyline", None)
            feat.pop("polygon", None)
            return raw, Expect(errors=(fw,))
        if kind == 5:
            raw["map_features"][fid] = ["not", "a", "dict"]
            return raw, Expect(errors=(fw,))
        feat[key] = [tuple(p) for p in np.asarray(feat[key], dtype=float).tolist()]
        return raw, Expect(notes=("stored as lists",))
    if name == "containers":
        kind = int(rng.integers(4))
        if kind == 0:
            raw["tracks"] = [[], {}, "x"][int(rng.integers(3))]
            return raw, Expect(errors=("tracks",))
        if kind == 1:
            raw["map_features"] = [[], "x", 3][int(rng.integers(3))]
            return raw, Expect(errors=("map_features",))
        if kind == 2:
            raw["metadata"] = ["x", 3, None][int(rng.integers(3))]
            return raw, Expect(errors=("metadata",))
        raw["tracks"][tid] = ["not a track"]
        return raw, Expect(errors=(where,))
    if name == "duplicate_track_id":
        others = [k for k in raw["tracks"] if str(k) != sdc]
        if not others:
            raise _Skip
        raw["tracks"]["7"] = raw["tracks"].pop(others[0])
        raw["tracks"][7] = copy.deepcopy(raw["tracks"]["7"])
        return raw, Expect(errors=("tracks",))
    if name == "many_agents":
        proto = raw["tracks"][next(k for k in raw["tracks"] if str(k) == sdc)]
        for i in range(1000):
            t2 = copy.deepcopy(proto)
            t2["state"]["position"] = np.array(t2["state"]["position"], dtype=float)
            t2["state"]["position"][:, :2] += rng.uniform(-45, 45, 2)
            t2["type"] = "PEDESTRIAN"
            raw["tracks"][f"many{i}"] = t2
        return raw, Expect(any=False)
    if name == "many_map":
        ego = raw["tracks"][next(k for k in raw["tracks"] if str(k) == sdc)]
        sx, sy = np.asarray(ego["state"]["position"], dtype=float)[int(_valid_steps(ego)[0]), :2]
        for i in range(150):
            y = sy - 14.0 + 28.0 * i / 150
            raw["map_features"][f"many{i}"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE",
                                               "polyline": np.array([[sx - 60.0, y], [sx + 60.0, y]])}
        return raw, Expect()
    if name == "zero_agents":
        raw["tracks"] = {k: v for k, v in raw["tracks"].items() if str(k) == sdc}
        return raw, Expect()
    if name == "zero_map":
        raw["map_features"] = {}
        return raw, Expect()
    # pickle-level faults: bytes
    blob = pickle.dumps(raw, protocol=4)
    if name == "pickle_truncated":
        return blob[: int(rng.integers(0, len(blob) - 1))], Expect(errors=("pickle",))
    if name == "pickle_bitflip":
        arr = bytearray(blob)
        for _ in range(int(rng.integers(1, 9))):
            arr[int(rng.integers(len(arr)))] ^= 1 << int(rng.integers(8))
        return bytes(arr), Expect(any=True)
    if name == "pickle_garbage":
        kind = int(rng.integers(3))
        data = [b"", rng.bytes(int(rng.integers(1, 4096))), json.dumps({"tracks": {}}).encode()][kind]
        return data, Expect(errors=("pickle", "file"))
    if name == "pickle_not_dict":
        return pickle.dumps([[1, 2], 3, "scene", None][int(rng.integers(4))], protocol=4), Expect(errors=("pickle",))
    if name == "pickle_protocol":
        proto = int(rng.choice([0, 2, 3, 5]))
        return pickle.dumps(raw, protocol=proto), (Expect() if proto == 3 else Expect(any=True))
    if name == "pickle_malicious":
        label, evil = _malicious(marker)[int(rng.integers(7))]
        spot = int(rng.integers(3))
        if spot == 0:
            raw["metadata"]["extra"] = evil
        elif spot == 1:
            raw["tracks"][tid]["metadata"] = evil
        else:
            raw = evil  # the whole file
        return pickle.dumps(raw, protocol=int(rng.choice([2, 4]))), Expect(errors=("pickle",))
    raise ValueError(f"unknown loader mutation {name}")


LOADER_MUTATIONS = ("nonfinite_valid", "nonfinite_invalid", "wrong_shape", "wrong_dtype", "complex_values",
                    "valid_not_binary", "size_nonpositive", "heading_far", "heading_one_in_degrees",
                    "heading_degrees", "coord_huge", "speed_impossible", "ts_repeat", "ts_backwards", "ts_nonfinite",
                    "ts_wrong_shape", "ts_missing", "length_mismatch", "sample_rate_bad", "sample_rate_vs_ts",
                    "scalar_types", "missing_key", "sdc_bad", "ego_metadata_type", "type_unknown", "map_fault",
                    "containers", "duplicate_track_id", "many_agents", "many_map", "zero_agents", "zero_map",
                    "pickle_truncated", "pickle_bitflip", "pickle_garbage", "pickle_not_dict", "pickle_protocol",
                    "pickle_malicious")


# --------------------------------------------------------------------------------------
# builder cases


def _oracle_count(scene: Scene, step: int, bounds) -> int:
    """Non-ego tracks valid at ``step`` with their centre inside ``bounds`` (what the oracle detects)."""
    others = np.flatnonzero(scene.valid[:, step])
    others = others[others != scene.sdc_index]
    with np.errstate(all="ignore"):
        c = to_local(scene.position[others, step, :2], ego_pose(scene, step))
    x0, x1, y0, y1 = bounds
    return int(((c[:, 0] >= x0) & (c[:, 0] <= x1) & (c[:, 1] >= y0) & (c[:, 1] <= y1)).sum())


def _builder_args(scene: Scene, rng, runtime_cfg) -> tuple[str, object, FrameConfig, NoiseConfig, Expect]:
    """(mutation, step, FrameConfig, NoiseConfig, expectation of the builder)."""
    frame_cfg = FrameConfig(ground_truth=bool(rng.random() < 0.2))
    if runtime_cfg is not None and rng.random() < 0.5:
        frame_cfg = runtime_cfg.frame_config(ground_truth=bool(rng.random() < 0.2))
    noise = NoiseConfig() if rng.random() < 0.5 else NoiseConfig.camera_like(int(rng.integers(1000)))
    try:
        steps = keyframe_steps(scene, frame_cfg)
    except SparseWorldError:
        steps = np.flatnonzero(scene.valid[scene.sdc_index])
    if len(steps) == 0:
        steps = np.flatnonzero(scene.valid[scene.sdc_index])
    good = int(rng.choice(steps))
    r = rng.random()
    if r < 0.6:
        return "keyframe", good, frame_cfg, noise, Expect()
    if r < 0.68:
        return "keyframe_np_int", np.int64(good), frame_cfg, noise, Expect()
    if r < 0.78:
        T = scene.num_steps
        invalid = np.flatnonzero(~scene.valid[scene.sdc_index])
        options = [-1 - int(rng.integers(100)), T + int(rng.integers(100))]
        if len(invalid):
            options.append(int(rng.choice(invalid)))
        return "step_bad", options[int(rng.integers(len(options)))], frame_cfg, noise, Expect(errors=("step",))
    if r < 0.86:
        return ("step_type", [float(good), np.float64(good), True, str(good), None][int(rng.integers(5))], frame_cfg,
                noise, Expect(errors=("step",)))
    if r < 0.93:  # configs are built inside the judged call (their own validation raises)
        kind = int(rng.integers(5))
        fc = [dict(num_agent_slots=-int(rng.integers(1, 10))), dict(map_points=int(rng.integers(-2, 2))),
              dict(keyframe_dt=float("nan")), dict(num_map_slots=-1),
              dict(agent_range=(float("nan"), 50.0, -50.0, 50.0))][kind]
        return "frame_config", good, partial(FrameConfig, **fc), noise, Expect(errors=("frame_config",))
    kind = int(rng.integers(4))
    nc = [dict(false_positives=-1.0), dict(position_sigma=float("nan")), dict(miss_rate=float("nan")),
          dict(false_positives=float("nan"))][kind]
    return "noise_config", good, frame_cfg, partial(NoiseConfig, **nc), Expect(errors=("noise",))


# --------------------------------------------------------------------------------------
# step cases


def _occupied(s) -> np.ndarray:
    occ = np.flatnonzero(s.mask)
    if len(occ) == 0:
        raise _Skip
    return occ


def _free(s) -> np.ndarray:
    free = np.flatnonzero(~s.mask)
    if len(free) == 0:
        raise _Skip
    return free


def _random_agents(rng, n: int, base_id: int) -> dict[str, np.ndarray]:
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0, 30, n)
    anchors = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(-1.0, 2.0, (n, 3)),
                               np.sin(yaw), np.cos(yaw), speed * np.cos(yaw), speed * np.sin(yaw),
                               np.zeros(n)]).astype(np.float32)
    track = np.where(rng.random(n) < 0.8, base_id + np.arange(n), -1).astype(np.int64)
    return {"anchors": anchors, "cls": rng.integers(0, 6, n).astype(np.int64), "track_id": track,
            "score": rng.uniform(0.01, 1.0, n).astype(np.float32), "mask": np.ones(n, bool)}


def _random_map(rng, n: int, q: int) -> dict[str, np.ndarray]:
    start = rng.uniform(-30, 30, (n, 1, 2))
    direction = rng.normal(size=(n, 1, 2))
    pts = start + direction * np.linspace(0, 10, q)[None, :, None]
    return {"points": pts.astype(np.float32), "cls": rng.integers(0, 3, n).astype(np.int64),
            "score": rng.uniform(0.01, 1.0, n).astype(np.float32), "mask": np.ones(n, bool)}


def _expected_kept(score: np.ndarray, mask: np.ndarray, capacity: int) -> list[int]:
    ranked = sorted(range(len(mask)), key=lambda i: (not mask[i], -float(score[i]), i))
    return sorted(ranked[:capacity])


def _set_arrays(s, arrays: dict[str, np.ndarray]):
    for k, v in arrays.items():
        setattr(s, k, v)


def _overflow(frame: Frame, which: str, rng, cfg) -> Expect:
    s = frame.agents if which == "agents" else frame.map
    cap = cfg.num_agents if which == "agents" else cfg.num_map
    n_extra = int(rng.integers(1, 3 * cap + 1))
    extra = _random_agents(rng, n_extra, 100000) if which == "agents" else _random_map(rng, n_extra, cfg.map_points)
    if which == "agents" and rng.random() < 0.3:
        extra["mask"][rng.random(n_extra) < 0.5] = False
        for k in ("anchors", "score", "cls"):
            extra[k][~extra["mask"]] = 0
        extra["track_id"][~extra["mask"]] = -1
    arrays = {k: np.concatenate([getattr(s, k), extra[k]]) for k in extra}
    if rng.random() < 0.5:  # shuffled: the runtime must still keep the best scores
        perm = rng.permutation(len(arrays["mask"]))
        arrays = {k: v[perm] for k, v in arrays.items()}
    _set_arrays(s, arrays)
    occ = int(arrays["mask"].sum())
    handled = {f"{which}.dropped": occ - cap} if occ > cap else {}
    return Expect(handled=handled, slots={which: _expected_kept(arrays["score"], arrays["mask"], cap)})


def _fewer(frame: Frame, which: str, rng, cfg) -> Expect:
    s = frame.agents if which == "agents" else frame.map
    cap = cfg.num_agents if which == "agents" else cfg.num_map
    keep = int(rng.integers(0, cap))
    _set_arrays(s, {k: v[:keep].copy() for k, v in vars(s).items() if isinstance(v, np.ndarray)})
    return Expect(handled={f"{which}.padded": cap - keep})


def _empty_set(frame: Frame, which: str, rng) -> Expect:
    s = frame.agents if which == "agents" else frame.map
    stale = rng.random() < 0.5
    n_occ = int(s.mask.sum())
    s.mask[:] = False
    if stale:
        return Expect(handled={f"{which}.padding_reset": n_occ} if n_occ else {})
    for k, v in vars(s).items():
        if isinstance(v, np.ndarray) and k != "mask":
            v[...] = -1 if k == "track_id" else 0
    return Expect()


def _padding_garbage(frame: Frame, which: str, rng) -> Expect:
    s = frame.agents if which == "agents" else frame.map
    free = _free(s)
    slots = rng.choice(free, size=min(len(free), int(rng.integers(1, 6))), replace=False)
    for i in slots:
        kind = int(rng.integers(5))
        geo = s.anchors if which == "agents" else s.points
        if kind == 0:
            geo[i].flat[int(rng.integers(geo[i].size))] = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
        elif kind == 1:
            geo[i] = np.float32(1e30)
        elif kind == 2:
            s.cls[i] = 99
        elif kind == 3:
            s.score[i] = np.nan
        elif which == "agents":
            s.track_id[i] = int(s.track_id[s.mask][0]) if s.mask.any() and s.track_id[s.mask][0] >= 0 else 5
        else:
            s.cls[i] = -7
    return Expect(handled={f"{which}.padding_reset": len(slots)})


def _agent_value(frame: Frame, rng, inside: bool) -> Expect:
    a = frame.agents
    i = int(rng.choice(_occupied(a)))
    F = {n: j for j, n in enumerate(AGENT_ANCHOR_FIELDS)}
    kind = int(rng.integers(5))
    sign = float(rng.choice([-1, 1]))
    if kind == 0:
        j = int(rng.choice([F["x"], F["y"], F["z"]]))
        a.anchors[i, j] = sign * (999.0 if inside else float(10 ** rng.uniform(3.01, 30)))
        return Expect() if inside else Expect(errors=(f"agents.anchors.{AGENT_ANCHOR_FIELDS[j]}",))
    if kind == 1:
        j = int(rng.choice([F["log_l"], F["log_w"], F["log_h"]]))
        if inside:
            a.anchors[i, j] = np.log(99.0) if sign > 0 else np.log(0.011)
            return Expect()
        beyond = float(rng.uniform(0.01, 40))
        a.anchors[i, j] = np.log(100.0) + beyond if sign > 0 else np.log(0.01) - beyond
        return Expect(errors=(f"agents.anchors.{AGENT_ANCHOR_FIELDS[j]}",))
    if kind == 2:
        if inside:
            a.anchors[i, [F["sin_yaw"], F["cos_yaw"]]] *= 1.005
            return Expect()
        a.anchors[i, [F["sin_yaw"], F["cos_yaw"]]] = [(0.0, 0.0), (2.0, 0.0), (0.5, 0.5)][int(rng.integers(3))]
        return Expect(errors=("agents.anchors.sin_yaw,cos_yaw",))
    if kind == 3:
        speed = 99.0 if inside else float(10 ** rng.uniform(2.01, 20))
        a.anchors[i, F["vx"]], a.anchors[i, F["vy"]] = speed * 0.6, speed * 0.8
        return Expect() if inside else Expect(errors=("agents.anchors.vx,vy",))
    a.anchors[i, F["vz"]] = sign * (99.0 if inside else float(10 ** rng.uniform(2.01, 20)))
    return Expect() if inside else Expect(errors=("agents.anchors.vz",))


def _wrong_array(s, name: str, key: str, rng, cfg) -> Expect:
    v = getattr(s, key)
    kind = int(rng.integers(4))
    field_name = f"{name}.{key}"
    if kind == 0:  # dtype
        options = {"anchors": [np.float64, np.float16, np.int32, object, ">f4"],
                   "points": [np.float64, np.int64, ">f4"],
                   "cls": [np.int32, np.float32, np.uint64], "track_id": [np.float64, np.int32],
                   "score": [np.float64, np.float16], "mask": [np.int8, np.uint8, np.float32]}[key]
        setattr(s, key, v.astype(options[int(rng.integers(len(options)))]))
        return Expect(errors=(field_name,))
    if kind == 1:  # not an array
        setattr(s, key, [v.tolist(), tuple(v.reshape(-1).tolist()), None, 3.0][int(rng.integers(4))])
        return Expect(errors=(field_name,))
    if kind == 2:  # first dimension
        setattr(s, key, np.concatenate([v, v[:1]]) if rng.random() < 0.5 else v[:-1].copy())
        first = "anchors" if name == "agents" else "points"
        return Expect(errors=(name + ".",)) if key == first else Expect(errors=(field_name,))
    q = cfg.map_points
    shapes = {"anchors": [(-1, 10), (-1, 12), (-1,), (1, -1, 11)], "points": [(-1, q + 1, 2), (-1, q, 3), (-1, q * 2)],
              "cls": [(-1, 1)], "track_id": [(1, -1)], "score": [(-1, 1)], "mask": [(-1, 1)]}[key]
    shape = shapes[int(rng.integers(len(shapes)))]
    n = v.shape[0]
    want = tuple(n if d == -1 else d for d in shape)
    setattr(s, key, np.resize(v, want).astype(v.dtype))
    return Expect(errors=(field_name,))


def _ego_case(frame: Frame, rng) -> Expect:
    e = frame.ego
    kind = int(rng.integers(12))
    bad = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
    if kind == 0:
        key = ("pose", "velocity", "acceleration", "size")[int(rng.integers(4))]
        arr = getattr(e, key).copy()
        j = int(rng.integers(len(arr)))
        arr[j] = bad
        setattr(e, key, arr)
        names = {"pose": ("x", "y", "yaw"), "velocity": ("vx", "vy"), "acceleration": ("ax", "ay"),
                 "size": ("length", "width", "height")}[key]
        return Expect(errors=(f"ego.{key}.{names[j]}",))
    if kind == 1:
        key = ("yaw_rate", "center_offset")[int(rng.integers(2))]
        setattr(e, key, bad)
        return Expect(errors=(f"ego.{key}",))
    if kind == 2:  # pose far away / just inside
        j = int(rng.integers(2))
        inside = rng.random() < 0.4
        e.pose = e.pose.copy()
        e.pose[j] = float(rng.choice([-1, 1])) * (9.9e6 if inside else float(10 ** rng.uniform(7.01, 300)))
        return Expect() if inside else Expect(errors=(f"ego.pose.{'xy'[j]}",))
    if kind == 3:  # heading
        e.pose = e.pose.copy()
        if rng.random() < 0.4:
            e.pose[2] = float(rng.choice([-1, 1]) * rng.uniform(np.pi, 2 * np.pi))
            return Expect()
        e.pose[2] = float(rng.choice([-1, 1]) * rng.uniform(2 * np.pi + 0.01, 1e6))
        return Expect(errors=("ego.pose.yaw",))
    if kind == 4:
        e.velocity = np.array([float(10 ** rng.uniform(2.01, 10)), 0.0])
        return Expect(errors=("ego.velocity",))
    if kind == 5:
        e.acceleration = np.array([0.0, float(10 ** rng.uniform(3.01, 10))])
        return Expect(errors=("ego.acceleration",))
    if kind == 6:
        e.yaw_rate = float(rng.choice([-1, 1]) * 10 ** rng.uniform(1.71, 10))
        return Expect(errors=("ego.yaw_rate",))
    if kind == 7:
        size = e.size.copy()
        j = int(rng.integers(3))
        size[j] = [0.0, -float(rng.uniform(0.1, 10)), float(10 ** rng.uniform(2.01, 9)), 0.001][int(rng.integers(4))]
        e.size = size
        return Expect(errors=(f"ego.size.{('length', 'width', 'height')[j]}",))
    if kind == 8:
        e.center_offset = float(rng.choice([-1, 1]) * rng.uniform(10.01, 1e9))
        return Expect(errors=("ego.center_offset",))
    if kind == 9:  # command
        c = [3, -1, 99, 2.0, True, "left", None, np.int64(1), np.int32(2)][int(rng.integers(9))]
        e.command = c
        ok = isinstance(c, (np.int64, np.int32))
        return Expect() if ok else Expect(errors=("ego.command",))
    if kind == 10:  # shapes and dtypes
        key = ("pose", "velocity", "acceleration", "size")[int(rng.integers(4))]
        v = getattr(e, key)
        choice = int(rng.integers(4))
        setattr(e, key, [v[:-1].copy(), np.concatenate([v, v[:1]]), v.reshape(-1, 1).copy(),
                         v.astype(np.int64) if key != "pose" else v.astype(np.float32)][choice])
        return Expect(errors=(f"ego.{key}",))
    key = ("yaw_rate", "center_offset")[int(rng.integers(2))]
    setattr(e, key, ["0.1", None, np.array([0.1]), True][int(rng.integers(4))])
    return Expect(errors=(f"ego.{key}",))


def _time_case(frame: Frame, rng, last: float | None) -> Expect:
    kind = int(rng.integers(6))
    if kind == 0 and last is not None:
        frame.timestamp = last
        return Expect(errors=("timestamp",))
    if kind == 1 and last is not None:
        frame.timestamp = last - float(10 ** rng.uniform(-2, 3))
        return Expect(errors=("timestamp",))
    if kind == 2:
        frame.timestamp = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
        return Expect(errors=("timestamp",))
    if kind == 3:
        frame.timestamp = ["1.0", None, True, np.array([1.0])][int(rng.integers(4))]
        return Expect(errors=("timestamp",))
    if kind == 4 and last is not None:
        frame.timestamp = last + float(10 ** rng.uniform(0.01, 6))
        return Expect(reset=True)
    frame.scene_id = [7, None, b"scene"][int(rng.integers(3))]
    return Expect(errors=("scene_id",))


def _set_group(frame: Frame, which: str, rng, cfg) -> Expect:
    s = frame.agents if which == "agents" else frame.map
    r = rng.random()
    geo_key = "anchors" if which == "agents" else "points"
    if r < 0.16:  # non-finite in an occupied slot
        i = int(rng.choice(_occupied(s)))
        geo = getattr(s, geo_key)
        j = int(rng.integers(geo[i].size))
        geo[i].flat[j] = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
        if which == "agents":
            return Expect(errors=(f"agents.anchors.{AGENT_ANCHOR_FIELDS[j]}",))
        return Expect(errors=("map.points",))
    if r < 0.30:
        if which == "agents":
            return _agent_value(frame, rng, inside=bool(rng.random() < 0.35))
        i = int(rng.choice(_occupied(s)))
        inside = rng.random() < 0.35
        s.points[i, int(rng.integers(cfg.map_points)), int(rng.integers(2))] = \
            float(rng.choice([-1, 1])) * (999.0 if inside else float(10 ** rng.uniform(3.01, 30)))
        return Expect() if inside else Expect(errors=("map.points",))
    if r < 0.36:
        i = int(rng.choice(_occupied(s)))
        s.score[i] = [np.nan, 1.5, -0.1, np.inf][int(rng.integers(4))]
        return Expect(errors=(f"{which}.score",))
    if r < 0.42:
        i = int(rng.choice(_occupied(s)))
        n_cls = cfg.num_agent_classes if which == "agents" else cfg.num_map_classes
        s.cls[i] = [n_cls, -1, 10 ** 9][int(rng.integers(3))]
        return Expect(errors=(f"{which}.cls",))
    if r < 0.50 and which == "agents":
        occ = _occupied(s)
        kind = int(rng.integers(3))
        if kind == 0:  # duplicated track id
            if len(occ) < 2:
                raise _Skip
            i, j = rng.choice(occ, 2, replace=False)
            s.track_id[i] = s.track_id[j] = int(rng.integers(0, 1000))
            return Expect(errors=("agents.track_id",))
        if kind == 1:
            s.track_id[int(rng.choice(occ))] = -int(10 ** rng.uniform(0.31, 9))
            return Expect(errors=("agents.track_id",))
        if len(occ) < 2:
            raise _Skip
        s.track_id[rng.choice(occ, 2, replace=False)] = -1  # two detections without a track: fine
        return Expect()
    if r < 0.60:
        return _padding_garbage(frame, which, rng)
    if r < 0.72:
        keys = [k for k, v in vars(s).items() if isinstance(v, np.ndarray)]  # the arrays of the set
        key = keys[int(rng.integers(len(keys)))]
        return _wrong_array(s, which, key, rng, cfg)
    if r < 0.82:
        return _overflow(frame, which, rng, cfg)
    if r < 0.88:
        return _fewer(frame, which, rng, cfg)
    if r < 0.95:
        return _empty_set(frame, which, rng)
    if r < 0.98:  # memory layout only: Fortran order or a strided view
        geo = getattr(s, geo_key)
        setattr(s, geo_key, np.asfortranarray(geo) if rng.random() < 0.5 else np.repeat(geo, 2, axis=0)[::2])
        return Expect()
    setattr(frame, which, [None, {"mask": s.mask}, "agents"][int(rng.integers(3))])
    return Expect(errors=(which,))


GROUPS = ("agents", "map", "ego", "time")


def _step_case(base: Frame, rng, cfg, last: float | None) -> tuple[Frame, str, Expect]:
    frame = copy.deepcopy(base)
    frame.timestamp = (last + 0.5) if last is not None else base.timestamp
    if rng.random() < 0.01:
        return [None, {"agents": 1}, base.agents][int(rng.integers(3))], "frame:type", Expect(errors=("frame",))
    n = 1 if rng.random() < 0.7 else int(rng.integers(2, 4))
    groups = list(rng.choice(GROUPS, size=n, replace=False))
    if "time" in groups:  # applied last: other groups do not touch the timestamp
        groups.remove("time")
        groups.append("time")
    expects, names = [], []
    for g in groups:
        for _ in range(8):  # retry mutations that do not apply to this frame
            try:
                if g in ("agents", "map"):
                    e = _set_group(frame, g, rng, cfg)
                elif g == "ego":
                    e = _ego_case(frame, rng)
                else:
                    e = _time_case(frame, rng, last)
                break
            except _Skip:
                continue
        else:
            continue
        expects.append(e)
        names.append(g)
    return frame, "+".join(names) or "none", _merge(expects) if expects else Expect()


# --------------------------------------------------------------------------------------
# running and judging


def _normalise_field(field_name: str) -> str:
    """Field names without track / feature ids, so that outcomes group by kind."""
    import re

    return re.sub(r"\[[^\]]*\]", "[*]", field_name)


def _float_arrays(obj, depth: int = 0):
    if depth > 4:
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f":
            yield obj
    elif isinstance(obj, (float, np.floating)):
        yield np.asarray(obj)
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _float_arrays(v, depth + 1)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _float_arrays(v, depth + 1)
    elif is_dataclass(obj):
        for f in fields(obj):
            if f.name != "timings_ms":
                yield from _float_arrays(getattr(obj, f.name), depth + 1)


@dataclass
class _Tally:
    outcomes: dict[str, Counter] = field(default_factory=lambda: {t: Counter() for t in ("loader", "builder", "step")})
    mutations: dict[str, Counter] = field(default_factory=lambda: {t: Counter() for t in ("loader", "builder", "step")})
    crashes: int = 0
    unexpected: int = 0
    known: Counter = field(default_factory=Counter)
    known_kinds: dict[str, Counter] = field(default_factory=dict)  # gap -> outcome kind -> cases
    examples: dict[str, list] = field(default_factory=lambda: {"crash": [], "unexpected": [], "known_gap": []})
    warnings: Counter = field(default_factory=Counter)

    def example(self, kind: str, record: dict) -> None:
        if len(self.examples[kind]) < 25:
            self.examples[kind].append(record)


def _judge(tally: _Tally, target: str, case: int, mutation: str, expect: Expect, exc: BaseException | None,
           check: Callable[[], str | None] | None) -> None:
    """Record one outcome; ``check`` verifies a success and returns a problem or None."""
    tally.mutations[target][mutation] += 1
    record = {"case": case, "target": target, "mutation": mutation}
    problem = None
    if exc is not None and not isinstance(exc, SparseWorldError):
        kind = f"crash:{type(exc).__name__}"
        record.update(error=f"{type(exc).__name__}: {str(exc)[:300]}",
                      where="".join(traceback.format_tb(exc.__traceback__)[-2:])[-600:])
        tally.outcomes[target][kind] += 1
        if expect.gap:
            tally.known[expect.gap] += 1
            tally.known_kinds.setdefault(expect.gap, Counter())[kind] += 1
            tally.example("known_gap", {**record, "gap": expect.gap})
        else:
            tally.crashes += 1
            tally.example("crash", record)
        return
    if exc is not None:
        fld = getattr(exc, "field", None) or getattr(exc, "stage", None) or "-"
        kind = f"{type(exc).__name__}:{_normalise_field(str(fld))}"
        tally.outcomes[target][kind] += 1
        record["error"] = str(exc)[:300]
        if expect.error:
            if not any(str(fld).startswith(e) for e in expect.errors):
                problem = f"error names {fld!r}, expected one of {list(expect.errors)}"
        elif not expect.any:
            problem = "a valid input was refused"
        if type(exc).__name__ == "RuntimeFault":
            problem = problem or "a stage failed on checked inputs"
    else:
        problem = check() if check else None
        kind = "accepted"
        if problem is None and expect.error:
            problem = f"accepted silently; expected an error naming one of {list(expect.errors)}"
            if expect.gap:
                tally.known[expect.gap] += 1
                tally.known_kinds.setdefault(expect.gap, Counter())["silent"] += 1
                tally.example("known_gap", {**record, "gap": expect.gap, "problem": problem})
                tally.outcomes[target]["silent:" + expect.gap] += 1
                return
        tally.outcomes[target][kind if not getattr(check, "kind", None) else check.kind] += 1
    if problem:
        tally.unexpected += 1
        tally.example("unexpected", {**record, "problem": problem})


class _Checked:
    """A success check with the outcome kind it established (set while checking)."""

    def __init__(self, fn):
        self.fn, self.kind = fn, None

    def __call__(self):
        return self.fn(self)


def _loader_check(expect: Expect, scene_box: list):
    def check(self):
        scene = scene_box[0]
        notes = " | ".join(scene.notes)
        self.kind = "handled:notes" if scene.notes else "accepted"
        missing = [n for n in expect.notes if n not in notes]
        if missing:
            return f"expected notes {missing}, got {list(scene.notes)}"
        return None
    return _Checked(check)


def _step_check(result, expect: Expect, cfg):
    def check(self):
        bad = sum(int((~np.isfinite(a)).sum()) for a in _float_arrays(result))
        keys = sorted(result.handled) + (["reset"] if result.reset else [])
        self.kind = "handled:" + ",".join(keys) if keys else "accepted"
        if bad:
            return f"{bad} non-finite values in the StepResult"
        if result.dropped.get("agents", 0) != result.handled.get("agents.dropped", 0) or \
                result.dropped.get("map", 0) != result.handled.get("map.dropped", 0):
            return f"dropped {result.dropped} disagrees with handled {result.handled}"
        if expect.handled is not None and result.handled != expect.handled:
            return f"handled {result.handled}, expected {expect.handled}"
        if expect.slots:
            for k, v in expect.slots.items():
                got = result.input_slots.get(k)
                if got is None or got.tolist() != v:
                    return f"input_slots[{k!r}] do not keep the highest scores"
        if expect.reset and not result.reset:
            return "a gap did not reset the cache"
        if result.plan.shape != (cfg.plan_steps, 2):
            return f"plan shape {result.plan.shape}"
        return None
    return _Checked(check)


def run_fuzz(cases: int = 10000, seed: int = 0, artifacts: Path | None = None, out: Path | None = None,
             log: Callable[[str], None] = print, threads: int = 1) -> dict:
    """Run ``cases`` generated bad inputs through the loader, the builder and ``Runtime.step``.

    ``artifacts``: an exported artifact folder; ``Runtime.step`` and builder-to-step cases run
    on it (one runtime, ``threads`` intra-op threads). None: only the loader and the builder
    are fuzzed. Shares: 35% loader, 15% builder, 50% step with artifacts; 60% / 40% without.

    Prints progress every tenth of the cases and, at the end, the outcomes by target and kind
    (typed error class and field, documented handling, acceptance), the crashes, the
    unexpected outcomes and the known gaps. With ``out``, writes ``out/fuzz.json`` (the
    returned dict). Returns ``cases``, ``seed``, ``seconds``, ``targets`` (cases per target),
    ``outcomes`` (per target: kind -> count), ``errors_by_kind`` and ``handled_by_kind``
    (all targets), ``mutations`` (per target: mutation -> cases), ``crashes``, ``unexpected``,
    ``known_gaps`` (key -> count, where, fault, fix), ``examples``, ``warnings`` and ``passed``
    (no crashes and no unexpected outcomes).
    """
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    tally = _Tally()
    rt = None
    cfg = None
    if artifacts is not None:
        from sparseworld.runtime.runtime import Runtime

        rt = Runtime.from_artifacts(artifacts, threads=threads)
        cfg = rt.cfg
    shares = (0.35, 0.15, 0.50) if rt is not None else (0.6, 0.4, 0.0)
    raws = _base_raws(rng)
    specials = _special_scenes(rng)
    reservoir: list[tuple[str, Scene]] = []
    step_bases: list[Frame] = []
    if rt is not None:
        fcfg = cfg.frame_config(ground_truth=False)
        for _, scene in specials[-2:] + specials[:1]:
            for s in keyframe_steps(scene, fcfg)[:12]:
                step_bases.append(build_frame(scene, int(s), fcfg, NoiseConfig.camera_like(int(s))))
    last: float | None = None
    targets = rng.choice(3, size=cases, p=shares)
    counts = Counter()
    with tempfile.TemporaryDirectory(prefix="sparseworld-fuzz-") as tmp:
        tmp = Path(tmp)
        marker = tmp / "command-ran"
        for case in range(cases):
            target = ("loader", "builder", "step")[int(targets[case])]
            counts[target] += 1
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if target == "loader":
                    _run_loader_case(case, rng, raws, tmp, marker, tally, reservoir)
                elif target == "builder":
                    last = _run_builder_case(case, rng, reservoir, specials, rt, cfg, last, tally)
                else:
                    last = _run_step_case(case, rng, step_bases, rt, cfg, last, tally)
            for w in caught:
                tally.warnings[f"{target}: {w.category.__name__}: {str(w.message)[:80]}"] += 1
            if cases >= 10 and (case + 1) % max(1, cases // 10) == 0:
                log(f"fuzz: {case + 1}/{cases} cases, {tally.crashes} crashes, {tally.unexpected} unexpected, "
                    f"{sum(tally.known.values())} in known gaps ({time.perf_counter() - t_start:.0f} s)")
    report = _report(tally, cases, seed, counts, artifacts, cfg, time.perf_counter() - t_start)
    _print_report(report, log)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "fuzz.json").write_text(json.dumps(report, indent=1, default=str))
        log(f"wrote {out / 'fuzz.json'}")
    return report


def _run_loader_case(case, rng, raws, tmp: Path, marker: Path, tally: _Tally, reservoir: list) -> None:
    name = LOADER_MUTATIONS[int(rng.integers(len(LOADER_MUTATIONS)))]
    raw = raws[int(rng.integers(len(raws)))]
    if name == "many_agents":
        raw = raws[0]  # the short synthetic scene: 1000 tracks of a long one cost seconds
    for _ in range(8):
        try:
            data, expect = _loader_case(name, raw, rng, marker)
            break
        except _Skip:
            name = LOADER_MUTATIONS[int(rng.integers(len(LOADER_MUTATIONS)))]
    else:
        return
    path = tmp / f"case{case}.pkl"
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        write_scene(data, path)
    box: list = []
    exc = None
    try:
        box.append(load_scene(path))
    except Exception as e:  # judged below: typed or crash
        exc = e
    path.unlink(missing_ok=True)
    if marker.exists():
        marker.unlink()
        tally.unexpected += 1
        tally.example("unexpected", {"case": case, "target": "loader", "mutation": name,
                                     "problem": "a pickle ran a command"})
    _judge(tally, "loader", case, name, expect, exc, _loader_check(expect, box) if not exc else None)
    if box and len(reservoir) < 64:
        reservoir.append((name, box[0]))
    elif box and rng.random() < 0.2:
        reservoir[int(rng.integers(len(reservoir)))] = (name, box[0])


def _restamp(frame: Frame, last: float | None) -> None:
    frame.timestamp = (last + 0.5) if last is not None else 0.0


def _run_builder_case(case, rng, reservoir, specials, rt, cfg, last, tally: _Tally):
    if reservoir and rng.random() < 0.6:
        origin, scene = reservoir[int(rng.integers(len(reservoir)))]
    else:
        origin, scene = specials[int(rng.integers(len(specials)))]
    name, step, frame_cfg, noise, expect = _builder_args(scene, rng, cfg)
    mutation = f"{name}@{origin}"
    frame, exc = None, None
    try:
        frame_cfg = frame_cfg() if isinstance(frame_cfg, partial) else frame_cfg
        noise = noise() if isinstance(noise, partial) else noise
        frame = build_frame(scene, step, frame_cfg, noise)
    except Exception as e:
        exc = e

    def check(self):
        self.kind = "handled:dropped" if frame.agents.dropped or frame.map.dropped else "accepted"
        a, m = frame.agents, frame.map
        if a.count > frame_cfg.num_agent_slots or m.count > frame_cfg.num_map_slots:
            return "more occupied slots than the capacity"
        if (a.dropped and a.count != frame_cfg.num_agent_slots) or (m.dropped and m.count != frame_cfg.num_map_slots):
            return "instances dropped while slots were free"
        if noise.is_oracle and name.startswith("keyframe"):
            n = _oracle_count(scene, int(step), frame_cfg.agent_range)
            if a.count != min(n, frame_cfg.num_agent_slots) or a.dropped != max(0, n - frame_cfg.num_agent_slots):
                return f"{n} agents in range, frame has {a.count} + {a.dropped} dropped"
        return None

    _judge(tally, "builder", case, mutation, expect, exc, _Checked(check) if exc is None else None)
    if frame is None or rt is None:
        return last
    # the built frame, moved onto the stream's clock, through the runtime
    _restamp(frame, last)
    a_cap, m_cap = cfg.num_agents, cfg.num_map
    handled = {}
    for which, s, cap in (("agents", frame.agents, a_cap), ("map", frame.map, m_cap)):
        S = len(s.mask)
        if S > cap and s.count > cap:
            handled[f"{which}.dropped"] = s.count - cap
        elif S < cap:
            handled[f"{which}.padded"] = cap - S
    step_expect = Expect(any=True, handled=handled)
    return _run_step(case, f"{mutation}->step", frame, step_expect, rt, cfg, last, tally)


def _run_step(case, mutation, frame, expect, rt, cfg, last, tally: _Tally):
    result, exc = None, None
    try:
        result = rt.step(frame)
    except Exception as e:
        exc = e
    _judge(tally, "step", case, mutation, expect, exc, _step_check(result, expect, cfg) if exc is None else None)
    if exc is None:
        return float(result.timestamp)
    if type(exc).__name__ == "RuntimeFault":
        return None  # the runtime reset its cache
    return last


def _run_step_case(case, rng, bases, rt, cfg, last, tally: _Tally):
    base = bases[int(rng.integers(len(bases)))]
    frame, names, expect = _step_case(base, rng, cfg, last)
    return _run_step(case, names, frame, expect, rt, cfg, last, tally)


def _report(tally: _Tally, cases: int, seed: int, counts: Counter, artifacts, cfg, seconds: float) -> dict:
    errors, handled = Counter(), Counter()
    for outcomes in tally.outcomes.values():
        for kind, n in outcomes.items():
            if kind.startswith(("crash:", "silent:")):
                continue
            if kind.startswith(("handled:", "accepted")):
                handled[kind] += n
            else:
                errors[kind] += n
    return {
        "cases": cases, "seed": seed, "seconds": round(seconds, 1),
        "artifacts": str(artifacts) if artifacts else None, "config": cfg.name if cfg else None,
        "targets": {t: counts.get(t, 0) for t in ("loader", "builder", "step")},
        "outcomes": {t: dict(sorted(c.items())) for t, c in tally.outcomes.items()},
        "errors_by_kind": dict(errors.most_common()), "handled_by_kind": dict(handled.most_common()),
        "mutations": {t: dict(sorted(c.items())) for t, c in tally.mutations.items()},
        "crashes": tally.crashes, "unexpected": tally.unexpected,
        "known_gaps": {k: {"count": n, "outcomes": dict(tally.known_kinds.get(k, {})), "where": KNOWN_GAPS[k][0],
                           "fault": KNOWN_GAPS[k][1], "fix": KNOWN_GAPS[k][2]} for k, n in sorted(tally.known.items())},
        "examples": tally.examples, "warnings": dict(tally.warnings.most_common(20)),
        "passed": tally.crashes == 0 and tally.unexpected == 0,
    }


def _print_report(report: dict, log: Callable[[str], None]) -> None:
    log(f"fuzz: {report['cases']} cases (seed {report['seed']}, {report['seconds']} s): "
        + ", ".join(f"{t} {n}" for t, n in report["targets"].items()))
    for target, outcomes in report["outcomes"].items():
        if not outcomes:
            continue
        log(f"  {target}:")
        for kind, n in sorted(outcomes.items(), key=lambda kv: -kv[1]):
            log(f"    {n:6d}  {kind}")
    log(f"  crashes: {report['crashes']}   unexpected: {report['unexpected']}")
    for k, g in report["known_gaps"].items():
        kinds = ", ".join(f"{kind} {n}" for kind, n in g["outcomes"].items())
        log(f"  known gap {k} ({g['count']} cases: {kinds}): {g['where']}: {g['fault']}; fix: {g['fix']}")
    for kind in ("crash", "unexpected"):
        for ex in report["examples"][kind][:5]:
            log(f"  {kind}: case {ex['case']} {ex['target']} {ex['mutation']}: {ex.get('problem') or ex.get('error')}")
    log("fuzz: " + ("PASS" if report["passed"] else "FAIL"))


if __name__ == "__main__":  # python -m sparseworld.bench.fuzz CASES [ARTIFACTS]
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
    art = Path(sys.argv[2]) if len(sys.argv) > 2 else None
    sys.exit(0 if run_fuzz(n, 0, art, None)["passed"] else 1)
