"""The evaluation's outputs: ``metrics.json``, ``report.md`` in the paper's layout, a PNG per metric.

Tables put methods in rows and horizons (or metrics) in columns; the best value of each
column is in bold when there is more than one method. Collision rates are fractions in
``metrics.json`` and percentages in the report.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Sequence

from sparseworld.runtime.predictions import PLAN_CANDIDATES

from .detection import DIST_THRESHOLDS
from .mapping import CHAMFER_THRESHOLDS
from .motion import MOTION_GROUPS
from .planning import SECONDS
from .targets import check_targets

PLOT_NAME = "forecast_vs_horizon.png"
_HORIZON_PLOTS = (("agents", "NDS", "Agents, NDS"), ("agents", "mAP", "Agents, mAP"), ("map", "mAP", "Map, mAP"))

Cell = float | None
Column = tuple[str, bool, Callable[[float], str]]  # header, higher is better, format


def write_report(results: dict, out: Path) -> list[Path]:
    """Write metrics.json, report.md and the PNG into ``out`` (created); return their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "metrics.json", out / "report.md", out / PLOT_NAME]
    results = {**results, "targets": check_targets(results["methods"])}
    paths[0].write_text(json.dumps(results, indent=2) + "\n")
    paths[1].write_text(markdown(results))
    plot_horizons(results, paths[2])
    return paths


def capacity_cuts(results: dict) -> list[tuple[str, dict]]:
    """(whose instances, counts of agents and map elements) that capacities cut, for the report and warnings."""
    setup = results["setup"]
    cuts = [("the ground truth (not scored)", setup["truth_beyond_capacity"])]
    if setup["noise"] != "oracle":  # oracle inputs are the truth frames
        cuts.append(("the noisy inputs", setup["inputs_beyond_capacity"]))
    return cuts + [(f"{name}'s inputs, to fit its slots", m["inputs_cut"])
                   for name, m in results["methods"].items() if "inputs_cut" in m]


def _capacity_lines(results: dict) -> list[str]:
    cap = results["setup"]["capacity"]
    lines = [f"Frames hold {cap['agents']} agents and {cap['map']} map elements in range; cut beyond that or "
             "to fit a model's slots (the lowest scores):"]
    lines += [f"- from {who}: {n['agents']} agents, {n['map']} map elements" for who, n in capacity_cuts(results)]
    return lines + [""]


def markdown(results: dict) -> str:
    setup, methods = results["setup"], results["methods"]
    noise = "oracle" if setup["noise"] == "oracle" else "camera-like perception stand-in"
    lines = ["# sparseworld evaluation", "",
             f"{len(setup['scenes'])} scenes ({', '.join(setup['scenes'])}), {setup['frames']} keyframes, "
             f"predictor inputs: {noise}, ground truth: exact; {setup['seconds']:.1f} s.", ""]
    lines += _capacity_lines(results)
    horizons = [f"{t:.1f} s" for t in setup["horizons"]]
    lines += _targets_section(results.get("targets") or check_targets(methods))
    lines += _forecast_section(methods, horizons)
    lines += _motion_section(methods)
    lines += _planning_section(methods)
    lines += ["## Time in the predictor", "",
              *table(["method", "ms / frame"], [(n, [m["predict_ms"]]) for n, m in methods.items()],
                     [("ms / frame", False, "{:.2f}".format)]), "",
              f"![scores against horizon]({PLOT_NAME})", ""]
    return "\n".join(lines)


def _forecast_section(methods: dict, horizons: list[str]) -> list[str]:
    score = "{:.3f}".format
    pct = "{:.1f}%".format
    cols: list[Column] = [(h, True, score) for h in horizons] + [(f"retention {horizons[-1]}", True, pct)]
    lines = ["## Future instance forecasting", "",
             f"Agents: nuScenes-style centre-distance mAP ({', '.join(map(str, DIST_THRESHOLDS))} m) and NDS; map: "
             f"MapTR-style Chamfer AP ({', '.join(map(str, CHAMFER_THRESHOLDS))} m). Retention: the score at "
             f"{horizons[-1]} as a percentage of the score at {horizons[0]}.", ""]
    for part, key, title in _HORIZON_PLOTS:
        rows = []
        for name, m in methods.items():
            f = m["forecast"]
            ret = f["retention"][f"{part}_{key}"][-1]
            rows.append((name, [r[key] for r in f[part]] + [ret]))
        lines += [f"### {title}", "", *table(["method", *(c[0] for c in cols)], rows, cols), ""]
    skipped = sorted({c for m in methods.values() for part in ("agents", "map")
                      for r in m["forecast"][part] for c in r["skipped"]})
    if skipped:
        lines += [f"Classes without ground truth at some horizon, left out of its mean: {', '.join(skipped)}.", ""]
    return lines


def _targets_section(found: list[dict]) -> list[str]:
    if not found:
        return []
    lines = ["## Targets", "", "| method | target | passed | detail |", "|---|---|---|---|"]
    lines += [f"| {t['method']} | {t['target']} | {'yes' if t['passed'] else '**no**'} | {t['detail']} |"
              for t in found]
    return lines + [""]


def _motion_section(methods: dict) -> list[str]:
    rows = []
    for name, m in methods.items():
        if m.get("base_motion"):
            rows += [(f"{name} (base)", m["base_motion"]), (f"{name} (refined)", m["motion"])]
        elif m["motion"]:
            rows.append((name, m["motion"]))
    if not rows:
        return []
    lines = ["## Motion prediction", "",
             "12 x 0.5 s; detections matched to the truth within 2 m by confidence (SparseDrive / UniAD); "
             "MR: the best mode's largest displacement over 2 m; EPA as UniAD.", ""]
    metric_cols = [("minADE (m)", False, "{:.3f}".format), ("minFDE (m)", False, "{:.3f}".format),
                   ("MR", False, "{:.3f}".format), ("EPA", True, "{:.3f}".format)]
    for group in MOTION_GROUPS:
        body = [(n, [r[group][k] if r[group] else None for k in ("minADE", "minFDE", "MR", "EPA")]) for n, r in rows]
        lines += [f"### {group}", "", *table(["method", *(c[0] for c in metric_cols)], body, metric_cols), ""]
    return lines


def _planning_section(methods: dict) -> list[str]:
    rows, truth = [], []
    for name, m in methods.items():
        p = m["planning"]
        if not p:
            continue
        for cand in PLAN_CANDIDATES:
            if cand in p:
                values = [p[cand]["L2"][k] for k in (*map("{}s".format, SECONDS), "avg")]
                for proto in ("collision_vad", "collision_box"):
                    values += [100.0 * p[cand][proto][k] for k in (*map("{}s".format, SECONDS), "avg")]
                rows.append((name if cand == "selected" else f"{name} ({cand})", values))
        truth.append(p["ground_truth"])
    if not rows:
        return []
    keys = [*map("{}s".format, SECONDS), "avg"]
    cols: list[Column] = ([(f"L2 {k}", False, "{:.2f}".format) for k in keys]
                          + [(f"col VAD {k}", False, "{:.2f}%".format) for k in keys]
                          + [(f"col box {k}", False, "{:.2f}%".format) for k in keys])
    gt = truth[0]
    return ["## Planning", "",
            "6 x 0.5 s; L2 (m) and collision rate at k s = mean over the first 2k steps (VAD). col VAD: "
            "VAD's 200 x 200 raster at 0.5 m; col box: SparseDrive's oriented boxes. A step counts only where "
            "the ground-truth trajectory is collision-free under the same test; it itself collides at "
            f"{100 * gt['collision_vad']['3s']:.2f}% (VAD) / {100 * gt['collision_box']['3s']:.2f}% (box) "
            f"of the steps up to 3 s, over {gt['frames']} frames.", "",
            *table(["method", *(c[0] for c in cols)], rows, cols), "", *_collision_log(methods)]


def _collision_log(methods: dict) -> list[str]:
    """Every frame where a plan candidate collided (where the ground truth did not), by method."""
    lines = ["### Colliding plans, frame by frame", "",
             "The steps (s) at which each candidate collides, VAD / box protocol; – : no counted collision; "
             "n/a: the method has no such candidate.", "",
             "| method | frame | " + " | ".join(PLAN_CANDIDATES) + " |", "|---|---|" + "---|" * len(PLAN_CANDIDATES)]
    found = False
    for name, m in methods.items():
        p = m["planning"] or {}
        by_frame: dict[str, dict[str, str]] = {}
        for c in p.get("collisions", []):
            steps = (", ".join(f"{t:g}" for t in c[k]) or "–" for k in ("vad_s", "box_s"))
            by_frame.setdefault(c["frame"], {})[c["candidate"]] = " / ".join(steps)
        for frame, cells in by_frame.items():
            row = [cells.get(c, "–") if c in p else "n/a" for c in PLAN_CANDIDATES]
            lines.append(f"| {name} | {frame} | " + " | ".join(row) + " |")
            found = True
    return [*lines, ""] if found else []


def table(headers: Sequence[str], rows: Sequence[tuple[str, Sequence[Cell]]], cols: Sequence[Column]) -> list[str]:
    """A markdown table: the best value of each column in bold when there are several rows."""
    best = []
    for i, (_, higher, _) in enumerate(cols):
        vals = [r[1][i] for r in rows if r[1][i] is not None]
        best.append((max(vals) if higher else min(vals)) if vals and len(rows) > 1 else None)
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * len(cols)) + "|"]
    for name, values in rows:
        cells = []
        for v, b, (_, _, fmt) in zip(values, best, cols):
            text = "–" if v is None else fmt(v)
            cells.append(f"**{text}**" if v is not None and b is not None and fmt(v) == fmt(b) else text)
        out.append("| " + " | ".join([name, *cells]) + " |")
    return out


def plot_horizons(results: dict, path: Path) -> Path:
    """Score against horizon for every method (one panel per score)."""
    from sparseworld.bev import pyplot
    plt = pyplot()
    horizons = results["setup"]["horizons"]
    fig, axes = plt.subplots(1, len(_HORIZON_PLOTS), figsize=(4.2 * len(_HORIZON_PLOTS), 3.6))
    for ax, (part, key, title) in zip(axes, _HORIZON_PLOTS):
        for name, m in results["methods"].items():
            ys = [r[key] for r in m["forecast"][part]]
            ax.plot(horizons, [float("nan") if y is None else y for y in ys], marker="o", label=name)
        ax.set_title(title)
        ax.set_xlabel("horizon (s)")
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
