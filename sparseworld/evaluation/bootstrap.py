"""How sure a difference between two of one method's outputs is, over the frames evaluated.

The refined motion against the baseline head's, the refined or selected plan against the base
plan: both sides come from the same frames, so a paired bootstrap resamples frames (with
replacement, the same draw for both sides) and recomputes the difference on each resample;
the interval is the central ``LEVEL`` of those differences (percentile method). Agents of
one frame are not independent, so frames, not agent instances, are resampled. An interval
that holds 0 means the evaluation cannot tell the two apart at its sample size.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

DRAWS = 500
LEVEL = 0.95
SEED = 0


def paired_interval(frames: int, difference: Callable[[np.ndarray], float | None],
                    draws: int = DRAWS) -> list[float] | None:
    """``[low, high]`` of ``difference(resampled frame indices)``; None without frames or when
    no resample gives a value."""
    if frames == 0:
        return None
    rng = np.random.default_rng(SEED)
    values = [difference(rng.integers(0, frames, frames)) for _ in range(draws)]
    values = [v for v in values if v is not None and np.isfinite(v)]
    if not values:
        return None
    low, high = np.percentile(values, [50 * (1 - LEVEL), 50 * (1 + LEVEL)])
    return [float(low), float(high)]
