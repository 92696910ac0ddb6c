"""Scene loading: every shipped scene, the restricted unpickler, accepted variations, faults."""
from __future__ import annotations

import copy
import os
import pickle

import numpy as np
import pytest

from conftest import NUSCENES_0061, shipped_files
from sparseworld.runtime import SceneError, load_scene
from sparseworld.runtime.scenes import DEFAULT_HEIGHT, MAP_FEATURE_CATEGORIES, parse_scene, write_scene
from sparseworld.runtime.frames import FrameConfig, build_frame, keyframe_steps
from sparseworld.runtime.spec import AGENT_CLASSES


@pytest.mark.parametrize("path", shipped_files(), ids=lambda p: p.name)
def test_every_shipped_scene_loads(path):
    scene = load_scene(path)
    T = scene.num_steps
    assert scene.position.shape == (len(scene.track_ids), T, 3)
    assert scene.valid[scene.sdc_index].any()
    assert np.isfinite(scene.position).all() and np.abs(scene.heading).max() <= np.pi
    assert len(scene.map_offsets) == len(scene.map_category) + 1


def test_shipped_folders_are_all_there():
    names = {p.parent.name for p in shipped_files()}
    assert {"nuscenes-mini", "train", "val"} <= names
    assert len(shipped_files()) == 85  # the data README's count


class _RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"metadata": {}, "tracks": _RunsACommand(marker)}, protocol=4))
    with pytest.raises(SceneError) as err:
        load_scene(path)
    msg = str(err.value)
    assert "evil.pkl" in msg and ("posix.system" in msg or "os.system" in msg) and "refused global" in msg
    assert not marker.exists()


def test_pickle_of_a_class_instance_is_refused(tmp_path):
    path = tmp_path / "obj.pkl"
    path.write_bytes(pickle.dumps({"x": np.random.default_rng(0)}, protocol=4))
    with pytest.raises(SceneError, match=r"obj\.pkl.*refused global numpy\.random"):
        load_scene(path)


def test_truncated_pickle_is_an_error_naming_the_file(tmp_path):
    data = NUSCENES_0061.read_bytes()
    path = tmp_path / "cut.pkl"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneError, match=r"cut\.pkl: pickle: not a readable pickle"):
        load_scene(path)


def test_numpy_scalars_are_allowed(tmp_path, raw):
    raw["metadata"]["sample_rate"] = np.float64(0.1)
    write_scene(raw, tmp_path / "s.pkl")
    assert load_scene(tmp_path / "s.pkl").sample_rate == pytest.approx(0.1)


# --- accepted variations (fixtures made by altering a shipped scene) --------------------

def _map_of(raw, ftype_prefix):
    return next(k for k, f in raw["map_features"].items() if f["type"].startswith(ftype_prefix))


def test_polylines_as_lists_of_tuples_and_planar(raw):
    ref = parse_scene(raw)
    lane, line = _map_of(raw, "LANE_"), _map_of(raw, "ROAD_LINE_")
    raw["map_features"][lane]["polyline"] = [tuple(p) for p in raw["map_features"][lane]["polyline"].tolist()]
    raw["map_features"][line]["polyline"] = raw["map_features"][line]["polyline"][:, :2]
    scene = parse_scene(raw)
    np.testing.assert_array_equal(scene.map_points, ref.map_points)
    assert any("lists" in n for n in scene.notes)


def test_sizes_as_flat_arrays(raw):
    ref = parse_scene(raw)
    for tr in raw["tracks"].values():
        for k in ("length", "width", "height"):
            tr["state"][k] = tr["state"][k][:, 0]
    np.testing.assert_array_equal(parse_scene(raw).size, ref.size)


def test_zero_velocities_at_track_ends_are_repaired(raw):
    ref = parse_scene(raw)
    ego = raw["tracks"]["ego"]["state"]
    ego["velocity"][0] = 0.0
    ego["velocity"][-1] = 0.0
    scene = parse_scene(raw)
    i = scene.sdc_index
    # the shipped velocities are central differences; the repair uses one-sided ones at the ends
    np.testing.assert_allclose(scene.velocity[i, [0, -1]], ref.velocity[i, [0, -1]], atol=0.3)
    p, ts = scene.position[i, :, :2], scene.ts
    np.testing.assert_allclose(scene.velocity[i, 0], (p[1] - p[0]) / (ts[1] - ts[0]), atol=1e-5)
    np.testing.assert_allclose(scene.velocity[i, -1], (p[-1] - p[-2]) / (ts[-1] - ts[-2]), atol=1e-5)
    assert np.linalg.norm(scene.velocity[i, 0]) > 1.0
    assert any("track ends" in n for n in scene.notes)


def test_tracks_without_velocity_height_or_z_get_them_derived_and_noted(raw):
    ref = parse_scene(raw)
    tids = [k for k in raw["tracks"] if k != "ego"][:3]
    for tid in tids:
        st = raw["tracks"][tid]["state"]
        del st["velocity"], st["height"]
        st["position"] = st["position"][:, :2]
    scene = parse_scene(raw)
    assert "3 tracks without state.velocity: finite differences of their positions" in scene.notes
    assert f"3 tracks without state.height: {DEFAULT_HEIGHT} m" in scene.notes
    assert "3 tracks with planar positions: z = 0" in scene.notes
    for tid in tids:
        i = scene.track_ids.index(tid)
        valid, p, ts = scene.valid[i], scene.position[i, :, :2], scene.ts
        t = int(np.flatnonzero(valid[1:-1] & valid[2:] & valid[:-2])[0]) + 1  # an inner step
        np.testing.assert_allclose(scene.velocity[i, t], 0.5 * ((p[t + 1] - p[t]) / (ts[t + 1] - ts[t])
                                                               + (p[t] - p[t - 1]) / (ts[t] - ts[t - 1])))
        assert (scene.size[i, valid, 2] == DEFAULT_HEIGHT).all() and (scene.position[i, :, 2] == 0).all()
        assert (scene.velocity[i, ~valid] == 0).all()
    other = [i for i, tid in enumerate(scene.track_ids) if tid not in tids]
    np.testing.assert_array_equal(scene.velocity[other], ref.velocity[other])


def test_a_3d_velocity_loses_its_vertical_part_with_a_note(raw):
    ref = parse_scene(raw)
    st = raw["tracks"]["ego"]["state"]
    st["velocity"] = np.concatenate([st["velocity"], np.ones((len(st["velocity"]), 1))], axis=1)
    scene = parse_scene(raw)
    np.testing.assert_array_equal(scene.velocity, ref.velocity)
    assert "1 tracks with 3-D velocities: the vertical one ignored" in scene.notes


def test_a_derived_impossible_speed_says_it_was_derived(raw):
    st = raw["tracks"]["ego"]["state"]
    del st["velocity"]
    st["position"][40, 0] += 50.0  # a jump of 50 m in 0.1 s (the central difference at step 39 sees it first)
    _fault(raw, r"tracks\['ego'\]\.state\.velocity: speed \d+\.\d m/s at step 39 exceeds 70 m/s \(finite "
                r"differences of its positions: the track has no velocity\)")


def test_a_velocity_of_one_component_is_refused(raw):
    raw["tracks"]["ego"]["state"]["velocity"] = raw["tracks"]["ego"]["state"]["velocity"][:, :1]
    _fault(raw, r"tracks\['ego'\]\.state\.velocity: shape \(191, 1\), expected \[191, 2 or 3\]")


def test_headings_in_degrees_are_converted(raw):
    ref = parse_scene(raw)
    for tr in raw["tracks"].values():
        tr["state"]["heading"] = np.rad2deg(tr["state"]["heading"])
    scene = parse_scene(raw)
    np.testing.assert_allclose(np.cos(scene.heading), np.cos(ref.heading), atol=1e-5)
    assert any("degrees" in n for n in scene.notes)


def test_ego_length_and_width_swapped_are_fixed(raw):
    st = raw["tracks"]["ego"]["state"]
    st["length"], st["width"] = st["width"].copy(), st["length"].copy()
    scene = parse_scene(raw)
    assert scene.size[scene.sdc_index, 0, 0] == pytest.approx(4.08)
    assert any("swapped" in n for n in scene.notes)


def test_crosswalk_polygon_becomes_a_closed_outline(raw):
    square = np.array([[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]], dtype=float)
    raw["map_features"]["xw"] = {"type": "CROSSWALK", "polygon": square}
    scene = parse_scene(raw)
    i = int(np.flatnonzero(scene.map_category == MAP_FEATURE_CATEGORIES.index("ped_crossing"))[0])
    outline = scene.polyline(i)
    assert len(outline) == 5 and np.array_equal(outline[0], outline[-1])


def test_metadrive_catch_all_types_are_read_and_noted(raw):
    # ScenarioNet's Waymo converter writes UNSET agents and UNKNOWN road lines / edges
    tid, obj = [k for k in raw["tracks"] if k != "ego"][:2]
    fid, line = next((k, f) for k, f in raw["map_features"].items() if f["type"].startswith("ROAD_LINE_"))
    raw["tracks"][tid]["type"] = "UNSET"
    raw["tracks"][obj]["type"] = "TRAFFIC_OBJECT"
    line["type"] = "UNKNOWN"
    scene = parse_scene(raw)
    assert AGENT_CLASSES[scene.track_class[scene.track_ids.index(tid)]] == "OTHER"
    assert AGENT_CLASSES[scene.track_class[scene.track_ids.index(obj)]] == "OTHER"
    assert "1 tracks of type TRAFFIC_OBJECT read as OTHER" in scene.notes
    assert MAP_FEATURE_CATEGORIES[scene.map_category[list(raw["map_features"]).index(fid)]] == "boundary"
    assert "1 tracks of type UNSET read as OTHER" in scene.notes
    assert "1 map features of type UNKNOWN read as boundary" in scene.notes


def test_unused_map_content_is_noted(raw):
    raw["map_features"]["stop"] = {"type": "STOP_SIGN", "polyline": np.zeros((1, 3)), "lane": []}
    raw["map_features"]["bump"] = {"type": "SPEED_BUMP", "polygon": np.eye(3)}
    raw["dynamic_map_states"] = {"7": {"type": "TRAFFIC_LIGHT", "state": {"object_state": ["LANE_STATE_GO"]}}}
    scene = parse_scene(raw)
    assert "map features the sparse map does not use, skipped: 1 SPEED_BUMP, 1 STOP_SIGN" in scene.notes
    assert any(n.startswith("1 dynamic map states (traffic lights) not used") for n in scene.notes)
    assert len(scene.map_category) == len(raw["map_features"]) - 2


def test_argoverse2_layout_loads_and_builds_frames(raw):
    # ScenarioNet's Argoverse 2 converter: bool validity, float32 states, the ego named 'AV',
    # crosswalks as polygons only, no road edges; the agents must come out as before
    raw["metadata"]["dataset"] = "av2"
    raw["tracks"]["ego"]["metadata"].pop("position_reference", None)
    ref = parse_scene(copy.deepcopy(raw))
    raw["tracks"]["AV"] = raw["tracks"].pop("ego")
    raw["metadata"]["sdc_id"] = "AV"
    for tr in raw["tracks"].values():
        st = tr["state"]
        st["valid"] = st["valid"] > 0
        for k in ("position", "heading", "velocity", "length", "width", "height"):
            st[k] = st[k].astype(np.float32)
    for k in [k for k, f in raw["map_features"].items() if f["type"].startswith("ROAD_EDGE_")]:
        del raw["map_features"][k]
    centre = ref.position[ref.sdc_index, 50, :2]
    square = np.array([[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]]) + np.r_[centre, 0]
    raw["map_features"]["xw"] = {"type": "CROSSWALK", "polygon": square.astype(np.float32)}
    scene = parse_scene(raw)
    assert scene.track_ids[scene.sdc_index] == "AV"
    cats = [MAP_FEATURE_CATEGORIES[c] for c in scene.map_category]
    assert "boundary" not in cats and cats.count("ped_crossing") == 1
    cfg = FrameConfig()
    steps = keyframe_steps(ref, cfg)
    assert np.array_equal(steps, keyframe_steps(scene, cfg)) and len(steps) > 30
    for t in steps:
        a, b = build_frame(ref, int(t), cfg).agents, build_frame(scene, int(t), cfg).agents
        assert a.count == b.count
        np.testing.assert_allclose(b.anchors[b.mask], a.anchors[a.mask], atol=2e-3)


def _fault(raw, match):
    with pytest.raises(SceneError, match=match) as err:
        parse_scene(raw, "x.pkl")
    assert "scene-0061" in str(err.value) and "x.pkl" in str(err.value)


def test_missing_ego_track(raw):
    del raw["tracks"]["ego"]
    _fault(raw, r"metadata\.sdc_id: ego track 'ego' is not among the tracks")


def test_inconsistent_T(raw):
    tid = next(k for k in raw["tracks"] if k != "ego")
    raw["tracks"][tid]["state"]["position"] = raw["tracks"][tid]["state"]["position"][:-1]
    _fault(raw, rf"tracks\['{tid}'\]\.state\.position: shape \(190, 3\).*T=191")


def test_nan_at_a_valid_step(raw):
    st = raw["tracks"]["ego"]["state"]
    st["position"][7, 0] = np.nan
    _fault(raw, r"tracks\['ego'\]\.state\.position: non-finite value at valid step 7")


def test_unknown_track_type(raw):
    tid = next(iter(raw["tracks"]))
    raw["tracks"][tid]["type"] = "SPACESHIP"
    _fault(raw, r"\.type: unknown type 'SPACESHIP'")


def test_dynamic_map_states_not_a_dict(raw):
    raw["dynamic_map_states"] = np.zeros(3)
    _fault(raw, r"dynamic_map_states: is ndarray, expected dict")


def test_missing_top_level_key(raw):
    del raw["map_features"]
    _fault(raw, r"map_features: missing top-level key")


def test_timestamps_going_backwards(raw):
    raw["metadata"]["ts"][5] = raw["metadata"]["ts"][3]
    _fault(raw, r"metadata\.ts: not strictly increasing at step 5")


def test_one_point_lane(raw):
    lane = _map_of(raw, "LANE_")
    raw["map_features"][lane]["polyline"] = raw["map_features"][lane]["polyline"][:1]
    _fault(raw, rf"map_features\['{lane}'\]\.polyline: has 1 point\(s\)")


def test_negative_size(raw):
    raw["tracks"]["ego"]["state"]["width"][3] = -1.0
    _fault(raw, r"tracks\['ego'\]\.state\.size: non-positive box size")


def test_impossible_speed(raw):
    raw["tracks"]["ego"]["state"]["velocity"][4] = [300.0, 0.0]
    _fault(raw, r"tracks\['ego'\]\.state\.velocity: speed 300\.0 m/s at step 4")
