"""The frame loop: baseline head, f-step Sparse Dreamer + FMP rollout, refiners.

The loop is written once against a :class:`StageRunner` (named numpy arrays in, named
numpy arrays out), so the exported runtime (onnxruntime sessions) and the PyTorch eager
pipeline (``models.runner.TorchRunner``) run exactly the same orchestration and host
geometry. Host geometry (poses, the ego motion of a plan, carrying anchors between
frames) is float64.

One frame at time t:

1. the Instance Memory Queue gives the history (frames < t, re-associated, carried into
   the current ego frame); the baseline head gives features, motion, plans and C_t;
   the frame is pushed into the queue;
2. a rollout cache starts from the same history; for j = 1..f: the Sparse Dreamer maps
   the instances of step j-1 and C_{j-1} to I_j in the predicted ego frame of step j,
   step j-1 is pushed into the rollout cache, the FMP runs on I_j (history: the rollout
   cache) and gives C_j;
3. the motion and planning refiners run with the f predicted frames as context.

With ``fast_k`` the rollout of step 2 runs on the top-K agent slots (``fastpath.py``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .config import ModelConfig
from .contracts import CONTRACTS
from .errors import FrameError
from .feeds import ego_status, frame_feeds
from .frames import Frame
from .geometry import compose_pose, relative_pose, rotate, to_parent, transform_anchors
from .fastpath import TopKSlots
from .imq import InstanceMemoryQueue, RolloutCache
from .spec import AGENT_ANCHOR_DIM

# A frame arriving later than this after the previous one starts a new scene (cache reset).
MAX_FRAME_GAP = 1.0  # seconds (two keyframes)
# Below this distance to the 1 s waypoint the plan gives no heading: the ego keeps its yaw.
MIN_HEADING_CHORD = 0.5  # metres


class StageRunner(Protocol):
    """Runs one stage: feeds by input name -> outputs by output name (batch of one)."""

    def run(self, stage: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


def plan_trajectory(action: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """The planned trajectory ``[P, 2]`` inside an action condition ``[Z]``."""
    return action[2:2 + 2 * cfg.plan_steps].reshape(cfg.plan_steps, 2).astype(np.float64)


def ego_motion(action: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """The next ego pose ``(dx, dy, dyaw)`` in the current frame implied by a plan.

    The position is the plan's first waypoint; the heading is the direction of the chord
    to the second waypoint, which for a circular arc is exactly the heading at the first.
    """
    traj = plan_trajectory(action, cfg)
    chord = traj[1]
    dyaw = float(np.arctan2(chord[1], chord[0])) if np.hypot(*chord) >= MIN_HEADING_CHORD else 0.0
    return np.array([traj[0, 0], traj[0, 1], dyaw])


def next_ego_status(action: np.ndarray, motion: np.ndarray, status: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """Ego status ``[vx, vy, ax, ay, yaw_rate]`` one step ahead, in the next ego frame.

    Velocity: central difference of the plan around the first waypoint, rotated into the
    next frame; acceleration: its change from the current velocity; yaw rate: dyaw / dt.
    """
    traj = plan_trajectory(action, cfg)
    dt = cfg.dt
    v_next = rotate(traj[1] / (2 * dt), -motion[2])
    v_now = rotate(status[0:2].astype(np.float64), -motion[2])
    return np.array([*v_next, *((v_next - v_now) / dt), motion[2] / dt], dtype=np.float32)


def with_features(state: dict, outputs: dict) -> dict:
    """``state`` with the agent, map and ego features a planner stage returned (its
    ``planner_*_feature`` outputs as the next stage's ``*_feature`` inputs)."""
    return {**state, **{f"{k}_feature": outputs[f"planner_{k}_feature"] for k in ("agent", "map", "ego")}}


def start_state(current: dict, base: dict) -> dict:
    """The instances a rollout starts from: the current frame's boxes, scores and masks with
    the baseline head's features (numpy arrays or torch tensors alike)."""
    return with_features({k: current[k] for k in ("agent_anchor", "agent_score", "agent_mask", "map_anchor",
                                                  "map_score", "map_mask")}, base)


def next_state(state: dict, dream: dict) -> dict:
    """The instances one step ahead: the dreamer's ``next_*`` outputs; the slots' masks stay."""
    return {**state, **{k.removeprefix("next_"): v for k, v in dream.items()}}


@dataclass
class RolloutResult:
    """Everything one frame produced (arrays without the batch axis). Some arrays are the
    pipeline's own buffers: valid until its next step (``copy.deepcopy`` to keep one)."""

    base: dict[str, np.ndarray]  # baseline head outputs
    future: list[dict[str, np.ndarray]]  # per rollout step: dreamer outputs merged with FMP outputs
    future_pose: np.ndarray  # [f, 3] predicted ego poses in the current ego frame (float64)
    forecast_agent_anchor: np.ndarray  # [f, A, 11] forecast agents carried into the current ego frame
    forecast_map_points: np.ndarray  # [f, M, Q, 2] forecast map carried into the current ego frame
    refined_motion: dict[str, np.ndarray]  # motion refiner outputs
    refined_plan: dict[str, np.ndarray]  # planning refiner outputs
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage (summed over steps)
    rollout_wall: float = 0.0  # seconds of the f-step rollout, cache updates and host work included (IGT)
    rollout_host: float = 0.0  # seconds of it outside the dreamer and FMP calls (host work)
    reset: str | None = None  # why the cache was reset before this frame, if it was


class Pipeline:
    """The per-frame loop over one runner; holds the Instance Memory Queue across frames."""

    def __init__(self, cfg: ModelConfig, runner: StageRunner, fast_k: int | None = None):
        """``fast_k``: roll out on the top-K agent slots (``runtime/fastpath.py``; the runner's
        dreamer and FMP then take K agent slots)."""
        self.cfg = cfg
        self.runner = runner
        self.fast = TopKSlots(cfg, fast_k) if fast_k else None
        self.history = InstanceMemoryQueue(cfg)
        self.rollout = RolloutCache(self.fast.small if self.fast else cfg)
        self.last_time: float | None = None
        # the frame's tensors, allocated once (what step returns is valid until the next step)
        f, n, d = cfg.future_steps, cfg.num_instances, cfg.embed_dims
        self._features, self._mask = np.zeros((n, d), np.float32), np.zeros(n, bool)  # the current frame's tokens
        small = self.rollout.cfg.num_instances  # a rollout step's tokens (K agent slots on the fast path)
        self._step_features, self._step_mask = np.zeros((small, d), np.float32), np.zeros(small, bool)
        self._context = {t.name: np.zeros(t.resolve(cfg), t.dtype)  # the refiners' future_* inputs
                         for stage in ("motion_refiner", "planning_refiner") for t in CONTRACTS[stage].inputs
                         if t.name.startswith("future_")}
        self._forecast_agents = np.zeros((f, cfg.num_agents, AGENT_ANCHOR_DIM))
        self._forecast_map = np.zeros((f, cfg.num_map, cfg.map_points, 2))
        self._anchor64 = np.zeros((cfg.num_agents, AGENT_ANCHOR_DIM))
        self._map64 = np.zeros((cfg.num_map, cfg.map_points, 2))

    def reset(self) -> None:
        """Forget the history (a scene cut)."""
        self.history.reset()
        self.last_time = None

    def _run(self, stage: str, feeds: dict[str, np.ndarray], timings: dict[str, float]) -> dict[str, np.ndarray]:
        names = CONTRACTS[stage].input_names
        t0 = time.perf_counter()
        out = self.runner.run(stage, {k: feeds[k] for k in names})
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
        return out

    def _check_time(self, frame: Frame) -> str | None:
        if self.last_time is None:
            return None
        gap = frame.timestamp - self.last_time
        if gap <= 0:
            raise FrameError("timestamp", f"{frame.timestamp:.3f} s does not follow the previous frame "
                             f"({self.last_time:.3f} s); call reset() for a new scene")
        if gap > MAX_FRAME_GAP:
            self.reset()
            return f"gap of {gap:.2f} s > {MAX_FRAME_GAP} s: cache reset"
        return None

    def step(self, frame: Frame) -> RolloutResult:
        cfg, m = self.cfg, self.cfg.num_map
        reset = self._check_time(frame)
        timings: dict[str, float] = {}
        current = frame_feeds(frame, cfg)
        pose, now = frame.ego.pose, frame.timestamp
        past = self.history.feeds(pose, now, frame.agents.track_id, frame.map.points, frame.map.mask)
        base = self._run("baseline_head", {**current, **past}, timings)
        token_mask, features = self._mask, _write_tokens(base, self._features)
        a = cfg.num_agents
        token_mask[:a], token_mask[a:a + m], token_mask[a + m] = frame.agents.mask, frame.map.mask, True
        # rollout: instances of the current step, in the current step's ego frame (fast path: K agent slots)
        state = start_state(current, base)
        fast, context = self.fast, self._context
        if fast is not None:
            top = fast.select(frame.agents.mask, frame.agents.score)
            tokens = fast.tokens(top)
            state = fast.gather(state, top)
            step_features = np.take(features, tokens, axis=0, out=self._step_features, mode="clip")
            rollout_mask = np.take(token_mask, tokens, out=self._step_mask, mode="clip")
            fast.start(frame.agents.anchors, frame.agents.mask, top)
        else:
            tokens, step_features, rollout_mask = None, features, token_mask
        self.rollout.seed(self.history, tokens)
        self.history.push(features, frame.agents.anchors, frame.map.points, token_mask, frame.agents.track_id, pose,
                          now)
        self.last_time = now

        action, status = base["action"], ego_status(frame)[None]
        step_pose, step_time = pose, now
        future, poses = [], []
        rollout_start = time.perf_counter()
        for j in range(cfg.future_steps):
            motion = ego_motion(action[0], cfg)
            past = self.rollout.feeds(step_pose, step_time, anchors=False)
            dream = self._run("dreamer_step", {**state, "action": action,
                                               "ego_motion": motion[None].astype(np.float32), **past}, timings)
            self.rollout.push(step_features, state["agent_anchor"][0], rollout_mask, step_pose, step_time)
            step_pose, step_time = compose_pose(step_pose, motion), step_time + cfg.dt
            status = next_ego_status(action[0], motion, status[0], cfg)[None]
            state = next_state(state, dream)
            past = self.rollout.feeds(step_pose, step_time)
            fmp = self._run("future_planner", {**state, "ego_status": status, "command": current["command"],
                                               **past}, timings)
            state = with_features(state, fmp)
            step_tokens = context["future_feature"][0, j]  # this step's tokens, every slot
            step_features = _write_tokens(fmp, step_tokens if fast is None else self._step_features)
            action = fmp["action"]
            out = {**dream, **fmp, "features": step_features}
            if fast is not None:
                fast.carry(motion)
                out = fast.expand(j, out, top, base["planner_agent_feature"][0], frame.agents.score, step_tokens)
            future.append(out)
            poses.append(relative_pose(pose, step_pose))
        rollout_wall = time.perf_counter() - rollout_start
        rollout_host = rollout_wall - timings["dreamer_step"] - timings["future_planner"]

        # refiners: the predicted frames as context, carried into the current ego frame
        future_pose = np.stack(poses)  # [f, 3]
        fut_anchor, fut_map = self._forecast_agents, self._forecast_map
        anchor64, map64 = self._anchor64, self._map64  # the stages' float32 outputs in float64
        for j, (s, p) in enumerate(zip(future, future_pose)):
            anchor64[...], map64.reshape(m, -1)[...] = s["next_agent_anchor"][0], s["next_map_anchor"][0]
            transform_anchors(anchor64, p, out=fut_anchor[j])
            to_parent(map64, p, out=fut_map[j])
        context["future_mask"][0] = token_mask
        context["future_agent_anchor"][0] = fut_anchor
        context["future_pose"][0] = future_pose
        cur_state = with_features(current, base)
        refined_motion = self._run("motion_refiner", {**cur_state, **context}, timings)
        refined_plan = self._run("planning_refiner", {**cur_state, **context}, timings)
        return RolloutResult(base=base, future=future, future_pose=future_pose, forecast_agent_anchor=fut_anchor,
                             forecast_map_points=fut_map, refined_motion=refined_motion, refined_plan=refined_plan,
                             timings=timings, rollout_wall=rollout_wall, rollout_host=rollout_host,
                             reset=reset)


def _write_tokens(outputs: dict[str, np.ndarray], into: np.ndarray) -> np.ndarray:
    """A stage's planner features (agents, map, ego; batch of one) as the tokens ``[N, D]`` of ``into``."""
    agent, map_ = outputs["planner_agent_feature"][0], outputs["planner_map_feature"][0]
    a, m = len(agent), len(map_)
    into[:a], into[a:a + m], into[a + m:] = agent, map_, outputs["planner_ego_feature"]
    return into
