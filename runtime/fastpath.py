"""The fast path: roll out the Sparse Dreamer and the FMP on the top-K agent slots only.

Once per frame, after the baseline head, :meth:`TopKSlots.select` picks the K most confident
occupied agent slots (fixed K, so the graphs keep static shapes; empty slots rank last; slot
order kept). The f-step rollout then runs in K-slot space: its state, its rollout cache
(seeded with those slots' history) and the dreamer and FMP graphs exported for K agent slots
(same weights). Each step's outputs are expanded back to every slot once
(:meth:`TopKSlots.expand`): occupied slots left out are carried forward by Global Instance
Alignment alone (constant velocity and ego motion, on the host in float64; empty slots keep
their padding), their features and scores stay as they were, and the FMP gives them no
motion of their own (their motion holds their position). Export validates this path at task
level.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .config import ModelConfig
from .contracts import CONTRACTS
from .geometry import invert_pose, transform_anchors
from .manifest import FAST_STAGES

# the dreamer and FMP outputs with an agent axis (axis 1, per the contracts): expanded to every slot
_CARRIED = tuple(t.name for stage in FAST_STAGES for t in CONTRACTS[stage].outputs if len(t.shape) > 1 and t.shape[1] == "A")


def gia_carry(anchors: np.ndarray, motion: np.ndarray, dt: float) -> np.ndarray:
    """Agent anchors ``[A, 11]`` advanced by their velocity over dt and expressed in the next ego
    frame ``motion = (dx, dy, dyaw)`` (Global Instance Alignment alone, float64)."""
    moved = np.array(anchors, dtype=np.float64)
    moved[:, 0:2] += moved[:, 8:10] * dt
    return transform_anchors(moved, invert_pose(np.asarray(motion, dtype=np.float64)))


class TopKSlots:
    """Selection, gathering and expansion of the fast path's K agent slots (module docstring)."""

    def __init__(self, cfg: ModelConfig, k: int):
        if not 0 < k <= cfg.num_agents:
            raise ValueError(f"top-k must be in [1, {cfg.num_agents}], got {k}")
        self.cfg, self.k = cfg, k
        self.small = replace(cfg, num_agents=k)  # the config of the K-slot graphs and rollout cache

    def select(self, mask: np.ndarray, score: np.ndarray) -> np.ndarray:
        """The K most confident occupied slots of ``mask``/``score [A]``, in slot order."""
        rank = np.where(mask, score, -1.0)
        return np.sort(np.argsort(-rank, kind="stable")[: self.k])

    def tokens(self, top: np.ndarray) -> np.ndarray:
        """Token indices of the K-slot frame: the kept agents, then every map element and the ego."""
        return np.concatenate([top, np.arange(self.cfg.num_agents, self.cfg.num_instances)])

    @staticmethod
    def gather(arrays: dict[str, np.ndarray], top: np.ndarray) -> dict[str, np.ndarray]:
        """Stage inputs ``[1, A, ...]`` named ``agent_*`` cut to the kept slots; the others as they are."""
        return {k: (np.take(v, top, axis=1) if k.startswith("agent_") else v) for k, v in arrays.items()}

    def expand(self, step: dict[str, np.ndarray], top: np.ndarray, carried: np.ndarray, feature: np.ndarray,
               score: np.ndarray) -> dict[str, np.ndarray]:
        """One rollout step's outputs (dreamer and FMP, K slots; ``features [K + M + 1, D]``) for every
        slot: the kept ones from ``step``, the others carried (``carried [A, 11]``: this step's GIA
        anchors; ``feature [A, D]`` and ``score [A]``: the current frame's)."""
        cfg = self.cfg
        a, modes, steps = cfg.num_agents, cfg.motion_modes, cfg.motion_steps
        here = carried[:, None, 0:2].astype(np.float32)  # np.repeat: much faster than copying a broadcast
        full = {"next_agent_anchor": carried[None].astype(np.float32), "next_agent_feature": feature[None].copy(),
                "next_agent_score": score[None].astype(np.float32),
                "planner_agent_feature": feature[None].copy(),
                "motion": np.repeat(here, modes * steps, axis=1).reshape(1, a, modes, steps, 2),
                "motion_score": np.full((1, a, modes), 1.0 / modes, np.float32)}
        out = dict(step)
        for name in _CARRIED:
            full[name][:, top] = step[name]
            out[name] = full[name]
        out["features"] = np.concatenate([full["planner_agent_feature"][0], step["features"][self.k:]])
        return out
