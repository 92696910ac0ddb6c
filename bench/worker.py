"""One backend, measured in its own process: ``python -m sparseworld.bench.worker --backend NAME ...``.

Backends (all run the same frame loop and trajectory selection, ``runtime.runtime.Runtime``):

- ``pytorch-eager``: the ``models/`` code, fp32;
- ``pytorch-compile-bf16``: each stage ``torch.compile``d with frozen weights (inductor
  freezing) under bf16 autocast, PyTorch's best CPU path (AMX bf16 here);
- ``runtime-fp32`` / ``-no-arena`` / ``-arena``: onnxruntime, fp32, the runtime's default (one
  memory arena shared by the stages) / the arena off / an arena per stage with memory patterns
  (``runtime.sessions.ARENA_MODES``);
- ``runtime-fast``: onnxruntime, the int8 graphs and the top-K fast path;
- ``dense-runtime``: the dense occupancy reference (``bench/dense.py``, ``dense.onnx`` in the
  artifacts folder given), f steps per frame by onnxruntime.

Frames: keyframes of one shipped nuScenes-mini scene at the model's capacities, looped
(reset at the loop). ``sparseworld bench`` keeps every backend's process loaded and has them
take turns through stdin (a line ``N``: time N frames; see ``serve``), so that the machine's
drift during the run falls on all backends alike. Writes one JSON file: per-frame timings (ms)
of every stage, each with its round, IPT (the baseline head), IGT (the f-step rollout with
cache updates), refiners, ATS, total, and memory (RSS after loading, peak RSS).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TextIO

from sparseworld.bench.proc import peak_rss_mb, rss_mb


@dataclass(frozen=True)
class Backend:
    """One benchmarked backend, as the worker runs it and the report names it."""

    label: str  # as the report names it
    peak: str | None  # the matmul peak (bench/machine.py) its GFLOP/s are compared with; None: no roofline
    arena: str = "shared"  # the runtime's onnxruntime memory (runtime.sessions.ARENA_MODES)
    representation: str = "sparse instances"


BACKENDS = {
    "pytorch-eager": Backend("PyTorch eager fp32", "torch_fp32"),
    "pytorch-compile-bf16": Backend("PyTorch torch.compile + bf16 autocast", "torch_bf16"),
    "runtime-fp32": Backend("runtime fp32 (onnxruntime, one shared arena)", "ort_fp32"),
    "runtime-fp32-no-arena": Backend("runtime fp32, arena off", "ort_fp32", arena="off"),
    "runtime-fp32-arena": Backend("runtime fp32, an arena per stage + memory patterns", "ort_fp32", arena="session"),
    "runtime-fast": Backend("runtime fast path (int8 + top-K)", "ort_int8"),
    "dense-runtime": Backend("dense occupancy reference (runtime)", None, representation="dense occupancy 200x200x16"),
}


class CompiledRunner:
    """torch.compile (frozen weights) under bf16 autocast; numpy in, numpy (fp32) out."""

    def __init__(self, stages):
        import torch
        import torch._inductor.config as inductor

        inductor.freezing = True
        self.torch = torch
        self.stages = {name: torch.compile(m) for name, m in stages.items()}

    def run(self, stage, feeds):
        import numpy as np

        from sparseworld.runtime.contracts import CONTRACTS
        torch = self.torch
        contract = CONTRACTS[stage]
        args = [torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in contract.input_names]
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            out = self.stages[stage](*args)
        return {n: (o.float() if o.is_floating_point() else o).numpy() for n, o in zip(contract.output_names, out)}


def _stages(manifest):
    """The PyTorch stages the artifacts were exported from (checkpoint or seeded init)."""
    from sparseworld.models.checkpoint import load_checkpoint
    from sparseworld.models.stages import build_stages

    weights = manifest.data["weights"]
    if "random_init" in weights:
        return build_stages(manifest.config, int(weights["random_init"]))
    return load_checkpoint(weights["checkpoint"])[1]


def make_runtime(backend: str, artifacts: Path, threads: int):
    from sparseworld.runtime.manifest import load_manifest
    from sparseworld.runtime.runtime import Runtime

    if backend.startswith("runtime"):
        fast = backend == "runtime-fast"
        return Runtime.from_artifacts(artifacts, threads=threads, precision="int8" if fast else "fp32",
                                      arena=BACKENDS[backend].arena, fast_path=fast)
    import torch

    torch.set_num_threads(threads)
    manifest = load_manifest(artifacts)
    stages = _stages(manifest)
    if backend == "pytorch-eager":
        from sparseworld.models.runner import TorchRunner
        return Runtime(manifest.config, TorchRunner(stages))
    return Runtime(manifest.config, CompiledRunner(stages))


def default_scene() -> Path:
    """The benchmarks' scene: shipped nuScenes-mini scene-0061."""
    from sparseworld.paths import shipped_scenes
    return shipped_scenes() / "nuscenes-mini" / "sd_nuscenes_scene-0061.pkl"


def frames_for(cfg, scene_path: Path, count: int):
    from sparseworld.runtime.frames import build_frame, keyframe_steps
    from sparseworld.runtime.noise import NoiseConfig
    from sparseworld.runtime.scenes import load_scene

    scene = load_scene(scene_path)
    fcfg = cfg.frame_config(ground_truth=False)
    steps = keyframe_steps(scene, fcfg)[:count]
    return [build_frame(scene, int(s), fcfg, NoiseConfig.camera_like(0)) for s in steps]


def load_dense(folder: Path, threads: int) -> tuple[dict, Callable[[], dict]]:
    """The dense reference's rollout (torch-free); one call: one f-step rollout's timing."""
    from sparseworld.bench.dense_rollout import DenseRollout
    from sparseworld.runtime.config import get_config

    cfg = get_config("paper")
    rollout = DenseRollout(folder / "dense.onnx", cfg, threads)
    return {"future_steps": cfg.future_steps}, lambda: {"rollout": rollout.step()}


def load_runtime(backend: str, artifacts: Path, scene: Path, threads: int) -> tuple[dict, Callable[[], dict]]:
    """A backend's runtime over the scene's keyframes, looped (reset at the loop); one call: one
    frame's timings."""
    runtime = make_runtime(backend, artifacts, threads)
    sequence = frames_for(runtime.cfg, scene, 16)
    runtime.reset()

    def frames():
        while True:
            yield from (runtime.step(f).timings_ms for f in sequence)
            runtime.reset()

    return {"future_steps": runtime.cfg.future_steps}, frames().__next__


def serve(backend: str, artifacts: Path, scene: Path, warmup: int, threads: int, commands: TextIO,
          replies: TextIO) -> dict:
    """Load the backend, run ``warmup`` frames, reply ``ready``; then for each line ``N`` of
    ``commands`` time N frames as the next round and reply ``done``; at the end of ``commands``
    return every figure (timings tagged with their round, memory)."""
    start_rss = rss_mb()
    t0 = time.perf_counter()
    info, frame = load_dense(artifacts, threads) if backend == "dense-runtime" else \
        load_runtime(backend, artifacts, scene, threads)
    loaded = {"rss_mb": rss_mb(), "seconds": time.perf_counter() - t0}
    first_call = None
    for _ in range(warmup):
        t = time.perf_counter()
        frame()
        first_call = first_call or (time.perf_counter() - t) * 1e3  # includes compilation for compiled backends
    print("ready", file=replies, flush=True)
    timings, rounds = [], 0
    for line in commands:
        timings += [{**frame(), "round": rounds} for _ in range(int(line))]
        rounds += 1
        print("done", file=replies, flush=True)
    return {"backend": backend, "threads": threads, "warmup": warmup, "frames": len(timings), "rounds": rounds,
            "rss_start_mb": start_rss, "rss_loaded_mb": loaded["rss_mb"], "load_seconds": loaded["seconds"],
            "first_frame_ms": first_call, "peak_rss_mb": peak_rss_mb(), "timings_ms": timings, **info}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backend", choices=list(BACKENDS), required=True)
    p.add_argument("--artifacts", type=Path, required=True)
    p.add_argument("--scene", type=Path, required=True)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    replies, sys.stdout = sys.stdout, sys.stderr  # the replies' channel carries nothing else
    a.out.write_text(json.dumps(serve(a.backend, a.artifacts, a.scene, a.warmup, a.threads, sys.stdin, replies)))


if __name__ == "__main__":
    main()
