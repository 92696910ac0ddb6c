"""The acceptance targets computed from an evaluation's results (hand-made numbers)."""
from __future__ import annotations

from sparseworld.evaluation.targets import check_targets


def _forecast(score: float) -> dict:
    rows = [{"horizon": 0.5 * h, "mAP": 1.0 if h == 0 else score - 0.01 * h,
             "NDS": 1.0 if h == 0 else score - 0.01 * h} for h in range(5)]
    return {"agents": rows, "map": [dict(r) for r in rows]}


def _plan(col_base: float, col_refined: float, l2_base: float, l2_refined: float) -> dict:
    cand = lambda col, l2: {"L2": {"avg": l2}, "collision_vad": {"avg": col}, "collision_box": {"avg": col}}  # noqa: E731
    return {"base": cand(col_base, l2_base), "refined": cand(col_refined, l2_refined)}


def _methods(model_score: float, mr_refined: float, plan: dict) -> dict:
    ref = {"forecast": _forecast(0.8), "motion": None, "planning": None}
    model = {"forecast": _forecast(model_score), "motion": {"car": {"MR": mr_refined}, "pedestrian": None},
             "base_motion": {"car": {"MR": 0.2}, "pedestrian": None}, "planning": plan}
    return {"projection": ref, "const-vel": ref, "eager": model}


def test_a_model_that_wins_everywhere_passes_every_target():
    found = {t["target"].split()[0]: t for t in check_targets(_methods(0.9, 0.15, _plan(0.02, 0.01, 1.0, 1.04)))}
    assert set(found) == {"forecast", "refined", "the"}
    assert all(t["passed"] and t["method"] == "eager" for t in found.values())


def test_each_failure_is_reported_with_where_it_failed():
    found = check_targets(_methods(0.8, 0.25, _plan(0.02, 0.01, 1.0, 1.06)))
    assert [t["passed"] for t in found] == [False, False, False]
    assert "0.5 s" in found[0]["detail"] and "+0.000" in found[0]["detail"]  # a tie is not a win
    assert "0.250 refined vs 0.200 base" in found[1]["detail"]
    assert "1.060x" in found[2]["detail"]
    more_collisions = check_targets(_methods(0.9, 0.15, _plan(0.01, 0.02, 1.0, 1.0)))[2]
    assert not more_collisions["passed"]


def test_references_alone_have_no_targets():
    ref = {"forecast": _forecast(0.8), "motion": None, "planning": None}
    assert check_targets({"projection": ref, "copy-paste": ref}) == []


def test_the_selected_plan_is_checked_too_when_reported():
    plan = _plan(0.02, 0.03, 1.0, 1.0)
    plan["selected"] = {"L2": {"avg": 0.9}, "collision_vad": {"avg": 0.01}, "collision_box": {"avg": 0.01}}
    found = [t for t in check_targets(_methods(0.9, 0.15, plan)) if "plan" in t["target"]]
    assert [t["passed"] for t in found] == [False, True]
    assert "ATS-selected" in found[1]["target"] and "1.00% selected vs 2.00% base" in found[1]["detail"]


def test_the_sample_sizes_behind_the_rates_are_given():
    plan = _plan(0.02, 0.01, 1.0, 1.0)
    plan["base"]["frames"] = 54
    methods = _methods(0.9, 0.15, plan)
    methods["eager"]["base_motion"]["car"]["num_gt"] = 816
    found = check_targets(methods)
    assert found[1]["detail"].endswith("0.150 refined vs 0.200 base (n = 816 agent instances)")
    assert found[2]["detail"].endswith("(n = 54 frames)")


def test_the_paired_intervals_of_the_differences_are_given():
    plan = _plan(0.02, 0.01, 1.0, 1.0)
    plan["refined"]["vs_base_interval"] = {"collision_vad": [-0.02, 0.001], "collision_box": None}
    methods = _methods(0.9, 0.15, plan)
    methods["eager"]["base_motion"]["car"]["num_gt"] = 816
    methods["eager"]["motion_vs_base_interval"] = {"car": [-0.08, -0.01], "pedestrian": None}
    found = check_targets(methods)
    assert found[1]["detail"].endswith("(n = 816 agent instances; difference 95% CI [-0.080, -0.010])")
    assert "vad collisions 1.00% refined vs 2.00% base (difference 95% CI [-2.000, +0.100] points); box " \
           "collisions 1.00% refined vs 2.00% base; L2" in found[2]["detail"]


def test_the_forecast_margin_carries_its_interval_when_there_is_one():
    methods = _methods(0.79, 0.15, _plan(0.02, 0.01, 1.0, 1.0))
    assert check_targets(methods)[0]["detail"].endswith("vs projection 0.790)")
    methods["eager"]["forecast_margin_interval"] = [-0.03, 0.01]
    assert check_targets(methods)[0]["detail"].endswith("vs projection 0.790; difference 95% CI [-0.030, +0.010])")
