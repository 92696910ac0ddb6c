"""Soak test: many frames through one runtime, watching resident memory and latency.

:func:`run_soak` streams ``frames`` keyframes through one ``Runtime``: the scenes are
looped (the runtime is reset at every scene cut, as a driving stack would at a new
drive), each loop with its own camera-like noise seed so the inputs differ between loops.
Frames are built outside the timed region; the latency is the wall time of
``Runtime.step`` alone. Resident memory is read from ``/proc/self/statm`` after every
frame. After the warm-up (the first ``warmup`` frames: session arenas and allocator pools
grow there), the targets are:

- memory: resident memory grows by less than ``MAX_GROWTH_MB`` (1 MB) per 1,000 frames
  (least-squares slope over all frames after the warm-up);
- latency: the p99 of the last window (1,000 frames, or half of what follows the warm-up
  in shorter runs) stays within ``MAX_P99_RATIO`` (10%) of the p99 of the first window
  after the warm-up.

Latency on a shared machine moves with whatever else runs there; the report keeps the
machine's load average next to the figures.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

MAX_GROWTH_MB = 1.0  # per 1,000 frames after warm-up
MAX_P99_RATIO = 1.10  # p99 of the last window / p99 of the first window after warm-up
_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    """Resident set size of this process (``/proc/self/statm``, second field, in pages)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def _scene_paths(scenes: list[Path]) -> list[Path]:
    from sparseworld.runtime.scenes import scene_files

    out: list[Path] = []
    for p in scenes:
        p = Path(p)
        out.extend(scene_files(p) if p.is_dir() else [p])
    return out


def run_soak(artifacts: Path, frames: int, out: Path, scenes: list[Path], threads: int | None = 1,
             warmup: int | None = None, log: Callable[[str], None] = print) -> dict:
    """Stream ``frames`` frames of ``scenes`` (files or folders) through one runtime on ``artifacts``.

    ``threads``: onnxruntime intra-op threads (1: the figures do not depend on the cores
    left free by other work). ``warmup``: frames before the measured part (default: a tenth
    of the run, at least 10 and at most 500).

    Prints a progress line every tenth of the run and a closing summary (frames, resets,
    RSS at the end of the warm-up and at the end, growth per 1,000 frames, p50/p99 of the
    first and the last window, pass/fail per target). Writes ``out/soak.png`` (resident
    memory and latency per frame, with the rolling p99 and both windows marked) and
    ``out/soak.json`` (the returned dict plus the per-frame series). Returns ``frames``,
    ``warmup``, ``window``, ``scenes``, ``resets``, ``errors``, ``nonfinite_plans``,
    ``rss_mb`` (start, end of warm-up, end, peak), ``rss_growth_mb_per_1000``,
    ``latency_ms`` (first / last window: p50, p99, and the ratio of the p99s),
    ``targets``, ``passed`` (per target and overall), ``seconds``, ``loadavg``,
    ``png`` and ``json``.
    """
    from sparseworld.runtime import NoiseConfig, Runtime, build_frame, keyframe_steps, load_scene
    from sparseworld.runtime.errors import SparseWorldError

    if frames < 4:
        raise ValueError("a soak needs at least 4 frames")
    try:  # fail before the run, not after it
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise ImportError("the soak draws its curve with matplotlib: pip install 'sparseworld[viz]'") from exc
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    warmup = warmup if warmup is not None else int(min(500, max(10, frames // 10)))
    warmup = min(warmup, frames // 2)
    window = int(min(1000, (frames - warmup) // 2))
    paths = _scene_paths(scenes)
    loaded = [load_scene(p) for p in paths]
    rt = Runtime.from_artifacts(artifacts, threads=threads)
    fcfg = rt.cfg.frame_config(ground_truth=False)
    plan = [(i, [int(s) for s in keyframe_steps(sc, fcfg)]) for i, sc in enumerate(loaded)]
    plan = [(i, steps) for i, steps in plan if steps]
    if not plan:
        raise SparseWorldError("soak: none of the scenes has a keyframe")

    latency = np.zeros(frames)
    rss = np.zeros(frames)
    errors: dict[str, int] = {}
    nonfinite = 0
    resets = 0
    t_start = time.perf_counter()
    rss0 = rss_bytes()
    n, loop, loops = 0, 0, 0
    while n < frames:
        noise = NoiseConfig.camera_like(seed=loop)
        loops += 1
        for i, steps in plan:
            rt.reset()  # a scene cut
            resets += 1
            for s in steps:
                if n >= frames:
                    break
                frame = build_frame(loaded[i], s, fcfg, noise)
                t0 = time.perf_counter()
                try:
                    result = rt.step(frame)
                    ok = True
                except SparseWorldError as exc:  # counted, never silent; the stream goes on
                    errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
                    ok = False
                latency[n] = (time.perf_counter() - t0) * 1e3
                if ok:
                    nonfinite += int(not np.isfinite(result.plan).all())
                    resets += int(result.reset is not None)
                    del result
                rss[n] = rss_bytes()
                n += 1
                if frames >= 10 and n % max(1, frames // 10) == 0:
                    log(f"soak: {n}/{frames} frames, RSS {rss[n - 1] / 1e6:.1f} MB, "
                        f"p50 {np.median(latency[max(0, n - 200):n]):.1f} ms ({time.perf_counter() - t_start:.0f} s)")
            if n >= frames:
                break
        loop += 1
    seconds = time.perf_counter() - t_start

    idx = np.arange(frames)
    post = idx >= warmup
    slope = float(np.polyfit(idx[post], rss[post], 1)[0]) if post.sum() >= 2 else 0.0  # bytes per frame
    growth = slope * 1000 / 1e6
    first = latency[warmup:warmup + window]
    last = latency[frames - window:]
    p = {name: {"p50": float(np.percentile(w, 50)), "p99": float(np.percentile(w, 99)),
                "frames": [int(a), int(b)]}
         for name, w, a, b in (("first", first, warmup, warmup + window), ("last", last, frames - window, frames))}
    ratio = p["last"]["p99"] / p["first"]["p99"] if p["first"]["p99"] > 0 else float("inf")
    passed = {"memory": growth < MAX_GROWTH_MB, "latency": ratio <= MAX_P99_RATIO,
              "no_errors": not errors and nonfinite == 0}
    passed["all"] = all(passed.values())
    report = {
        "frames": frames, "warmup": warmup, "window": window, "scenes": [str(p_) for p_ in paths],
        "config": rt.cfg.name, "threads": threads, "loops": loops,
        "resets": resets, "errors": errors, "nonfinite_plans": nonfinite,
        "rss_mb": {"start": rss0 / 1e6, "after_warmup": float(rss[warmup] / 1e6), "end": float(rss[-1] / 1e6),
                   "peak": float(rss.max() / 1e6)},
        "rss_growth_mb_per_1000": growth,
        "latency_ms": {**p, "p99_ratio_last_first": ratio},
        "targets": {"rss_growth_mb_per_1000": f"< {MAX_GROWTH_MB}", "p99_ratio_last_first": f"<= {MAX_P99_RATIO}"},
        "passed": passed, "seconds": seconds, "loadavg": list(os.getloadavg()),
        "png": str(out / "soak.png"), "json": str(out / "soak.json"),
    }
    _plot(out / "soak.png", latency, rss, warmup, window, report)
    (out / "soak.json").write_text(json.dumps({**report, "series": {"latency_ms": latency.round(4).tolist(),
                                                                   "rss_mb": (rss / 1e6).round(4).tolist()}}))
    log(f"soak: {frames} frames ({report['loops']} loop(s) over {len(plan)} scenes, {resets} resets) in "
        f"{seconds:.0f} s, config {rt.cfg.name}, {threads} thread(s); load average {report['loadavg'][0]:.2f}")
    log(f"  RSS {report['rss_mb']['after_warmup']:.1f} MB after {warmup} warm-up frames -> "
        f"{report['rss_mb']['end']:.1f} MB; growth {growth:+.3f} MB per 1,000 frames (target < {MAX_GROWTH_MB}): "
        f"{'pass' if passed['memory'] else 'FAIL'}")
    log(f"  latency p50/p99: first {window} {p['first']['p50']:.2f}/{p['first']['p99']:.2f} ms, last {window} "
        f"{p['last']['p50']:.2f}/{p['last']['p99']:.2f} ms; p99 ratio {ratio:.3f} (target <= {MAX_P99_RATIO}): "
        f"{'pass' if passed['latency'] else 'FAIL'}")
    log(f"  errors {errors or 0}, non-finite plans {nonfinite}; wrote {out / 'soak.png'}, {out / 'soak.json'}")
    return report


def _rolling_p99(x: np.ndarray, w: int) -> np.ndarray:
    out = np.full(len(x), np.nan)
    for i in range(w, len(x) + 1, max(1, w // 10)):
        out[i - 1] = np.percentile(x[i - w:i], 99)
    return out


def _plot(path: Path, latency: np.ndarray, rss: np.ndarray, warmup: int, window: int, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = np.arange(len(latency))
    fig, (ax_m, ax_t) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    ax_m.plot(frames, rss / 1e6, lw=1.0, color="tab:blue")
    post = frames >= warmup
    if post.sum() >= 2:
        a, b = np.polyfit(frames[post], rss[post] / 1e6, 1)
        ax_m.plot(frames[post], a * frames[post] + b, "--", color="k", lw=0.8,
                  label=f"fit after warm-up: {a * 1000:+.3f} MB / 1,000 frames")
        ax_m.legend(loc="lower right")
    ax_m.axvspan(0, warmup, color="0.9")
    ax_m.set_ylabel("resident memory (MB)")
    ax_m.set_title(f"soak: {len(latency)} frames, config {report['config']}, {report['threads']} thread(s); "
                   f"memory {'pass' if report['passed']['memory'] else 'FAIL'}, "
                   f"latency {'pass' if report['passed']['latency'] else 'FAIL'}")
    ax_t.plot(frames, latency, ".", ms=1.5, color="0.5", label="step latency")
    w = max(10, min(1000, window))
    rolling = _rolling_p99(latency, w)
    at = ~np.isnan(rolling)
    ax_t.plot(frames[at], rolling[at], "-", color="tab:red", lw=1.0, label=f"rolling p99 ({w} frames)")
    lat = report["latency_ms"]
    for name, color in (("first", "tab:green"), ("last", "tab:purple")):
        a, b = lat[name]["frames"]
        ax_t.hlines(lat[name]["p99"], a, b, colors=color, lw=2.0, label=f"{name} window p99 {lat[name]['p99']:.2f} ms")
    ax_t.axvspan(0, warmup, color="0.9")
    top = np.percentile(latency[warmup:], 99.9) if len(latency) > warmup else latency.max()
    ax_t.set_ylim(0, top * 1.3)
    ax_t.set_xlabel("frame")
    ax_t.set_ylabel("Runtime.step (ms)")
    ax_t.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
