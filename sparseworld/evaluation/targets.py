"""The trained model's acceptance targets, checked on one evaluation's results.

For every model-backed method (a method that is not a reference) of a run that also holds
the references:

- ``forecast``: its forecast beats every reference at every future horizon, for agents
  (mAP and NDS) and the map (mAP);
- ``motion``: its refined motion has a lower miss rate than its baseline head's motion, in
  every motion group;
- ``planning``: its refined trajectory collides less than its base trajectory (the average
  over 1-3 s, VAD raster and oriented boxes) and its L2 is at most ``L2_ALLOWANCE`` times
  the base's; the same is checked for the plan Adaptive Trajectory Selection returns (the
  SCL at inference), when the method reports one.

Each target is a dict ``{"method", "target", "passed", "detail"}``; the motion and planning
details end with the sample size behind their rates (agent instances, frames). A target
whose inputs are missing (no references, no base motion) is not listed.
"""
from __future__ import annotations

from .bootstrap import LEVEL
from .references import REFERENCES

L2_ALLOWANCE = 1.05
FORECAST_SCORES = (("agents", "mAP"), ("agents", "NDS"), ("map", "mAP"))


def check_targets(methods: dict) -> list[dict]:
    refs = [n for n in REFERENCES if n in methods]
    out = []
    for name, m in methods.items():
        if name in REFERENCES:
            continue
        if refs:
            out.append(_forecast(name, m, {r: methods[r] for r in refs}))
        if m.get("motion") and m.get("base_motion"):
            out.append(_motion(name, m["motion"], m["base_motion"], m.get("motion_vs_base_interval") or {}))
        plan = m.get("planning") or {}
        for cand in ("refined", "selected"):
            if "base" in plan and cand in plan:
                out.append(_planning(name, plan, cand))
    return out


def smallest_forecast_margin(m: dict, refs: dict) -> dict | None:
    """Where the method's forecast is closest to (or furthest behind) the best reference: its
    margin, part, score, horizon index and that reference; None if no horizon compares."""
    worst = None
    for part, key in FORECAST_SCORES:
        for h, row in enumerate(m["forecast"][part]):
            if h == 0:
                continue
            best_ref, best = max(((r, ref["forecast"][part][h][key]) for r, ref in refs.items()),
                                 key=lambda x: -1.0 if x[1] is None else x[1])
            ours = row[key]
            if ours is None or best is None:
                continue
            if worst is None or ours - best < worst["margin"]:
                worst = {"margin": ours - best, "part": part, "score": key, "h": h, "reference": best_ref,
                         "where": f"{part} {key} at {row['horizon']:.1f} s: {ours:.3f} vs {best_ref} {best:.3f}"}
    return worst


def _forecast(name: str, m: dict, refs: dict) -> dict:
    worst = smallest_forecast_margin(m, refs)
    passed = worst is not None and worst["margin"] > 0
    detail = "no comparable horizon" if worst is None else f"smallest margin {worst['margin']:+.3f}" + _notes(
        worst["where"], _interval(m.get("forecast_margin_interval")))
    return {"method": name, "target": "forecast beats every reference at every horizon, agents and map",
            "passed": passed, "detail": detail}


def _motion(name: str, refined: dict, base: dict, intervals: dict) -> dict:
    groups = [g for g in refined if refined[g] and base.get(g)]
    parts = [f"{g} MR {refined[g]['MR']:.3f} refined vs {base[g]['MR']:.3f} base"
             + _notes(_count(base[g], "num_gt", "agent instances"), _interval(intervals.get(g))) for g in groups]
    passed = bool(groups) and all(refined[g]["MR"] < base[g]["MR"] for g in groups)
    return {"method": name, "target": "refined motion misses less than the baseline head's",
            "passed": passed, "detail": "; ".join(parts)}


def _notes(*notes: str) -> str:
    """`` (a; b)`` of the notes that are not empty."""
    kept = [n for n in notes if n]
    return f" ({'; '.join(kept)})" if kept else ""


def _interval(low_high: list[float] | None, scale: float = 1.0, unit: str = "") -> str:
    """The paired bootstrap interval of a difference (``evaluation/bootstrap.py``), when known."""
    if not low_high:
        return ""
    low, high = (scale * v for v in low_high)
    return f"difference {100 * LEVEL:.0f}% CI [{low:+.3f}, {high:+.3f}]{unit}"


def _count(metrics: dict, key: str, what: str) -> str:
    """The sample size behind a rate (small sets move it in large steps), when the metrics carry it."""
    return f"n = {metrics[key]} {what}" if key in metrics else ""


_PLAN_TARGETS = {"refined": "the planning refiner (trained with SCL)",
                 "selected": "the ATS-selected plan (SCL at inference)"}


def _planning(name: str, plan: dict, cand: str) -> dict:
    base, other = plan["base"], plan[cand]
    cols = {p: (other[p]["avg"], base[p]["avg"]) for p in ("collision_vad", "collision_box")}
    l2_ratio = other["L2"]["avg"] / max(base["L2"]["avg"], 1e-9)
    passed = all(r < b for r, b in cols.values()) and l2_ratio <= L2_ALLOWANCE
    ci = other.get("vs_base_interval") or {}
    detail = "; ".join(f"{p.split('_')[1]} collisions {100 * r:.2f}% {cand} vs {100 * b:.2f}% base"
                       + _notes(_interval(ci.get(p), 100.0, " points")) for p, (r, b) in cols.items())
    detail += f"; L2 {other['L2']['avg']:.2f} m vs {base['L2']['avg']:.2f} m ({l2_ratio:.3f}x, at most {L2_ALLOWANCE}x)"
    detail += _notes(_count(base, "frames", "frames"))
    return {"method": name, "target": f"{_PLAN_TARGETS[cand]} collides less than the base trajectory without "
            "raising L2 more than 5%", "passed": passed, "detail": detail}
