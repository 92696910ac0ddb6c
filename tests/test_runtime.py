"""The embedded runtime: instance caches, trajectory selection, torch-free operation, parity with eager."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import BLOCK_TORCH, NUSCENES, NUSCENES_0061, distance_to_polyline
from sparseworld.runtime import FrameError, load_scene
from sparseworld.runtime.config import get_config
from sparseworld.runtime.frames import build_frame, keyframe_steps
from sparseworld.runtime.imq import InstanceMemoryQueue
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.safety import THETA, ego_boxes, sav_vectors, box_object, signed_distance
from sparseworld.runtime.selection import SCL_TIE, select_trajectory

CFG = get_config("tiny")
A, M, N, D = CFG.num_agents, CFG.num_map, CFG.num_instances, CFG.embed_dims


def _push(q, i, pose, time, track_ids):
    feat = np.full((N, D), float(i), np.float32)
    anchors = np.zeros((A, 11))
    anchors[:, 7] = 1.0
    mask = np.zeros(N, bool)
    mask[: len(track_ids)] = True
    mask[-1] = True
    tid = np.full(A, -1)
    tid[: len(track_ids)] = track_ids
    q.push(feat, anchors, np.zeros((M, CFG.map_points, 2)), mask, tid, np.asarray(pose, float), time)


@pytest.mark.parametrize("frames", [1, CFG.cache_frames, CFG.cache_frames + 3])
def test_ring_buffer_order_and_masks(frames):
    q = InstanceMemoryQueue(CFG)
    for i in range(frames):
        _push(q, i, [i, 0, 0], 0.5 * i, [7, 8])
    now = 0.5 * frames
    tid = np.full(A, -1)
    tid[:2] = [7, 8]
    feeds = q.feeds(np.array([frames, 0, 0.0]), now, tid, np.zeros((M, CFG.map_points, 2)), np.zeros(M, bool))
    m = CFG.cache_frames
    stored = min(frames, m)
    newest = list(range(frames - stored, frames))
    # oldest first; empty entries in front, masked and zero
    for j in range(m - stored):
        assert not feeds["past_mask"][0, j].any() and not feeds["past_feature"][0, j].any()
    for j, i in enumerate(newest, start=m - stored):
        assert (feeds["past_feature"][0, j, :2] == i).all()
        assert feeds["past_mask"][0, j, :2].all() and not feeds["past_mask"][0, j, 2:A].any()
        assert feeds["past_mask"][0, j, -1]  # the ego token
        assert feeds["past_time"][0, j] == pytest.approx(now - 0.5 * i)
        np.testing.assert_allclose(feeds["past_pose"][0, j], [i - frames, 0, 0])


def test_cached_box_is_carried_into_the_current_ego_frame():
    q = InstanceMemoryQueue(CFG)
    anchors = np.zeros((A, 11))
    anchors[0] = [10, 2, 0, 1, 0.5, 0.4, 0, 1, 3, 0, 0]  # 10 m ahead, 2 m left, heading +x at 3 m/s
    feat = np.zeros((N, D), np.float32)
    mask = np.zeros(N, bool)
    mask[[0, -1]] = True
    tid = np.full(A, -1)
    tid[0] = 5
    q.push(feat, anchors, np.zeros((M, CFG.map_points, 2)), mask, tid, np.array([100.0, 50.0, 0.0]), 0.0)
    # the ego moved 4 m along +x and turned 90 degrees left
    feeds = q.feeds(np.array([104.0, 50.0, np.pi / 2]), 0.5, tid, np.zeros((M, CFG.map_points, 2)), np.zeros(M, bool))
    got = feeds["past_agent_anchor"][0, -1, 0]
    # by hand: world (110, 52) seen from (104, 50) facing +y: x = 52 - 50 = 2, y = -(110 - 104) = -6
    np.testing.assert_allclose(got[:2], [2.0, -6.0], atol=1e-5)
    np.testing.assert_allclose(got[6:8], [-1.0, 0.0], atol=1e-6)  # heading now -90 deg
    np.testing.assert_allclose(got[8:10], [0.0, -3.0], atol=1e-5)


def test_slots_are_re_associated_by_track_id():
    q = InstanceMemoryQueue(CFG)
    _push(q, 1, [0, 0, 0], 0.0, [11, 22, 33])
    q.feature[0, :3, 0] = [11, 22, 33]  # tag each cached slot with its track
    tid = np.full(A, -1)
    tid[:4] = [33, 99, 11, -1]  # reordered, one new track, one false positive
    feeds = q.feeds(np.zeros(3), 0.5, tid, np.zeros((M, CFG.map_points, 2)), np.zeros(M, bool))
    assert feeds["past_feature"][0, -1, [0, 2], 0].tolist() == [33, 11]
    assert feeds["past_mask"][0, -1, :4].tolist() == [True, False, True, False]


def test_map_elements_are_re_associated_by_their_carried_centroids():
    """Cached elements are carried by the ego motion (here 2 m ahead and a quarter turn left) and
    matched to the current element with the mutually nearest centroid within MAP_MATCH_RADIUS."""
    from sparseworld.runtime.imq import MAP_MATCH_RADIUS

    assert M >= 4
    q = InstanceMemoryQueue(CFG)
    line = np.linspace(-1, 1, CFG.map_points)[:, None] * [1.0, 0.0]  # a 2 m segment along x
    cached = np.zeros((M, CFG.map_points, 2))
    cached[:3] = line + np.array([[[10.0, 0.0]], [[30.0, 5.0]], [[10.5, 0.0]]])
    mask = np.zeros(N, bool)
    mask[A:A + 3] = True
    feat = np.zeros((N, D), np.float32)
    feat[A:A + 3, 0] = [1, 2, 3]  # tag each cached element
    q.push(feat, np.zeros((A, 11)), cached, mask, np.full(A, -1), np.array([0.0, 0.0, 0.0]), 0.0)
    # the same world places seen from (2, 0) facing +y: world (x, y) -> (y, 2 - x)
    current = np.zeros((M, CFG.map_points, 2))
    world = [np.array([10.0, 0.2]), np.array([30.0, 5.0 + 0.8 * MAP_MATCH_RADIUS]), np.array([50.0, 0.0])]
    for slot, c in zip((3, 0, 1), world):
        current[slot] = line[:, ::-1] + [c[1], 2.0 - c[0]]
    current_mask = np.zeros(M, bool)
    current_mask[[0, 1, 3]] = True
    feeds = q.feeds(np.array([2.0, 0.0, np.pi / 2]), 0.5, np.full(A, -1), current, current_mask)
    got = feeds["past_feature"][0, -1, A:A + M, 0]
    kept = feeds["past_mask"][0, -1, A:A + M]
    # slot 3 sits at the cached element 0 (element 2 is 0.5 m farther: not mutual nearest),
    # slot 0 within the radius of element 1, slot 1 is new
    assert kept.tolist()[:4] == [True, False, False, True] and got[[0, 3]].tolist() == [2, 1]
    assert not kept[4:].any()


def _straight(speed=4.0, steps=6):
    return np.stack([np.arange(1, steps + 1) * speed * 0.5, np.zeros(steps)], 1)


def _parked(x, y=0.0, steps=6):
    boxes = np.tile([x, y, 0.0, 4.5, 1.9], (steps, 1, 1))
    return boxes, np.ones((steps, 1), bool)


def test_ats_avoids_a_parked_car_in_the_base_path():
    base = _straight(4.0)  # reaches x = 12 m
    left = base + [0.0, 4.0]
    forecasts = [_parked(8.0), _parked(8.0)]
    sel = select_trajectory({"base": base, "future": base, "refined": left}, forecasts, (4.08, 1.85), 0.0)
    assert sel.candidates["base"].collides and not sel.candidates["refined"].collides
    first_hit = int(np.flatnonzero(sel.candidates["base"].collision_steps)[0])
    assert first_hit == 1  # at x = 4 m the ego front (6.04 m) passes the car's back (5.75 m); not at 2 m
    assert sel.selected == "refined" and not sel.all_collide


def test_ats_all_clear_picks_refined():
    forecasts = [_parked(0.0, 40.0), _parked(0.0, 40.0)]
    traj = _straight()
    sel = select_trajectory({"base": traj, "future": traj * 0.9, "refined": traj * 1.1}, forecasts, (4.08, 1.85), 0.0)
    assert sel.selected == "refined" and all(c.scl == 0.0 for c in sel.candidates.values())
    np.testing.assert_array_equal(sel.adjusted, sel.candidates["refined"].trajectory)


def test_ats_breaks_scl_ties_by_rule_not_by_rounding():
    """base and future pass a car equally close but for 1 nm: the tie goes to base (the rule),
    not to whichever rounding made smaller; a real difference still decides."""
    close = _straight(4.0) + [0.0, 1.2]  # within theta of a car 1 m right of the centre line
    forecasts = [_parked(6.0, -1.0), _parked(6.0, -1.0)]
    into = _straight(4.0) + [0.0, -1.0]  # refined drives into it
    sel = select_trajectory({"base": close, "future": close + [0.0, 1e-9], "refined": into}, forecasts,
                            (4.08, 1.85), 0.0)
    c = sel.candidates
    assert c["refined"].collides and 0 < c["future"].scl < c["base"].scl < c["future"].scl + SCL_TIE
    assert sel.selected == "base"
    sel = select_trajectory({"base": close, "future": close + [0.0, 0.05], "refined": into}, forecasts,
                            (4.08, 1.85), 0.0)
    assert sel.selected == "future"  # 5 cm further away is a real difference


def test_adjustment_moves_the_ego_at_least_theta_from_the_box():
    traj = _straight(4.0) + [0.0, 1.2]  # passes a car 2.2 m to the side of its centre line: too close
    boxes, mask = _parked(6.0, -1.0)
    v = sav_vectors(traj, (4.08, 1.85), 0.0, boxes, mask)
    assert np.linalg.norm(v, axis=1).max() > 0
    adjusted = ego_boxes(traj, (4.08, 1.85), 0.0)
    adjusted[:, :2] += v  # the adjustment translates the ego box
    for t in np.flatnonzero(np.linalg.norm(v, axis=1) > 0):
        d, _ = signed_distance(box_object(adjusted[t]), box_object(boxes[t, 0]))
        assert d >= THETA - 1e-6


def test_overlap_is_pushed_out_along_the_minimum_translation():
    ego = np.array([[6.0, 0.0]])
    boxes = np.array([[[8.0, 0.5, 0.0, 4.0, 2.0]]])
    v = sav_vectors(ego, (4.0, 2.0), 0.0, boxes, np.ones((1, 1), bool))
    # overlap 2 m in x, 1.5 m in y: leave along -y by 1.5 + theta
    np.testing.assert_allclose(v[0], [0.0, -(1.5 + THETA)], atol=1e-6)


def test_runtime_runs_where_torch_cannot_be_imported(tiny_artifacts):
    folder = tiny_artifacts[0]
    code = BLOCK_TORCH + f"""
import numpy as np
from sparseworld.runtime import load_scene
from sparseworld.runtime.frames import build_frame, keyframe_steps
from sparseworld.runtime.runtime import Runtime
rt = Runtime.from_artifacts({str(folder)!r}, threads=1)
scene = load_scene({str(NUSCENES_0061)!r})
for s in keyframe_steps(scene)[:3]:
    r = rt.step(build_frame(scene, int(s), rt.cfg.frame_config(ground_truth=False)))
    assert np.isfinite(r.plan).all() and np.isfinite(r.forecast_agents.anchors).all()
assert not BLOCKED, f"torch imports tried: {{BLOCKED}}"
print("ok", r.selection.selected)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("ok")


def test_first_frame_gap_reset_and_time_going_backwards(tiny_artifacts):
    from sparseworld.runtime.runtime import Runtime

    rt = Runtime.from_artifacts(tiny_artifacts[0])
    scene = load_scene(NUSCENES_0061)
    steps = keyframe_steps(scene)
    fcfg = CFG.frame_config(ground_truth=False)
    first = rt.step(build_frame(scene, int(steps[0]), fcfg))
    assert first.reset is None and np.isfinite(first.plan).all()
    assert not rt.pipeline.history.past_mask.any()  # the first frame ran on an empty cache
    rt.step(build_frame(scene, int(steps[1]), fcfg))
    gap = rt.step(build_frame(scene, int(steps[6]), fcfg))
    assert gap.reset and "gap of 2.50 s" in gap.reset
    assert not rt.pipeline.history.past_mask.any()
    with pytest.raises(FrameError, match="timestamp: .* does not follow the previous frame"):
        rt.step(build_frame(scene, int(steps[2]), fcfg))


def test_runtime_matches_the_eager_pipeline(tiny_artifacts, tmp_path):
    import itertools
    import json
    import shutil

    from sparseworld.export.parity import MIN_SAME_SELECTION, run_parity, write_parity
    from sparseworld.models.runner import TorchRunner
    from sparseworld.runtime.runtime import Runtime

    folder, stages, _ = tiny_artifacts
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for path in sorted(NUSCENES.glob("*.pkl"))[:2]:
        shutil.copy(path, scenes)
    report = run_parity(Runtime(CFG, TorchRunner(stages)), Runtime.from_artifacts(folder), [scenes],
                        NoiseConfig.camera_like(), progress=False)
    s = report.summary()
    assert s["scenes"] == 2 and s["frames"] > 60
    assert s["same_selection"] >= MIN_SAME_SELECTION and report.passed
    assert s["plan_m"]["max"] < 1e-3 and s["motion_m"]["max"] < 1e-3
    assert max(d["max"] for d in s["agent_drift_m"] + s["map_drift_m"]) < 1e-3
    json_path, md_path = write_parity(report, tmp_path / "parity", {"reference": "eager", "candidate": "ort",
                                                                     "noise": "camera"})
    assert json.loads(json_path.read_text())["summary"]["frames"] == s["frames"]
    assert "Same ATS selection on" in md_path.read_text()
    short = run_parity(Runtime(CFG, TorchRunner(stages)), Runtime.from_artifacts(folder), [scenes],
                       NoiseConfig.camera_like(), progress=False, frames=2)
    first_two = [r for _, g in itertools.groupby(report.records, key=lambda r: r.scene) for r in list(g)[:2]]
    assert len(first_two) == 4 and short.records == first_two  # each scene's first two frames, as in the full run


def test_host_geometry_of_the_rollout_is_float64(tiny_artifacts):
    """After real frames the poses, the carried forecasts and the caches' geometry are float64
    (the stages' tensors are float32; geometry carried across frames must not be)."""
    from sparseworld.runtime.runtime import Runtime

    p = Runtime.from_artifacts(tiny_artifacts[0], threads=1).pipeline
    scene = load_scene(NUSCENES_0061)
    fcfg = CFG.frame_config(ground_truth=False)
    for step in keyframe_steps(scene, fcfg)[:3]:
        frame = build_frame(scene, int(step), fcfg)
        assert frame.ego.pose.dtype == np.float64
        result = p.step(frame)
    geometry = {"future_pose": result.future_pose, "forecast_agent_anchor": result.forecast_agent_anchor,
                "forecast_map_points": result.forecast_map_points,
                "history.pose": p.history.pose, "history.agent_anchor": p.history.agent_anchor,
                "rollout.pose": p.rollout.pose, "rollout.agent_anchor": p.rollout.agent_anchor}
    assert {k: v.dtype for k, v in geometry.items()} == {k: np.dtype(np.float64) for k in geometry}
    # and float64 values: the poses and carried forecasts went through no float32 on their way (rounding
    # to float32 changes them); the caches' anchors are the stages' float32 boxes, kept to be carried
    rounded = [k for k, v in geometry.items() if k not in ("history.agent_anchor", "rollout.agent_anchor")
               and np.array_equal(v, v.astype(np.float32).astype(np.float64))]
    assert not rounded, rounded
    assert np.array_equal(p.history.pose[p.history.order()[-1]], frame.ego.pose)  # the frame's pose as it is


def _fast_runner(stages, k):
    """Full-size torch stages, with the dreamer and FMP rebuilt for k agent slots (same weights)."""
    from dataclasses import replace

    from sparseworld.models.runner import TorchRunner
    from sparseworld.models.stages import STAGE_CLASSES
    from sparseworld.runtime.manifest import FAST_STAGES

    small = dict(stages)
    for name in FAST_STAGES:
        small[name] = STAGE_CLASSES[name](replace(CFG, num_agents=k)).eval()
        small[name].load_state_dict(stages[name].state_dict())
    return TorchRunner(small)


def test_fast_path_equals_the_full_rollout_when_k_covers_the_occupied_slots(tiny_artifacts):
    from sparseworld.models.runner import TorchRunner
    from sparseworld.runtime.rollout import Pipeline

    stages = tiny_artifacts[1]
    scene = load_scene(sorted(NUSCENES.glob("*.pkl"))[4])  # scene-0757: few agents
    frames = [build_frame(scene, int(s), CFG.frame_config(ground_truth=False)) for s in keyframe_steps(scene)[:4]]
    k = max(f.agents.count for f in frames) + 2
    assert k < A
    full, fast = Pipeline(CFG, TorchRunner(stages)), Pipeline(CFG, _fast_runner(stages, k), fast_k=k)
    for frame in frames:
        a, b = full.step(frame), fast.step(frame)
        mask = frame.agents.mask
        np.testing.assert_allclose(a.forecast_agent_anchor[:, mask], b.forecast_agent_anchor[:, mask], atol=1e-4)
        np.testing.assert_allclose(a.refined_plan["plan"], b.refined_plan["plan"], atol=1e-4)


def test_fast_path_carries_left_out_slots_at_constant_velocity(tiny_artifacts):
    """A slot outside the top K keeps its feature and score, and its forecast, carried into the
    current ego frame, is its box moved at its own velocity: x + (j + 1) dt v at step j."""
    from sparseworld.runtime.rollout import Pipeline

    stages = tiny_artifacts[1]
    scene = load_scene(NUSCENES_0061)
    frame = build_frame(scene, 50, CFG.frame_config(ground_truth=False))
    k = 4
    assert frame.agents.count > k
    r = Pipeline(CFG, _fast_runner(stages, k), fast_k=k).step(frame)
    a = frame.agents
    rank = np.where(a.mask, a.score, -1.0)
    left = np.sort(np.argsort(-rank, kind="stable")[k:])
    left = left[a.mask[left]]
    assert len(left)
    x, v = a.anchors[left, :2].astype(np.float64), a.anchors[left, 8:10].astype(np.float64)
    for j in range(CFG.future_steps):
        np.testing.assert_allclose(r.forecast_agent_anchor[j, left, :2], x + (j + 1) * CFG.dt * v, atol=1e-4)
        np.testing.assert_allclose(r.forecast_agent_anchor[j, left, 6:10], a.anchors[left, 6:10], atol=1e-5)
        np.testing.assert_array_equal(r.future[j]["next_agent_feature"][0, left],
                                      r.base["planner_agent_feature"][0, left])
        np.testing.assert_array_equal(r.future[j]["next_agent_score"][0, left], a.score[left])
        assert r.future[j]["features"].shape == (N, D)


def test_fcl_objects_are_reused_from_frame_to_frame():
    from sparseworld.runtime.safety import BoxPool

    base = _straight(4.0)
    cands = {"base": base, "future": base + [0.0, 2.0], "refined": base + [0.0, 4.0]}
    forecasts = [_parked(8.0), _parked(8.0, 2.0)]
    pool = BoxPool()
    first = select_trajectory(cands, forecasts, (4.08, 1.85), 0.0, pool=pool)
    size = len(pool._items)
    assert size > 0  # the selection made its fcl objects in the pool
    for _ in range(3):
        again = select_trajectory(cands, forecasts, (4.08, 1.85), 0.0, pool=pool)
    assert len(pool._items) == size  # no new fcl objects after the first frame
    plain = select_trajectory(cands, forecasts, (4.08, 1.85), 0.0)
    for sel in (again, plain):
        assert sel.selected == first.selected
        for n in cands:
            assert sel.candidates[n].collides == first.candidates[n].collides
            np.testing.assert_allclose(sel.candidates[n].sav, first.candidates[n].sav, atol=1e-9)


def test_the_near_prefilter_keeps_every_pair_fcl_finds_within_the_margin():
    """near_each on the separation (the separating-axis gap, a lower bound of the distance) against fcl's signed
    distance on random oriented boxes: no pair closer than the margin is dropped, and none
    farther than sqrt(2) x the margin is kept."""
    from sparseworld.runtime.safety import box_object, near_each, separation, signed_distance

    rng = np.random.default_rng(0)
    kept = dropped = 0
    for _ in range(2000):
        ego = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3), rng.uniform(1, 6),
                        rng.uniform(0.5, 3)])
        agent = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3), rng.uniform(0.3, 6),
                          rng.uniform(0.3, 3)])
        d, _ = signed_distance(box_object(ego), box_object(agent))
        for margin in (0.0, 0.5):
            near = near_each(separation(ego[None, None], agent[None, None]), np.ones((1, 1), bool), margin)[0, 0, 0]
            if d < margin:
                assert near, (ego, agent, d, margin)
                kept += 1
            elif d > math.sqrt(2) * margin + 1e-4:
                assert not near, (ego, agent, d, margin)
                dropped += 1
    assert kept > 500 and dropped > 500  # both sides were exercised


def test_overlaps_found_by_the_sav_queries_are_fcls_on_every_pair():
    """The trajectory selection takes its collision flags from the SAV's screened fcl queries and
    checks the adjusted plan with ``collisions``: both equal fcl's collision query on every
    (ego box, agent box) pair of the step, unscreened, on random crowded scenes; theta <= 0 is refused."""
    import fcl

    from sparseworld.runtime.safety import EgoObjects, Obstacles, collisions

    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(40):
        egos = np.concatenate([rng.uniform(-6, 6, (3, 6, 2)), rng.uniform(-3, 3, (3, 6, 1)),
                               rng.uniform(1, 6, (3, 6, 1)), rng.uniform(0.5, 3, (3, 6, 1))], -1)
        agents = np.concatenate([rng.uniform(-8, 8, (6, 9, 2)), rng.uniform(-3, 3, (6, 9, 1)),
                                 rng.uniform(0.3, 6, (6, 9, 2))], -1)
        mask = rng.random((6, 9)) < 0.8
        want = np.array([[any(mask[t, k] and fcl.collide(box_object(egos[c, t]), box_object(agents[t, k]),
                                                         fcl.CollisionRequest(), fcl.CollisionResult()) > 0
                              for k in range(9)) for t in range(6)] for c in range(3)])
        obstacles = Obstacles(agents, mask)
        _, got = obstacles.assess(egos)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(collisions([obstacles], egos, [EgoObjects(e) for e in egos]), want)
        hits += int(want.sum())
    assert 50 < hits < 40 * 18  # overlapping and clear steps both exercised
    # boxes that touch face to face (to rounding), where fcl's query with contacts, which the SAV
    # needs, finds no contact in about one case in ten while the plain query counts a collision
    yaw, length, width = rng.uniform(-3, 3, 300), rng.uniform(1, 5, (300, 2)), rng.uniform(1, 5, (300, 2))
    shift = rng.uniform(-0.4, 0.4, 300) * width[:, 0]
    ego = np.stack([np.zeros(300), np.zeros(300), yaw, length[:, 0], width[:, 0]], -1)[:, None]  # [300, 1, 5]
    ahead, side = length.sum(1) / 2, shift
    agent = np.stack([np.cos(yaw) * ahead - np.sin(yaw) * side, np.sin(yaw) * ahead + np.cos(yaw) * side, yaw,
                      length[:, 1], width[:, 1]], -1)[:, None, None]  # [300, 1, 1, 5]
    for e, a in zip(ego, agent):
        want = fcl.collide(box_object(e[0]), box_object(a[0, 0]), fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        obstacles = Obstacles(a, np.ones((1, 1), bool))
        assert obstacles.assess(e)[1][0] == want == collisions([obstacles], e, [EgoObjects(e)])[0, 0]
    for theta in (0.0, -0.5):
        with pytest.raises(ValueError, match="theta"):
            Obstacles(agents, mask).assess(egos, theta=theta)


def test_signed_distance_of_overlapping_boxes_does_not_depend_on_the_heap():
    """An ego box overlapping an agent box along parallel faces (a pair from a tiny-model run):
    fcl's signed-distance query gave witness points that differed by ~4e-13 m depending on
    the heap state (9 calls in 10 under this churn), so identical runtimes in one process
    disagreed bitwise. The same (d, n) every time, and the exact overlap along x."""
    ego = np.array([22.39, 0.0, 0.0, 4.079999923706055, 1.7300000190734863])
    agent = np.array([24.694271087646484, -0.012941360473632812, 1.9728154063877843, 0.7374166122046251,
                      1.9085005840468838])
    rng = np.random.default_rng(0)
    junk, seen = [], set()
    for _ in range(1000):
        junk.append(bytearray(int(rng.integers(1, 5000))))
        if len(junk) > 200:
            junk.pop(int(rng.integers(len(junk))))
        d, n = signed_distance(box_object(ego), box_object(agent))
        seen.add((d, *n.tolist()))
    assert len(seen) == 1, seen
    (d, nx, ny), = seen
    assert d == pytest.approx(-0.7581666798968634, abs=1e-12) and (nx, ny) == (-1.0, 0.0)


@pytest.mark.parametrize("pushes", [1, CFG.cache_frames, CFG.cache_frames + 3])
def test_rollout_cache_hands_out_the_last_frames_oldest_first_without_a_copy(pushes):
    """Views of one contiguous slice, oldest first, empty entries in front (masked, zero time and
    pose), masked tokens' features zeroed; anchors carried into the step's frame."""
    from sparseworld.runtime.imq import RolloutCache

    ring = RolloutCache(CFG)
    m = CFG.cache_frames
    for k in range(pushes):
        mask = np.zeros(N, bool)
        mask[[0, k + 1, -1]] = True
        anchors = np.zeros((A, 11))
        anchors[0, :2] = [1.0, 2.0]  # in frame k, whose origin is at x = k
        ring.push(np.full((N, D), k + 1.0, np.float32), anchors, mask, np.array([k, 0.0, 0.0]), 0.5 * k)
    feeds = ring.feeds(np.array([pushes, 0.0, 0.0]), 0.5 * pushes)
    assert np.shares_memory(feeds["past_feature"], ring.feature) and feeds["past_feature"].flags.c_contiguous
    stored = min(pushes, m)
    for j in range(m - stored):
        assert not feeds["past_mask"][0, j].any() and not feeds["past_feature"][0, j].any()
        assert feeds["past_time"][0, j] == 0.0 and not feeds["past_pose"][0, j].any()
    for j, k in enumerate(range(pushes - stored, pushes), start=m - stored):
        kept = np.zeros(N, bool)
        kept[[0, k + 1, -1]] = True
        np.testing.assert_array_equal(feeds["past_mask"][0, j], kept)
        np.testing.assert_array_equal(feeds["past_feature"][0, j, :, 0], np.where(kept, k + 1.0, 0.0))
        assert feeds["past_time"][0, j] == pytest.approx(0.5 * (pushes - k))
        np.testing.assert_allclose(feeds["past_agent_anchor"][0, j, 0, :2], [k + 1.0 - pushes, 2.0])
    assert "past_agent_anchor" not in ring.feeds(np.zeros(3), 0.0, anchors=False)
    ring.reset()
    assert not ring.feeds(np.zeros(3), 0.0)["past_mask"].any()


def test_rollout_cache_starts_from_the_re_associated_history():
    from sparseworld.runtime.imq import RolloutCache

    q = InstanceMemoryQueue(CFG)
    _push(q, 1, [0, 0, 0], 0.0, [11, 22])
    q.feature[0, :2, 0] = [11, 22]
    tid = np.full(A, -1)
    tid[:2] = [22, 11]  # the two tracks swapped slots
    hist = q.feeds(np.array([1.0, 0, 0]), 0.5, tid, np.zeros((M, CFG.map_points, 2)), np.zeros(M, bool))
    ring = RolloutCache(CFG)
    ring.seed(q)
    feeds = ring.feeds(np.array([1.0, 0, 0]), 0.5)
    for name in ("past_feature", "past_mask", "past_time", "past_pose", "past_agent_anchor"):
        np.testing.assert_array_equal(feeds[name], hist[name], err_msg=name)
    assert feeds["past_feature"][0, -1, :2, 0].tolist() == [22, 11]


def test_forecast_map_is_slot_aligned_and_an_untrained_dreamer_keeps_it_in_place(tiny_artifacts):
    """Slot i of each horizon is the forecast of the frame's element i; with the dreamer's map
    refinement at its initial zero the forecast is map GIA, which keeps the static map in place
    (current frame): an element is kept as it is, or, where the patch edge cut it, goes on
    further along its end (``models.gia.continue_map``)."""
    from sparseworld.runtime.runtime import Runtime

    rt = Runtime.from_artifacts(tiny_artifacts[0], threads=1)
    scene = load_scene(NUSCENES_0061)
    fcfg = CFG.frame_config(ground_truth=False)
    x_max, y_max = fcfg.map_range[1], fcfg.map_range[3]  # the patch is symmetric
    longer = 0
    for step in keyframe_steps(scene, fcfg)[:3]:
        frame = build_frame(scene, int(step), fcfg)
        fm = rt.step(frame).forecast_map
        m = frame.map
        assert (fm.mask == m.mask).all() and (fm.cls == m.cls).all()
        for j in range(fm.mask.shape[0]):
            for s in np.flatnonzero(m.mask):
                if distance_to_polyline(fm.points[j, s, [0, -1]], m.points[s]).max() > 0.01:  # goes beyond it
                    longer += 1
                    edge = np.abs(np.abs(m.points[s, [0, -1]]) - [x_max, y_max]).min() < 0.5  # the cut end
                    assert edge
                else:
                    np.testing.assert_allclose(fm.points[j, s], m.points[s], atol=1e-3)
    assert longer > 0  # the ego drives: some element cut ahead goes on


class _AllocatedOnce:
    """A stage runner whose outputs (zeros: plans stand still) are allocated once, so that what
    tracemalloc sees during a step is the frame loop's own host work."""

    def __init__(self, cfg, fast_k):
        from sparseworld.runtime.contracts import CONTRACTS
        from sparseworld.runtime.fastpath import TopKSlots
        from sparseworld.runtime.manifest import FAST_STAGES

        small = TopKSlots(cfg, fast_k).small if fast_k else cfg  # the K-slot graphs' config
        self.out = {stage: {t.name: np.zeros(t.resolve(small if stage in FAST_STAGES else cfg), t.dtype)
                            for t in c.outputs} for stage, c in CONTRACTS.items()}

    def run(self, stage, feeds):  # noqa: ARG002 (a session's signature)
        return self.out[stage]


@pytest.mark.parametrize("fast_k", [None, 300])
def test_the_frame_loop_keeps_its_tensors_in_buffers(fast_k):
    """At the paper's capacities (900 agent + 100 map slots, 4 cached frames, 4 steps: ~20 MB of stage
    tensors per frame) a warm frame's host work allocates under 150 kB at its peak (slot index
    arrays and Python objects; one [A, 11] float64 array is 79 kB) and keeps none of it: stage
    inputs, the rollout's tokens, the refiners' context, the fast path's expanded outputs and the
    float64 geometry of the re-association, GIA and the forecasts carried back live in buffers
    allocated once. (Before the buffers: 10 MB / 20 MB peaks, 4.6 / 14 MB kept per frame; before
    the geometry buffers: 0.9 MB peaks.)"""
    import tracemalloc

    from sparseworld.runtime.frames import resize_frame
    from sparseworld.runtime.rollout import Pipeline

    cfg = get_config("paper")
    scene = load_scene(NUSCENES_0061)
    fcfg = cfg.frame_config(ground_truth=False)
    frames = [resize_frame(build_frame(scene, int(s), fcfg), cfg.num_agents, cfg.num_map)
              for s in keyframe_steps(scene, fcfg)[:7]]
    pipe = Pipeline(cfg, _AllocatedOnce(cfg, fast_k), fast_k=fast_k)
    for f in frames[:6]:  # warm: the history holds m frames
        pipe.step(f)
    tracemalloc.start()
    try:
        start = tracemalloc.get_traced_memory()[0]
        result = pipe.step(frames[6])
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert result.future[-1]["features"].shape == (cfg.num_instances, cfg.embed_dims)
    assert peak - start < 150_000
    assert now - start < 100_000
