"""nuScenes-style detection metrics of agent boxes (at 0 s and at every forecast horizon).

Follows the nuScenes devkit's detection evaluation (``nuscenes.eval.detection``, config
``detection_cvpr_2019``): boxes of each class are kept within the class range of the ego
(ground truth and predictions alike, ``filter_eval_boxes``); per class, predictions by
descending score take the nearest free ground-truth centre (2-D) within 0.5, 1, 2 or 4 m;
AP is the 101-point interpolated precision above 10% recall less 10% precision; the TP
errors at 2 m are ATE (centre distance), ASE (1 - aligned 3-D IoU), AOE (yaw difference;
period pi for barriers) and AVE (velocity difference), not computed for cones (AOE, AVE)
and barriers (AVE) as in the devkit. Our classes stand in for the nuScenes ones (VEHICLE
for car, truck, bus, trailer and construction vehicle; CYCLIST for bicycle and motorcycle);
``OTHER`` is not evaluated. The attribute error does not exist here, so

    NDS = (5 mAP + sum over the errors of (1 - min(1, error))) / (5 + number of errors),

the devkit's formula over the four errors we have. At a future horizon the ranges are
measured from the ego's true pose at that time.
"""
from __future__ import annotations

import numpy as np

from sparseworld.runtime.frames import AgentSet
from sparseworld.runtime.predictions import decode_boxes
from sparseworld.runtime.spec import AGENT_CLASSES

from .matching import average_precision, greedy_match, pr_curve, tp_error
from .store import FrameStore, ranked_by_class

DETECTION_CLASSES = ("VEHICLE", "PEDESTRIAN", "CYCLIST", "TRAFFIC_CONE", "TRAFFIC_BARRIER")
# nuScenes class_range (m from the ego) of car, pedestrian, bicycle, traffic_cone, barrier.
CLASS_RANGE = {"VEHICLE": 50.0, "PEDESTRIAN": 40.0, "CYCLIST": 40.0, "TRAFFIC_CONE": 30.0, "TRAFFIC_BARRIER": 30.0}
DIST_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
TP_THRESHOLD = 2.0  # nuScenes dist_th_tp
TP_ERRORS = ("trans_err", "scale_err", "orient_err", "vel_err")
TP_ERROR_NAMES = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE"}
NO_TP_ERROR = {"TRAFFIC_CONE": ("orient_err", "vel_err"), "TRAFFIC_BARRIER": ("vel_err",)}  # as the devkit
MAP_WEIGHT = 5.0  # nuScenes mean_ap_weight


def class_table(groups: dict[str, tuple[str, ...]]) -> np.ndarray:
    """AGENT_CLASSES index -> index of its evaluation group (-1: not evaluated)."""
    table = np.full(len(AGENT_CLASSES), -1, dtype=np.int64)
    for g, members in enumerate(groups.values()):
        table[[AGENT_CLASSES.index(m) for m in members]] = g
    return table


def select_agents(a: AgentSet, table: np.ndarray, ranges: np.ndarray,
                  ego_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slots of evaluated agents within their group's range of ``ego_xy``: (slots [K], group [K])."""
    group = table[a.cls]
    keep = a.mask & (group >= 0)
    dist = np.linalg.norm(decode_boxes(a.anchors).center - ego_xy, axis=1)
    keep &= dist <= ranges[np.maximum(group, 0)]
    slots = np.flatnonzero(keep)
    return slots, group[slots]


def centers(a: AgentSet, slots: np.ndarray) -> np.ndarray:
    return decode_boxes(a.anchors[slots]).center


def tp_errors(pred: AgentSet, p: np.ndarray, gt: AgentSet, g: np.ndarray, barrier: np.ndarray) -> np.ndarray:
    """ATE, ASE, AOE, AVE of matched pairs (slots ``p`` of ``pred`` with ``g`` of ``gt``): ``[K, 4]``."""
    pb, gb = decode_boxes(pred.anchors[p]), decode_boxes(gt.anchors[g])
    trans = np.linalg.norm(pb.center - gb.center, axis=1)
    inter = np.prod(np.minimum(pb.size, gb.size), axis=1)
    scale = 1.0 - inter / (pb.size.prod(axis=1) + gb.size.prod(axis=1) - inter)
    period = np.where(barrier, np.pi, 2 * np.pi)  # nuScenes yaw_diff / angle_diff
    orient = np.abs((gb.yaw - pb.yaw + period / 2) % period - period / 2)
    vel = np.linalg.norm(pb.velocity - gb.velocity, axis=1)
    return np.stack([trans, scale, orient, vel], axis=1)


class DetectionAccumulator:
    """Matches of one horizon over many frames; ``result()`` gives mAP, TP errors and NDS."""

    def __init__(self) -> None:
        self._table = class_table({c: (c,) for c in DETECTION_CLASSES})
        self._ranges = np.array([CLASS_RANGE[c] for c in DETECTION_CLASSES])
        # per frame: ground truths per class; each prediction's class, score, matches per
        # threshold and TP errors
        self.store = FrameStore((len(DETECTION_CLASSES),), [((), np.int64), ((), np.float64),
                                                            ((len(DIST_THRESHOLDS),), bool),
                                                            ((len(TP_ERRORS),), np.float64)])

    def add(self, pred: AgentSet, gt: AgentSet, ego_xy: np.ndarray) -> None:
        """One frame: predictions and ground truth at the same time, the ego's position then."""
        p, pc = select_agents(pred, self._table, self._ranges, ego_xy)
        g, gc = select_agents(gt, self._table, self._ranges, ego_xy)
        dist = np.linalg.norm(centers(pred, p)[:, None] - centers(gt, g)[None], axis=-1)  # [P, G]
        dist[pc[:, None] != gc[None, :]] = np.inf
        thresholds = np.array(DIST_THRESHOLDS)[:, None, None]
        score = pred.score[p].astype(np.float64)
        match = greedy_match(dist, dist[None] < thresholds, score)  # [L, P]
        j = match[DIST_THRESHOLDS.index(TP_THRESHOLD)]
        err = np.full((len(p), len(TP_ERRORS)), np.nan)
        ok = j >= 0
        barrier = pc[ok] == DETECTION_CLASSES.index("TRAFFIC_BARRIER")
        err[ok] = tp_errors(pred, p[ok], gt, g[j[ok]], barrier)
        self.store.add(np.bincount(gc, minlength=len(DETECTION_CLASSES)), pc, score, (match >= 0).T, err)

    def result(self, frames: np.ndarray | None = None) -> dict:
        """mAP, TP errors and NDS; ``frames``: score these frames instead of all (``FrameStore.gather``)."""
        npos_all, (cls, score, tp, err) = self.store.gather(frames)
        k_tp = DIST_THRESHOLDS.index(TP_THRESHOLD)
        ranked, counts = ranked_by_class(DETECTION_CLASSES, npos_all, cls, score)
        out: dict = {**counts, "AP": {}, "class_errors": {}}
        for name, o, npos in ranked:
            conf = score[o]
            out["AP"][name] = {str(th): average_precision(pr_curve(tp[o, k], conf, npos)[0])
                               for k, th in enumerate(DIST_THRESHOLDS)}
            is_tp = tp[o, k_tp]
            _, confidence = pr_curve(is_tp, conf, npos)
            out["class_errors"][name] = {
                e: (None if e in NO_TP_ERROR.get(name, ()) else tp_error(confidence, conf[is_tp], err[o[is_tp], i]))
                for i, e in enumerate(TP_ERRORS)}
        if not out["AP"]:
            out.update(mAP=None, NDS=None, **{TP_ERROR_NAMES[e]: None for e in TP_ERRORS})
            return out
        out["mAP"] = float(np.mean([np.mean(list(ap.values())) for ap in out["AP"].values()]))
        scores = []
        for e in TP_ERRORS:
            vals = [v[e] for v in out["class_errors"].values() if v[e] is not None]
            out[TP_ERROR_NAMES[e]] = float(np.mean(vals)) if vals else None
            if vals:
                scores.append(1.0 - min(1.0, out[TP_ERROR_NAMES[e]]))
        out["NDS"] = float((MAP_WEIGHT * out["mAP"] + sum(scores)) / (MAP_WEIGHT + len(scores)))
        return out
