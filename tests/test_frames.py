"""The ego-frame observation: capacities and masks, overflow, ego, commands, ground truth, noise."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import NGSIM_TRAIN, NUSCENES_0061, synthetic_scene
from sparseworld.runtime import FrameError, load_scene
from sparseworld.runtime.frames import build_frame, keyframe_steps
from sparseworld.runtime.geometry import to_local
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.scenes import parse_scene
from sparseworld.runtime.spec import (AGENT_ANCHOR_DIM, COMMANDS, FORECAST_STEPS, MAP_CLASSES, MAP_POINTS,
                                      MOTION_STEPS, NUM_AGENT_SLOTS, NUM_MAP_SLOTS, NUSCENES_REAR_AXLE_TO_CENTER,
                                      PLAN_STEPS)


@pytest.fixture(scope="module")
def nuscenes():
    return load_scene(NUSCENES_0061)


def test_capacities_and_masks_hold(nuscenes):
    f = build_frame(nuscenes, int(keyframe_steps(nuscenes)[20]))
    a, m = f.agents, f.map
    assert a.anchors.shape == (NUM_AGENT_SLOTS, AGENT_ANCHOR_DIM) and a.anchors.dtype == np.float32
    assert a.mask.shape == a.cls.shape == a.score.shape == a.track_id.shape == (NUM_AGENT_SLOTS,)
    assert m.points.shape == (NUM_MAP_SLOTS, MAP_POINTS, 2) and m.points.dtype == np.float32
    # valid slots first, padding zero; the count is every non-ego track in range
    k = a.count
    assert a.mask[:k].all() and not a.mask[k:].any()
    assert not a.anchors[k:].any() and (a.track_id[k:] == -1).all()
    xy = to_local(nuscenes.position[:, f.step, :2], f.ego.pose)
    in_range = nuscenes.valid[:, f.step] & (np.abs(xy) <= 50).all(1)
    in_range[nuscenes.sdc_index] = False
    assert k == in_range.sum() > 20
    assert set(a.track_id[:k]) == set(np.flatnonzero(in_range))
    # map: inside the +-30 x +-15 m patch, sparse classes only
    pts = m.points[m.mask]
    assert m.count > 0 and (np.abs(pts[..., 0]) <= 30 + 1e-4).all() and (np.abs(pts[..., 1]) <= 15 + 1e-4).all()
    assert set(m.cls[m.mask]) <= set(range(len(MAP_CLASSES)))
    gt = f.gt
    assert gt.agent_future.shape == (NUM_AGENT_SLOTS, MOTION_STEPS, 2)
    assert gt.ego_future.shape == (PLAN_STEPS, 3)
    assert gt.future_agents.anchors.shape == (FORECAST_STEPS, NUM_AGENT_SLOTS, AGENT_ANCHOR_DIM)
    assert gt.future_map.points.shape == (FORECAST_STEPS, NUM_MAP_SLOTS, MAP_POINTS, 2)


def test_agent_overflow_keeps_the_best_and_counts_the_rest():
    rng = np.random.default_rng(0)
    agents = [{"xy": tuple(rng.uniform(-45, 45, 2)), "type": "PEDESTRIAN", "size": (0.7, 0.7, 1.7)}
              for _ in range(950)]
    scene = parse_scene(synthetic_scene(agents, {"xy": (0.0, 0.0)}))
    f = build_frame(scene, 0)
    assert f.agents.count == NUM_AGENT_SLOTS and f.agents.dropped == 50
    dist = np.linalg.norm(scene.position[1:, 0, :2], axis=1)
    kept = f.agents.track_id[f.agents.mask] - 1
    assert dist[kept].max() <= np.sort(dist)[NUM_AGENT_SLOTS - 1] + 1e-9  # oracle: nearest kept
    noisy = build_frame(scene, 0, noise=NoiseConfig.camera_like())
    perceived = 950 - noisy.perception.missed_agents + noisy.perception.false_positives
    assert noisy.agents.count + noisy.agents.dropped == perceived
    assert np.all(np.diff(noisy.agents.score[noisy.agents.mask]) <= 0)  # sorted by score


def test_map_overflow_is_counted():
    lines = {f"l{i}": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                       "polyline": np.array([[-20.0, -14 + 0.2 * i, 0], [20.0, -14 + 0.2 * i, 0]])} for i in range(130)}
    scene = parse_scene(synthetic_scene([], {"xy": (0.0, 0.0)}, map_features=lines))
    f = build_frame(scene, 0)
    assert f.map.count == NUM_MAP_SLOTS and f.map.dropped == 30
    kept = f.map.points[f.map.mask]
    np.testing.assert_allclose(kept[:, [0, -1], 0], np.tile([-20.0, 20.0], (NUM_MAP_SLOTS, 1)), atol=1e-5)
    # ties in score go to the nearest lines: the kept ones are the 100 closest to y = 0
    assert np.abs(kept[:, 0, 1]).max() <= np.sort(np.abs(-14 + 0.2 * np.arange(130)))[NUM_MAP_SLOTS - 1] + 1e-5


def test_nuscenes_ego_box_sits_ahead_of_the_rear_axle(nuscenes):
    f = build_frame(nuscenes, 50)
    assert f.ego.center_offset == NUSCENES_REAR_AXLE_TO_CENTER
    assert f.ego.size[0] == pytest.approx(4.08) and f.ego.size[1] == pytest.approx(1.73)
    ngsim = load_scene(sorted(NGSIM_TRAIN.glob("*.pkl"))[0])
    assert build_frame(ngsim, 0).ego.center_offset == 0.0


@pytest.mark.parametrize("yaw_rate,expected", [(0.0, "straight"), (0.5, "left"), (-0.5, "right")])
def test_command_follows_the_ego_future(yaw_rate, expected):
    # constant speed 8 m/s along a circle of the given yaw rate: heading and velocity consistent
    T, dt = 40, 0.1
    t = np.arange(T) * dt
    yaw = yaw_rate * t
    if yaw_rate:
        xy = np.stack([np.sin(yaw), 1 - np.cos(yaw)], 1) * 8 / yaw_rate
    else:
        xy = np.stack([8 * t, 0 * t], 1)
    raw = synthetic_scene([], {"xy": (0.0, 0.0)}, T=T)
    st = raw["tracks"]["ego"]["state"]
    st["position"][:, :2], st["heading"] = xy, yaw.astype(np.float32)
    st["velocity"] = (8 * np.stack([np.cos(yaw), np.sin(yaw)], 1)).astype(np.float32)
    f = build_frame(parse_scene(raw), 0)
    assert COMMANDS[f.ego.command] == expected
    assert f.ego.yaw_rate == pytest.approx(yaw_rate, abs=1e-5)
    np.testing.assert_allclose(f.ego.velocity, [8, 0], atol=0.05)
    assert f.gt.ego_future_mask.all()


def test_future_ground_truth_is_in_the_current_ego_frame(nuscenes):
    step = 50
    f = build_frame(nuscenes, step)
    gt = f.gt
    # slot futures: world positions 0.5 s apart, seen from now
    slot = int(np.flatnonzero(gt.agent_future_mask[:, 3])[0])
    track = f.agents.track_id[slot]
    np.testing.assert_allclose(gt.agent_future[slot, 3],
                               to_local(nuscenes.position[track, step + 20, :2], f.ego.pose), atol=1e-4)
    np.testing.assert_allclose(gt.ego_future[1, :2],
                               to_local(nuscenes.position[nuscenes.sdc_index, step + 10, :2], f.ego.pose), atol=1e-9)
    # forecast targets at 1.0 s: the agents then, in this frame
    fa = gt.future_agents
    h = 1
    rows = fa.track_id[h][fa.mask[h]]
    np.testing.assert_allclose(fa.anchors[h][fa.mask[h]][:, :2],
                               to_local(nuscenes.position[rows, step + 10, :2], f.ego.pose), atol=1e-3)
    assert gt.future_valid.all()


def test_frames_are_deterministic_for_a_seed(nuscenes):
    noise = NoiseConfig.camera_like(seed=3)
    a, b = build_frame(nuscenes, 60, noise=noise), build_frame(nuscenes, 60, noise=noise)
    np.testing.assert_array_equal(a.agents.anchors, b.agents.anchors)
    np.testing.assert_array_equal(a.map.points, b.map.points)
    c = build_frame(nuscenes, 60, noise=NoiseConfig.camera_like(seed=4))
    assert not np.array_equal(a.agents.anchors, c.agents.anchors)
    oracle = build_frame(nuscenes, 60)
    np.testing.assert_array_equal(oracle.agents.anchors, oracle.gt.agents.anchors)
    assert (oracle.agents.score[oracle.agents.mask] == 1).all()


def test_noise_is_reported(nuscenes):
    f = build_frame(nuscenes, 60, noise=NoiseConfig.camera_like())
    truth = f.gt.agents.count
    assert f.perception.missed_agents > 0
    assert f.agents.count == truth - f.perception.missed_agents + f.perception.false_positives
    fp = f.agents.mask & (f.agents.track_id == -1)
    assert fp.sum() == f.perception.false_positives
    assert not f.gt.agent_future_mask[fp].any()  # false positives have no future


def test_keyframes_are_2hz_and_bad_steps_are_refused(nuscenes):
    steps = keyframe_steps(nuscenes)
    assert len(steps) > 30 and (np.diff(nuscenes.ts[steps]) == pytest.approx(0.5))
    shifted = keyframe_steps(nuscenes, offset=3)
    assert shifted[0] == steps[0] + 3 and (np.diff(shifted) == steps[1] - steps[0]).all()
    with pytest.raises(FrameError, match="offset: must be in"):
        keyframe_steps(nuscenes, offset=5)
    with pytest.raises(FrameError, match="step: .*outside"):
        build_frame(nuscenes, 10_000)
