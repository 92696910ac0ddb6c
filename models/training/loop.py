"""Staged training of the five stages: baseline head, world model, refiners.

Stages (each with its own AdamW, warm-up and cosine decay, gradient clipping):

1. **baseline** (``baseline_head``): SparseDrive's motion and planning losses.
2. **world** (``dreamer_step`` + ``future_planner``), the baseline frozen: the Sparse
   Dreamer and the FMP rolled out autoregressively for f steps exactly as
   ``runtime.rollout.Pipeline`` does at inference (the host functions ``ego_motion`` and
   ``next_ego_status`` on detached values, the rollout cache seeded from the history), with
   gradients through the whole f-step chain of instance states and actions; supervised by
   the forecast losses at every step, plus the FMP's plan and motion against the recorded
   futures seen from its predicted ego frame.
3. **refiners** (``motion_refiner`` + ``planning_refiner``), the world model frozen: the
   motion loss (on the refiner's learned modes alone, ``learned_only=True``: the forecast mode
   joins them at inference), the planning loss (optionally with the mode scores distilled from
   the baseline head's, ``LossWeights.plan_distill``, and L1 on the selected plan), and the
   Safety-Critical Loss on the selected plan (the one inference uses). They may train on their
   own scenes (``TrainConfig.refiner_data``): a refiner learns to correct the baseline head's
   errors, and on the scenes that head was trained on those errors are smaller than on new
   ones (stacking on held-out data).

**History.** Training streams scenes the way inference does (Sparse4D/SparseDrive's
streaming training): every batch row is a *stream* that walks one sequence keyframe by
keyframe and keeps its own ``runtime.imq.InstanceMemoryQueue``, into which the baseline
head's features (detached) are pushed after every step. The first keyframes of a scene
see an empty or short cache, later ones a full one, as at inference; a finished stream
takes the next sequence of a seeded shuffle and resets its cache.

**Model selection.** At its first step, every ``val_every`` steps and at its end a stage is
validated on the ``val`` scenes and each trained module keeps its weights from the step with
its lowest validation loss: the stage's total loss, but for a module whose own losses separate
from the others' (``SELECTED_ON``: the two refiners, which share no loss term), those alone.
Step 0 is the warm start, so a refiner that never validates better than the baseline head it
starts as (``warm_start``) ships as that copy.

**Determinism and resume.** Initial weights come from stage 1's seed, each stage's sequence
order from (its seed, rank, epoch); there is no other randomness. The training state (weights,
optimizer moments, every stream's position and memory queue, the loss history) is saved
as safetensors (tensors plus JSON metadata; loads without running code) and resuming
from it continues exactly where it stopped.

**Scaling out.** Under ``torchrun --nproc_per_node N`` every process streams its own
share of the sequences (``--batch`` rows each) and the objective is wrapped in
``DistributedDataParallel`` (gloo on CPU), which averages the gradients.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from sparseworld.runtime.config import ModelConfig, get_config
from sparseworld.runtime.contracts import EGO_STATUS_FIELDS, PLAN_STATUS_FIELDS
from sparseworld.runtime.errors import SparseWorldError
from sparseworld.runtime.geometry import compose_pose, relative_pose
from sparseworld.runtime.imq import InstanceMemoryQueue, RolloutCache
from sparseworld.runtime.rollout import (MAX_FRAME_GAP, ego_motion, next_ego_status, next_state, start_state,
                                        with_features)

from ..checkpoint import load_checkpoint, save_checkpoint
from ..layers import FFN, AttentionBlock, zero_init
from ..stages import build_stages
from . import losses as L
from . import schedule
from .anchors import fit_anchors, set_anchors
from .data import INPUT_FIELDS, DataConfig, SequenceKey, SequenceStore, collate, discover, length, record_at, \
    sequence_keys
from .scl import DEFAULT_THETA, forecast_boxes, mode_costs, motion_boxes

STATE_FORMAT = "sparseworld-train-state-3"  # 2: the memory queues keep map centroids; 3: a best step per module
STAGE_NAMES = {1: "baseline", 2: "world", 3: "refiners"}
TRAINED = {1: ("baseline_head",), 2: ("dreamer_step", "future_planner"), 3: ("motion_refiner", "planning_refiner")}
# the validation losses (LossWeights fields) that select a module on its own; the others: the stage's total
SELECTED_ON = {"motion_refiner": ("motion_reg", "motion_cls"),
               "planning_refiner": ("plan_reg", "plan_cls", "plan_selected_reg", "plan_status", "scl",
                                       "plan_safety_cls")}
SCL_MIN_SCORE = 0.3  # agents below this confidence are not obstacles of the Safety-Critical Loss
STATUS_TARGET = [EGO_STATUS_FIELDS.index(f) for f in PLAN_STATUS_FIELDS]  # the ego status fields plans predict


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in the checkpoint and the training state)."""

    config: str = "small"
    data: tuple[str, ...] = ()  # folders or files, each optionally suffixed @offsets (e.g. out/sumo@0,2)
    refiner_data: tuple[str, ...] = ()  # stage 3's training scenes, in the same form (empty: ``data``)
    val: tuple[str, ...] = ()  # validation scenes (model selection); never trained on
    stages: tuple[int, ...] = (1, 2, 3)
    steps: tuple[int, int, int] = schedule.STEPS
    batch: tuple[int, int, int] = schedule.BATCH  # rows per process and step
    lr: tuple[float, float, float] = schedule.LR
    weight_decay: float = schedule.WEIGHT_DECAY
    warmup: int = schedule.WARMUP
    clip: float = schedule.CLIP
    seed: tuple[int, int, int] = schedule.SEEDS  # data order per stage; stage 1's also the initial weights
    oracle_offsets: tuple[int, ...] = schedule.ORACLE_OFFSETS
    theta: float = DEFAULT_THETA
    val_every: int = schedule.VAL_EVERY  # steps between validations (0: only at the start and end of each stage)
    log_every: int = schedule.LOG_EVERY
    save_every: int = schedule.SAVE_EVERY
    cache: str = schedule.CACHE
    weights: L.LossWeights = field(default_factory=L.LossWeights)
    freeze: tuple[str, ...] = ()  # parameters ("stage.module...") starting with one of these stay as they start

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        d = json.loads(text)
        # a weight newer than the record: the term off (its default, or the value that turns it off)
        d["weights"] = L.LossWeights(**{**L.OFF_IN_OLDER_RECORDS, **d["weights"]})
        for k in ("data", "val", "stages", "steps", "batch", "lr", "oracle_offsets"):
            d[k] = tuple(d[k])
        d["refiner_data"] = tuple(d.get("refiner_data", ()))  # absent in records before it existed
        d["freeze"] = tuple(d.get("freeze", ()))  # absent in records before it existed
        d["seed"] = tuple(d["seed"]) if isinstance(d["seed"], list) else (d["seed"],) * 3  # one seed before
        return cls(**d)


# --------------------------------------------------------------------------------------
# distributed


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def _barrier(d: Dist) -> None:
    if d.world > 1:
        dist.barrier()


# --------------------------------------------------------------------------------------
# data sources and streams


def parse_sources(sources: tuple[str, ...], cfg: ModelConfig, oracle_offsets: tuple[int, ...]) -> list[SequenceKey]:
    """Sequence keys of ``PATH`` or ``PATH@k,k`` sources (default: all 5 keyframe offsets)."""
    keys: list[SequenceKey] = []
    for src in sources:
        path, _, offs = src.partition("@")
        try:
            offsets = tuple(int(k) for k in offs.split(",")) if "@" in src else (0, 1, 2, 3, 4)
        except ValueError:
            offsets = (-1,)
        if min(offsets) < 0:
            raise SparseWorldError(f"{src}: the keyframe offsets after '@' must be integers >= 0, e.g. {path}@0,2")
        found = sequence_keys(discover([path]), DataConfig(offsets=offsets, oracle_offsets=oracle_offsets), cfg)
        unused = sorted(set(offsets) - {k.offset for k in found}) if "@" in src else []
        if unused:  # offsets at or beyond every scene's keyframe stride (e.g. 2 Hz sources have only offset 0)
            raise SparseWorldError(f"{src}: no scene there has keyframe offset(s) {unused} (offsets run below the "
                                   "scene's keyframe stride: 0-4 at 10 Hz, 0 at 2 Hz)")
        keys += found
    return list(dict.fromkeys(keys))


class Streams:
    """``batch`` rows, each walking one sequence at a time with its own memory queue and rollout cache.

    ``cycle``: draw sequences forever from a seeded shuffle (training); otherwise walk the
    keys once, in order (validation), and let rows fall idle when they run out.
    """

    def __init__(self, store: SequenceStore, keys: list[SequenceKey], cfg: ModelConfig, batch: int, seed: int,
                 d: Dist = Dist(), cycle: bool = True):
        self.store, self.cfg, self.cycle = store, cfg, cycle
        self.keys = keys[d.rank::d.world] if cycle else keys
        if not self.keys:
            raise SparseWorldError(f"rank {d.rank}: no training sequences (sources hold {len(keys)} for "
                                   f"{d.world} processes)")
        self.seed, self.rank = seed, d.rank
        self.epoch, self.cursor = 0, 0
        self.order = self._order(0)
        self.seq = [-1] * batch
        self.pos = [0] * batch
        self.last_time = [math.nan] * batch
        self.imq = [InstanceMemoryQueue(cfg) for _ in range(batch)]
        self.rollout = [RolloutCache(cfg) for _ in range(batch)]
        self.done = False

    def _order(self, epoch: int) -> np.ndarray:
        if not self.cycle:
            return np.arange(len(self.keys))
        return np.random.default_rng([self.seed, self.rank, epoch]).permutation(len(self.keys))

    def _next_sequence(self) -> int:
        if self.cursor >= len(self.order):
            if not self.cycle:
                return -1
            self.epoch += 1
            self.cursor = 0
            self.order = self._order(self.epoch)
        k = int(self.order[self.cursor])
        self.cursor += 1
        return k

    def next(self) -> tuple[list[int], list[dict]]:
        """The next keyframe of every active row: (row indices, records)."""
        rows, records = [], []
        for b in range(len(self.seq)):
            tries = 0
            while self.seq[b] < 0 or self.pos[b] >= length(self.store.get(self.keys[self.seq[b]])):
                if self.seq[b] == -2:
                    break
                k = self._next_sequence()
                if k < 0:
                    self.seq[b] = -2  # idle for good
                    break
                self.seq[b], self.pos[b], self.last_time[b] = k, 0, math.nan
                self.imq[b].reset()
                tries += 1
                if tries > len(self.keys) + 1:
                    raise SparseWorldError("every training sequence is empty (no keyframe with a valid ego)")
            if self.seq[b] == -2:
                continue
            rec = record_at(self.store.get(self.keys[self.seq[b]]), self.pos[b])
            self.pos[b] += 1
            if not math.isnan(self.last_time[b]) and float(rec["time"]) - self.last_time[b] > MAX_FRAME_GAP:
                self.imq[b].reset()
            self.last_time[b] = float(rec["time"])
            rows.append(b)
            records.append(rec)
        self.done = not rows
        return rows, records

    # --- state for resume

    _RING = ("feature", "agent_anchor", "map_centroid", "mask", "track_id", "pose", "time")

    def state(self) -> tuple[dict, dict[str, torch.Tensor]]:
        meta = {"epoch": self.epoch, "cursor": self.cursor, "seq": self.seq, "pos": self.pos,
                "last_time": self.last_time, "count": [q.count for q in self.imq], "keys": len(self.keys)}
        tensors = {f"{name}.{b}": torch.from_numpy(np.ascontiguousarray(getattr(q, name)))
                   for b, q in enumerate(self.imq) for name in self._RING}
        return meta, tensors

    def load_state(self, meta: dict, tensors: dict[str, torch.Tensor]) -> None:
        if meta["keys"] != len(self.keys) or len(meta["seq"]) != len(self.seq):
            raise SparseWorldError(f"resume: the training state has {meta['keys']} sequences and {len(meta['seq'])} "
                                   f"rows, this run {len(self.keys)} and {len(self.seq)}: use the same data, "
                                   "--batch and number of processes")
        self.epoch, self.cursor = meta["epoch"], meta["cursor"]
        self.order = self._order(self.epoch)
        self.seq, self.pos, self.last_time = list(meta["seq"]), list(meta["pos"]), list(meta["last_time"])
        for b, q in enumerate(self.imq):
            for name in self._RING:
                getattr(q, name)[...] = tensors[f"{name}.{b}"].numpy()
            q.count = int(meta["count"][b])


# --------------------------------------------------------------------------------------
# host side of one step (numpy, per row): history feeds, pushes, rollout caches


def _copy_feeds(feeds: list[dict[str, np.ndarray]], names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.concatenate([f[k] for f in feeds])) for k in names}


def history_feeds(streams: Streams, rows: list[int], records: list[dict], cfg: ModelConfig) -> dict[str, torch.Tensor]:
    feeds = []
    for b, r in zip(rows, records):
        pts = r["map_anchor"].reshape(cfg.num_map, cfg.map_points, 2).astype(np.float64)
        f = streams.imq[b].feeds(r["pose"], float(r["time"]), r["track_id"], pts, r["map_mask"])
        feeds.append({k: v.copy() for k, v in f.items()})
    return _copy_feeds(feeds, ("past_feature", "past_agent_anchor", "past_mask"))


def _token_mask(r: dict) -> np.ndarray:
    return np.concatenate([r["agent_mask"], r["map_mask"], [True]])


def push_history(streams: Streams, rows: list[int], records: list[dict], features: np.ndarray, cfg: ModelConfig,
                 seed: bool) -> None:
    """After the baseline head: (seed the rollout caches from the history, then) push the frame."""
    for i, (b, r) in enumerate(zip(rows, records)):
        if seed:
            streams.rollout[b].seed(streams.imq[b])
        pts = r["map_anchor"].reshape(cfg.num_map, cfg.map_points, 2).astype(np.float64)
        streams.imq[b].push(features[i], r["agent_anchor"], pts, _token_mask(r), r["track_id"], r["pose"],
                            float(r["time"]))


def _tokens(agent: torch.Tensor, map_: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
    return torch.cat([agent, map_, ego[:, None]], 1)  # [B, N, D]


# --------------------------------------------------------------------------------------
# the objective of each stage (an nn.Module so that DDP can wrap it)


class Objective(nn.Module):
    """forward(batch, past, host) -> (loss, logs, baseline token features for the memory queue)."""

    def __init__(self, stages: dict[str, nn.Module], cfg: ModelConfig, tc: TrainConfig, stage: int):
        super().__init__()
        self.stages = nn.ModuleDict(stages)
        self.cfg, self.tc, self.stage = cfg, tc, stage

    def baseline(self, batch, past):
        s = self.stages["baseline_head"]
        names = s.contract.output_names
        feeds = {**batch, **past}
        out = s(*[feeds[k] for k in s.contract.input_names])
        return dict(zip(names, out))

    def forward(self, batch: dict, past: dict, host: tuple):
        w, cfg = self.tc.weights, self.cfg
        logs: dict[str, torch.Tensor] = {}
        grad = torch.is_grad_enabled()
        with torch.set_grad_enabled(grad and self.stage == 1):
            base = self.baseline(batch, past)
        features = _tokens(base["planner_agent_feature"], base["planner_map_feature"],
                           base["planner_ego_feature"]).detach().numpy()
        if self.stage == 1:
            return motion_plan_losses(base, base, batch, w, logs), logs, features
        streams, rows, records = host
        push_history(streams, rows, records, features, cfg, seed=True)
        with torch.set_grad_enabled(grad and self.stage == 2):
            steps = rollout(self.stages, cfg, batch, base, streams, rows, records, features)
        if self.stage == 2:
            loss = world_losses(steps, batch, cfg, w, logs)
            return loss, logs, features
        context = refiner_context(steps, batch, cfg)
        loss = refiner_losses(self.stages, context, batch, base, cfg, self.tc, logs)
        return loss, logs, features


def rollout(stages, cfg: ModelConfig, batch: dict, base: dict, streams: Streams, rows: list[int], records: list[dict],
            features: np.ndarray) -> list[dict]:
    """The f-step Sparse Dreamer + FMP rollout of ``runtime.rollout.Pipeline.step``, batched."""
    dreamer, fmp = stages["dreamer_step"], stages["future_planner"]
    state = start_state(batch, base)
    action = base["action"]
    status = batch["ego_status"].numpy().copy()
    pose0 = [r["pose"] for r in records]
    step_pose, step_time = list(pose0), [float(r["time"]) for r in records]
    step_features = features
    token_masks = [_token_mask(r) for r in records]
    caches = [streams.rollout[b] for b in rows]
    out = []
    for _ in range(cfg.future_steps):
        act = action.detach().numpy().astype(np.float64)
        motion = np.stack([ego_motion(a, cfg) for a in act])  # [B, 3]
        past = _copy_feeds([c.feeds(p, t, anchors=False) for c, p, t in zip(caches, step_pose, step_time)],
                           ("past_feature", "past_mask", "past_time", "past_pose"))
        feeds = {**state, **past, "action": action, "ego_motion": torch.from_numpy(motion.astype(np.float32))}
        dream = dict(zip(dreamer.contract.output_names, dreamer(*[feeds[k] for k in dreamer.contract.input_names])))
        anchors = state["agent_anchor"].detach().numpy().astype(np.float64)
        for i, c in enumerate(caches):
            c.push(step_features[i], anchors[i], token_masks[i], step_pose[i], step_time[i])
        step_pose = [compose_pose(p, mo) for p, mo in zip(step_pose, motion)]
        step_time = [t + cfg.dt for t in step_time]
        status = np.stack([next_ego_status(a, mo, s, cfg) for a, mo, s in zip(act, motion, status)])
        state = next_state(state, dream)
        past = _copy_feeds([c.feeds(p, t) for c, p, t in zip(caches, step_pose, step_time)],
                           ("past_feature", "past_agent_anchor", "past_mask"))
        feeds = {**state, **past, "ego_status": torch.from_numpy(status), "command": batch["command"]}
        plan = dict(zip(fmp.contract.output_names, fmp(*[feeds[k] for k in fmp.contract.input_names])))
        # the FMP's auxiliary motion head (training only) on the agent features it returned
        plan["motion"], plan["motion_score"] = fmp.motion(plan["planner_agent_feature"], state["agent_anchor"])
        state = with_features(state, plan)
        tokens = _tokens(plan["planner_agent_feature"], plan["planner_map_feature"], plan["planner_ego_feature"])
        step_features = tokens.detach().numpy()
        action = plan["action"]
        pose = np.stack([relative_pose(p0, p) for p0, p in zip(pose0, step_pose)])  # predicted ego pose in ego(t)
        out.append({**dream, **plan, "tokens": tokens, "pose": torch.from_numpy(pose.astype(np.float32))})
    return out


def world_losses(steps: list[dict], batch: dict, cfg: ModelConfig, w: L.LossWeights, logs: dict) -> torch.Tensor:
    """Forecast losses of every rollout step, and the FMP's plan and motion from its predicted frame."""
    b, m, q, p = batch["agent_mask"].shape[0], cfg.num_map, cfg.map_points, cfg.plan_steps
    bounds = cfg.frame_config().map_range
    sums = {k: 0.0 for k in ("agent_reg", "agent_cls", "map_reg", "map_cls", "fmp_plan_reg", "fmp_plan_cls",
                             "fmp_motion_reg")}
    for j, s in enumerate(steps):  # rollout step j + 1, ground-truth horizon index j
        valid_h = batch["future_valid"][:, j]
        anchor = L.carry_anchors(s["next_agent_anchor"], s["pose"])
        reg, cls = L.agent_forecast_loss(anchor, s["next_agent_score"], batch["agent_target"][:, j],
                                         batch["agent_found"][:, j], batch["agent_mask"] & valid_h[:, None])
        sums["agent_reg"], sums["agent_cls"] = sums["agent_reg"] + reg, sums["agent_cls"] + cls
        pts = L.carry_points(s["next_map_anchor"].reshape(b, m, q, 2), s["pose"])
        reg, cls = L.map_forecast_loss(pts, s["next_map_score"], batch["map_target"][:, j], batch["map_found"][:, j],
                                       batch["map_mask"] & valid_h[:, None], bounds, batch["ego_future_pose"][:, j])
        sums["map_reg"], sums["map_cls"] = sums["map_reg"] + reg, sums["map_cls"] + cls
        # the FMP at time (j + 1) dt: its plan step k is the recorded ego position of index j + 1 + k
        shift = j + 1
        target = torch.zeros(b, p, 2)
        mask = torch.zeros(b, p, dtype=torch.bool)
        if shift < p:
            target[:, :p - shift] = L.local_points(batch["ego_future"][:, shift:], s["pose"])
            mask[:, :p - shift] = batch["ego_future_mask"][:, shift:]
        reg, cls = L.plan_loss(s["plan"], s["plan_score"], batch["command"], target, mask)
        sums["fmp_plan_reg"], sums["fmp_plan_cls"] = sums["fmp_plan_reg"] + reg, sums["fmp_plan_cls"] + cls
        t_all = cfg.motion_steps
        fut = torch.zeros_like(batch["agent_future"])
        fmask = torch.zeros_like(batch["agent_future_mask"])
        fut[:, :, :t_all - shift] = L.local_points(batch["agent_future"][:, :, shift:], s["pose"])
        fmask[:, :, :t_all - shift] = batch["agent_future_mask"][:, :, shift:]
        reg, _ = L.motion_loss(s["motion"], s["motion_score"], fut, fmask, batch["agent_mask"], batch["agent_class"],
                               w.motion_pedestrian)
        sums["fmp_motion_reg"] = sums["fmp_motion_reg"] + reg
    f = len(steps)
    for k, v in sums.items():
        logs[k] = v / f
    return (w.agent_reg * logs["agent_reg"] + w.agent_cls * logs["agent_cls"] + w.map_reg * logs["map_reg"]
            + w.map_cls * logs["map_cls"] + w.future_plan_reg * (logs["fmp_plan_reg"] + 0.5 * logs["fmp_motion_reg"])
            + w.future_plan_cls * logs["fmp_plan_cls"])


def refiner_context(steps: list[dict], batch: dict, cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """The refiners' future context, as the Pipeline builds it (carried into the current ego frame)."""
    b, f = batch["agent_mask"].shape[0], cfg.future_steps
    token_mask = torch.cat([batch["agent_mask"], batch["map_mask"], torch.ones(b, 1, dtype=torch.bool)], 1)
    return {"future_feature": torch.stack([s["tokens"] for s in steps], 1),
            "future_mask": token_mask[:, None].expand(b, f, -1).contiguous(),
            "future_agent_anchor": torch.stack([L.carry_anchors(s["next_agent_anchor"], s["pose"]) for s in steps], 1),
            "future_pose": torch.stack([s["pose"] for s in steps], 1)}


def refiner_losses(stages, ctx: dict, batch: dict, base: dict, cfg: ModelConfig, tc: TrainConfig,
                   logs: dict) -> torch.Tensor:
    w = tc.weights
    mr, pr = stages["motion_refiner"], stages["planning_refiner"]
    cur = with_features({k: batch[k] for k in INPUT_FIELDS}, base)
    feeds = {**cur, **ctx}
    # the learned modes alone: winner-take-all with the forecast mode among them did worse (run14)
    motion = dict(zip(mr.contract.output_names, mr(*[feeds[k] for k in mr.contract.input_names], learned_only=True)))
    plan = dict(zip(pr.contract.output_names, pr(*[feeds[k] for k in pr.contract.input_names])))
    loss = motion_plan_losses(motion, plan, batch, w, logs, teacher=base["plan_score"])
    selected = L.selected_plan(plan["plan"], plan["plan_score"], batch["command"])  # [B, P, 2]
    logs["plan_selected_reg"] = L.trajectory_l1(selected, batch["ego_future"], batch["ego_future_mask"])
    loss = loss + w.plan_selected_reg * logs["plan_selected_reg"]
    # obstacles: the current agents along the world model's forecast and along the baseline's best motion
    # mode (as Adaptive Trajectory Selection does); each plan keeps the worse of the two
    obstacle = (batch["agent_mask"] & (batch["agent_score"] >= SCL_MIN_SCORE))[:, None].expand(-1, cfg.plan_steps, -1)
    forecasts = (forecast_boxes(batch["agent_anchor"], ctx["future_agent_anchor"], cfg.plan_steps, cfg.dt),
                 motion_boxes(base["motion"], base["motion_score"], batch["agent_anchor"], cfg.plan_steps))
    cost_of = partial(mode_costs, ego_size=batch["ego_size"], center_offset=batch["center_offset"],
                      forecasts=forecasts, agent_mask=obstacle, theta=tc.theta)
    if w.plan_safety_cls:  # every mode's SCL, the selected one's with its gradient
        trajs, probs = L.command_plans(plan["plan"], plan["plan_score"], batch["command"])  # [B, Kp, P, 2], [B, Kp]
        cost = cost_of(trajs)  # [B, Kp]
        logs["scl"] = cost.gather(1, L.selected_mode(probs)[:, None]).mean()
        # the scores learn the cost: the expected SCL under the command's mode probabilities (cost detached)
        logs["plan_safety_cls"] = (probs * cost.detach()).sum(-1).mean()
        loss = loss + w.plan_safety_cls * logs["plan_safety_cls"]
    else:
        logs["scl"] = cost_of(selected[:, None]).mean()
    return loss + w.scl * logs["scl"]


def selection_loss(name: str, res: dict[str, float], w: L.LossWeights) -> float:
    """The validation loss that selects module ``name``'s weights (``SELECTED_ON``), from the
    validation means ``res``."""
    terms = SELECTED_ON.get(name)
    return res["loss"] if terms is None else sum(getattr(w, k) * res[k] for k in terms if getattr(w, k))


def motion_plan_losses(motion: dict, plan: dict, batch: dict, w: L.LossWeights, logs: dict,
                       teacher: torch.Tensor | None = None) -> torch.Tensor:
    """SparseDrive's motion and planning losses (stage 1 on the baseline head's outputs, stage 3 on
    the refiners', the plan scores distilled from ``teacher``, the baseline head's, by the share
    ``w.plan_distill``), logged and weighted."""
    agent_ok = batch["agent_mask"] & (batch["track_id"] >= 0)
    logs["motion_reg"], logs["motion_cls"] = L.motion_loss(motion["motion"], motion["motion_score"],
                                                           batch["agent_future"], batch["agent_future_mask"], agent_ok,
                                                           batch["agent_class"], w.motion_pedestrian)
    logs["plan_reg"], logs["plan_cls"] = L.plan_loss(plan["plan"], plan["plan_score"], batch["command"],
                                                     batch["ego_future"], batch["ego_future_mask"], teacher,
                                                     w.plan_distill)
    logs["plan_status"] = L.status_loss(plan["plan_status"], batch["ego_status"][:, STATUS_TARGET])
    return (w.motion_reg * logs["motion_reg"] + w.motion_cls * logs["motion_cls"] + w.plan_reg * logs["plan_reg"]
            + w.plan_cls * logs["plan_cls"] + w.plan_status * logs["plan_status"])


# --------------------------------------------------------------------------------------
# warm starts


def zero_residuals(module: nn.Module) -> None:
    """Zero the last projection of every residual branch: the module starts as the identity."""
    for m in module.modules():
        if isinstance(m, AttentionBlock):
            zero_init(m.attn.out)
        elif isinstance(m, FFN):
            zero_init(m.net[-1])


def _copy(dst: nn.Module, src: nn.Module) -> None:
    dst.load_state_dict(src.state_dict())


def warm_start(stages: dict, stage: int) -> None:
    """Initialise the stages a stage trains from the baseline head it builds on.

    - stage 2: the Future Motion Planner starts as a copy of the baseline head's planner
      (same layers and heads, its own weights from then on); the dreamer starts at GIA
      (its heads are zero-initialised by the model);
    - stage 3: each refiner starts as the identity on the baseline's features (every residual
      branch's last projection zeroed, the attention and FFN layers otherwise copied from the
      baseline planner) with the baseline's motion / planning head, so that before training
      the refined motion and plan equal the baseline's (the motion but for its forecast mode,
      ``MotionHead``), and training refines them.
    """
    base = stages["baseline_head"]
    if stage == 2:
        fmp = stages["future_planner"]
        _copy(fmp.core, base.core)
        _copy(fmp.motion, base.motion)
        _copy(fmp.plan, base.plan)
    elif stage == 3:
        mr, pr = stages["motion_refiner"], stages["planning_refiner"]
        for name in ("agent_pos", "map_pos"):
            _copy(getattr(mr.core, name), getattr(base.core, name))
        mr.core.null_key.data.copy_(base.core.null_key.data)
        if mr.core.context_time.shape == base.core.context_time.shape:
            mr.core.context_time.data.copy_(base.core.context_time.data)
        for dst, src in zip(mr.core.layers, base.core.layers):
            _copy(dst, src)
        zero_residuals(mr.core)
        _copy(mr.motion, base.motion)
        zero_residuals(pr)
        _copy(pr.plan, base.plan)


# --------------------------------------------------------------------------------------
# the trainer


def lr_at(step: int, steps: int, base: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 5% of ``base``."""
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(steps - warmup, 1)
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


class Trainer:
    """Runs the selected stages; saves the checkpoint and the training state; resumes."""

    def __init__(self, tc: TrainConfig, out: str | Path, state_path: str | Path | None = None,
                 init: str | Path | None = None, threads: int | None = None, progress: bool = True,
                 d: Dist | None = None, config: ModelConfig | None = None):
        """``config``: the model's (a resumed state's own); default the preset ``tc.config`` names."""
        self.tc, self.out = tc, Path(out)
        self.state_path = Path(state_path) if state_path else default_state_path(self.out)
        self.d = d or init_distributed()
        if threads:
            torch.set_num_threads(threads)
        self.progress = progress and self.d.main
        self.cfg = config or get_config(tc.config)
        if init:
            cfg, self.stages, _ = load_checkpoint(init)
            if cfg.name != self.cfg.name:
                raise SparseWorldError(f"--init {init}: checkpoint config '{cfg.name}' differs from --config "
                                       f"'{self.cfg.name}'")
            if cfg != self.cfg:  # a checkpoint made before the preset changed: it keeps its own config
                changed = [f"{k} {v} (preset {getattr(self.cfg, k)})" for k, v in cfg.to_dict().items()
                           if v != getattr(self.cfg, k)]
                if self.d.main:
                    print(f"--init {init}: trains the checkpoint's config, which differs from the preset "
                          f"'{cfg.name}' in {', '.join(changed)}", file=sys.stderr)
                self.cfg = cfg
        else:
            self.stages = build_stages(self.cfg, seed=tc.seed[0])
        names = [f"{n}.{k}" for n, s in self.stages.items() for k, _ in s.named_parameters()]
        unknown = [f for f in tc.freeze if not any(n.startswith(f) for n in names)]
        if unknown:
            raise SparseWorldError(f"--freeze {unknown[0]}: no parameter starts with it (e.g. {names[0]})")
        self.store = SequenceStore(tc.cache, self.cfg, DataConfig(oracle_offsets=tc.oracle_offsets))
        self.keys = parse_sources(tc.data, self.cfg, tc.oracle_offsets)
        self.refiner_keys = (parse_sources(tc.refiner_data, self.cfg, tc.oracle_offsets) if tc.refiner_data
                             else self.keys)
        self.val_keys = parse_sources(tuple(f"{v}@0" if "@" not in v else v for v in tc.val), self.cfg,
                                      tc.oracle_offsets) if tc.val else []
        overlap = {k.file for k in self.keys + self.refiner_keys} & {k.file for k in self.val_keys}
        if overlap:
            raise SparseWorldError(f"validation scenes are also training scenes: {sorted(overlap)[:3]}")
        self.history: list[dict] = []  # logged loss means
        self.val_history: list[dict] = []
        self.stage_index, self.step = 0, 0  # position in tc.stages, step within it
        self.elapsed = 0.0
        self.info_extra: dict = {}
        self.streams: Streams | None = None
        self.optim: torch.optim.Optimizer | None = None
        self.best: dict[str, tuple[float, dict, int]] = {}  # per module: (validation loss, its weights, step)
        self._pending_optim = self._pending_streams = self._pending_best = None  # set by resume()
        self.anchors_fitted = init is not None  # a checkpoint brings its anchors

    # --- setup of a stage

    def _trainable(self, stage: int) -> list[nn.Parameter]:
        """The stage's parameters, less those ``tc.freeze`` names; only these get gradients."""
        for name, s in self.stages.items():
            s.requires_grad_(name in TRAINED[stage])
        out = []
        for name in TRAINED[stage]:
            for key, p in self.stages[name].named_parameters():
                p.requires_grad_(not f"{name}.{key}".startswith(self.tc.freeze))
                out += [p] if p.requires_grad else []
        return out

    def _begin_stage(self, stage: int) -> None:
        i = stage - 1
        if self.step == 0 and self._pending_optim is None:
            warm_start(self.stages, stage)
        params = self._trainable(stage)
        self.optim = torch.optim.AdamW(params, lr=self.tc.lr[i], weight_decay=self.tc.weight_decay)
        self.objective = Objective(dict(self.stages), self.cfg, self.tc, stage)
        self.model = self.objective
        if self.d.world > 1:
            self.model = nn.parallel.DistributedDataParallel(self.objective, find_unused_parameters=True)
        keys = self.refiner_keys if stage == 3 else self.keys
        self.streams = Streams(self.store, keys, self.cfg, self.tc.batch[i], self.tc.seed[i] * 1000 + stage, self.d)
        self.best = {}

    def fit_anchors(self) -> None:
        """k-means mode anchors from the offset-0 training sequences (rank 0; broadcast to the others)."""
        if self.d.main:
            keys = [k for k in self.keys if k.offset == 0] or self.keys
            records = [record_at(seq, i) for k in tqdm(keys, desc="anchors", unit="seq", disable=not self.progress,
                                                       file=sys.stderr)
                       for seq in [self.store.get(k)] for i in range(length(seq))]
            motion, plan, counts = fit_anchors(records, self.cfg, self.tc.seed[0])
            self.info_extra["anchors"] = counts
        else:
            motion = torch.zeros(self.cfg.motion_modes, self.cfg.motion_steps, 2)
            plan = torch.zeros(self.cfg.num_commands, self.cfg.plan_modes, self.cfg.plan_steps, 2)
        if self.d.world > 1:
            dist.broadcast(motion, 0)
            dist.broadcast(plan, 0)
        set_anchors(self.stages, motion, plan)
        self.anchors_fitted = True

    # --- running

    def global_step(self) -> int:
        """Optimizer steps taken over all stages of this run."""
        return sum(self.tc.steps[s - 1] for s in self.tc.stages[:self.stage_index]) + self.step

    def run(self, until: int | None = None) -> Path | None:
        """Run the remaining stages; with ``until``, stop after that many steps in all (saving the
        training state, returning None) so that ``Trainer.resume`` can continue."""
        start = time.perf_counter() - self.elapsed
        if not self.anchors_fitted and 1 in self.tc.stages and self.stage_index == 0 and self.step == 0:
            self.fit_anchors()
        resumed_optim = self._pending_optim
        while self.stage_index < len(self.tc.stages):
            stage = self.tc.stages[self.stage_index]
            self._begin_stage(stage)
            if resumed_optim is not None:
                self.optim.load_state_dict(resumed_optim)
                self.streams.load_state(*self._pending_streams)
                self.best = self._pending_best or {}
                resumed_optim = self._pending_optim = None
            if not self._run_stage(stage, start, until):
                self.elapsed = time.perf_counter() - start
                if self.d.main:
                    self.save_state()
                else:
                    self._gather_streams()
                _barrier(self.d)
                return None
            self.stage_index += 1
            self.step = 0
        self.elapsed = time.perf_counter() - start
        if self.d.main:
            self.save_checkpoint()
            self.save_state()
        _barrier(self.d)
        return self.out

    def _run_stage(self, stage: int, start: float, until: int | None = None) -> bool:
        """Train one stage to its end (True) or until the global step ``until`` (False)."""
        i = stage - 1
        steps = self.tc.steps[i]
        bar = tqdm(total=steps, initial=self.step, desc=f"stage {stage} {STAGE_NAMES[stage]}", unit="step",
                   disable=not self.progress, file=sys.stderr, dynamic_ncols=True)
        window: dict[str, list[float]] = {}
        while self.step < steps:
            if until is not None and self.global_step() >= until:
                bar.close()
                return False
            if self.val_keys and self.step == 0:  # the warm start is a candidate too (once, also on resume)
                self._validate(stage, start)
            lr = lr_at(self.step, steps, self.tc.lr[i], self.tc.warmup)
            for g in self.optim.param_groups:
                g["lr"] = lr
            logs = self.train_step(stage)
            for k, v in logs.items():
                window.setdefault(k, []).append(v)
            self.step += 1
            bar.update()
            bar.set_postfix({k: f"{np.mean(v[-20:]):.3f}" for k, v in window.items() if k in _SHOWN}, refresh=False)
            if self.step % self.tc.log_every == 0 or self.step == steps:
                self.history.append({"stage": stage, "step": self.step, "lr": lr,
                                     "seconds": round(time.perf_counter() - start, 1),
                                     **{k: float(np.mean(v)) for k, v in window.items()}})
                window = {}
            if self.val_keys and self.tc.val_every and self.step % self.tc.val_every == 0 and self.step < steps:
                self._validate(stage, start)
            if self.tc.save_every and self.step % self.tc.save_every == 0 and self.step < steps:
                self.elapsed = time.perf_counter() - start
                if self.d.main:
                    self.save_state()
                else:
                    self._gather_streams()
        bar.close()
        if self.val_keys:
            self._validate(stage, start, final=True)
        return True

    def train_step(self, stage: int) -> dict[str, float]:
        rows, records = self.streams.next()
        batch = collate(records)
        past = history_feeds(self.streams, rows, records, self.cfg)
        self.optim.zero_grad(set_to_none=True)
        loss, logs, features = self.model(batch, past, (self.streams, rows, records))
        if stage == 1:
            push_history(self.streams, rows, records, features, self.cfg, seed=False)
        loss.backward()
        params = [p for g in self.optim.param_groups for p in g["params"]]
        gnorm = torch.nn.utils.clip_grad_norm_(params, self.tc.clip)
        if not torch.isfinite(gnorm):  # the same on every process (DDP averages the gradients first)
            bad = [k for k, v in {**logs, "loss": loss}.items() if not torch.isfinite(v)]
            raise SparseWorldError(
                f"stage {stage} ({STAGE_NAMES[stage]}) step {self.step + 1}: non-finite gradient "
                f"(non-finite loss terms: {', '.join(bad) or 'none'}); the weights were not updated. Lower this "
                f"stage's --lr (now {self.tc.lr[stage - 1]:g}), or resume from the last training state "
                f"({self.state_path}, saved every --save-every steps)")
        self.optim.step()
        out = {k: float(v.detach()) for k, v in logs.items()}
        out["loss"] = float(loss.detach())
        out["grad_norm"] = float(gnorm)
        return out

    # --- validation (model selection on held-out scenes)

    @torch.no_grad()
    def validate(self, stage: int) -> dict[str, float]:
        """Mean losses of ``stage`` over the validation sequences, each walked once from an empty cache."""
        streams = Streams(self.store, self.val_keys, self.cfg, self.tc.batch[stage - 1], 0, cycle=False)
        objective = Objective(dict(self.stages), self.cfg, self.tc, stage)
        sums: dict[str, float] = {}
        n = 0
        while True:
            rows, records = streams.next()
            if not rows:
                break
            batch = collate(records)
            past = history_feeds(streams, rows, records, self.cfg)
            loss, logs, features = objective(batch, past, (streams, rows, records))
            if stage == 1:
                push_history(streams, rows, records, features, self.cfg, seed=False)
            for k, v in {**logs, "loss": loss}.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(rows)
            n += len(rows)
        return {k: v / max(n, 1) for k, v in sums.items()} | {"frames": n}

    def _validate(self, stage: int, start: float, final: bool = False) -> None:
        res = self.validate(stage)
        self.val_history.append({"stage": stage, "step": self.step, "seconds": round(time.perf_counter() - start, 1),
                                 **res})
        if self.progress:
            tqdm.write(f"val stage {stage} step {self.step}: " + ", ".join(
                f"{k} {v:.3f}" for k, v in res.items() if k != "frames"), file=sys.stderr)
        for n in TRAINED[stage]:
            loss = selection_loss(n, res, self.tc.weights)
            if n not in self.best or loss < self.best[n][0]:
                self.best[n] = (loss, {k: v.clone() for k, v in self.stages[n].state_dict().items()}, self.step)
        if final:  # model selection: each module's best validated weights
            for n, (_, weights, step) in self.best.items():
                if step != self.step:
                    self.stages[n].load_state_dict(weights)
            self.val_history[-1]["selected_steps"] = {n: b[2] for n, b in self.best.items()}

    # --- checkpoint and training state

    def info(self) -> dict:
        return {"train_config": json.loads(self.tc.to_json()), "stages_done": list(self.tc.stages[:self.stage_index]),
                "wall_seconds": round(self.elapsed, 1), "processes": self.d.world, "loss_history": self.history,
                "val_history": self.val_history, "sequences": len(self.keys),
                "refiner_sequences": len(self.refiner_keys), **self.info_extra}

    def save_checkpoint(self, path: str | Path | None = None) -> None:
        path = Path(path or self.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(path, self.cfg, self.stages, self.info())

    def _gather_streams(self):
        meta, tensors = self.streams.state()
        if self.d.world == 1:
            return [(meta, tensors)]
        got = [None] * self.d.world
        dist.all_gather_object(got, (meta, {k: v.numpy() for k, v in tensors.items()}))
        return [(m, {k: torch.from_numpy(v) for k, v in t.items()}) for m, t in got]

    def save_state(self) -> None:
        """Weights, optimizer moments, stream positions and memory queues (safetensors + JSON metadata)."""
        tensors = {f"model.{name}.{k}": v.detach().contiguous().clone() for name, s in self.stages.items()
                   for k, v in s.state_dict().items()}
        optim_meta = None
        if self.optim is not None and self.stage_index < len(self.tc.stages):
            sd = self.optim.state_dict()
            for pid, st in sd["state"].items():
                for k, v in st.items():
                    tensors[f"optim.{pid}.{k}"] = v.detach().clone().reshape(v.shape)
            optim_meta = {"param_groups": sd["param_groups"], "ids": sorted(sd["state"])}
        streams_meta = []
        if self.streams is not None and self.stage_index < len(self.tc.stages):
            for r, (meta, t) in enumerate(self._gather_streams()):
                streams_meta.append(meta)
                tensors.update({f"streams.{r}.{k}": v for k, v in t.items()})
        if self.stage_index < len(self.tc.stages):
            for n, (_, sd, _) in self.best.items():
                tensors.update({f"best.{n}.{k}": v for k, v in sd.items()})
        meta = {"format": STATE_FORMAT, "config": json.dumps(self.cfg.to_dict()), "train": self.tc.to_json(),
                "progress": json.dumps({"stage_index": self.stage_index, "step": self.step,
                                        "anchors_fitted": self.anchors_fitted, "elapsed": self.elapsed,
                                        "world": self.d.world, "history": self.history,
                                        "val_history": self.val_history, "info_extra": self.info_extra,
                                        "optim": optim_meta, "streams": streams_meta,
                                        "best": {n: [b[0], b[2]] for n, b in self.best.items()}})}
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.state_path.with_suffix(".tmp")
        save_file(tensors, str(tmp), metadata=meta)
        os.replace(tmp, self.state_path)

    @classmethod
    def resume(cls, path: str | Path, out: str | Path, threads: int | None = None, progress: bool = True,
               d: Dist | None = None, **overrides) -> "Trainer":
        """A trainer that continues the training state at ``path`` exactly where it stopped."""
        path = Path(path)
        if not path.is_file():
            raise SparseWorldError(f"resume: no training state at {path}")
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        if meta.get("format") != STATE_FORMAT:
            raise SparseWorldError(f"resume: {path} is not a training state (format {meta.get('format')!r}); "
                                   "to start from a model checkpoint use --init")
        tc = TrainConfig.from_json(meta["train"])
        if overrides:
            tc = replace(tc, **overrides)
        t = cls(tc, out, state_path=path, threads=threads, progress=progress, d=d,
                config=ModelConfig.from_dict(json.loads(meta["config"])))
        prog = json.loads(meta["progress"])
        if prog["world"] != t.d.world:
            raise SparseWorldError(f"resume: the state was written by {prog['world']} processes, this run has "
                                   f"{t.d.world}")
        for name, s in t.stages.items():
            s.load_state_dict({k[len(name) + 7:]: v for k, v in tensors.items() if k.startswith(f"model.{name}.")})
        t.stage_index, t.step = prog["stage_index"], prog["step"]
        t.anchors_fitted, t.elapsed = prog["anchors_fitted"], prog["elapsed"]
        t.history, t.val_history, t.info_extra = prog["history"], prog["val_history"], prog["info_extra"]
        t._pending_optim = None
        t._pending_best = None
        if prog["optim"] is not None:
            state = {pid: {k[len(f"optim.{pid}."):]: v for k, v in tensors.items() if k.startswith(f"optim.{pid}.")}
                     for pid in prog["optim"]["ids"]}
            t._pending_optim = {"state": state, "param_groups": prog["optim"]["param_groups"]}
            r = t.d.rank
            t._pending_streams = (prog["streams"][r], {k[len(f"streams.{r}."):]: v for k, v in tensors.items()
                                                       if k.startswith(f"streams.{r}.")})
            t._pending_best = {n: (loss, {k[len(f"best.{n}."):]: v for k, v in tensors.items()
                                          if k.startswith(f"best.{n}.")}, step)
                               for n, (loss, step) in prog["best"].items()}
        return t


_SHOWN = ("loss", "motion_reg", "plan_reg", "agent_reg", "agent_cls", "map_reg", "map_cls", "scl")


def default_state_path(out: Path) -> Path:
    return out.with_name(out.stem + ".train-state.safetensors")
