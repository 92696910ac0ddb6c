"""Frame-level parity of the exported runtime with the PyTorch eager pipeline.

Both run the same frame loop (:class:`sparseworld.runtime.runtime.Runtime`: memory queue,
rollout, refiners, Adaptive Trajectory Selection); only the stage runner differs. Every
keyframe of every scene goes through both, in scene order, from the same frames. Per
frame: whether ATS selected the same candidate, the distance between the two adjusted
plans, the drift of the forecast agent centres and map points per rollout step (occupied
slots), and the largest difference of the refined motion. The report gives the agreement
rate against ``MIN_SAME_SELECTION`` and the distributions of the differences.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
from tqdm import tqdm

from sparseworld.runtime.frames import Frame, build_frame, keyframe_steps
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.runtime import Runtime, StepResult
from sparseworld.runtime.scenes import load_scene, scene_files

MIN_SAME_SELECTION = 0.999  # the bar: the same ATS choice on at least 99.9% of frames


@dataclass
class ParityRecord:
    """The differences of one frame (metres; ``same`` compares the ATS choices)."""

    scene: str
    step: int
    same: bool
    selected: tuple[str, str]  # (reference, candidate)
    plan: float
    agent_drift: list[float]  # per rollout step
    map_drift: list[float]
    motion: float


@dataclass
class ParityReport:
    records: list[ParityRecord] = field(default_factory=list)

    @property
    def same_rate(self) -> float:
        return float(np.mean([r.same for r in self.records])) if self.records else float("nan")

    @property
    def passed(self) -> bool:
        return bool(self.records) and self.same_rate >= MIN_SAME_SELECTION

    def summary(self) -> dict:
        def stats(values: Iterable[float]) -> dict:
            v = np.asarray(list(values), dtype=np.float64)
            return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}
        r = self.records
        steps = len(r[0].agent_drift) if r else 0
        return {
            "frames": len(r), "scenes": len({x.scene for x in r}),
            "same_selection": self.same_rate, "min_same_selection": MIN_SAME_SELECTION, "passed": self.passed,
            "differing": [{"scene": x.scene, "step": x.step, "selected": list(x.selected)} for x in r if not x.same],
            "plan_m": stats(x.plan for x in r), "motion_m": stats(x.motion for x in r),
            "agent_drift_m": [stats(x.agent_drift[k] for x in r) for k in range(steps)],
            "map_drift_m": [stats(x.map_drift[k] for x in r) for k in range(steps)],
        }


def compare_step(ref: StepResult, got: StepResult, frame: Frame, step: int) -> ParityRecord:
    """The differences between two runtimes' results for the same frame."""
    am, mm = frame.agents.mask, frame.map.mask
    ra, ga = ref.forecast_agents.anchors, got.forecast_agents.anchors
    agent = [float(np.abs(ra[k, am, :2] - ga[k, am, :2]).max(initial=0)) for k in range(ra.shape[0])]
    maps = [float(np.abs(ref.forecast_map.points[k, mm] - got.forecast_map.points[k, mm]).max(initial=0))
            for k in range(ref.forecast_map.points.shape[0])]
    motion = float(np.abs(ref.motion_refined.trajs[am] - got.motion_refined.trajs[am]).max(initial=0))
    plan = float(np.linalg.norm(ref.plan - got.plan, axis=-1).max())
    return ParityRecord(frame.scene_id, step, ref.selection.selected == got.selection.selected,
                        (ref.selection.selected, got.selection.selected), plan, agent, maps, motion)


def run_parity(reference: Runtime, candidate: Runtime, folders: list[Path], noise: NoiseConfig = NoiseConfig(),
               progress: bool = True, frames: int | None = None) -> ParityReport:
    """Every keyframe (``frames``: the first ones) of every scene of ``folders`` through both
    runtimes (reset per scene)."""
    cfg = reference.cfg
    fcfg = cfg.frame_config(ground_truth=False)
    scenes = [load_scene(f) for d in folders for f in scene_files(d)]
    steps = [keyframe_steps(s, fcfg)[:frames] for s in scenes]
    report = ParityReport()
    with tqdm(total=sum(map(len, steps)), desc="parity", unit="frame", disable=not progress, file=sys.stderr) as bar:
        for scene, scene_steps in zip(scenes, steps):
            reference.reset()
            candidate.reset()
            for s in scene_steps:
                frame = build_frame(scene, int(s), fcfg, noise)
                report.records.append(compare_step(reference.step(frame), candidate.step(frame), frame, int(s)))
                bar.update()
    return report


def write_parity(report: ParityReport, out: Path, setup: dict) -> list[Path]:
    """``parity.json`` (summary, setup, every frame) and ``parity.md``."""
    out.mkdir(parents=True, exist_ok=True)
    s = report.summary()
    paths = [out / "parity.json", out / "parity.md"]
    paths[0].write_text(json.dumps({"setup": setup, "summary": s,
                                    "frames": [vars(r) for r in report.records]}, indent=2) + "\n")
    fmt = "{:.2e}".format
    lines = ["# Runtime vs PyTorch eager: frame-level parity", "",
             f"{s['frames']} keyframes of {s['scenes']} scenes; reference: {setup['reference']}; candidate: "
             f"{setup['candidate']}; inputs: {setup['noise']}.", "",
             f"**Same ATS selection on {100 * s['same_selection']:.2f}% of frames** (bar: "
             f"{100 * MIN_SAME_SELECTION:.1f}%; {'passed' if s['passed'] else 'FAILED'}).", "",
             "| difference (m) | median | p99 | max |", "|---|---:|---:|---:|",
             f"| adjusted plan | {fmt(s['plan_m']['median'])} | {fmt(s['plan_m']['p99'])} | "
             f"{fmt(s['plan_m']['max'])} |",
             f"| refined motion | {fmt(s['motion_m']['median'])} | {fmt(s['motion_m']['p99'])} | "
             f"{fmt(s['motion_m']['max'])} |"]
    for name, key in (("agent centres", "agent_drift_m"), ("map points", "map_drift_m")):
        for k, st in enumerate(s[key]):
            lines.append(f"| forecast {name}, step {k + 1} | {fmt(st['median'])} | {fmt(st['p99'])} | "
                         f"{fmt(st['max'])} |")
    if s["differing"]:
        lines += ["", "Frames selected differently (reference, candidate):", ""]
        lines += [f"- {d['scene']} step {d['step']}: {d['selected'][0]} vs {d['selected'][1]}" for d in s["differing"]]
    paths[1].write_text("\n".join(lines) + "\n")
    return paths
