"""MapTR-style vectorised map AP (at 0 s and at every forecast horizon).

Follows MapTR's evaluation as SparseDrive ships it (``evaluation/map/AP.py`` and
``distance.py``): the Chamfer distance of two polylines is the mean of the two directed
mean nearest-point distances between their points (here the 20 resampled points of each
element); per class and threshold (0.5, 1.0, 1.5 m), predictions by descending score are
true positives when their nearest ground truth is within the threshold and not yet
covered (a prediction whose nearest ground truth is taken is a false positive, it does
not fall back to the next one); AP is the area under the precision envelope ('area' mode),
over all frames. A class's AP is the mean over the thresholds, mAP the mean over classes
that have ground truth (a class without any is skipped and listed).
"""
from __future__ import annotations

import numpy as np

from sparseworld.runtime.frames import MapSet
from sparseworld.runtime.spec import MAP_CLASSES

from .matching import curve_points
from .store import FrameStore, ranked_by_class

CHAMFER_THRESHOLDS = (0.5, 1.0, 1.5)


def chamfer_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Chamfer distances ``[P, G]`` between polylines ``a [P, n, 2]`` and ``b [G, n, 2]``."""
    x, y = a.reshape(-1, 2), b.reshape(-1, 2)
    sq = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * x @ y.T  # [P n, G n]
    d = np.sqrt(np.maximum(sq, 0.0)).reshape(len(a), a.shape[1], len(b), b.shape[1])  # [P, n, G, n]
    return (d.min(axis=3).mean(axis=1) + d.min(axis=1).mean(axis=2)) / 2


def covered_match(dist: np.ndarray, score: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """MapTR's true positives ``[P, L]``: by descending score, nearest ground truth within the
    threshold and not covered by a higher-scoring prediction."""
    tp = np.zeros((len(score), len(thresholds)), dtype=bool)
    if dist.size == 0:
        return tp
    order = np.argsort(-score, kind="stable")
    nearest, dmin = dist.argmin(axis=1)[order], dist.min(axis=1)[order]
    for k, th in enumerate(thresholds):
        cand = np.flatnonzero(dmin <= th)
        _, first = np.unique(nearest[cand], return_index=True)  # the best-scoring claim of each GT
        tp[order[cand[first]], k] = True
    return tp


def area_ap(tp: np.ndarray, score: np.ndarray, npos: int) -> float:
    """Area under the precision envelope of ``tp`` sorted by descending ``score`` (mmdet
    'area'), read at ``matching.curve_points``."""
    recall, precision, _ = curve_points(tp, score, npos)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.maximum.accumulate(np.concatenate([[0.0], precision, [0.0]])[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


class MapAccumulator:
    """Matches of one horizon over many frames; ``result()`` gives AP per class and mAP."""

    def __init__(self) -> None:
        # per frame: ground truths per class; each prediction's class, score and matches per threshold
        self.store = FrameStore((len(MAP_CLASSES),), [((), np.int64), ((), np.float64),
                                                      ((len(CHAMFER_THRESHOLDS),), bool)])

    def add(self, pred: MapSet, gt: MapSet) -> None:
        p, g = np.flatnonzero(pred.mask), np.flatnonzero(gt.mask)
        pc, gc = pred.cls[p], gt.cls[g]
        dist = chamfer_matrix(pred.points[p].astype(np.float64), gt.points[g].astype(np.float64))
        dist[pc[:, None] != gc[None, :]] = np.inf
        score = pred.score[p].astype(np.float64)
        self.store.add(np.bincount(gc, minlength=len(MAP_CLASSES)), pc, score,
                       covered_match(dist, score, np.array(CHAMFER_THRESHOLDS)))

    def result(self, frames: np.ndarray | None = None) -> dict:
        """AP per class and mAP; ``frames``: score these frames instead of all (``FrameStore.gather``)."""
        npos_all, (cls, score, tp) = self.store.gather(frames)
        ranked, counts = ranked_by_class(MAP_CLASSES, npos_all, cls, score)
        out: dict = {**counts, "AP": {}}
        for name, o, npos in ranked:
            per = {str(th): area_ap(tp[o, k], score[o], npos) for k, th in enumerate(CHAMFER_THRESHOLDS)}
            out["AP"][name] = {**per, "mean": float(np.mean(list(per.values())))}
        out["mAP"] = float(np.mean([ap["mean"] for ap in out["AP"].values()])) if out["AP"] else None
        return out
