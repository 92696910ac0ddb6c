"""Per-frame records of a metric accumulator, so that any set of frames can be scored.

Each frame adds count vectors (summed over frames: ground truths per class, ...) and rows
(concatenated: one per detection). ``gather(frames)`` returns both for the frames given, in
the order added, repeats allowed: all frames for the metric itself, a bootstrap resample for
its interval (``bootstrap.py``). ``ranked_by_class`` walks the gathered rows class by class.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


class FrameStore:
    def __init__(self, counts: tuple[int, ...], rows: Sequence[tuple[tuple[int, ...], type]]):
        """``counts``: the shape of a frame's counts; ``rows``: (trailing shape, dtype) of each row array."""
        self._counts = counts
        self._empty = [np.zeros((0, *shape), dtype) for shape, dtype in rows]
        self._frames: list[tuple[np.ndarray, tuple[np.ndarray, ...]]] = []

    def __len__(self) -> int:
        return len(self._frames)

    def add(self, counts: np.ndarray, *rows: np.ndarray) -> None:
        self._frames.append((counts, rows))

    def gather(self, frames: Sequence[int] | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
        """(summed counts, concatenated rows) of ``frames`` (default: all)."""
        chosen = self._frames if frames is None else [self._frames[i] for i in frames]
        counts = sum((c for c, _ in chosen), np.zeros(self._counts, np.int64))
        return counts, [np.concatenate([e] + [r[k] for _, r in chosen]) for k, e in enumerate(self._empty)]


def ranked_by_class(classes: Sequence[str], npos: np.ndarray, cls: np.ndarray,
                    score: np.ndarray) -> tuple[list[tuple[str, np.ndarray, int]], dict]:
    """The AP loop's input of ``detection.py`` and ``mapping.py``: for each class with ground
    truth (name, its predictions' rows by descending score, its ground-truth count), and the
    counts of every class (``num_gt``, ``num_pred``; ``skipped``: the classes without ground truth)."""
    ranked, counts = [], {"num_gt": {}, "num_pred": {}, "skipped": []}
    for c, name in enumerate(classes):
        sel = np.flatnonzero(cls == c)
        counts["num_gt"][name], counts["num_pred"][name] = int(npos[c]), len(sel)
        if npos[c] == 0:
            counts["skipped"].append(name)
        else:
            ranked.append((name, sel[np.argsort(-score[sel], kind="stable")], int(npos[c])))
    return ranked, counts
