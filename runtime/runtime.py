"""The public runtime: ``Runtime.from_artifacts(path).step(frame) -> StepResult``.

One call per 0.5 s keyframe: the frame loop of :mod:`.rollout` (baseline head, f-step
Sparse Dreamer + FMP rollout over the instance caches, refiners) followed by Adaptive
Trajectory Selection (:mod:`.selection`). ``reset()`` forgets the history at a scene cut;
a timestamp gap over ``rollout.MAX_FRAME_GAP`` resets by itself and says so in
``StepResult.reset``. A runtime holds per-scene state: use one per stream and call it from
one thread at a time; a second concurrent ``step``/``reset`` on the same runtime raises
``ConcurrentUseError`` and changes nothing. Independent runtimes may run in parallel threads.

Every frame is checked first (:mod:`.checks`): a fault raises ``FrameError`` and leaves
the runtime unchanged; overflow and stale padding are handled as documented there and
counted in ``StepResult.dropped`` / ``StepResult.handled``. Non-finite stage outputs or
plans raise ``RuntimeFault`` (never returned); the cache is then reset and the next
result's ``reset`` says so.
"""
from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .checks import check_frame, check_rollout, check_selection
from .config import ModelConfig
from .errors import ConcurrentUseError, FrameError, RuntimeFault
from .frames import AgentSet, Frame, MapSet, stack_sets
from .geometry import to_parent
from .manifest import Manifest, load_manifest
from .predictions import EgoPlan, MotionForecast, Prediction, plan_from
from .rollout import Pipeline, RolloutResult, StageRunner, plan_trajectory
from .safety import BoxPool
from .selection import Selection, forecast_boxes, select_trajectory
from .sessions import OrtRunner
from .spec import FORECAST_STEPS


@dataclass
class StepResult:
    """What one frame gives back. Positions are in the frame's (current) ego frame."""

    scene_id: str
    timestamp: float
    forecast_agents: AgentSet  # stacked [f, A]: forecast boxes at t + 0.5 s .. t + f * 0.5 s
    forecast_map: MapSet  # stacked [f, M]: slot i is the forecast of the frame's map element i
    future_pose: np.ndarray  # [f, 3] predicted ego poses
    motion_base: MotionForecast  # baseline head
    motion_refined: MotionForecast  # motion refiner
    selection: Selection  # the three candidates with SCL and collision flags, the selected one
    timings_ms: dict[str, float] = field(default_factory=dict)  # per stage, ats, host, total
    reset: str | None = None
    dropped: dict[str, int] = field(default_factory=dict)  # "agents", "map": slots cut for capacity (checks.py)
    handled: dict[str, int] = field(default_factory=dict)  # other input handlings applied, with counts (checks.py)
    input_slots: dict[str, np.ndarray] = field(default_factory=dict)  # cut set -> the input slot of each slot

    @property
    def plan(self) -> np.ndarray:
        """The selected and adjusted ego plan ``[P, 2]``."""
        return self.selection.adjusted


def future_trajectory(rollout: RolloutResult, cfg: ModelConfig) -> np.ndarray:
    """The ``future`` candidate: the rollout's predicted ego positions, continued by the last FMP plan."""
    steps = min(cfg.future_steps, cfg.plan_steps)
    head = rollout.future_pose[:steps, :2]
    rest = cfg.plan_steps - steps
    if rest == 0:
        return head
    last_plan = plan_trajectory(rollout.future[steps - 1]["action"][0], cfg)[:rest]
    return np.concatenate([head, to_parent(last_plan, rollout.future_pose[steps - 1])])


def _exclusive(method):
    """Refuse a call while another guarded call of the same runtime runs (non-blocking lock)."""

    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        if not self._busy.acquire(blocking=False):
            raise ConcurrentUseError(method.__name__)
        try:
            return method(self, *args, **kwargs)
        finally:
            self._busy.release()

    return guarded


class Runtime:
    """The frame loop plus trajectory selection over any stage runner (onnxruntime or PyTorch)."""

    def __init__(self, cfg: ModelConfig, runner: StageRunner, manifest: Manifest | None = None,
                 fast_k: int | None = None):
        """``fast_k``: the rollout runs on the top-K agent slots (the runner's dreamer and FMP take K)."""
        self.cfg = cfg
        self.manifest = manifest
        self.pipeline = Pipeline(cfg, runner, fast_k)
        self._busy = threading.Lock()
        self._boxes = BoxPool()  # fcl objects of the trajectory selection, reused every frame
        self._fault_reset: str | None = None  # why the cache was reset after a failed step (reported once)

    @classmethod
    def from_artifacts(cls, path: str | Path, threads: int | None = None, precision: str = "fp32",
                       arena: str = "shared", fast_path: bool = False) -> "Runtime":
        """Load exported artifacts: the manifest and every file are checked before any session starts.

        ``precision="int8"`` runs the quantized heavy stages; ``fast_path=True`` runs the dreamer
        and FMP on the top-K agent slots (both only if the export made and validated them);
        ``arena`` says where onnxruntime keeps intermediate tensors (``sessions.ARENA_MODES``:
        "shared", one arena for every stage, the default and leanest; "off"; "session").
        """
        manifest = load_manifest(path)
        runner = OrtRunner(manifest, precision, threads, arena, fast=fast_path)
        return cls(manifest.config, runner, manifest, manifest.fast_config.num_agents if fast_path else None)

    @_exclusive
    def reset(self) -> None:
        """Forget the history (call at a scene cut)."""
        self.pipeline.reset()
        self._fault_reset = None

    def _faulted(self, fault: RuntimeFault) -> RuntimeFault:
        self.pipeline.reset()
        self._fault_reset = f"previous step failed ({fault}): cache reset"
        return fault

    @_exclusive
    def step(self, frame: Frame) -> StepResult:
        cfg = self.cfg
        t0 = time.perf_counter()
        checked = check_frame(frame, cfg)  # FrameError: refused, nothing changed
        frame = checked.frame
        try:
            r = self.pipeline.step(frame)
            check_rollout(r)
            t_ats = time.perf_counter()
            a = frame.agents
            motions = {"base": r.base, "refined": r.refined_motion}
            forecasts = forecast_boxes([(o["motion"][0], o["motion_score"][0]) for o in motions.values()],
                                       a.anchors, a.score, a.mask, cfg.plan_steps)
            candidates = {"base": plan_trajectory(r.base["action"][0], cfg), "future": future_trajectory(r, cfg),
                          "refined": plan_trajectory(r.refined_plan["action"][0], cfg)}
            selection = select_trajectory(candidates, forecasts, (float(frame.ego.size[0]), float(frame.ego.size[1])),
                                          frame.ego.center_offset, pool=self._boxes)
            t_sel = time.perf_counter()
            check_selection(selection)
        except FrameError:
            raise  # a timestamp that does not increase: refused before the cache changed
        except RuntimeFault as exc:
            self._faulted(exc)
            raise
        except Exception as exc:  # a stage failing on checked inputs: typed, and the cache is not trusted
            raise self._faulted(RuntimeFault("frame loop", type(exc).__name__, str(exc))) from exc
        reset = "; ".join(x for x in (self._fault_reset, r.reset) if x) or None
        self._fault_reset = None
        t_end = time.perf_counter()
        timings = {k: v * 1e3 for k, v in r.timings.items()}
        timings["ats"] = (t_sel - t_ats) * 1e3
        timings["rollout"] = r.rollout_wall * 1e3  # IGT: f x (dreamer + FMP) with cache updates
        timings["total"] = (t_end - t0) * 1e3
        timings["host"] = timings["total"] - timings["ats"] - sum(r.timings.values()) * 1e3
        timings["rollout_host"] = r.rollout_host * 1e3  # the part of "host" inside the rollout (IGT)
        m = frame.map  # slot i of each horizon: the forecast of the frame's instance i
        forecast_agents = stack_sets([AgentSet(r.forecast_agent_anchor[h].astype(np.float32), a.cls, a.track_id,
                                               s["next_agent_score"][0], a.mask, 0) for h, s in enumerate(r.future)])
        forecast_map = stack_sets([MapSet(r.forecast_map_points[h].astype(np.float32), m.cls, s["next_map_score"][0],
                                          m.mask, 0) for h, s in enumerate(r.future)])
        return StepResult(frame.scene_id, frame.timestamp, forecast_agents, forecast_map, r.future_pose,
                          MotionForecast(r.base["motion"][0], r.base["motion_score"][0]),
                          MotionForecast(r.refined_motion["motion"][0], r.refined_motion["motion_score"][0]),
                          selection, timings, reset, dropped=checked.dropped, handled=checked.handled,
                          input_slots=checked.input_slots)


def to_prediction(frame: Frame, result: StepResult) -> Prediction:
    """The evaluation harness's per-frame structure (horizons beyond the rollout are masked):
    the refined motion as ``motion``, the baseline head's as ``base_motion``."""
    f = result.forecast_agents.mask.shape[0]
    agents, maps = [], []
    for h in range(FORECAST_STEPS):
        src_a = result.forecast_agents if h < f else None
        src_m = result.forecast_map if h < f else None
        agents.append(_horizon(src_a, h, frame.agents))
        maps.append(_horizon(src_m, h, frame.map))
    sel = result.selection
    plan: EgoPlan = plan_from(base=sel.candidates["base"].trajectory, future=sel.candidates["future"].trajectory,
                              refined=sel.candidates["refined"].trajectory, selected=sel.adjusted)
    return Prediction(agents=frame.agents, future_agents=stack_sets(agents), map=frame.map,
                      future_map=stack_sets(maps), motion=result.motion_refined, plan=plan,
                      base_motion=result.motion_base)


def _horizon(stacked, h: int, like):
    """Horizon ``h`` of a stacked set, or an empty set shaped like ``like`` when not forecast."""
    cls = type(like)
    if stacked is None:
        empty = {k: np.zeros_like(v) for k, v in vars(like).items() if isinstance(v, np.ndarray)}
        return cls(**empty, dropped=0)
    return cls(**{k: v[h] for k, v in vars(stacked).items() if k != "dropped"}, dropped=0)
