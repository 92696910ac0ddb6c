"""Evaluation metrics on hand-made cases with known answers, and the reference predictors."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import synthetic_scene
from sparseworld.evaluation.detection import DetectionAccumulator
from sparseworld.evaluation.harness import MethodMetrics, evaluate, make_predictor, retention
from sparseworld.evaluation.mapping import MapAccumulator, chamfer_matrix
from sparseworld.evaluation.motion import MotionAccumulator
from sparseworld.evaluation.planning import Obstacles, PlanningAccumulator, collide_boxes, collide_raster
from sparseworld.evaluation.references import constant_velocity, copy_paste, projection
from sparseworld.runtime.frames import AgentSet, FrameConfig, MapSet, build_frame
from sparseworld.runtime.predictions import (MotionForecast, PredictionError, check_prediction, plan_from,
                                             unstack)
from sparseworld.runtime.scenes import parse_scene, write_scene
from sparseworld.runtime.spec import AGENT_ANCHOR_DIM, AGENT_CLASSES, MAP_CLASSES, MOTION_STEPS

SIZES = {"VEHICLE": (4.5, 1.9, 1.6), "PEDESTRIAN": (0.7, 0.7, 1.7), "CYCLIST": (1.8, 0.7, 1.6),
         "TRAFFIC_CONE": (0.4, 0.4, 0.9), "TRAFFIC_BARRIER": (2.0, 0.5, 1.0)}


def agent_set(xy, cls="VEHICLE", score=1.0, yaw=0.0, v=(0.0, 0.0), slots=32) -> AgentSet:
    xy = np.atleast_2d(np.asarray(xy, float))
    k = len(xy)
    cls = [cls] * k if isinstance(cls, str) else list(cls)
    anchors = np.zeros((slots, AGENT_ANCHOR_DIM), np.float32)
    anchors[:k, :2] = xy
    anchors[:k, 3:6] = np.log([SIZES[c] for c in cls])
    anchors[:k, 6], anchors[:k, 7] = np.sin(yaw), np.cos(yaw)
    anchors[:k, 8:10] = v
    out = AgentSet(anchors, np.zeros(slots, np.int64), np.full(slots, -1, np.int64), np.zeros(slots, np.float32),
                   np.zeros(slots, bool))
    out.cls[:k] = [AGENT_CLASSES.index(c) for c in cls]
    out.track_id[:k], out.score[:k], out.mask[:k] = np.arange(k), score, True
    return out


def spread(n: int, gap: float = 12.0) -> np.ndarray:
    """n well separated positions within 30 m of the ego."""
    return np.stack([np.arange(n) % 5 * gap - 24.0, np.arange(n) // 5 * gap - 12.0], axis=1)


# --------------------------------------------------------------------------------------
# detection


def test_a_perfect_prediction_gives_ap_one_and_zero_errors():
    acc = DetectionAccumulator()
    for frame in range(4):
        classes = [list(SIZES)[(i + frame) % 5] for i in range(10)]
        gt = agent_set(spread(10) + frame, classes, yaw=0.3, v=(1.0, -2.0))
        acc.add(gt, gt, np.zeros(2))
    r = acc.result()
    assert r["skipped"] == [] and set(r["AP"]) == set(SIZES)
    assert all(ap == pytest.approx(1.0) for per in r["AP"].values() for ap in per.values())
    assert r["mAP"] == pytest.approx(1.0) and r["NDS"] == pytest.approx(1.0)
    assert r["mATE"] == pytest.approx(0.0, abs=1e-6) and r["mAVE"] == pytest.approx(0.0, abs=1e-6)
    assert r["class_errors"]["TRAFFIC_CONE"]["orient_err"] is None  # nuScenes: no AOE for cones


def test_a_shift_of_1_5_m_passes_2_and_4_m_and_fails_half_and_1_m():
    acc = DetectionAccumulator()
    gt = agent_set(spread(8))
    acc.add(agent_set(spread(8) + [1.5, 0.0]), gt, np.zeros(2))
    r = acc.result()
    assert r["AP"]["VEHICLE"] == pytest.approx({"0.5": 0.0, "1.0": 0.0, "2.0": 1.0, "4.0": 1.0})
    assert r["mAP"] == pytest.approx(0.5) and r["mATE"] == pytest.approx(1.5, abs=1e-6)
    assert r["skipped"] == ["PEDESTRIAN", "CYCLIST", "TRAFFIC_CONE", "TRAFFIC_BARRIER"]


def test_matching_goes_by_confidence_and_counts_the_loser_as_false_positive():
    acc = DetectionAccumulator()
    pred = agent_set([[10.0, 0.1], [10.0, 1.5]], score=np.array([0.3, 0.9]))  # slot order is not score order
    acc.add(pred, agent_set([[10.0, 0.0]]), np.zeros(2))
    ap = acc.result()["AP"]["VEHICLE"]
    # 2 and 4 m: the confident box takes the truth at rank 1 (precision 1, and 0.5 at recall 1 exactly,
    # where the devkit's interpolation meets the false positive)
    assert ap["2.0"] == ap["4.0"] == pytest.approx((89 * 0.9 + 0.4) / (90 * 0.9))
    # 0.5 and 1 m: the confident box matches nothing, the second takes the truth at rank 2, so precision
    # rises linearly to 0.5 at recall 1: mean of max(0.5 r - 0.1, 0) / 0.9 over r = 0.11 .. 1.00 is 0.2
    assert ap["0.5"] == ap["1.0"] == pytest.approx(0.2)


def test_tp_errors_are_a_running_mean_by_score_and_tied_scores_one_point():
    gt = agent_set(spread(10))
    shift = np.zeros((10, 2))
    shift[0, 0], shift[1:, 0] = 0.1, 1.0  # the most confident match is 0.1 m off, the rest 1 m
    ranked, tied = DetectionAccumulator(), DetectionAccumulator()
    ranked.add(agent_set(spread(10) + shift, score=1.0 - 0.01 * np.arange(10)), gt, np.zeros(2))
    tied.add(agent_set(spread(10) + shift), gt, np.zeros(2))  # every score 1
    # distinct scores (the devkit): the running mean (0.1 + (k - 1)) / k after k matches, read
    # along recall 0.11 .. 1.0
    k = np.arange(11, 101) / 10
    lo = np.floor(k).astype(int)
    run = (0.1 + np.arange(10)) / np.arange(1, 11)
    expected = np.mean(run[lo - 1] + (k - lo) * (run[np.minimum(lo, 9)] - run[lo - 1]))
    assert ranked.result()["mATE"] == pytest.approx(expected, abs=1e-4)
    # tied: one operating point, the mean of all ten matches at every recall
    assert tied.result()["mATE"] == pytest.approx(0.91, abs=1e-6)


def test_tied_scores_do_not_make_results_depend_on_the_order_of_frames():
    """A reference predictor scores every box 1: its AP and errors must not change when the
    same frames come in another order (a bootstrap resample reorders them)."""
    gt = agent_set(spread(10))
    near, far = np.zeros((10, 2)), np.zeros((10, 2))
    near[:, 0], far[:3, 0], far[3:, 0] = 0.2, 0.6, 5.0  # frame 1: 3 boxes 0.6 m off, 7 false positives
    det, maps = DetectionAccumulator(), MapAccumulator()
    for shift in (near, far):
        det.add(agent_set(spread(10) + shift), gt, np.zeros(2))
    lines = map_set([straight(-6.0), straight(0.0), straight(6.0)])
    maps.add(lines, lines)
    maps.add(map_set([straight(-5.0), straight(3.0), straight(9.0)]), lines)
    for acc, keys in ((det, ("mAP", "NDS", "mATE")), (maps, ("mAP",))):
        forward, backward = acc.result(np.array([0, 1])), acc.result(np.array([1, 0]))
        assert [backward[k] for k in keys] == pytest.approx([forward[k] for k in keys], abs=1e-12)
        assert 0.0 < forward["mAP"] < 1.0


def test_orientation_and_velocity_errors_enter_nds():
    acc = DetectionAccumulator()
    acc.add(agent_set(spread(6), yaw=0.5, v=(1.0, 0.0)), agent_set(spread(6)), np.zeros(2))
    r = acc.result()
    assert r["mAOE"] == pytest.approx(0.5, abs=1e-6) and r["mAVE"] == pytest.approx(1.0, abs=1e-6)
    assert r["NDS"] == pytest.approx((5 * 1.0 + 1 + 1 + 0.5 + 0.0) / 9)


def test_class_ranges_are_measured_from_the_ego_at_that_time():
    far = agent_set([[65.0, 0.0], [30.0, 30.0]], ["VEHICLE", "PEDESTRIAN"])  # 65 m and 42 m from the origin
    now, later = DetectionAccumulator(), DetectionAccumulator()
    now.add(far, far, np.zeros(2))
    later.add(far, far, np.array([20.0, 0.0]))  # 45 m and 31 m from the ego in 2 s
    assert now.result()["mAP"] is None and now.result()["skipped"] == list(SIZES)
    assert later.result()["AP"].keys() == {"VEHICLE", "PEDESTRIAN"} and later.result()["mAP"] == pytest.approx(1.0)


# --------------------------------------------------------------------------------------
# map


def map_set(lines, cls="divider", score=1.0, slots=8) -> MapSet:
    lines = np.asarray(lines, np.float32)
    k = len(lines)
    out = MapSet(np.zeros((slots, 20, 2), np.float32), np.zeros(slots, np.int64), np.zeros(slots, np.float32),
                 np.zeros(slots, bool))
    out.points[:k], out.cls[:k], out.score[:k], out.mask[:k] = lines, MAP_CLASSES.index(cls), score, True
    return out


def straight(y: float, x0: float = -20.0, x1: float = 20.0) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, 20), np.full(20, y)], axis=1)


def test_chamfer_distance_of_parallel_lines_is_their_offset():
    d = chamfer_matrix(straight(0.0)[None], np.stack([straight(0.75), straight(3.0, 0.0, 40.0)]))
    assert d[0, 0] == pytest.approx(0.75)
    assert d[0, 1] > 3.0  # half the line is 20 m away


def test_map_ap_perfect_and_shifted_by_0_75_m():
    perfect, shifted = MapAccumulator(), MapAccumulator()
    gt = map_set([straight(-6.0), straight(0.0), straight(6.0)])
    perfect.add(gt, gt)
    shifted.add(map_set([straight(-5.25), straight(0.75), straight(6.75)]), gt)
    p, s = perfect.result(), shifted.result()
    assert p["AP"]["divider"] == {"0.5": 1.0, "1.0": 1.0, "1.5": 1.0, "mean": 1.0} and p["mAP"] == 1.0
    assert p["skipped"] == ["ped_crossing", "boundary"]
    assert s["AP"]["divider"]["0.5"] == 0.0 and s["AP"]["divider"]["1.0"] == s["AP"]["divider"]["1.5"] == 1.0
    assert s["mAP"] == pytest.approx(2 / 3)


def test_map_prediction_whose_nearest_truth_is_taken_is_a_false_positive():
    acc = MapAccumulator()  # MapTR: no fall-back to the second-nearest truth
    pred = map_set([straight(0.2), straight(0.4)], score=np.array([0.9, 0.8]))  # both nearest to y = 0
    acc.add(pred, map_set([straight(0.0), straight(1.2)]))
    ap = acc.result()["AP"]["divider"]
    assert ap["1.0"] == pytest.approx(0.5)  # recall 1/2 at precision 1, then a false positive


# --------------------------------------------------------------------------------------
# motion


def motion_case(offsets: np.ndarray, xy=((10.0, 0.0), (-10.0, 5.0)), score=1.0, extra_fp: int = 0,
                acc: MotionAccumulator | None = None):
    """True agents moving at 2 m/s along x; predictions = truth + offsets [A, K, T, 2]."""
    xy = np.asarray(xy, float)
    t = 0.5 * np.arange(1, MOTION_STEPS + 1)
    future = np.zeros((32, MOTION_STEPS, 2), np.float32)
    future[:len(xy)] = xy[:, None] + np.stack([2.0 * t, 0.0 * t], 1)[None]
    mask = np.zeros((32, MOTION_STEPS), bool)
    mask[:len(xy)] = True
    gt = agent_set(xy)
    pred = agent_set(np.concatenate([xy, np.full((extra_fp, 2), 30.0)]), score=score)
    trajs = np.zeros((32, offsets.shape[1], MOTION_STEPS, 2), np.float32)
    trajs[:len(xy)] = future[:len(xy), None] + offsets
    acc = MotionAccumulator() if acc is None else acc
    acc.add(pred, MotionForecast(trajs, np.ones((32, offsets.shape[1]), np.float32)), gt, future, mask)
    return acc.result()["car"]


def test_motion_metrics_of_resampled_frames():
    """``result(frames)`` scores the frames given, repeats counted (a bootstrap resample)."""
    acc = MotionAccumulator()
    motion_case(np.zeros((2, 1, MOTION_STEPS, 2)), acc=acc)  # frame 0: exact
    motion_case(np.full((2, 1, MOTION_STEPS, 2), 3.0), acc=acc)  # frame 1: 4.2 m off, misses
    assert len(acc.store) == 2 and acc.result([0, 1]) == acc.result()
    # every score 1: one operating point, the plain share of misses, whatever the frames' order
    assert acc.result()["car"]["MR"] == pytest.approx(0.5) and acc.result([1, 0]) == acc.result()
    ranked = MotionAccumulator()  # the exact frame scored more confidently: a running mean along recall
    motion_case(np.zeros((2, 1, MOTION_STEPS, 2)), score=np.array([0.9, 0.8]), acc=ranked)
    motion_case(np.full((2, 1, MOTION_STEPS, 2), 3.0), score=np.array([0.7, 0.6]), acc=ranked)
    assert 0.0 < ranked.result()["car"]["MR"] < 0.5
    twice = acc.result(np.array([1, 1]))["car"]
    assert twice["MR"] == 1.0 and twice["num_gt"] == 4 and twice["EPA"] == 0.0
    assert acc.result([0])["car"]["MR"] == 0.0


def test_paired_bootstrap_interval():
    from sparseworld.evaluation.bootstrap import paired_interval

    assert paired_interval(0, lambda idx: 0.0) is None
    assert paired_interval(20, lambda idx: 0.25) == [0.25, 0.25]
    d = np.r_[np.ones(10), np.zeros(30)]  # per-frame differences: mean 0.25, standard error 0.068
    low, high = paired_interval(len(d), lambda idx: d[idx].mean())
    assert 0.0 < low < 0.25 < high and high - low == pytest.approx(2 * 1.96 * np.sqrt(0.25 * 0.75 / 40), rel=0.3)
    # a statistic every resample moves the same way (here: the share of distinct frames) has no interval
    assert paired_interval(30, lambda idx: len(np.unique(idx)) / 30) is None
    # nor one that all but a resample or two move the same way: the bias correction would put both
    # ends among the outermost resamples, an "interval" [1.65, 1.67] that does not hold the difference, 0
    assert paired_interval(15, lambda idx: len(np.unique(idx)) / 15 - 1 + 2.0 * (idx[:2] == 0).all()) is None
    # undefined where the resample lacks frames 0-2 (about 4% of the resamples): those are left out
    d = np.r_[np.ones(10), np.zeros(30)]
    some = paired_interval(len(d), lambda idx: d[idx].mean() if np.isin([0, 1, 2], idx).any() else None)
    assert some is not None and some[0] < 0.25 < some[1]
    # undefined where it lacks frame 0 (about 36%): no interval rather than one of the other resamples
    assert paired_interval(len(d), lambda idx: d[idx].mean() if 0 in idx else None) is None


def test_a_perfect_motion_gives_zero_ade_and_full_epa():
    r = motion_case(np.zeros((2, 6, MOTION_STEPS, 2)))
    assert r["minADE"] == r["minFDE"] == r["MR"] == 0.0 and r["EPA"] == 1.0


def test_min_over_modes_and_a_constant_offset():
    off = np.zeros((2, 3, MOTION_STEPS, 2))
    off[:, 0] = [5.0, 0.0]  # a bad mode
    off[:, 1, :, 1] = 1.0  # 1 m to the side all along
    off[:, 2] = [0.0, -3.0]
    r = motion_case(off)
    assert r["minADE"] == pytest.approx(1.0) and r["minFDE"] == pytest.approx(1.0) and r["MR"] == 0.0
    assert r["EPA"] == 1.0  # minFDE 1 m < 2 m: hits


def test_miss_rate_uses_the_largest_displacement_over_time():
    off = np.zeros((2, 1, MOTION_STEPS, 2))
    off[:, 0, 5, 1] = 2.5  # off by 2.5 m at 3 s, exact at 6 s
    r = motion_case(off)
    assert r["minFDE"] == 0.0 and r["MR"] == 1.0 and r["EPA"] == 1.0
    assert r["minADE"] == pytest.approx(2.5 / MOTION_STEPS)


def test_epa_counts_false_positives_at_half_weight():
    off = np.zeros((2, 1, MOTION_STEPS, 2))
    off[1, 0, :, 0] = np.linspace(0.25, 3.0, MOTION_STEPS)  # second agent ends 3 m off: no hit
    r = motion_case(off, extra_fp=1)
    assert r["EPA"] == pytest.approx((1 - 0.5 * 1) / 2)
    assert r["true_positives"] == 2 and r["hits"] == 1


def test_epa_matching_leaves_a_truth_free_for_a_later_hit():
    xy = np.array([[10.0, 0.0]])
    future = np.zeros((32, MOTION_STEPS, 2), np.float32)
    future[0] = xy + np.stack([np.linspace(1, 12, MOTION_STEPS), np.zeros(MOTION_STEPS)], 1)
    mask = np.zeros((32, MOTION_STEPS), bool)
    mask[0] = True
    pred = agent_set([[10.0, 0.5], [10.0, 1.0]], score=np.array([0.9, 0.8]))
    trajs = np.zeros((32, 1, MOTION_STEPS, 2), np.float32)
    trajs[0, 0] = future[0] + [0.0, 4.0]  # the confident detection's motion misses
    trajs[1, 0] = future[0]
    acc = MotionAccumulator()
    acc.add(pred, MotionForecast(trajs, np.ones((32, 1), np.float32)), agent_set(xy), future, mask)
    r = acc.result()["car"]
    assert r["true_positives"] == 1 and r["hits"] == 1  # the second detection hits (UniAD's EPA)
    assert r["EPA"] == pytest.approx((1 - 0.5) / 1)


# --------------------------------------------------------------------------------------
# planning


def parked(xy, yaw=0.0, steps=6, length=4.5, width=1.9) -> Obstacles:
    xy = np.atleast_2d(np.asarray(xy, float))
    n = len(xy)
    return Obstacles(center=np.tile(xy, (steps, 1, 1)), yaw=np.full((steps, n), yaw),
                     size=np.tile([length, width], (n, 1)), valid=np.ones((steps, n), bool),
                     cls=np.full(n, AGENT_CLASSES.index("VEHICLE")))


def test_a_straight_plan_through_a_parked_car_collides_from_the_step_it_reaches_it():
    plan = np.stack([2.0 * np.arange(1, 7), np.zeros(6)], 1)[None]  # 4 m/s; the car spans x 6.75 .. 11.25
    car = parked([9.0, 0.0])
    expected = [False, False, True, True, True, True]  # the ego's front (x + 2.04 m) passes 6.75 m at step 3
    assert collide_raster(plan, car, 0.0)[0].tolist() == expected
    assert collide_boxes(plan, car, 0.0)[0].tolist() == expected
    # shifted 1.39 m forward (a rear-axle reference) the ego reaches the car a step earlier and has
    # passed it at step 6 (its rear at 12 + 1.39 - 2.04 m)
    assert collide_boxes(plan, car, 1.39)[0].tolist() == [False, True, True, True, True, False]
    assert not collide_boxes(plan + [0.0, 2.0], car, 0.0).any()  # 2 m to the side: 0.925 + 0.95 < 2


def test_the_box_footprint_turns_with_the_plan_and_vads_does_not():
    plan = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], 1)[None]  # driving along +y
    car = parked([3.0, 8.0])  # x 0.75 .. 5.25, y 7.05 .. 8.95
    assert collide_boxes(plan, car, 0.0)[0].tolist() == [False, False, True, True, True, False]
    assert collide_raster(plan, car, 0.0)[0].tolist() == [False, False, False, True, False, False]


def planning_frame(ego_v: float, car_x: float = 9.0, T: int = 31):
    scene = parse_scene(synthetic_scene([{"xy": (car_x, 0.0)}], {"xy": (0.0, 0.0), "v": (ego_v, 0.0)}, T=T))
    return build_frame(scene, 0)


def test_collisions_count_only_where_the_true_trajectory_is_free():
    straight4 = np.stack([2.0 * np.arange(1, 7), np.zeros(6)], 1)  # 4 m/s: hits the car from step 3
    acc = PlanningAccumulator()
    f = planning_frame(ego_v=2.0)  # the true ego (2 m/s) itself reaches the car at steps 5 and 6
    acc.add(plan_from(selected=straight4), f.gt, f.ego.center_offset, "scene at 2.0 s")
    r = acc.result()
    assert r["ground_truth"]["collision_box"]["3s"] == pytest.approx(2 / 6)
    counted = {"1s": 0.0, "2s": 2 / 4, "3s": 2 / 6, "avg": (0.5 + 1 / 3) / 3}  # steps 3 and 4 of 6
    assert r["selected"]["collision_box"] == pytest.approx(counted)
    assert r["selected"]["collision_vad"] == r["selected"]["collision_box"]
    # the log names the frame and the counted steps' times (1.5 and 2 s), not the true ego's (2.5, 3 s)
    assert r["collisions"] == [{"frame": "scene at 2.0 s", "candidate": "selected", "vad_s": [1.5, 2.0],
                                "box_s": [1.5, 2.0]}]
    # a plan that collides exactly where the true trajectory does: nothing is counted
    same = PlanningAccumulator()
    g = planning_frame(ego_v=4.0, car_x=5.0)  # the true ego drives through the car (steps 1 to 4)
    same.add(plan_from(selected=straight4), g.gt, g.ego.center_offset)
    assert same.result()["ground_truth"]["collision_box"]["3s"] == pytest.approx(4 / 6)
    assert same.result()["selected"]["collision_box"]["3s"] == 0.0
    assert same.result()["selected"]["collision_vad"]["3s"] == 0.0 and same.result()["collisions"] == []


def test_a_candidate_against_the_base_plan_gets_a_paired_interval():
    straight4 = np.stack([2.0 * np.arange(1, 7), np.zeros(6)], 1)
    hit, clear = planning_frame(ego_v=2.0), planning_frame(ego_v=4.0, car_x=40.0)
    acc = PlanningAccumulator()
    acc.add(plan_from(selected=straight4, base=hit.gt.ego_future[:, :2]), hit.gt, hit.ego.center_offset)
    for _ in range(3):
        truth = clear.gt.ego_future[:, :2]
        acc.add(plan_from(selected=truth, base=truth), clear.gt, clear.ego.center_offset)
    ci = acc.result()["selected"]["vs_base_interval"]
    assert ci["collision_box"][0] == 0.0 and ci["collision_box"][1] > 0.0  # only the selected plan collides
    assert ci["L2"][0] >= 0.0 and ci["L2"][1] > 0.0  # and it is off the true path in that frame
    same = PlanningAccumulator()
    same.add(plan_from(selected=straight4, base=straight4), hit.gt, hit.ego.center_offset)
    assert same.result()["selected"]["vs_base_interval"] == {k: [0.0, 0.0] for k in ("L2", "collision_vad",
                                                                                       "collision_box")}
    assert "vs_base_interval" not in same.result()["base"]


def test_l2_at_k_seconds_is_the_mean_over_the_first_2k_steps_and_short_futures_are_skipped():
    f = planning_frame(ego_v=4.0, car_x=40.0)
    truth = f.gt.ego_future[:, :2]
    acc = PlanningAccumulator()
    acc.add(plan_from(selected=truth + np.stack([np.zeros(6), 0.1 * np.arange(1, 7)], 1), base=truth), f.gt, 0.0)
    acc.add(plan_from(selected=truth), planning_frame(ego_v=4.0, T=20).gt, 0.0)  # 1.9 s of future: skipped
    r = acc.result()
    assert r["selected"]["L2"] == pytest.approx({"1s": 0.15, "2s": 0.25, "3s": 0.35, "avg": 0.25})
    assert r["base"]["L2"]["avg"] == pytest.approx(0.0, abs=1e-6) and "refined" not in r
    assert r["skipped_frames"] == 1 and r["selected"]["frames"] == 1


def test_retention_is_a_percentage_of_the_current_frame_score():
    assert retention([0.8, 0.6, 0.4]) == pytest.approx([100.0, 75.0, 50.0])
    assert retention([None, 0.5]) == [None, None] and retention([0.0, 0.5]) == [None, None]


# --------------------------------------------------------------------------------------
# reference predictors and the prediction structure


LINES = {"l0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.array([[-60.0, 3.0, 0], [60.0, 3.0, 0]])},
         "l1": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.array([[-10.0, -20.0, 0], [25.0, 10.0, 0]])},
         "l2": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.array([[-5.0, -8.0, 0], [5.0, -8.0, 0]])}}
MOVERS = [{"xy": (12.0, -4.0), "v": (5.0, 0.0)}, {"xy": (-15.0, 8.0), "v": (0.0, -2.0), "type": "PEDESTRIAN",
                                                  "size": (0.7, 0.7, 1.7)}, {"xy": (20.0, 10.0)}]


def scene_with(ego: dict, T: int = 31):
    return parse_scene(synthetic_scene(MOVERS, ego, T=T, map_features=LINES))


def test_projection_equals_copy_paste_exactly_when_the_ego_stands_still():
    f = build_frame(scene_with({"xy": (0.0, 0.0)}), 0)
    a, b = copy_paste(f), projection(f)
    for x, y in ((a.future_agents, b.future_agents), (a.future_map, b.future_map)):
        for name in ("anchors", "points", "cls", "score", "mask"):
            if hasattr(x, name):
                assert np.array_equal(getattr(x, name), getattr(y, name)), name


def test_with_a_moving_ego_copy_paste_keeps_ego_relative_places_and_projection_world_places():
    f = build_frame(scene_with({"xy": (0.0, 0.0), "v": (6.0, 1.0)}), 0)
    a, b = copy_paste(f), projection(f)
    h = 3  # 2 s
    pose = f.gt.ego_future[h]
    assert not np.allclose(a.future_agents.anchors[h], b.future_agents.anchors[h])
    np.testing.assert_array_equal(b.future_agents.anchors[h], f.agents.anchors)
    moved = a.future_agents.anchors[h][f.agents.mask, :2] - pose[:2]
    np.testing.assert_allclose(moved, f.agents.anchors[f.agents.mask, :2], atol=1e-4)  # same place seen from the ego
    np.testing.assert_array_equal(unstack(b.future_map, h).points, f.map.points)  # the map stays where it is


def test_the_evaluation_crops_every_predicted_map_to_the_true_patch():
    """As detection counts only agents in range of the true ego, the map is scored inside the
    patch at the true ego pose: a forecast element wholly outside it is no false positive,
    one reaching out of it is scored on its part inside."""
    truth = build_frame(scene_with({"xy": (0.0, 0.0)}), 0, FrameConfig(ground_truth=True))  # the ego stands still
    h = 3
    n = truth.map.points.shape[1]

    def scored(slot: int, points: np.ndarray, cls: int) -> dict:
        pred = projection(truth)
        fm = pred.future_map
        fm.points[h, slot], fm.cls[h, slot], fm.score[h, slot], fm.mask[h, slot] = points, cls, 1.0, True
        metrics = MethodMetrics(FrameConfig().map_range)
        metrics.add(pred, truth, 0.0)
        return metrics.result()["forecast"]["map"][h + 1]

    assert scored(0, truth.map.points[0], int(truth.map.cls[0]))["mAP"] == pytest.approx(1.0)  # projection itself
    far = np.stack([np.linspace(200.0, 210.0, n), np.zeros(n)], -1).astype(np.float32)
    free = int(np.flatnonzero(~truth.map.mask)[0])
    res = scored(free, far, 0)
    assert sum(res["num_pred"].values()) == truth.map.count and res["mAP"] == pytest.approx(1.0)
    s = int(np.flatnonzero((np.abs(truth.map.points[:, -1, 0] - 30.0) < 1e-3) & truth.map.mask)[0])  # cut at x = 30
    line = truth.map.points[s]
    longer = np.concatenate([line, line[-1] + (line[-1] - line[0]) * np.linspace(0.05, 1.0, n)[:, None]])
    res = scored(s, longer[::2][:n].astype(np.float32), int(truth.map.cls[s]))  # twice as long, half of it outside
    assert res["mAP"] == pytest.approx(1.0, abs=1e-6)


def test_constant_velocity_is_exact_on_constant_velocity_scenes(tmp_path):
    write_scene(synthetic_scene(MOVERS, {"xy": (0.0, 0.0), "v": (6.0, 0.0)}, T=41, map_features=LINES,
                                scene_id="straight"), tmp_path / "straight.pkl")
    names = ("copy-paste", "projection", "const-vel")
    res = evaluate([tmp_path], {n: make_predictor(n, {}) for n in names}, progress=False)["methods"]
    at_2s = {n: res[n]["forecast"]["agents"][-1] for n in names}
    assert at_2s["const-vel"]["mAP"] == pytest.approx(1.0) and at_2s["const-vel"]["mATE"] < 1e-4
    assert at_2s["projection"]["mAP"] < 0.9 and at_2s["copy-paste"]["mAP"] < at_2s["projection"]["mAP"]
    assert res["const-vel"]["forecast"]["retention"]["agents_mAP"][-1] == pytest.approx(100.0)
    motion = res["const-vel"]["motion"]
    assert motion["car"]["minADE"] < 1e-4 and motion["car"]["MR"] == 0.0
    # every truth counts, but the last of the 9 keyframes has no future to hit (UniAD's EPA)
    assert motion["car"]["EPA"] == pytest.approx(8 / 9) and motion["pedestrian"]["EPA"] == pytest.approx(8 / 9)
    assert res["const-vel"]["planning"]["selected"]["L2"]["avg"] < 1e-4
    assert res["copy-paste"]["motion"] is None and res["copy-paste"]["planning"] is None


def test_reference_predictions_pass_the_check_and_a_bad_shape_is_named():
    f = build_frame(scene_with({"xy": (0.0, 0.0), "v": (3.0, 0.0)}), 0)
    pred = constant_velocity(f)
    check_prediction(pred)
    assert pred.plan.get("selected").shape == (6, 2) and pred.plan.get("base") is None
    pred.motion = MotionForecast(pred.motion.trajs[:, :, :6], pred.motion.scores)
    with pytest.raises(PredictionError, match=r"prediction\.motion\.trajs: shape .* expected"):
        check_prediction(pred)
