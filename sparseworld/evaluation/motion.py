"""Motion prediction metrics: minADE, minFDE, miss rate and EPA, as SparseDrive evaluates them.

Follows SparseDrive's ``evaluation/motion/motion_utils.py`` (UniAD's protocol on the
nuScenes devkit): classes are grouped into ``car`` (vehicles and cyclists) and
``pedestrian`` and kept within the nuScenes class range (50 m, 40 m); per group,
detections by descending score take the nearest free ground-truth centre within 2 m.
For a true positive, over the ground truth's valid future steps (12 x 0.5 s):
minADE = min over modes of the mean displacement, minFDE = min over modes of the
displacement at the last valid step, miss = (min over modes of the maximum displacement)
> 2 m. Each is reported like a nuScenes TP error (running mean over the true positives
read along the precision/recall curve, averaged from 10% recall to the highest reached; tied
scores, as on oracle inputs, one point of it: ``matching``).
EPA (UniAD): a second matching in which a detection takes its nearest free ground truth
only if it is within 2 m *and* its minFDE to it is below 2 m (a hit), then
EPA = (hits - 0.5 x false positives of the first matching) / ground truths.

Deviation: a true positive whose ground truth has no valid future step is left out of
minADE, minFDE and miss rate (SparseDrive counts it as zero error); it is never a hit.
"""
from __future__ import annotations

import numpy as np

from sparseworld.runtime.frames import AgentSet
from sparseworld.runtime.predictions import MotionForecast

from .detection import centers, class_table, select_agents
from .matching import greedy_match, pr_curve, tp_error
from .store import FrameStore

MOTION_GROUPS = {"car": ("VEHICLE", "CYCLIST"), "pedestrian": ("PEDESTRIAN",)}
GROUP_RANGE = {"car": 50.0, "pedestrian": 40.0}  # nuScenes class_range of car and pedestrian
MATCH_THRESHOLD = 2.0
MISS_THRESHOLD = 2.0
EPA_FP_WEIGHT = 0.5
MOTION_ERRORS = ("minADE", "minFDE", "MR")


def displacement_errors(trajs: np.ndarray, future: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """minADE, minFDE, miss (1.0 / 0.0) of ``trajs [K, M, T, 2]`` against ``future [K, T, 2]``
    valid at ``mask [K, T]``: ``[K, 3]``; NaN where no step is valid."""
    d = np.linalg.norm(trajs - future[:, None], axis=-1)  # [K, M, T]
    n = mask.sum(axis=1)
    last = mask.shape[1] - 1 - np.argmax(mask[:, ::-1], axis=1)
    ade = (d * mask[:, None]).sum(axis=2).min(axis=1) / np.maximum(n, 1)
    fde = np.take_along_axis(d, last[:, None, None], axis=2)[..., 0].min(axis=1)
    miss = np.where(mask[:, None], d, 0.0).max(axis=2).min(axis=1) > MISS_THRESHOLD
    out = np.stack([ade, fde, miss.astype(float)], axis=1)
    out[n == 0] = np.nan
    return out


class MotionAccumulator:
    """Motion of the current-frame detections over many frames; ``result()`` per group."""

    def __init__(self) -> None:
        self._table = class_table(MOTION_GROUPS)
        self._ranges = np.array([GROUP_RANGE[g] for g in MOTION_GROUPS])
        # per frame: ground truths, hits and false positives per group; each detection's group,
        # score, true-positive flag and errors
        self.store = FrameStore((3, len(MOTION_GROUPS)), [((), np.int64), ((), np.float64), ((), bool),
                                                          ((len(MOTION_ERRORS),), np.float64)])

    def add(self, agents: AgentSet, motion: MotionForecast, gt: AgentSet, future: np.ndarray,
            future_mask: np.ndarray) -> None:
        """One frame: detections and their motion; the true agents now with their futures
        ``[S, 12, 2]`` (current ego frame) and masks ``[S, 12]``."""
        p, pc = select_agents(agents, self._table, self._ranges, np.zeros(2))
        g, gc = select_agents(gt, self._table, self._ranges, np.zeros(2))
        dist = np.linalg.norm(centers(agents, p)[:, None] - centers(gt, g)[None], axis=-1)  # [P, G]
        dist[pc[:, None] != gc[None, :]] = np.inf
        near = dist < MATCH_THRESHOLD
        # displacement errors of every pair that may match
        pi, gi = np.nonzero(near)
        err = np.full((len(p), len(g), len(MOTION_ERRORS)), np.nan)
        err[pi, gi] = displacement_errors(motion.trajs[p[pi]].astype(np.float64),
                                          future[g[gi]].astype(np.float64), future_mask[g[gi]])
        hit = near & (np.nan_to_num(err[..., 1], nan=np.inf) < MISS_THRESHOLD)
        score = agents.score[p].astype(np.float64)
        match = greedy_match(dist, np.stack([near, hit]), score)  # [2, P]: detection, EPA
        j = match[0]
        tp = j >= 0
        e = np.full((len(p), len(MOTION_ERRORS)), np.nan)
        e[tp] = err[np.flatnonzero(tp), j[tp]]
        n = len(MOTION_GROUPS)
        counts = np.stack([np.bincount(gc, minlength=n), np.bincount(pc[match[1] >= 0], minlength=n),
                           np.bincount(pc[~tp], minlength=n)])
        self.store.add(counts, pc, score, tp, e)

    def result(self, frames: np.ndarray | None = None) -> dict:
        """Per group; ``frames``: the frames (indices in the order added, repeats allowed) to score
        instead of all (a bootstrap resample)."""
        (npos_all, hits, fp), (cls, score, tp, err) = self.store.gather(frames)
        out: dict = {}
        for c, name in enumerate(MOTION_GROUPS):
            npos = int(npos_all[c])
            if npos == 0:
                out[name] = None
                continue
            sel = np.flatnonzero(cls == c)
            o = sel[np.argsort(-score[sel], kind="stable")]
            conf = score[o]
            _, confidence = pr_curve(tp[o], conf, npos)
            row = {m: tp_error(confidence, conf[tp[o]], err[o[tp[o]], i]) for i, m in enumerate(MOTION_ERRORS)}
            row["EPA"] = float((hits[c] - EPA_FP_WEIGHT * fp[c]) / npos)
            row.update(num_gt=npos, num_pred=len(sel), true_positives=int(tp[sel].sum()), hits=int(hits[c]))
            out[name] = row
        return out
