"""Score-ordered greedy matching and the nuScenes precision / recall / TP-error machinery.

Follows ``nuscenes.eval.detection.algo`` (``accumulate``, ``calc_ap``, ``calc_tp``) and
``nuscenes.eval.common.utils.cummean`` of the nuScenes devkit, which SparseDrive's motion
evaluation reuses. Matching is per frame (a ground truth can only be taken within its own
frame, so only the order of a frame's own predictions matters); curves are over all frames.

Tied scores (the oracle and the reference predictors give every box score 1) are one
operating point of the curves: precision, recall and the TP errors' running means are read
after the whole run of predictions that share a score, as scikit-learn's precision-recall
curve takes one threshold per distinct score. The devkit reads them prediction by
prediction, in sort order, which among ties is only the order the frames were added in:
read that way, constant velocity's NDS at 1.0 s on NGSIM val was 0.677 (0.634 as one point,
in any order), and a bootstrap resample, which reorders the frames, scored it lower. With
distinct scores both agree.
"""
from __future__ import annotations

import numpy as np

RECALL_POINTS = 101  # nuScenes DetectionMetricData.nelem
MIN_RECALL = 0.1  # nuScenes detection_cvpr_2019: min_recall
MIN_PRECISION = 0.1  # and min_precision


def greedy_match(dist: np.ndarray, accept: np.ndarray, score: np.ndarray) -> np.ndarray:
    """nuScenes' matching: predictions by descending score each take the nearest free ground truth.

    ``dist [P, G]`` (inf: may never match, e.g. another class), ``accept [L, P, G]`` bool
    (one matching per layer, e.g. per distance threshold: a prediction takes its nearest
    free ground truth only where ``accept`` holds, else it is unmatched and takes nothing),
    ``score [P]``. Returns ``[L, P]`` the matched ground-truth index, -1 for none.
    Predictions accepted nowhere skip the sequential loop.
    """
    layers, p, g = accept.shape
    match = np.full((layers, p), -1, dtype=np.int64)
    if p == 0 or g == 0:
        return match
    order = np.argsort(-score, kind="stable")
    order = order[accept[:, order].any(axis=(0, 2))]
    taken = np.zeros((layers, g), dtype=bool)
    rows = np.arange(layers)
    for i in order:
        d = np.where(taken, np.inf, dist[i])  # [L, G]
        j = d.argmin(axis=1)  # [L]
        ok = np.isfinite(d[rows, j]) & accept[rows, i, j]
        match[ok, i] = j[ok]
        taken[rows[ok], j[ok]] = True
    return match


def cummean(x: np.ndarray) -> np.ndarray:
    """Running mean ignoring NaNs (nuScenes ``cummean``; all NaN: ones)."""
    if np.isnan(x).all():
        return np.ones(len(x))
    total = np.nancumsum(x.astype(float))
    count = np.cumsum(~np.isnan(x))
    return np.divide(total, count, out=np.zeros_like(total), where=count != 0)


def tie_ends(score: np.ndarray) -> np.ndarray:
    """The index of the last prediction of every run of equal scores in ``score`` (descending)."""
    return np.flatnonzero(np.r_[score[1:] != score[:-1], len(score) > 0])


def curve_points(tp: np.ndarray, score: np.ndarray, npos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Recall and precision after each run of tied scores (the curves' points, module
    docstring) and the index ending each run, of ``tp [N]`` bool by descending ``score [N]``."""
    end = tie_ends(score)
    ctp = np.cumsum(tp)[end].astype(float)
    return ctp / npos, ctp / (end + 1), end


def pr_curve(tp: np.ndarray, score: np.ndarray, npos: int) -> tuple[np.ndarray, np.ndarray]:
    """Precision and confidence at 101 recall points (nuScenes ``accumulate``).

    ``tp [N]`` bool and ``score [N]`` of every prediction, by descending score, read at
    :func:`curve_points`. No true positive gives zeros (``DetectionMetricData.no_predictions``).
    """
    if npos == 0 or not tp.any():
        return np.zeros(RECALL_POINTS), np.zeros(RECALL_POINTS)
    rec, prec, end = curve_points(tp, score, npos)
    recall_points = np.linspace(0.0, 1.0, RECALL_POINTS)
    return np.interp(recall_points, rec, prec, right=0), np.interp(recall_points, rec, score[end], right=0)


def average_precision(precision: np.ndarray) -> float:
    """nuScenes ``calc_ap``: mean precision above 10% recall, less 10% precision, normalised."""
    prec = precision[round(100 * MIN_RECALL) + 1:] - MIN_PRECISION
    return float(np.clip(prec, 0.0, None).mean() / (1.0 - MIN_PRECISION))


def tp_error(confidence: np.ndarray, tp_score: np.ndarray, errors: np.ndarray) -> float:
    """nuScenes ``calc_tp`` of one error: its running mean over the true positives (by
    descending score ``tp_score``; tied ones all take the mean at the end of their run), read
    at the curve's confidences, averaged from 10% recall to the highest recall reached; 1 when
    that is below 10%. NaN errors are left out (``cummean``).
    """
    first = round(100 * MIN_RECALL) + 1
    nonzero = np.flatnonzero(confidence)
    last = nonzero[-1] if len(nonzero) else 0
    if last < first:
        return 1.0
    end = tie_ends(tp_score)
    running = cummean(errors)[end[np.searchsorted(end, np.arange(len(tp_score)))]]
    curve = np.interp(confidence[::-1], tp_score[::-1], running[::-1])[::-1]
    return float(curve[first:last + 1].mean())
