"""The evaluation loop: every keyframe of every scene through every predictor, every metric.

The ground truth is always the oracle frame's (``NoiseConfig()``, exact boxes and maps);
the predictors see the frame built with ``EvalConfig.noise`` (the perception stand-in), so
``--noise camera`` degrades their inputs and never the truth they are scored against.

Every method is scored at horizon h where the ego truly is then: detection counts the
agents (predicted and true) within range of the true ego position, and the map patch at
the true ego pose crops the predicted map as the frame builder cut the true one
(``runtime.frames.map_in_patch``), so no method is charged for map it forecast outside
the patch the truth was cut to.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from time import perf_counter
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from sparseworld.runtime.errors import SparseWorldError
from sparseworld.runtime.frames import Frame, FrameConfig, build_frame, keyframe_steps, map_in_patch
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.predictions import FORECAST_HORIZONS, Prediction, at_horizon, check_prediction
from sparseworld.runtime.scenes import load_scene, scene_files

from .bootstrap import DRAWS, difference_of, paired_interval
from .detection import DetectionAccumulator
from .mapping import MapAccumulator
from .motion import MOTION_GROUPS, MotionAccumulator
from .planning import PlanningAccumulator
from .references import REFERENCES, Predictor
from .targets import smallest_forecast_margin

# Predictors backed by trained models: the option naming their weights, the module that
# will provide ``load_predictor(path) -> Predictor``, and what they need.
MODEL_PREDICTORS = {
    "eager": ("checkpoint", "sparseworld.models.predictor", "the trained PyTorch models (sparseworld train)"),
    "runtime": ("artifacts", "sparseworld.runtime.predictor",
                "the exported ONNX artifacts (sparseworld export) and the runtime that runs them"),
}
PREDICTOR_NAMES = (*REFERENCES, *MODEL_PREDICTORS)


class PredictorUnavailable(SparseWorldError):
    """A model-backed predictor was asked for but cannot be built (what is missing in the message)."""


@dataclass(frozen=True)
class EvalConfig:
    frame: FrameConfig = field(default_factory=FrameConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)  # applied to the predictors' inputs only


def make_predictor(name: str, weights: dict[str, Path | None]) -> Predictor:
    """A predictor by name (PREDICTOR_NAMES). Model-backed ones take their path from
    ``weights[option]`` (``checkpoint`` / ``artifacts``) and raise PredictorUnavailable
    saying what they need when it or their package is missing."""
    if name in REFERENCES:
        return REFERENCES[name]
    option, module, needs = MODEL_PREDICTORS[name]
    path = weights.get(option)
    if path is None:
        raise PredictorUnavailable(f"--predictor {name} needs {needs}: pass --{option} PATH")
    try:
        found = importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        found = False
    if not found:
        raise PredictorUnavailable(f"--predictor {name} needs {needs}, which this version does not provide yet "
                                   f"(no module {module}); evaluate the references for now: "
                                   f"--predictor {' '.join(REFERENCES)}")
    return importlib.import_module(module).load_predictor(path)


class MethodMetrics:
    """Every accumulator of one predictor, fed one (prediction, truth frame) pair at a time.

    ``map_range``: the frame builder's map patch (``FrameConfig.map_range``)."""

    def __init__(self, map_range: tuple[float, float, float, float]) -> None:
        self.map_range = map_range
        self.agents = [DetectionAccumulator() for _ in FORECAST_HORIZONS]
        self.map = [MapAccumulator() for _ in FORECAST_HORIZONS]
        self.horizon_frames = np.zeros(len(FORECAST_HORIZONS), dtype=np.int64)
        self.motion: MotionAccumulator | None = None
        self.base_motion: MotionAccumulator | None = None
        self.planning: PlanningAccumulator | None = None
        self.seconds = 0.0  # time spent in the predictor
        self.frames = 0

    def add(self, pred: Prediction, truth: Frame, seconds: float) -> None:
        gt = truth.gt
        for h in range(len(FORECAST_HORIZONS)):
            if h and not gt.future_valid[h - 1]:  # the ego's future ends: nothing to score
                continue
            ego_xy = gt.ego_future[h - 1, :2] if h else np.zeros(2)
            self.agents[h].add(at_horizon(pred.agents, pred.future_agents, h),
                               at_horizon(gt.agents, gt.future_agents, h), ego_xy)
            pred_map = at_horizon(pred.map, pred.future_map, h)
            if h:
                pred_map = map_in_patch(pred_map, gt.ego_future[h - 1], self.map_range)
            self.map[h].add(pred_map, at_horizon(truth.map, gt.future_map, h))
            self.horizon_frames[h] += 1
        if pred.motion is not None:
            self.motion = self.motion or MotionAccumulator()
            self.motion.add(pred.agents, pred.motion, gt.agents, gt.agent_future, gt.agent_future_mask)
        if pred.base_motion is not None:
            self.base_motion = self.base_motion or MotionAccumulator()
            self.base_motion.add(pred.agents, pred.base_motion, gt.agents, gt.agent_future, gt.agent_future_mask)
        if pred.plan is not None:
            self.planning = self.planning or PlanningAccumulator()
            self.planning.add(pred.plan, gt, truth.ego.center_offset, f"{truth.scene_id} at {truth.timestamp:.1f} s")
        self.seconds += seconds
        self.frames += 1

    def result(self) -> dict:
        agents = [{"horizon": t, "frames": int(n), **a.result()}
                  for t, n, a in zip(FORECAST_HORIZONS, self.horizon_frames, self.agents)]
        maps = [{"horizon": t, "frames": int(n), **m.result()}
                for t, n, m in zip(FORECAST_HORIZONS, self.horizon_frames, self.map)]
        return {
            "forecast": {"agents": agents, "map": maps,
                         "retention": {"agents_mAP": retention([r["mAP"] for r in agents]),
                                       "agents_NDS": retention([r["NDS"] for r in agents]),
                                       "map_mAP": retention([r["mAP"] for r in maps])}},
            "motion": self.motion.result() if self.motion else None,
            "base_motion": self.base_motion.result() if self.base_motion else None,
            "motion_vs_base_interval": self._motion_vs_base(),
            "planning": self.planning.result() if self.planning else None,
            "frames": self.frames,
            "predict_ms": 1000.0 * self.seconds / max(self.frames, 1),
        }

    def _motion_vs_base(self) -> dict[str, list[float] | None] | None:
        """Paired bootstrap intervals of (refined - base) miss rate per motion group, over frames."""
        if not (self.motion and self.base_motion):
            return None

        def miss_rate(group: str) -> Callable[[dict], float | None]:
            return lambda r: None if r[group] is None else r[group]["MR"]

        return {g: paired_interval(len(self.motion.store), difference_of(self.motion, self.base_motion, miss_rate(g)))
                for g in MOTION_GROUPS}


def retention(scores: list[float | None]) -> list[float | None]:
    """Each horizon's score as a percentage of the 0 s score (None where undefined)."""
    base = scores[0]
    return [None if s is None or not base else 100.0 * s / base for s in scores]


def evaluate(folders: Sequence[Path], predictors: dict[str, Predictor], cfg: EvalConfig = EvalConfig(),
             progress: bool = True) -> dict:
    """Run every predictor on every 2 Hz keyframe (offset 0) of the scenes in ``folders``."""
    frame_cfg = replace(cfg.frame, ground_truth=True)
    files = [f for d in folders for f in scene_files(d)]
    scenes = [load_scene(f) for f in files]
    steps = [keyframe_steps(s, frame_cfg) for s in scenes]
    metrics = {name: MethodMetrics(frame_cfg.map_range) for name in predictors}
    # instances in range beyond the frames' capacity: true ones (not scored) and, with noise, the inputs'
    beyond = {"truth": {"agents": 0, "map": 0}, "inputs": {"agents": 0, "map": 0}}
    cut_before = {name: dict(p.cut) for name, p in predictors.items() if hasattr(p, "cut")}
    start = perf_counter()
    with tqdm(total=sum(map(len, steps)), desc="eval", unit="frame", disable=not progress, file=sys.stderr) as bar:
        for scene, scene_steps in zip(scenes, steps):
            for step in scene_steps:
                truth = build_frame(scene, int(step), frame_cfg)
                inputs = truth if cfg.noise.is_oracle else build_frame(scene, int(step), frame_cfg, cfg.noise)
                for side, frame in (("truth", truth), ("inputs", inputs)):
                    beyond[side]["agents"] += frame.agents.dropped
                    beyond[side]["map"] += frame.map.dropped
                for name, predict in predictors.items():
                    t = perf_counter()
                    pred = predict(inputs)
                    spent = perf_counter() - t
                    check_prediction(pred)
                    metrics[name].add(pred, truth, spent)
                bar.update()
    if progress:
        print(f"eval: scoring, with bootstrap intervals ({DRAWS} resamples of the frames)", file=sys.stderr)
    methods = forecast_margin_intervals({name: m.result() for name, m in metrics.items()}, metrics)
    for name, before in cut_before.items():  # model predictors count what they cut to fit their slots
        methods[name]["inputs_cut"] = {k: v - before[k] for k, v in predictors[name].cut.items()}
    return {
        "setup": {"folders": [str(f) for f in folders], "scenes": [s.scene_id for s in scenes],
                  "frames": int(sum(map(len, steps))), "horizons": list(FORECAST_HORIZONS),
                  "capacity": {"agents": frame_cfg.num_agent_slots, "map": frame_cfg.num_map_slots},
                  "truth_beyond_capacity": beyond["truth"], "inputs_beyond_capacity": beyond["inputs"],
                  "noise": "oracle" if cfg.noise.is_oracle else asdict(cfg.noise),
                  "seconds": perf_counter() - start},  # predicting and scoring
        "methods": methods,
    }


def forecast_margin_intervals(results: dict, metrics: dict[str, MethodMetrics]) -> dict:
    """``results`` with, for each model method, the paired bootstrap interval of its smallest
    forecast margin over the references (``targets.smallest_forecast_margin``), over that
    horizon's frames: ``forecast_margin_interval``."""
    refs = {r: results[r] for r in REFERENCES if r in results}
    for name, m in results.items():
        worst = None if name in REFERENCES or not refs else smallest_forecast_margin(m, refs)
        if worst is None:
            continue
        ours, ref = (getattr(metrics[n], worst["part"])[worst["h"]] for n in (name, worst["reference"]))
        margin = difference_of(ours, ref, lambda r, key=worst["score"]: r[key])
        m["forecast_margin_interval"] = paired_interval(len(ours.store), margin)
    return results
