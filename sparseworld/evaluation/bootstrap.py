"""How sure a difference between two outputs is, over the frames evaluated.

The refined motion against the baseline head's, a plan candidate against the base plan, a
model's forecast against the best reference: both sides come from the same frames, so a
paired bootstrap resamples frames (with replacement, the same draw for both sides) and
recomputes the difference on each resample. Agents of one frame are not independent, so
frames, not agent instances, are resampled. The metrics are not means over frames (AP and
the TP-error miss rate read ranked detections along a precision-recall curve), and their
resampled values are biased (a resample holds about 63% of the frames, some twice), so the
interval is the bias-corrected and accelerated one (BCa, Efron 1987; acceleration from the
leave-one-frame-out jackknife). Where every resample falls on one side of the full-sample
difference there is no such interval, and none is reported; nor where the interval would not
hold the full-sample difference itself (nearly every resample on one side: the bias
correction then puts both ends among the outermost resamples). A resample on which the
difference has no value (a class absent from the frames drawn) is left out; where more than
``1 - MIN_DEFINED`` of them are, no interval is reported either, as it would describe only
the resamples that hold the class. An interval that holds 0 means the evaluation cannot tell
the two apart at its size.
"""
from __future__ import annotations

from statistics import NormalDist
from typing import Any, Callable, Protocol

import numpy as np

DRAWS = 500
LEVEL = 0.95
MIN_DEFINED = 0.9  # share of the resamples on which the difference must have a value
SEED = 0


class Scored(Protocol):
    """An accumulator whose result can be recomputed over a subset of its frames."""

    def result(self, frames: np.ndarray | None = None) -> Any: ...


def difference_of(ours: Scored, theirs: Scored, read: Callable[[Any], float | None]
                  ) -> Callable[[np.ndarray], float | None]:
    """``read(ours.result(idx)) - read(theirs.result(idx))`` as a function of the frame indices
    (None where either side has no value): what ``paired_interval`` resamples."""
    def at(idx: np.ndarray) -> float | None:
        a, b = read(ours.result(idx)), read(theirs.result(idx))
        return None if a is None or b is None else a - b
    return at


def paired_interval(frames: int, difference: Callable[[np.ndarray], float | None],
                    draws: int = DRAWS) -> list[float] | None:
    """BCa ``[low, high]`` of ``difference(frame indices)``; None without frames, without a value
    on all frames, with a value on fewer than ``MIN_DEFINED`` of the resamples, when the
    resamples do not straddle it, or when the interval does not hold it."""
    if frames == 0 or (full := difference(np.arange(frames))) is None:
        return None
    rng = np.random.default_rng(SEED)
    values = np.array([v for v in (difference(rng.integers(0, frames, frames)) for _ in range(draws))
                       if v is not None and np.isfinite(v)])
    if len(values) < MIN_DEFINED * draws:
        return None
    below = np.mean(values < full) + 0.5 * np.mean(values == full)
    if not 0.0 < below < 1.0:
        return None
    normal = NormalDist()
    z0 = normal.inv_cdf(below)
    everyone = np.arange(frames)
    jack = np.array([v for v in (difference(np.delete(everyone, i)) for i in range(frames if frames > 1 else 0))
                     if v is not None and np.isfinite(v)])
    d = jack.mean() - jack if len(jack) else jack
    spread = float((d ** 2).sum())
    accel = float((d ** 3).sum()) / (6 * spread ** 1.5) if spread > 0 else 0.0
    quantiles = [normal.cdf(z0 + (z0 + z) / (1 - accel * (z0 + z)))
                 for z in (normal.inv_cdf((1 - LEVEL) / 2), normal.inv_cdf((1 + LEVEL) / 2))]
    low, high = np.quantile(values, quantiles)
    if not low <= full <= high:
        return None  # the bias correction broke down (nearly every resample on one side)
    return [float(low), float(high)]
