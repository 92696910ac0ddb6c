"""The fast path: roll out the Sparse Dreamer and the FMP on the top-K agent slots only.

Once per frame, after the baseline head, :meth:`TopKSlots.select` picks the K most confident
occupied agent slots (fixed K, so the graphs keep static shapes; empty slots rank last; slot
order kept). The f-step rollout then runs in K-slot space: its state, its rollout cache
(seeded with those slots' history) and the dreamer and FMP graphs exported for K agent slots
(same weights). Each step's outputs are expanded back to every slot once
(:meth:`TopKSlots.expand`): occupied slots left out are carried forward by Global Instance
Alignment alone (constant velocity and ego motion, on the host in float64; empty slots keep
their padding) and their features and scores stay as they were. Export validates this path at
task level.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .config import ModelConfig
from .contracts import CONTRACTS
from .geometry import invert_pose, transform_anchors
from .manifest import FAST_STAGES
from .spec import AGENT_ANCHOR_DIM, ANCHOR_VXY, ANCHOR_XY

# the dreamer and FMP outputs with an agent axis (axis 1, per the contracts): expanded to every slot
_CARRIED = tuple(t.name for stage in FAST_STAGES for t in CONTRACTS[stage].outputs
                 if len(t.shape) > 1 and t.shape[1] == "A")


def gia_carry(anchors: np.ndarray, motion: np.ndarray, dt: float) -> np.ndarray:
    """Agent anchors ``[A, 11]`` advanced by their velocity over dt and expressed in the next ego
    frame ``motion = (dx, dy, dyaw)`` (Global Instance Alignment alone, float64)."""
    moved = np.array(anchors, dtype=np.float64)
    moved[:, ANCHOR_XY] += moved[:, ANCHOR_VXY] * dt
    return transform_anchors(moved, invert_pose(np.asarray(motion, dtype=np.float64)))


class TopKSlots:
    """Selection, gathering and expansion of the fast path's K agent slots (module docstring).

    Gathered inputs and expanded outputs live in buffers allocated once (per rollout step for
    the expanded ones): what :meth:`gather` and :meth:`expand` return is valid until the next frame.
    """

    def __init__(self, cfg: ModelConfig, k: int):
        if not 0 < k <= cfg.num_agents:
            raise ValueError(f"top-k must be in [1, {cfg.num_agents}], got {k}")
        self.cfg, self.k = cfg, k
        self.small = replace(cfg, num_agents=k)  # the config of the K-slot graphs and rollout cache
        specs = {t.name: t for stage in FAST_STAGES for t in CONTRACTS[stage].outputs}
        # every step's outputs for every slot; planner_agent_feature lives in the caller's token buffer
        self._full = {name: np.zeros((cfg.future_steps, *specs[name].resolve(cfg)), specs[name].dtype)
                      for name in _CARRIED if name != "planner_agent_feature"}
        self._gathered: dict[str, np.ndarray] = {}
        self.carried = np.zeros((cfg.num_agents, AGENT_ANCHOR_DIM))  # left-out slots, moved by GIA step by step
        self.left_out = np.zeros(cfg.num_agents, bool)  # occupied slots not kept (empty ones stay padding)

    def select(self, mask: np.ndarray, score: np.ndarray) -> np.ndarray:
        """The K most confident occupied slots of ``mask``/``score [A]``, in slot order."""
        rank = np.where(mask, score, -1.0)
        return np.sort(np.argsort(-rank, kind="stable")[: self.k])

    def tokens(self, top: np.ndarray) -> np.ndarray:
        """Token indices of the K-slot frame: the kept agents, then every map element and the ego."""
        return np.concatenate([top, np.arange(self.cfg.num_agents, self.cfg.num_instances)])

    def gather(self, arrays: dict[str, np.ndarray], top: np.ndarray) -> dict[str, np.ndarray]:
        """Stage inputs ``[1, A, ...]`` named ``agent_*`` cut to the kept slots; the others as they are."""
        out = dict(arrays)
        for name, v in arrays.items():
            if name.startswith("agent_"):
                buf = self._gathered.get(name)
                if buf is None:
                    buf = self._gathered[name] = np.empty((v.shape[0], self.k, *v.shape[2:]), v.dtype)
                out[name] = np.take(v, top, axis=1, out=buf, mode="clip")
        return out

    def start(self, anchors: np.ndarray, mask: np.ndarray, top: np.ndarray) -> None:
        """The frame's left-out occupied slots and their anchors (``[A, 11]``), before the rollout."""
        self.carried[:] = anchors
        self.left_out[:] = mask
        self.left_out[top] = False

    def carry(self, motion: np.ndarray) -> None:
        """Move the left-out slots one step by GIA alone (``motion``: the step's ego motion)."""
        if self.left_out.any():
            self.carried[self.left_out] = gia_carry(self.carried[self.left_out], motion, self.cfg.dt)

    def expand(self, j: int, step: dict[str, np.ndarray], top: np.ndarray, feature: np.ndarray, score: np.ndarray,
               tokens: np.ndarray) -> dict[str, np.ndarray]:
        """Rollout step ``j``'s outputs (dreamer and FMP, K slots; ``features [K + M + 1, D]``) for every
        slot: the kept ones from ``step``, the others carried (:attr:`carried`; ``feature [A, D]`` and
        ``score [A]``: the current frame's). ``tokens [N, D]``: where the step's tokens for every slot go."""
        a = self.cfg.num_agents
        full = {name: buf[j] for name, buf in self._full.items()}
        full["planner_agent_feature"] = tokens[None, :a]
        full["next_agent_anchor"][0] = self.carried
        full["next_agent_feature"][0] = full["planner_agent_feature"][0] = feature
        full["next_agent_score"][0] = score
        out = dict(step)
        for name in _CARRIED:
            full[name][:, top] = step[name]
            out[name] = full[name]
        tokens[a:] = step["features"][self.k:]
        out["features"] = tokens
        return out
