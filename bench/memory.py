"""Where a runtime process's memory goes: ``python -m sparseworld.bench.memory --artifacts DIR``.

Resident memory (MB) after each phase of the benchmark's runtime process (``bench/worker.py``):
the interpreter, the imports (numpy, onnxruntime, python-fcl, the runtime), the stage sessions,
the scene and its frames (``--eager``: the benchmark's PyTorch eager process instead, whose
imports add torch and whose stages are the ``models/`` modules the artifacts came from), then
per frame the peak above the memory before it (``VmHWM``, reset through
``/proc/self/clear_refs``) and what stays after it; last, glibc's heap (``mallinfo2``): what it
holds from the system and how much of that is in use (the rest is freed memory it keeps
resident). Linux and glibc only.

``--stages``: also each stage call's peak above the memory before it, in the first frame. With
``--arena off`` and glibc's mmap threshold fixed (``MALLOC_MMAP_THRESHOLD_=131072``, so that a
freed tensor goes back to the system at once) that is what the stage's run holds at once. The
first call of each session is its first run (the dreamer's and FMP's later calls in the frame
show whether that added anything).
"""
from __future__ import annotations

import argparse
import ctypes
import functools
from pathlib import Path

from sparseworld.bench.proc import peak_rss_mb, reset_peak, rss_mb


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]


def glibc_heap_mb() -> tuple[float, float]:
    """(held from the system, in use) by glibc's malloc, MB, over all its arenas."""
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _MallInfo2
    m = libc.mallinfo2()
    return (m.arena + m.hblkhd) / 2**20, (m.uordblks + m.hblkhd) / 2**20


def _stage_peaks(runner, frame_step) -> list[tuple[str, float, float]]:
    """``(stage, RSS before, peak during)`` of every stage call ``frame_step()`` makes through
    ``runner`` (the peak restarts at each call)."""
    run, calls = runner.run, []

    def recorded(stage, feeds):
        start = rss_mb()
        reset_peak()
        out = run(stage, feeds)
        calls.append((stage, start, peak_rss_mb()))
        return out
    runner.run = recorded  # shadows the class's method on this instance until the frame is done
    try:
        frame_step()
    finally:
        del runner.run
    return calls


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artifacts", type=Path, required=True, help="an export folder (e.g. out/paper)")
    kind = p.add_mutually_exclusive_group()
    kind.add_argument("--fast", action="store_true", help="the fast path (int8 + top-K) instead of fp32")
    kind.add_argument("--eager", action="store_true", help="the PyTorch eager process (fp32) instead of the runtime")
    p.add_argument("--arena", default=None, help="runtime.sessions.ARENA_MODES: shared (default), off, session")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--scene", type=Path, default=None, help="default: the benchmark's scene-0061")
    p.add_argument("--stages", action="store_true", help="each stage call's peak in the first frame, too")
    a = p.parse_args()
    if a.eager and a.arena is not None:
        p.error("--arena is the runtime's; the PyTorch eager process has no onnxruntime arena")
    rows = [("interpreter", rss_mb())]
    import fcl  # noqa: F401
    import numpy  # noqa: F401
    import onnxruntime  # noqa: F401

    if a.eager:
        import torch  # noqa: F401
    from sparseworld.bench.worker import default_scene, frames_for, make_runtime
    from sparseworld.runtime.runtime import Runtime
    rows.append(("imports", rss_mb()))
    if a.eager:
        rt = make_runtime("pytorch-eager", a.artifacts, a.threads)
    else:
        rt = Runtime.from_artifacts(a.artifacts, threads=a.threads, precision="int8" if a.fast else "fp32",
                                    arena=a.arena or "shared", fast_path=a.fast)
    rows.append(("stages (PyTorch)" if a.eager else "sessions", rss_mb()))
    frames = frames_for(rt.cfg, a.scene or default_scene(), a.frames)
    rt.reset()
    rows.append(("scene and frames", rss_mb()))
    print(f"{'phase':<22} {'RSS (MB)':>9} {'added':>7}")
    for (name, mb), prev in zip(rows, [0.0] + [r[1] for r in rows]):
        print(f"{name:<22} {mb:9.1f} {mb - prev:7.1f}")
    for i, frame in enumerate(frames):
        if a.stages and i == 0:
            for stage, start, peak in _stage_peaks(rt.pipeline.runner, functools.partial(rt.step, frame)):
                print(f"  {stage:<18} peak +{peak - start:.1f} MB over the {start:.1f} before its call")
            print(f"frame 1: per-stage peaks above; RSS after it {rss_mb():.1f} MB")
            continue
        before = rss_mb()
        reset_peak()
        rt.step(frame)
        peak = peak_rss_mb()
        print(f"frame {i + 1}: peak {peak:.1f} MB (+{peak - before:.1f} over the {before:.1f} before it), "
              f"after it {rss_mb():.1f}")
    held, used = glibc_heap_mb()
    print(f"glibc heap: {held:.1f} MB held, {used:.1f} in use, {held - used:.1f} freed but kept")


if __name__ == "__main__":
    main()
