"""The fast path: run the Sparse Dreamer and the FMP on the top-K agent slots only.

The caches keep every slot. For each dreamer and FMP call, :class:`TopKRunner` picks the
K most confident occupied agent slots (fixed K, so the graphs keep static shapes; empty
slots rank last), gathers their inputs, runs graphs exported for K agent slots (same
weights), and scatters the outputs back. Slots left out are carried forward by Global
Instance Alignment alone (constant velocity and ego motion, on the host in float64): their
features and scores stay as they were, and the FMP gives them no motion of their own
(their motion holds their current position). Export validates this path at task level.
"""
from __future__ import annotations

import time

import numpy as np

from .config import ModelConfig
from .geometry import invert_pose, transform_anchors
from .manifest import FAST_STAGES
from .rollout import StageRunner


def _agent_axis(name: str) -> int | None:
    """Which axis of a feed or output indexes agent slots (None: none); tokens handled apart."""
    if name.startswith("agent_") or name.startswith("next_agent_") or name in ("planner_agent_feature", "motion",
                                                                                 "motion_score"):
        return 1
    if name == "past_agent_anchor":
        return 2
    return None


class TopKRunner:
    """Wraps a runner whose dreamer and FMP graphs take ``k`` agent slots (see module docstring)."""

    def __init__(self, runner: StageRunner, cfg: ModelConfig, k: int):
        if not 0 < k <= cfg.num_agents:
            raise ValueError(f"top-k must be in [1, {cfg.num_agents}], got {k}")
        self.runner, self.cfg, self.k = runner, cfg, k
        self.host_seconds = 0.0  # spent in run() outside the inner runner (gathers, GIA, scatters)

    def run(self, stage: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if stage not in FAST_STAGES:
            return self.runner.run(stage, feeds)
        t0 = time.perf_counter()
        small, top = self._gather(feeds)
        t1 = time.perf_counter()
        out = self.runner.run(stage, small)
        t2 = time.perf_counter()
        full = self._scatter(stage, feeds, out, top)
        self.host_seconds += t1 - t0 + time.perf_counter() - t2
        return full

    def _gather(self, feeds: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The K-slot feeds and the slots kept (the K most confident occupied ones, in slot order)."""
        a = self.cfg.num_agents
        rank = np.where(feeds["agent_mask"][0], feeds["agent_score"][0], -1.0)
        top = np.sort(np.argsort(-rank, kind="stable")[: self.k])  # slot order kept
        tokens = np.concatenate([top, np.arange(a, self.cfg.num_instances)])
        small = {}
        for name, value in feeds.items():
            axis = _agent_axis(name)
            if axis is not None:
                small[name] = np.take(value, top, axis=axis)
            elif name in ("past_feature", "past_mask"):
                small[name] = np.take(value, tokens, axis=2)
            else:
                small[name] = value
        return small, top

    def _scatter(self, stage: str, feeds: dict[str, np.ndarray], out: dict[str, np.ndarray],
                 top: np.ndarray) -> dict[str, np.ndarray]:
        full = self._carried(stage, feeds)
        for name, value in out.items():
            if _agent_axis(name) is not None:
                full[name][:, top] = value
            else:
                full[name] = value
        return full

    def _carried(self, stage: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Full-size outputs for the slots the K-slot graph does not see."""
        cfg = self.cfg
        if stage == "dreamer_step":
            anchor = feeds["agent_anchor"][0].astype(np.float64)
            anchor[:, 0:2] += anchor[:, 8:10] * cfg.dt
            gia = transform_anchors(anchor, invert_pose(feeds["ego_motion"][0].astype(np.float64)))
            return {"next_agent_anchor": gia[None].astype(np.float32),
                    "next_agent_feature": feeds["agent_feature"].copy(), "next_agent_score": feeds["agent_score"].copy()}
        here = np.broadcast_to(feeds["agent_anchor"][0, :, None, None, 0:2],
                               (cfg.num_agents, cfg.motion_modes, cfg.motion_steps, 2))
        return {"planner_agent_feature": feeds["agent_feature"].copy(), "motion": here[None].copy(),
                "motion_score": np.full((1, cfg.num_agents, cfg.motion_modes), 1.0 / cfg.motion_modes, np.float32)}
