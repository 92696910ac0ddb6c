"""SUMO scene generation: ScenarioNet conventions, scene content and byte-for-byte reproducibility."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumo")

from sparseworld.runtime.scenes import load_scene, read_pickle  # noqa: E402
from sparseworld.sumo import generate_scenes  # noqa: E402

T = 200
TOP_KEYS = {"id", "version", "length", "metadata", "tracks", "dynamic_map_states", "map_features"}
TRACK_TYPES = {"VEHICLE", "PEDESTRIAN", "CYCLIST"}
STATE = {"position": (np.float64, 3), "heading": (np.float32, None), "velocity": (np.float32, 2),
         "valid": (np.float32, None), "length": (np.float32, 1), "width": (np.float32, 1),
         "height": (np.float32, 1)}
LINE_TYPES = {"LANE_SURFACE_STREET", "ROAD_LINE_BROKEN_SINGLE_WHITE", "ROAD_LINE_SOLID_SINGLE_YELLOW",
              "ROAD_EDGE_BOUNDARY", "CROSSWALK"}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sumo")
    calls: list[int] = []
    paths = generate_scenes(out, 2, seed=0, progress=calls.append)
    return out, paths, calls


@pytest.fixture(scope="module")
def scenes(generated):
    return [read_pickle(p) for p in generated[1]]  # the restricted unpickler, as for any scene


def _plain(obj, where="scene"):
    """Only dicts with str keys, lists, str, int, float, bool, None and numpy arrays (no numpy scalars)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert isinstance(k, str), f"{where}: key {k!r}"
            _plain(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _plain(v, f"{where}[{i}]")
    else:
        assert obj is None or type(obj) in (str, int, float, bool, np.ndarray), f"{where}: {type(obj)}"


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Points [P, 2] inside a convex polygon [K, 2] (either orientation)."""
    edge = np.roll(polygon, -1, axis=0) - polygon
    rel = points[:, None, :] - polygon[None]
    cross = edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]
    return (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)


def test_files_manifest_and_progress(generated, scenes):
    out, paths, calls = generated
    assert calls == [1, 1]
    manifest = json.loads((out / "manifest.json").read_text())
    assert [m["file"] for m in manifest] == [p.name for p in paths]
    for path, scene, entry in zip(paths, scenes, manifest):
        assert path.name == f"sd_sumo_{scene['id']}.pkl"
        assert entry == {"file": path.name, "scenario_id": scene["id"], "dataset": "sumo", "length": T,
                         "num_tracks": len(scene["tracks"]), "num_map_features": len(scene["map_features"]),
                         "sdc_id": scene["metadata"]["sdc_id"], "sdc_is_proxy": False,
                         "ego_maneuver": scene["metadata"]["ego_maneuver"]}


def test_scenarionet_conventions(scenes):
    for scene in scenes:
        _plain(scene)
        assert set(scene) == TOP_KEYS and scene["version"] == "1.0" and scene["length"] == T
        assert scene["dynamic_map_states"] == {}
        meta = scene["metadata"]
        assert meta["scenario_id"] == meta["id"] == scene["id"] and meta["dataset"] == "sumo"
        assert meta["sample_rate"] == 0.1 and meta["coordinate"] == "right-handed"
        assert meta["sdc_is_proxy"] is False and meta["metadrive_processed"] is False
        assert meta["ts"].dtype == np.float64 and np.allclose(meta["ts"], np.arange(T) * 0.1)
        assert meta["ego_maneuver"] in ("left", "right", "straight")
        assert meta["source"].startswith("sumo ") and "license" in meta
        for tid, track in scene["tracks"].items():
            assert track["type"] in TRACK_TYPES
            assert track["metadata"] == {"type": track["type"], "object_id": tid, "original_id": tid,
                                         "track_length": T, "original_type": track["metadata"]["original_type"],
                                         "dataset": "sumo"}
            state = track["state"]
            assert set(state) == set(STATE)
            valid = state["valid"] > 0
            assert valid.any() and np.isin(state["valid"], (0.0, 1.0)).all()
            for key, (dtype, width) in STATE.items():
                arr = state[key]
                assert arr.dtype == dtype and arr.shape == ((T,) if width is None else (T, width)), (tid, key)
                assert np.isfinite(arr).all() and not arr[~valid].any(), (tid, key)
            assert (np.abs(state["heading"]) <= np.pi + 1e-6).all()
            assert (state["length"][valid] > 0).all() and (state["width"][valid] > 0).all()
            speed = np.linalg.norm(state["velocity"][valid], axis=1)
            assert speed.max() < 30.0
        sdc = scene["tracks"][meta["sdc_id"]]
        assert sdc["type"] == "VEHICLE" and (sdc["state"]["valid"] == 1).all()
        for fid, feature in scene["map_features"].items():
            assert feature["type"] in LINE_TYPES, fid
            line = feature["polyline"]
            assert line.dtype == np.float64 and line.ndim == 2 and line.shape[1] == 3 and len(line) >= 2
            assert np.isfinite(line).all() and not line[:, 2].any()
            if feature["type"] == "CROSSWALK":
                polygon = feature["polygon"]
                assert polygon.dtype == np.float64 and polygon.shape[1] == 3
                assert np.array_equal(line[:-1], polygon) and np.array_equal(line[-1], polygon[0])


def test_content(scenes):
    """Crosswalks with pedestrians on them, cyclists, traffic lights, lane lines; the ego turns as labelled."""
    for scene in scenes:
        features = scene["map_features"].values()
        types = [f["type"] for f in features]
        assert all(types.count(t) > 0 for t in LINE_TYPES)
        assert scene["metadata"]["num_traffic_lights"] > 0
        tracks = scene["tracks"].values()
        assert {t["type"] for t in tracks} == TRACK_TYPES
        walkers = np.concatenate([t["state"]["position"][t["state"]["valid"] > 0, :2]
                                  for t in tracks if t["type"] == "PEDESTRIAN"])
        crossings = [f["polygon"][:, :2] for f in features if f["type"] == "CROSSWALK"]
        assert any(_inside(walkers, polygon).any() for polygon in crossings)
        heading = scene["tracks"][scene["metadata"]["sdc_id"]]["state"]["heading"].astype(np.float64)
        turn = np.degrees(np.unwrap(heading)[-1] - heading[0])
        maneuver = scene["metadata"]["ego_maneuver"]
        assert {"left": turn > 45, "right": turn < -45, "straight": abs(turn) < 30}[maneuver], (maneuver, turn)


def test_same_seed_same_bytes(generated, tmp_path):
    out, paths, _ = generated
    again = generate_scenes(tmp_path, 2, seed=0)
    assert [p.name for p in again] == [p.name for p in paths]
    for a, b in zip(paths, again):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert (out / "manifest.json").read_bytes() == (tmp_path / "manifest.json").read_bytes()


def test_loads_with_the_runtime_loader(generated):
    for path in generated[1]:
        scene = load_scene(path)
        assert scene.position.shape[1] == T and scene.valid[scene.sdc_index].all()


def _pedestrian_speeds(scene) -> list[np.ndarray]:
    return [np.linalg.norm(t["state"]["velocity"][t["state"]["valid"] > 0], axis=-1)
            for t in scene["tracks"].values() if t["type"] == "PEDESTRIAN"]


def _standing_10s(speeds: np.ndarray) -> bool:
    run = 0
    for still in speeds < 0.05:
        run = run + 1 if still else 0
        if run >= 100:  # 10 s at 0.1 s
            return True
    return False


def test_lingering_pedestrians_stand_then_stroll(scenes, tmp_path):
    """Every background pedestrian lingering: many more stand still for 10 s, and many more
    stroll well below walking speed, than in the same seed's scene without them."""
    lingering = read_pickle(generate_scenes(tmp_path, 1, seed=0, lingering=1.0)[0])
    demand = lingering["metadata"]["demand"]
    assert demand["lingering_share"] == 1.0
    assert 0 < demand["num_lingering_persons"] < demand["num_planned_persons"]  # not the ego junction's crossers
    assert lingering["id"] == scenes[0]["id"] + "_linger100"
    assert "num_lingering_persons" not in scenes[0]["metadata"]["demand"]

    def counts(scene):
        speeds = _pedestrian_speeds(scene)
        moving = [s[s > 0.05] for s in speeds]
        return (sum(map(_standing_10s, speeds)),
                sum(len(m) > 10 and np.median(m) < 0.9 for m in moving))
    (stand, slow), (stand0, slow0) = counts(lingering), counts(scenes[0])
    assert stand >= stand0 + 5 and slow >= slow0 + 5, ((stand, slow), (stand0, slow0))


def test_lingering_share_out_of_range_is_refused(tmp_path):
    with pytest.raises(ValueError, match="lingering must be a share between 0 and 1"):
        generate_scenes(tmp_path, 1, seed=0, lingering=1.5)
