"""The validation ladder export runs on its own graphs (fatal by default).

1. **Per stage**: every stage is run by onnxruntime on the inputs it received during a
   real PyTorch rollout over frames built from the shipped scenes (so dreamer and FMP see
   real intermediate tensors, caches included), against PyTorch's outputs: max absolute
   and relative error of every output and cosine similarity; occupied slots only.
2. **Rollout**: the whole frame loop run by both backends from the same frames; drift of
   forecast agent centres and map points per rollout step, in metres.
3. **Decisions**: the selected motion mode of every agent (baseline and refined) and the
   selected ego plan mode (base, refined and each rollout step's) agree frame by frame.

fp32 is gated exactly on all three. Reduced paths (int8, the top-K fast path) are gated at
task level: rollout drift, plan-mode agreement on the frames where the reference's choice
is decisive (its best mode leads the runner-up by at least ``DECISIVE_MARGIN`` of
probability; near ties are counted and reported, not gated), and forecast mAP.
"""
from __future__ import annotations

import copy

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import CONTRACTS
from sparseworld.runtime.frames import Frame, build_frame, keyframe_steps
from sparseworld.runtime.manifest import FAST_STAGES
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.polylines import point_to_polyline
from sparseworld.runtime.rollout import Pipeline, RolloutResult, StageRunner
from sparseworld.runtime.scenes import load_scene, scene_files

# fp32 gates (the tolerances)
FP32_MAX_ABS = 1e-4  # anchors, scores, trajectories, actions
FP32_MIN_COSINE = 0.99999  # features
FP32_MAX_DRIFT = 1e-3  # metres at the last rollout step
# int8 gates (task level)
INT8_MAX_DRIFT = 0.05
INT8_MIN_AGREEMENT = 0.99
MAX_MAP_LOSS_POINTS = 1.0  # forecast mAP of a reduced path vs fp32, in points
DECISIVE_MARGIN = 0.01  # task level: plan choices the reference makes by less probability are near ties
# task level: a rollout step whose predicted ego pose differs by more (m, rad) follows another plan
SAME_POSE = 1e-3


def forecast_map(results: list[RolloutResult], frames: list[Frame]) -> float:
    """Agent forecast mAP (nuScenes-style, the evaluation harness) over every rollout horizon."""
    from sparseworld.evaluation.detection import DetectionAccumulator
    from sparseworld.runtime.frames import AgentSet
    from sparseworld.runtime.predictions import unstack

    horizons = results[0].forecast_agent_anchor.shape[0] if results else 0
    acc = [DetectionAccumulator() for _ in range(horizons)]
    for r, frame in zip(results, frames):
        gt, a = frame.gt, frame.agents
        for h in range(horizons):
            if h >= len(gt.future_valid) or not gt.future_valid[h]:
                continue
            pred = AgentSet(r.forecast_agent_anchor[h].astype(np.float32), a.cls, a.track_id,
                            r.future[h]["next_agent_score"][0], a.mask)
            acc[h].add(pred, unstack(gt.future_agents, h), gt.ego_future[h, :2])
    scores = [x.result()["mAP"] for x in acc]
    scores = [v for v in scores if v is not None]
    return float(np.mean(scores)) if scores else 0.0


def _map_drift(ref: np.ndarray, got: np.ndarray) -> np.ndarray:
    """How far two forecasts ``[f, S, Q, 2]`` of the same elements part: per element, the larger
    distance of either one's points from the other polyline, the direction where it is
    smaller (``[f, S]``). Map GIA continues an element cut by the patch edge by as much as the
    predicted ego motion says, which differs wherever the plans differ (gated as decisions);
    where the shorter forecast lies on the longer one that difference costs no drift."""
    f, s, q, _ = ref.shape
    a, b = ref.reshape(f * s, q, 2), got.reshape(f * s, q, 2)
    d = np.minimum(point_to_polyline(a, b).max(-1), point_to_polyline(b, a).max(-1))
    return d.reshape(f, s)


class RecordingRunner:
    """Passes calls through and keeps (stage, feeds, outputs) of each."""

    def __init__(self, runner: StageRunner):
        self.runner = runner
        self.calls: list[tuple[str, dict, dict]] = []

    def run(self, stage: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.runner.run(stage, feeds)
        self.calls.append((stage, {k: v.copy() for k, v in feeds.items()}, out))
        return out


def validation_sequences(cfg: ModelConfig, folders: list[Path], scenes: int, frames: int) -> list[list[Frame]]:
    """Consecutive keyframes of the first ``scenes`` scenes (camera-like noise, seed 0; with ground truth)."""
    files = [f for folder in folders for f in scene_files(folder)][:scenes]
    noise, fcfg = NoiseConfig.camera_like(seed=0), cfg.frame_config()
    out = []
    for f in files:
        scene = load_scene(f)
        out.append([build_frame(scene, int(s), fcfg, noise) for s in keyframe_steps(scene, fcfg)[:frames]])
    return out


@dataclass
class OutputParity:
    stage: str
    output: str
    kind: str  # "feature" (cosine gate) or "value" (max-abs gate)
    max_abs: float
    max_rel: float
    cosine: float
    passed: bool


@dataclass
class LadderReport:
    precision: str
    parity: list[OutputParity] = field(default_factory=list)
    drift_agents: list[float] = field(default_factory=list)  # per rollout step, metres
    drift_map: list[float] = field(default_factory=list)
    agreement: dict[str, float] = field(default_factory=dict)  # decision -> fraction of frames/agents
    forecast_map: dict[str, float] = field(default_factory=dict)  # "reference" / "candidate": forecast mAP (0-1)
    near_ties: dict[str, int] = field(default_factory=dict)  # task level: frames whose plan choice was a near tie
    map_steps_apart: int = 0  # task level: rollout steps (frames x steps) left out of the map drift, see run_ladder
    frames: int = 0
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def stage_summary(self, stage: str) -> dict:
        rows = [p for p in self.parity if p.stage == stage]
        values = [p.max_abs for p in rows if p.kind == "value"]
        cos = [p.cosine for p in rows if p.kind == "feature"]
        return {"max_abs": max(values, default=0.0), "min_cosine": min(cos, default=1.0),
                "passed": all(p.passed for p in rows)}

    def to_dict(self) -> dict:
        return {"precision": self.precision, "frames": self.frames, "passed": self.passed,
                "failures": self.failures, "drift_agents_m": self.drift_agents, "drift_map_m": self.drift_map,
                "agreement": self.agreement, "forecast_mAP": self.forecast_map, "plan_near_ties": self.near_ties,
                "map_steps_apart": self.map_steps_apart,
                "stages": {s: self.stage_summary(s) for s in CONTRACTS},
                "outputs": [p.__dict__ for p in self.parity]}


def _occupied(stage: str, name: str, value: np.ndarray, feeds: dict) -> np.ndarray:
    spec = next(t for t in CONTRACTS[stage].outputs if t.name == name)
    if len(spec.shape) > 1 and spec.shape[1] == "A":
        return value[feeds["agent_mask"]]
    if len(spec.shape) > 1 and spec.shape[1] == "M":
        return value[feeds["map_mask"]]
    return value


def _compare(ref: np.ndarray, got: np.ndarray) -> tuple[float, float, float]:
    ref, got = ref.astype(np.float64).ravel(), got.astype(np.float64).ravel()
    if ref.size == 0:
        return 0.0, 0.0, 1.0
    diff = float(np.abs(ref - got).max())
    rel = diff / max(float(np.abs(ref).max()), 1e-6)
    denom = np.linalg.norm(ref) * np.linalg.norm(got)
    cos = float(ref @ got / denom) if denom > 0 else float(np.array_equal(ref, got))
    return diff, rel, cos


def stage_parity(calls: list[tuple[str, dict, dict]], runner: StageRunner, gate: bool) -> list[OutputParity]:
    """Rung 1: every recorded call re-run by ``runner``; worst figures per stage output."""
    worst: dict[tuple[str, str], list[float]] = {}
    for stage, feeds, ref in calls:
        got = runner.run(stage, feeds)
        for name in CONTRACTS[stage].output_names:
            a = _occupied(stage, name, ref[name], feeds)
            b = _occupied(stage, name, got[name], feeds)
            if a.dtype == np.int64 or a.dtype == bool:
                a, b = a.astype(np.float64), b.astype(np.float64)
            d, r, c = _compare(a, b)
            w = worst.setdefault((stage, name), [0.0, 0.0, 1.0])
            w[0], w[1], w[2] = max(w[0], d), max(w[1], r), min(w[2], c)
    rows = []
    for (stage, name), (d, r, c) in worst.items():
        kind = "feature" if name.endswith("feature") else "value"
        ok = (c >= FP32_MIN_COSINE) if kind == "feature" else (d <= FP32_MAX_ABS)
        rows.append(OutputParity(stage, name, kind, d, r, c, ok or not gate))
    return rows


def _run_sequences(cfg: ModelConfig, runner: StageRunner, sequences: list[list[Frame]],
                   fast_k: int | None = None) -> list[RolloutResult]:
    pipe, out = Pipeline(cfg, runner, fast_k), []
    for frames in sequences:
        pipe.reset()
        out += [copy.deepcopy(pipe.step(f)) for f in frames]  # the pipeline reuses its buffers
    return out


def _selected_plan_mode(outputs: dict, command: int) -> int:
    return int(np.argmax(outputs["plan_score"][0, command]))


def _plan_agrees(ref: dict, got: dict, command: int, margin: float) -> bool | None:
    """Same selected plan mode; None (not counted) where the reference itself picks its mode by less
    than ``margin`` of probability over the runner-up (a near tie no backend can be held to)."""
    scores = np.sort(ref["plan_score"][0, command])
    if margin > 0 and scores[-1] - scores[-2] < margin:
        return None
    return _selected_plan_mode(ref, command) == _selected_plan_mode(got, command)


def run_ladder(cfg: ModelConfig, reference: StageRunner, candidate: StageRunner, sequences: list[list[Frame]],
               precision: str = "fp32", fast_k: int | None = None,
               fast_reference: StageRunner | None = None) -> LadderReport:
    """All three rungs; failures are collected (not raised) so the report shows every one.

    ``fast_k``: the candidate runs the fast path (its dreamer and FMP take K agent slots); rung 1
    then replays the candidate's own K-slot calls of those two stages through ``fast_reference``
    (the K-slot PyTorch modules), and the reference's calls of the other stages through the candidate.
    """
    report = LadderReport(precision)
    exact = precision == "fp32"  # reduced precision and the fast path are gated at task level
    recorder = RecordingRunner(reference)
    ref_results = _run_sequences(cfg, recorder, sequences)
    if fast_k:
        fast_recorder = RecordingRunner(candidate)
        got_results = _run_sequences(cfg, fast_recorder, sequences, fast_k)
    else:
        got_results = _run_sequences(cfg, candidate, sequences)
    frames = [f for seq in sequences for f in seq]
    report.frames = len(frames)
    # rung 1
    if fast_k:
        report.parity = (stage_parity([c for c in recorder.calls if c[0] not in FAST_STAGES], candidate, exact)
                         + stage_parity([c for c in fast_recorder.calls if c[0] in FAST_STAGES], fast_reference,
                                        exact))
    else:
        report.parity = stage_parity(recorder.calls, candidate, gate=exact)
    report.failures += [f"{p.stage}.{p.output}: max abs {p.max_abs:.2e}, cosine {p.cosine:.7f}"
                        for p in report.parity if not p.passed]
    # rung 2
    drift_a = np.zeros(cfg.future_steps)
    drift_m = np.zeros(cfg.future_steps)
    agree = {"base motion mode": [], "refined motion mode": [], "base plan mode": [], "rollout plan mode": [],
             "refined plan mode": []}
    ties = {"base plan mode": 0, "rollout plan mode": 0, "refined plan mode": 0}
    for frame, ref, got in zip(frames, ref_results, got_results):
        am, mm = frame.agents.mask, frame.map.mask
        da = np.linalg.norm(ref.forecast_agent_anchor[:, am, :2] - got.forecast_agent_anchor[:, am, :2], axis=-1)
        dm = _map_drift(ref.forecast_map_points[:, mm], got.forecast_map_points[:, mm])
        # map GIA follows the predicted ego motion: once the rollout's plans part (a decision,
        # gated below), the maps may part too; reduced paths' map drift counts the steps before
        apart = ~np.logical_and.accumulate((np.abs(ref.future_pose - got.future_pose) <= SAME_POSE).all(-1))
        if not exact:
            dm[apart] = 0.0
            report.map_steps_apart += int(apart.sum())
        drift_a = np.maximum(drift_a, da.reshape(cfg.future_steps, -1).max(axis=1, initial=0.0))
        drift_m = np.maximum(drift_m, dm.reshape(cfg.future_steps, -1).max(axis=1, initial=0.0))
        for key, r, g in (("base motion mode", ref.base, got.base),
                          ("refined motion mode", ref.refined_motion, got.refined_motion)):
            agree[key] += list(r["motion_score"][0, am].argmax(-1) == g["motion_score"][0, am].argmax(-1))
        cmd = frame.ego.command
        margin = 0.0 if exact else DECISIVE_MARGIN
        plans = [("base plan mode", ref.base, got.base), ("refined plan mode", ref.refined_plan, got.refined_plan)]
        plans += [("rollout plan mode", r, g) for r, g, off in zip(ref.future, got.future, apart) if exact or not off]
        for key, r, g in plans:
            same = _plan_agrees(r, g, cmd, margin)
            if same is None:
                ties[key] += 1
            else:
                agree[key].append(same)
    report.drift_agents, report.drift_map = drift_a.tolist(), drift_m.tolist()
    report.agreement = {k: float(np.mean(v)) if v else 1.0 for k, v in agree.items()}
    report.near_ties = ties
    max_drift = FP32_MAX_DRIFT if exact else INT8_MAX_DRIFT
    for what, d in (("agent", drift_a[-1]), ("map", drift_m[-1])):
        if d > max_drift:
            report.failures.append(f"rollout: {what} drift {d:.2e} m at step {cfg.future_steps} > {max_drift} m")
    # task level: forecast mAP with the evaluation harness (reported always, gated for reduced paths)
    report.forecast_map = {"reference": forecast_map(ref_results, frames),
                           "candidate": forecast_map(got_results, frames)}
    loss = 100 * (report.forecast_map["reference"] - report.forecast_map["candidate"])
    if not exact and loss > MAX_MAP_LOSS_POINTS:
        report.failures.append(f"forecast mAP {100 * report.forecast_map['candidate']:.1f} is {loss:.1f} points below "
                               f"fp32's {100 * report.forecast_map['reference']:.1f} (> {MAX_MAP_LOSS_POINTS})")
    # rung 3 (task-level gates cover the plan decisions only; motion modes are reported)
    min_agree = 1.0 if exact else INT8_MIN_AGREEMENT
    for key, frac in report.agreement.items():
        if frac < min_agree and (exact or "plan" in key):
            report.failures.append(f"decisions: {key} agrees on {frac:.1%} < {min_agree:.0%}")
    return report
