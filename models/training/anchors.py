"""Mode anchors by k-means over training trajectories, as SparseDrive builds them.

- Agent motion anchors ``[K, T, 2]``: the recorded futures of agents with a complete 6 s
  future, each expressed in its own heading frame (origin at its current centre, x along
  its current heading), clustered into K modes.
- Ego plan anchors ``[C, Kp, P, 2]``: the recorded ego futures with a complete 3 s future,
  per driving command, clustered into Kp modes each. A command with fewer trajectories
  than modes keeps the default anchors for the modes it cannot fill.

The anchors are written into the ``anchors`` buffers of every MotionHead (baseline head,
Future Motion Planner, motion refiner) and PlanHead (baseline head, FMP, planning
refiner) before stage 1, so they travel with the checkpoint.
"""
from __future__ import annotations

import numpy as np
import torch

from sparseworld.runtime.config import ModelConfig

from ..planner import MotionHead, PlanHead, default_motion_anchors, default_plan_anchors


def kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 50) -> np.ndarray:
    """Centres ``[k, D]`` of ``x [N, D]`` (k-means++ start, Lloyd iterations; N >= k)."""
    rng = np.random.default_rng(seed)
    x = x.astype(np.float64)
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - np.asarray(centres)[None]) ** 2).sum(-1), axis=1)
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(x), 1.0 / len(x))
        centres.append(x[rng.choice(len(x), p=p)])
    c = np.asarray(centres)
    for _ in range(iters):
        assign = ((x[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([x[assign == j].mean(0) if (assign == j).any() else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c


def _sample(x: np.ndarray, limit: int, seed: int) -> np.ndarray:
    if len(x) <= limit:
        return x
    return x[np.random.default_rng(seed).choice(len(x), limit, replace=False)]


def motion_samples(records: list[dict]) -> np.ndarray:
    """Complete agent futures ``[N, T, 2]`` in each agent's heading frame."""
    out = []
    for r in records:
        ok = r["agent_mask"] & (r["track_id"] >= 0) & r["agent_future_mask"].all(-1)
        for s in np.flatnonzero(ok):
            a = r["agent_anchor"][s]
            c, sn = float(a[7]), float(a[6])
            rel = r["agent_future"][s] - a[None, 0:2]
            out.append(np.stack([c * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + c * rel[:, 1]], -1))
    return np.asarray(out, dtype=np.float64).reshape(-1, *records[0]["agent_future"].shape[1:])


def fit_anchors(records: list[dict], cfg: ModelConfig, seed: int = 0, limit: int = 20000):
    """(motion anchors ``[K, T, 2]``, plan anchors ``[C, Kp, P, 2]``, counts) from training records."""
    k, t = cfg.motion_modes, cfg.motion_steps
    motion = default_motion_anchors(cfg).numpy().astype(np.float64)
    trajs = _sample(motion_samples(records), limit, seed)
    if len(trajs) >= k:
        motion = kmeans(trajs.reshape(len(trajs), -1), k, seed).reshape(k, t, 2)
        motion = motion[np.argsort(np.linalg.norm(motion[:, -1], axis=-1))]  # slow to fast
    plan = default_plan_anchors(cfg).numpy().astype(np.float64)
    counts = {"motion": int(len(trajs))}
    for c in range(cfg.num_commands):
        ego = np.asarray([r["ego_future"] for r in records if r["command"] == c and r["ego_future_mask"].all()])
        counts[f"plan_command_{c}"] = int(len(ego))
        ego = _sample(ego, limit, seed)
        kp = min(cfg.plan_modes, len(ego))
        if kp:
            centres = kmeans(ego.reshape(len(ego), -1), kp, seed).reshape(kp, cfg.plan_steps, 2)
            plan[c, :kp] = centres[np.argsort(np.linalg.norm(centres[:, -1], axis=-1))]
    return torch.tensor(motion, dtype=torch.float32), torch.tensor(plan, dtype=torch.float32), counts


def set_anchors(stages: dict, motion: torch.Tensor, plan: torch.Tensor) -> int:
    """Write the anchors into every MotionHead / PlanHead of the stages; returns how many heads."""
    n = 0
    for stage in stages.values():
        for mod in stage.modules():
            if isinstance(mod, MotionHead):
                mod.anchors.copy_(motion)
                n += 1
            elif isinstance(mod, PlanHead):
                mod.anchors.copy_(plan)
                n += 1
    return n
