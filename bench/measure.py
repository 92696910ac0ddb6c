"""Statistics and memory readings shared by the benchmarks."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np


def stats(values_ms: list[float]) -> dict[str, float]:
    """p50 / p90 / p99 / mean / std (ms) and the sample count."""
    v = np.asarray(values_ms, dtype=np.float64)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "mean": float(v.mean()), "std": float(v.std())}


def call_seconds(fn: Callable[[], object]) -> float:
    """Wall time of one call of ``fn`` (s)."""
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def median_ms(fn: Callable[[], object], calls: int, warmup: int = 1) -> float:
    """Median wall time (ms) of ``calls`` timed calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    return 1e3 * float(np.median([call_seconds(fn) for _ in range(calls)]))


def growth_exponent(x: list[float], y: list[float]) -> float:
    """Slope of log y against log x (cost ~ x^slope), least squares."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0])
