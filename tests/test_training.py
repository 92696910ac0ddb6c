"""Training: losses on hand-made cases, k-means anchors, map matching, and tiny-config runs
(the loss goes down, resume continues exactly, a seed is deterministic, DDP with 2 processes)."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import NGSIM_TRAIN, NUSCENES_0061  # noqa: E402
from sparseworld.models.checkpoint import load_checkpoint  # noqa: E402
from sparseworld.models.planner import MotionHead, PlanHead  # noqa: E402
from sparseworld.models.training import losses as L  # noqa: E402
from sparseworld.models.training.anchors import kmeans  # noqa: E402
from sparseworld.models.training.data import match_map  # noqa: E402
from sparseworld.models.training.loop import Trainer, TrainConfig  # noqa: E402
from sparseworld.runtime.geometry import to_local, to_parent, transform_anchors  # noqa: E402

NGSIM_SCENE = NGSIM_TRAIN / "sd_ngsim-commonroad_USA_Lanker-1_2_T-1.pkl"


# --------------------------------------------------------------------------------------
# losses with known answers


def test_winner_take_all_picks_the_closest_mode():
    target = torch.stack([torch.arange(1.0, 4.0), torch.zeros(3)], -1)  # [T=3, 2]
    trajs = torch.stack([target + torch.tensor([0.0, 2.0]), target + torch.tensor([0.5, 0.0])])[None]  # [1, K=2, 3, 2]
    probs = torch.tensor([[0.25, 0.75]])
    mask = torch.tensor([[True, True, False]])
    reg, cls, best = L.winner_take_all(trajs, probs, target[None], mask)
    assert best.tolist() == [1]
    assert reg.item() == pytest.approx(0.5)  # L1 of the best mode per valid step
    assert cls.item() == pytest.approx(-math.log(0.75))


def test_motion_loss_weighs_pedestrian_rows_by_their_weight():
    future = torch.zeros(1, 2, 3, 2)  # [B, A=2, T=3, 2]: agent 0 a car, agent 1 a pedestrian
    motion = torch.zeros(1, 2, 2, 3, 2)  # two modes each; mode 0 is the better one for both
    motion[0, 0, :, :, 0] = torch.tensor([1.0, 3.0])[:, None]  # the car off by 1 m at every step
    motion[0, 1, :, :, 0] = torch.tensor([4.0, 6.0])[:, None]  # the pedestrian by 4 m
    score = torch.tensor([[[0.5, 0.5], [0.25, 0.75]]])
    fmask, amask = torch.ones(1, 2, 3, dtype=torch.bool), torch.ones(1, 2, dtype=torch.bool)
    cls = torch.tensor([[0, L.PEDESTRIAN]])
    reg, ce = L.motion_loss(motion, score, future, fmask, amask)
    assert (reg.item(), ce.item()) == (pytest.approx(2.5), pytest.approx((math.log(2) + math.log(4)) / 2))
    assert L.motion_loss(motion, score, future, fmask, amask, cls, 1.0) == (reg, ce)
    reg0, ce0 = L.motion_loss(motion, score, future, fmask, amask, cls, 0.0)
    assert (reg0.item(), ce0.item()) == (pytest.approx(1.0), pytest.approx(math.log(2)))
    reg3, ce3 = L.motion_loss(motion, score, future, fmask, amask, cls, 3.0)
    assert (reg3.item(), ce3.item()) == (pytest.approx(13.0 / 4.0), pytest.approx((math.log(2) + 3 * math.log(4)) / 4))
    # a weighted count below 1 still averages: one pedestrian row at 0.25
    only_ped = torch.tensor([[False, True]])
    assert L.motion_loss(motion, score, future, fmask, only_ped, cls, 0.25)[0].item() == pytest.approx(4.0)


def test_plan_loss_uses_the_modes_of_the_ground_truth_command_only():
    p = 2
    plan = torch.zeros(1, 3, 2, p, 2)  # [B, C, Kp, P, 2]
    plan[0, 1, 0] = 1.0  # command 1 (left), mode 0: off by 1 in x and y at every step
    plan[0, 2, 1] = 5.0  # another command's mode that would be far better if it counted
    score = torch.full((1, 3, 2), 0.5)
    target = torch.full((1, p, 2), 5.0)
    reg, cls = L.plan_loss(plan, score, torch.tensor([1]), target, torch.ones(1, p, dtype=torch.bool))
    assert reg.item() == pytest.approx(8.0)  # |1 - 5| * 2 coordinates, mode 0 of command 1
    assert cls.item() == pytest.approx(math.log(2))


def test_plan_classification_target_mixes_the_teachers_scores_by_its_share():
    p = 2
    plan = torch.zeros(1, 3, 2, p, 2)
    plan[0, 0, 1] = 1.0  # command 0: mode 1 is the best (the target is 1 everywhere)
    target, mask = torch.ones(1, p, 2), torch.ones(1, p, dtype=torch.bool)
    score = torch.tensor([[[0.8, 0.2], [0.5, 0.5], [0.5, 0.5]]])
    teacher = torch.tensor([[[0.25, 0.75], [0.9, 0.1], [0.9, 0.1]]])  # other commands' rows must not count
    command = torch.tensor([0])
    gt = -math.log(0.2)
    soft = -(0.25 * math.log(0.8) + 0.75 * math.log(0.2))
    for share, want in ((0.0, gt), (1.0, soft), (0.25, 0.75 * gt + 0.25 * soft)):
        reg, cls = L.plan_loss(plan, score, command, target, mask, teacher, share)
        assert cls.item() == pytest.approx(want, rel=1e-6)
        assert reg.item() == pytest.approx(0.0)  # the teacher changes the scores' target only
    # no valid step: no row counts
    assert L.plan_loss(plan, score, command, target, ~mask, teacher, 1.0)[1].item() == 0.0


def test_selected_plan_is_the_most_likely_mode_of_the_command_and_its_l1_counts_valid_steps():
    plan = torch.zeros(1, 3, 2, 2, 2)
    plan[0, 2, 0] = 3.0  # command 2, mode 0
    plan[0, 2, 1] = 7.0
    score = torch.tensor([[[0.1, 0.9], [0.1, 0.9], [0.6, 0.4]]])
    selected = L.selected_plan(plan, score, torch.tensor([2]))
    assert torch.equal(selected, torch.full((1, 2, 2), 3.0))
    mask = torch.tensor([[True, False]])
    assert L.trajectory_l1(selected, torch.zeros(1, 2, 2), mask).item() == pytest.approx(6.0)  # |3| * 2, step 0


def test_focal_loss_known_values():
    prob = torch.tensor([0.5, 0.9, 0.2])
    target = torch.tensor([True, True, False])
    mask = torch.tensor([True, False, True])
    expected = 2 * np.mean([0.5 * 0.25 * math.log(2), 0.5 * 0.04 * -math.log(0.8)])
    assert L.focal_loss(prob, target, mask).item() == pytest.approx(expected, rel=1e-5)
    assert L.focal_loss(prob, target, torch.zeros(3, dtype=torch.bool)).item() == 0.0


def test_soft_focal_loss_and_forecast_quality():
    prob, mask = torch.tensor([0.5, 0.8]), torch.ones(2, dtype=torch.bool)
    target = torch.tensor([0.5, 0.25])  # a soft target met exactly costs nothing
    expected = np.mean([0.0, -(0.25 * math.log(0.8) + 0.75 * math.log(0.2)) * 0.55 ** 2])
    assert L.focal_loss(prob, target, mask).item() == pytest.approx(expected, rel=1e-5)
    centre = torch.zeros(1, 4, 2, requires_grad=True)
    target_xy = torch.tensor([[[0.3, 0.0], [0.0, 1.5], [3.0, 4.0], [0.0, 0.1]]])  # 0.3, 1.5, 5 and 0.1 m off
    found = torch.tensor([[True, True, True, False]])
    quality = L.forecast_quality(centre, target_xy, found)
    assert quality.tolist() == [[1.0, 0.5, 0.0, 0.0]]  # thresholds 0.5, 1, 2, 4 m met; a lost track scores 0
    assert not quality.requires_grad


def test_map_confidence_target_is_the_share_of_chamfer_thresholds_met():
    line = torch.stack([torch.linspace(0.0, 20.0, 5), torch.zeros(5)], -1)  # points 5 m apart
    target = torch.stack([line, line, line])[None]  # [1, 3, 5, 2]
    pts = target + torch.tensor([[0.0], [0.75], [2.0]])[None, :, None, :] * torch.tensor([0.0, 1.0])  # 0, 0.75, 2 m off
    score = torch.full((1, 3), 0.6)
    found, valid = torch.ones(1, 3, dtype=torch.bool), torch.ones(1, 3, dtype=torch.bool)
    _, cls = L.map_forecast_loss(pts, score, target, found, valid, (-30.0, 30.0, -15.0, 15.0), torch.zeros(1, 3))
    quality = torch.tensor([[1.0, 2.0 / 3.0, 0.0]])  # thresholds 0.5, 1, 1.5 m
    assert cls.item() == pytest.approx(L.focal_loss(score, quality, valid).item(), rel=1e-6)
    assert cls.item() != pytest.approx(L.focal_loss(score, found, valid).item(), rel=1e-3)


def test_forecast_losses_mask_and_direction():
    line = torch.stack([torch.linspace(0.0, 20.0, 5), torch.zeros(5)], -1)  # points 5 m apart
    pts = torch.stack([line, line + torch.tensor([0.0, 5.0]), line + torch.tensor([0.0, 10.0])])[None]  # [1, 3, 5, 2]
    target = pts.flip(-2).clone()  # the same polylines in the other point order
    target[0, 2] += 10.0  # slot 2 is wrong but not matched
    found, valid = torch.tensor([[True, True, False]]), torch.ones(1, 3, dtype=torch.bool)
    patch, at_ego = (-30.0, 30.0, -15.0, 15.0), torch.zeros(1, 3)
    reg, cls = L.map_forecast_loss(pts, torch.tensor([[1.0, 1.0, 0.0]]), target, found, valid, patch, at_ego)
    assert reg.item() == pytest.approx(0.0, abs=1e-5)
    assert cls.item() == pytest.approx(0.0, abs=1e-5)
    shifted = pts + torch.tensor([0.3, 0.4])  # every point 0.5 m off: Chamfer 0.5 m
    reg, _ = L.map_forecast_loss(shifted, torch.ones(1, 3), pts, found, valid, patch, at_ego)
    assert reg.item() == pytest.approx(0.5, abs=1e-5)
    # the part of a prediction outside the true ego's patch is cropped at evaluation: no cost
    line = torch.stack([torch.linspace(0.0, 20.0, 5), torch.zeros(5)], -1)[None, None]  # [1, 1, 5, 2]
    longer = torch.stack([torch.linspace(0.0, 40.0, 9), torch.zeros(9)], -1)[None, None, [0, 2, 4, 6, 8]]
    one = torch.ones(1, 1, dtype=torch.bool)
    reg, _ = L.map_forecast_loss(longer, torch.ones(1, 1), line, one, one, (-30.0, 20.0, -15.0, 15.0), at_ego)
    assert reg.item() == pytest.approx(0.5 * np.mean([0.0, 5.0, 0.0, 5.0, 0.0]), abs=1e-4)  # target -> prediction only
    reg, _ = L.map_forecast_loss(longer, torch.ones(1, 1), line, one, one, patch, at_ego)
    assert reg.item() > 2.0  # the same prediction, all of it in the patch: the overshoot costs
    anchor = torch.zeros(1, 2, 11)
    tgt = anchor.clone()
    tgt[0, 0, 0] = 2.0  # 2 m off in x
    reg, _ = L.agent_forecast_loss(anchor, torch.ones(1, 2), tgt, torch.tensor([[True, False]]),
                                   torch.ones(1, 2, dtype=torch.bool))
    assert reg.item() == pytest.approx(2.0 * L.ANCHOR_WEIGHTS[0])


def test_frame_helpers_match_the_host_geometry():
    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(2, 4, 11))
    yaw = rng.uniform(-np.pi, np.pi, (2, 4))
    anchors[..., 6], anchors[..., 7] = np.sin(yaw), np.cos(yaw)
    pose = np.array([[3.0, -1.0, 0.4], [-2.0, 5.0, -2.0]])
    got = L.carry_anchors(torch.tensor(anchors), torch.tensor(pose)).numpy()
    for b in range(2):
        np.testing.assert_allclose(got[b], transform_anchors(anchors[b], pose[b]), atol=1e-9)
    pts = rng.normal(size=(2, 3, 5, 2))
    np.testing.assert_allclose(L.carry_points(torch.tensor(pts), torch.tensor(pose)).numpy()[1],
                               to_parent(pts[1], pose[1]), atol=1e-9)
    np.testing.assert_allclose(L.local_points(torch.tensor(pts), torch.tensor(pose)).numpy()[0],
                               to_local(pts[0], pose[0]), atol=1e-9)


def test_kmeans_finds_separated_clusters():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = np.concatenate([c + 0.1 * rng.normal(size=(50, 2)) for c in centres])
    got = kmeans(x, 3, seed=0)
    assert np.abs(np.sort(got, axis=0) - np.sort(centres, axis=0)).max() < 0.1


def test_map_matching_follows_a_line_that_is_cut_and_extended():
    line = np.stack([np.linspace(-30, 30, 20), np.zeros(20)], -1)  # a divider along the ego's lane
    ahead = np.stack([np.linspace(-10, 50, 20), np.zeros(20)], -1)  # the same divider 2 s later
    other = ahead + [0.0, 3.5]  # the next divider
    cur = np.stack([line, line + [0.0, 3.5]])
    fut = np.stack([other, ahead])
    pairs = match_map(cur, np.array([0, 0]), np.array([True, True]), fut, np.array([0, 0]), np.array([True, True]))
    assert sorted(pairs) == [(0, 1), (1, 0)]
    # different classes never match; far lines never match
    assert match_map(cur, np.array([0, 0]), np.array([True, True]), fut, np.array([2, 2]), np.array([True, True])) == []
    assert match_map(cur, np.array([0, 0]), np.array([True, False]), fut + [0.0, 20.0], np.array([0, 0]),
                     np.array([True, True])) == []


# --------------------------------------------------------------------------------------
# tiny-config runs


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("train-cache")


def _config(cache, **kw) -> TrainConfig:
    base = dict(config="tiny", data=(f"{NUSCENES_0061}@0,1", f"{NGSIM_SCENE}@0"), stages=(1, 2, 3), steps=(3, 3, 2),
                batch=(3, 2, 2), warmup=2, log_every=1, save_every=0, cache=str(cache))
    base.update(kw)
    return TrainConfig(**base)


def _weights(path) -> dict[str, torch.Tensor]:
    _, stages, _ = load_checkpoint(path)
    return {f"{n}.{k}": v for n, s in stages.items() for k, v in s.state_dict().items()}


def test_a_few_steps_lower_the_loss(cache, tmp_path):
    tc = _config(cache, data=(f"{NUSCENES_0061}@0",), stages=(1,), steps=(40, 1, 1), batch=(4, 1, 1), lr=(3e-3,) * 3,
                 warmup=1)
    t = Trainer(tc, tmp_path / "m.safetensors", threads=1, progress=False)
    t.run()
    loss = [h["loss"] for h in t.history]
    assert np.mean(loss[-8:]) < 0.7 * np.mean(loss[:8]), loss
    # the k-means anchors went into every head
    _, stages, info = load_checkpoint(tmp_path / "m.safetensors")
    heads = [m for s in stages.values() for m in s.modules() if isinstance(m, (MotionHead, PlanHead))]
    assert len(heads) == 6 and info["anchors"]["motion"] > 0
    torch.testing.assert_close(stages["baseline_head"].motion.anchors, stages["motion_refiner"].motion.anchors)


def test_resume_continues_exactly_and_a_seed_is_deterministic(cache, tmp_path):
    tc = _config(cache)
    straight = Trainer(tc, tmp_path / "a.safetensors", threads=1, progress=False)
    straight.run()
    again = Trainer(tc, tmp_path / "b.safetensors", threads=1, progress=False)
    again.run()
    wa, wb = _weights(tmp_path / "a.safetensors"), _weights(tmp_path / "b.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa), "same seed, different weights"
    # interrupted inside stage 2 (rollout caches and memory queues in flight), then resumed
    part = Trainer(tc, tmp_path / "c.safetensors", threads=1, progress=False)
    assert part.run(until=4) is None
    resumed = Trainer.resume(part.state_path, tmp_path / "c.safetensors", threads=1, progress=False)
    assert (resumed.stage_index, resumed.step) == (1, 1)
    resumed.run()
    wc = _weights(tmp_path / "c.safetensors")
    diff = [k for k in wa if not torch.equal(wa[k], wc[k])]
    assert not diff, f"resumed run differs in {diff[:5]}"
    # another seed gives other weights
    other = Trainer(_config(cache, seed=(1, 1, 1), stages=(1,)), tmp_path / "d.safetensors", threads=1, progress=False)
    other.run()
    wd = _weights(tmp_path / "d.safetensors")
    assert not torch.equal(wa["baseline_head.plan.reg.0.weight"], wd["baseline_head.plan.reg.0.weight"])


def test_stages_trained_one_run_each_give_the_run_of_all_three_and_seeds_are_per_stage(cache, tmp_path):
    # the shipped checkpoint was trained so (checkpoints/README.md): each stage's run starts from
    # the file of the one before, with that stage's data-order seed
    Trainer(_config(cache, seed=(0, 0, 1)), tmp_path / "all.safetensors", threads=1, progress=False).run()
    init = None
    for stage in (1, 2, 3):
        part = tmp_path / f"stage{stage}.safetensors"
        Trainer(_config(cache, stages=(stage,), seed=(0, 0, 1)), part, init=init, threads=1, progress=False).run()
        init = part
    whole, parts = _weights(tmp_path / "all.safetensors"), _weights(init)
    assert [k for k in whole if not torch.equal(whole[k], parts[k])] == []
    # another order for stage 3 alone: stages 1 and 2 as before, the refiners not
    Trainer(_config(cache, seed=(0, 0, 2)), tmp_path / "s2.safetensors", threads=1, progress=False).run()
    other = _weights(tmp_path / "s2.safetensors")
    moved = {k.split(".")[0] for k in whole if not torch.equal(whole[k], other[k])}
    assert moved == {"motion_refiner", "planning_refiner"}
    # a training state written when one seed served every stage resumes with it for each
    old = json.loads(_config(cache).to_json())
    old["seed"] = 3
    assert TrainConfig.from_json(json.dumps(old)).seed == (3, 3, 3)
    # a record from before the expected-SCL term trained without it, though the default now has it
    del old["weights"]["plan_safety_cls"]
    assert TrainConfig.from_json(json.dumps(old)).weights.plan_safety_cls == 0.0 < L.LossWeights().plan_safety_cls


def test_frozen_parameters_keep_the_values_their_stage_starts_them_with(cache, tmp_path):
    from sparseworld.runtime.errors import SparseWorldError
    Trainer(_config(cache, stages=(1,), steps=(2, 1, 1)), tmp_path / "a.safetensors", threads=1, progress=False).run()
    tc = _config(cache, stages=(3,), steps=(1, 1, 3), freeze=("motion_refiner.motion",))
    Trainer(tc, tmp_path / "b.safetensors", init=tmp_path / "a.safetensors", threads=1, progress=False).run()
    w = _weights(tmp_path / "b.safetensors")
    heads = [k for k in w if k.startswith("motion_refiner.motion.")]
    # stage 3 starts the refined motion's head as a copy of the baseline head's, and there it stays
    assert heads and all(torch.equal(w[k], w[k.replace("motion_refiner", "baseline_head", 1)]) for k in heads)
    # the rest of the stage trains: the refiner core's zero-started residual projections moved
    assert w["motion_refiner.core.layers.0.temporal.attn.out.weight"].abs().sum() > 0
    assert not torch.equal(w["planning_refiner.plan.reg.0.weight"], w["baseline_head.plan.reg.0.weight"])
    with pytest.raises(SparseWorldError, match="--freeze motion_refiner.moton: no parameter starts with it"):
        Trainer(_config(cache, freeze=("motion_refiner.moton",)), tmp_path / "c.safetensors", threads=1,
                progress=False)


def test_the_refiners_train_on_their_own_scenes(cache, tmp_path):
    from sparseworld.runtime.errors import SparseWorldError
    tc = _config(cache, data=(f"{NUSCENES_0061}@0",), refiner_data=(f"{NGSIM_SCENE}@0",), steps=(2, 2, 2))
    t = Trainer(tc, tmp_path / "m.safetensors", threads=1, progress=False)
    head, seen = t.stages["motion_refiner"].motion, []
    fit = head.forward
    head.forward = lambda feature, anchor, forecast=None: (seen.append(forecast), fit(feature, anchor, forecast))[1]
    t.run()
    # the motion refiner trained on its learned modes alone: its head never saw the forecast mode
    assert t.cfg.forecast_mode and seen and all(f is None for f in seen)
    # the last stage (3) streamed the refiner scenes only; the record keeps them
    assert {Path(k.file).name for k in t.streams.keys} == {NGSIM_SCENE.name}
    assert TrainConfig.from_json(tc.to_json()) == tc
    cfg, stages, info = load_checkpoint(tmp_path / "m.safetensors")
    assert info["train_config"]["refiner_data"] == [f"{NGSIM_SCENE}@0"] and info["refiner_sequences"] == 1
    assert cfg.forecast_mode  # at inference the forecast mode joins the learned ones
    with pytest.raises(SparseWorldError, match="validation scenes are also training scenes"):
        Trainer(_config(cache, refiner_data=(f"{NGSIM_SCENE}@0",), val=(str(NGSIM_SCENE),)),
                tmp_path / "v.safetensors", threads=1, progress=False)


@pytest.mark.parametrize("safety", [0.0, 2.0])
def test_the_mode_safety_term_enters_the_stage_3_objective_and_its_model_selection(cache, tmp_path, safety):
    """``plan_safety_cls``: weighted, it is logged, counted in the loss and in the planning
    refiner's selection; unweighted, it is not computed at all."""
    from sparseworld.models.training.loop import SELECTED_ON, selection_loss
    w = L.LossWeights(plan_safety_cls=safety)
    tc = _config(cache, data=(f"{NUSCENES_0061}@0",), stages=(1, 3), steps=(1, 1, 2), val=(str(NGSIM_SCENE),),
                 val_every=1, weights=w)
    t = Trainer(tc, tmp_path / "m.safetensors", threads=1, progress=False)
    t.run()
    logs = [h for h in t.history if h["stage"] == 3]
    vals = [v for v in t.val_history if v["stage"] == 3]
    assert all(("plan_safety_cls" in r) == bool(safety) for r in logs + vals)
    terms = ("motion_reg", "motion_cls", "plan_reg", "plan_cls", "plan_status", "plan_selected_reg", "scl",
             "plan_safety_cls")
    for h in logs + vals:  # the stage's loss is its weighted terms, the safety term among them
        assert h["loss"] == pytest.approx(sum(getattr(w, k) * h.get(k, 0.0) for k in terms), rel=1e-5)
        assert sum(selection_loss(n, h, w) for n in SELECTED_ON) == pytest.approx(h["loss"], rel=1e-5)
    if safety:
        assert min(h["plan_safety_cls"] for h in logs) > 0  # the streams' scenes have agents near some mode


def test_each_refiner_keeps_the_weights_of_its_own_best_validated_step(cache, tmp_path):
    from sparseworld.models.training.loop import SELECTED_ON, selection_loss
    tc = _config(cache, data=(f"{NUSCENES_0061}@0",), stages=(1, 3), steps=(2, 1, 6),
                 lr=(3e-3, 3e-3, 3e-2), val=(str(NGSIM_SCENE),), val_every=1)
    t = Trainer(tc, tmp_path / "m.safetensors", threads=1, progress=False)
    t.run()
    vals = [v for v in t.val_history if v["stage"] == 3]
    assert [v["step"] for v in vals] == [0, 1, 2, 3, 4, 5, 6]  # step 0: the warm start
    for v in vals:  # the two refiners' own losses make up the stage's
        assert sum(selection_loss(n, v, tc.weights) for n in SELECTED_ON) == pytest.approx(v["loss"], rel=1e-6)
    chosen = vals[-1]["selected_steps"]
    for n in SELECTED_ON:
        assert chosen[n] == min(vals, key=lambda v: selection_loss(n, v, tc.weights))["step"]
    assert len(set(chosen.values())) == 2, chosen  # the motion loss jumps at this rate: the two part ways
    # each refiner holds the weights it had at its step: the same run stopped there has them too
    _, stages, _ = load_checkpoint(tmp_path / "m.safetensors")
    for n, step in chosen.items():
        part = Trainer(tc, tmp_path / f"{n}.safetensors", threads=1, progress=False)
        part.run(until=tc.steps[0] + step)
        got, want = stages[n].state_dict(), part.stages[n].state_dict()
        assert all(torch.equal(got[k], want[k]) for k in got), n
    # stopped at stage 3's start and resumed: the warm start is validated once, the same steps are kept
    part = Trainer(tc, tmp_path / "r.safetensors", threads=1, progress=False)
    assert part.run(until=tc.steps[0]) is None
    resumed = Trainer.resume(part.state_path, tmp_path / "r.safetensors", threads=1, progress=False)
    resumed.run()
    again = [v for v in resumed.val_history if v["stage"] == 3]
    assert [v["step"] for v in again] == [v["step"] for v in vals]
    assert again[-1]["selected_steps"] == chosen


def test_the_default_refiner_scenes_leave_out_the_baseline_heads_sumo_and_nuscenes_scenes():
    from sparseworld.models.training.command import default_data, default_refiner_data
    base, refiners = default_data(), default_refiner_data()
    # the second SUMO set and the one real source the two share, the NGSIM train split
    assert refiners == ["out/sumo_stage3@0,2", base[1]] and base[1].endswith("ngsim/train")


def test_train_names_the_command_that_makes_missing_default_sumo_scenes(tmp_path, monkeypatch):
    from sparseworld.cli import main
    from sparseworld.paths import shipped_checkpoint
    monkeypatch.chdir(tmp_path)
    (tmp_path / "out" / "sumo_train").mkdir(parents=True)
    with pytest.raises(SystemExit, match="--refiner-data includes SUMO scenes in out/sumo_stage3; make them "
                                         "first: sparseworld data sumo --out out/sumo_stage3 --scenes 60 --seed 2"):
        main(["train", "--config", "tiny", "--no-progress"])
    # without stage 3 the refiners' scenes are not needed
    shutil.copy(NGSIM_SCENE, tmp_path / "out" / "sumo_train")
    assert main(["train", "--init", str(shipped_checkpoint()), "--stages", "2", "--steps", "0", "0", "0", "--val",
                 "--no-progress", "--out", str(tmp_path / "m.safetensors")]) == 0
    assert load_checkpoint(tmp_path / "m.safetensors")[2]["train_config"]["refiner_data"] == []


def test_training_sources_name_offsets_that_are_not_integers_or_that_no_scene_has():
    from sparseworld.models.training.loop import parse_sources
    from sparseworld.runtime.config import get_config
    from sparseworld.runtime.errors import SparseWorldError
    cfg = get_config("tiny")
    keys = parse_sources((f"{NGSIM_SCENE}@0,4",), cfg, (0,))
    assert [k.offset for k in keys] == [0, 4]
    with pytest.raises(SparseWorldError, match=r"@0,5: no scene there has keyframe offset\(s\) \[5\]"):
        parse_sources((f"{NGSIM_SCENE}@0,5",), cfg, (0,))
    for bad in ("x", "-1", ""):
        with pytest.raises(SparseWorldError, match=rf"@{bad}: the keyframe offsets after '@' must be integers >= 0"):
            parse_sources((f"{NGSIM_SCENE}@{bad}",), cfg, (0,))


def test_a_non_finite_gradient_stops_training_before_the_weights_change(cache, tmp_path, monkeypatch):
    from sparseworld.runtime.errors import SparseWorldError
    status_loss = L.status_loss
    monkeypatch.setattr(L, "status_loss", lambda pred, target: status_loss(pred, target) * float("nan"))
    t = Trainer(_config(cache, stages=(1,)), tmp_path / "m.safetensors", threads=1, progress=False)
    with pytest.raises(SparseWorldError, match=r"stage 1 \(baseline\) step 1: non-finite gradient \(non-finite loss "
                                               r"terms: plan_status, loss\); the weights were not updated"):
        t.run()
    assert all(torch.isfinite(p).all() for p in t.stages["baseline_head"].parameters())


def test_training_state_refuses_a_model_checkpoint(cache, tmp_path):
    from sparseworld.runtime.errors import SparseWorldError
    t = Trainer(_config(cache, stages=(1,), steps=(1, 1, 1)), tmp_path / "m.safetensors", threads=1, progress=False)
    t.run()
    with pytest.raises(SparseWorldError, match="use --init"):
        Trainer.resume(tmp_path / "m.safetensors", tmp_path / "x.safetensors")


def test_ddp_with_two_processes(cache, tmp_path):
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    if torchrun is None:
        pytest.skip("torchrun is not installed next to this python")
    out = tmp_path / "ddp.safetensors"
    cmd = [torchrun, "--nproc_per_node", "2", "--master_port", "29533", "-m", "sparseworld", "train",
           "--config", "tiny",
           "--data", f"{NUSCENES_0061}@0,1", f"{NGSIM_SCENE}@0", "--val", "--steps", "2", "2", "2", "--batch", "2",
           "--cache", str(cache), "--out", str(out), "--threads", "1", "--no-progress", "--save-every", "0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    _, _, info = load_checkpoint(out)
    assert info["processes"] == 2 and info["stages_done"] == [1, 2, 3]
    assert all(np.isfinite(h["loss"]) for h in info["loss_history"])


def test_warm_start_makes_the_refiners_equal_the_baseline_heads():
    from sparseworld.models.inputs import example_inputs
    from sparseworld.models.stages import build_stages
    from sparseworld.models.training.loop import warm_start
    from sparseworld.runtime.config import get_config

    cfg = get_config("tiny")
    torch.manual_seed(0)
    stages = build_stages(cfg)
    base = stages["baseline_head"]
    mi = example_inputs("motion_refiner", cfg, seed=1)
    pi = example_inputs("planning_refiner", cfg, seed=2)
    with torch.no_grad():
        before = stages["motion_refiner"](**mi)[1]  # mode scores (untrained trajectories are the anchors)
        # the base head's motion, with the refiner's forecast mode in its least likely mode
        forecast = stages["motion_refiner"].forecast(mi["agent_anchor"], mi["agent_mask"], mi["future_agent_anchor"],
                                                     mi["future_mask"])
        assert forecast[1].any()
        want_motion = base.motion(mi["agent_feature"], mi["agent_anchor"], forecast)
        want_plan = base.plan(pi["ego_feature"], pi["ego_status"], pi["command"])
        assert not torch.allclose(before, want_motion[1], atol=1e-3)  # not equal by construction
        warm_start(stages, 3)
        for got, want in zip(stages["motion_refiner"](**mi), want_motion):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
        for got, want in zip(stages["planning_refiner"](**pi), want_plan):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
        warm_start(stages, 2)
        fmp, b = stages["future_planner"].state_dict(), base.state_dict()
        assert all(torch.equal(v, b[k]) for k, v in fmp.items())


def test_init_trains_the_checkpoint_s_own_config(cache, tmp_path, capsys):
    # a checkpoint made before its preset changed keeps its config (here: the map refinement off)
    from dataclasses import replace

    from sparseworld.models.checkpoint import save_checkpoint
    from sparseworld.models.stages import build_stages
    from sparseworld.runtime.config import get_config
    from sparseworld.runtime.errors import SparseWorldError
    cfg = replace(get_config("tiny"), map_refine=False)
    save_checkpoint(tmp_path / "a.safetensors", cfg, build_stages(cfg))
    t = Trainer(_config(cache, stages=(2,), steps=(1, 2, 1)), tmp_path / "b.safetensors",
                init=tmp_path / "a.safetensors", threads=1, progress=False)
    assert t.cfg == cfg and "map_refine False (preset True)" in capsys.readouterr().err
    assert t.run(until=1) is None  # interrupted: the resumed run keeps the checkpoint's config too
    resumed = Trainer.resume(t.state_path, tmp_path / "b.safetensors", threads=1, progress=False)
    assert resumed.cfg == cfg
    resumed.run()
    trained, stages, _ = load_checkpoint(tmp_path / "b.safetensors")
    assert trained == cfg and stages["dreamer_step"].dreamer.map_reg is None
    with pytest.raises(SparseWorldError, match="checkpoint config 'tiny' differs from --config 'small'"):
        Trainer(_config(cache, config="small"), tmp_path / "c.safetensors", init=tmp_path / "a.safetensors",
                threads=1, progress=False)
