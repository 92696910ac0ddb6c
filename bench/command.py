"""``sparseworld bench``: the paper's efficiency table, measured side by side in one run.

Every backend runs in its own process (``bench/worker.py``) so that one backend's memory
does not colour another's. This machine's speed drifts, so the processes stay loaded and take
turns: the timed frames come in rounds, every backend once per round, and IGT ratios are
computed pair by pair within each round (the reported ratio: their median over the rounds).
Writes ``bench.json`` (every figure with units and settings), ``bench.md`` (the paper's table
first, then backends, roofline, sweeps, targets) and PNGs.
"""
from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from time import perf_counter

import numpy as np

from sparseworld.bench.measure import stats
from sparseworld.bench.worker import BACKENDS, default_scene
from sparseworld.cliargs import at_least
from sparseworld.runtime.errors import SparseWorldError

WORKER_TIMEOUT_S = 3600  # s: the longest a worker may take to load, warm up or time its frames


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help="the paper's efficiency table, measured on this machine",
        description="Measure memory (IM: peak RSS, the median of --memory-runs processes per backend), the "
                    "baseline head (IPT), the 4-frame generation "
                    "(IGT: Sparse Dreamer + FMP per step, cache updates included), refiners, ATS and the whole "
                    "frame for PyTorch eager, torch.compile + bf16, the runtime (fp32 with one shared arena, the "
                    "arena off, an arena per stage; fast path) and a "
                    "dense occupancy reference, each in its own process (all loaded at once, so the machine needs "
                    "the sum of their IM; they take turns in rounds); the machine's matmul peaks and achieved "
                    "GFLOP/s; sweeps over agent slots, horizon, cached frames and threads. Export the artifacts "
                    "first: sparseworld export --config paper --random-init --precision int8 --fast-topk 300 "
                    "--out DIR. "
                    "--soak N and --fuzz N run the long-run and bad-input benchmarks instead.")
    p.add_argument("--artifacts", type=Path, required=True, help="artifact folder (paper config for the table)")
    p.add_argument("--out", type=Path, required=True, help="report folder (created)")
    p.add_argument("--backends", nargs="+", choices=list(BACKENDS), default=list(BACKENDS), metavar="NAME",
                   help=f"subset of {', '.join(BACKENDS)}")
    p.add_argument("--frames", type=at_least(1), default=20, help="timed frames per backend (default 20)")
    p.add_argument("--warmup", type=at_least(0), default=3, help="untimed frames first (default 3)")
    p.add_argument("--rounds", type=at_least(1), default=4,
                   help="the timed frames come in this many rounds, every backend taking its turn in each "
                        "(the order rotating); IGT ratios are medians over the rounds' ratios (default 4)")
    p.add_argument("--threads", type=at_least(1), default=2, help="intra-op threads (default 2; --soak runs 1)")
    p.add_argument("--memory-runs", type=at_least(1), default=3,
                   help="IM is the median peak of this many processes per backend: the timed one, then the "
                        "others one at a time, each running the same warm-up and frames (a process's peak "
                        "moves by tens of MB from run to run; default 3, 1: the timed process alone)")
    p.add_argument("--no-sweeps", action="store_true", help="skip the scaling sweeps")
    p.add_argument("--scene", type=Path, default=None, help="scene whose frames are used (default scene-0061)")
    p.add_argument("--soak", type=at_least(1), default=None, metavar="N",
                   help="instead: stream N frames through one runtime")
    p.add_argument("--fuzz", type=at_least(1), default=None, metavar="N", help="instead: N generated bad inputs")
    p.add_argument("--seed", type=int, default=0, help="seed of --fuzz (default 0)")
    p.set_defaults(func=run)


class _Worker:
    """One backend's process (``bench/worker.py``), loaded and waiting for its turns."""

    def __init__(self, backend: str, artifacts: Path, scene: Path, args, out: Path, tag: str = ""):
        """``tag``: names a further process of the same backend (its raw files ``raw_BACKEND.TAG.*``)."""
        name = f"raw_{backend}" + (f".{tag}" if tag else "")
        self.backend, self.target, self.log = backend, out / f"{name}.json", out / f"{name}.log"
        cmd = [sys.executable, "-m", "sparseworld.bench.worker", "--backend", backend, "--artifacts", str(artifacts),
               "--scene", str(scene), "--warmup", str(args.warmup), "--threads", str(args.threads),
               "--out", str(self.target)]
        print(f"[bench] loading {BACKENDS[backend].label} ...", file=sys.stderr)
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True)
        self.replies: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.error = self._await("ready")

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.replies.put(line.strip())
        self.replies.put(None)  # the process ended

    def _await(self, word: str) -> str | None:
        """None once the worker replies ``word``; else why it did not."""
        try:
            while (line := self.replies.get(timeout=WORKER_TIMEOUT_S)) != word:
                if line is None:
                    return self._why()
        except queue.Empty:
            self.proc.kill()
            return f"no reply in {WORKER_TIMEOUT_S} s"
        return None

    def _why(self) -> str:
        """The ended worker's last line of stderr."""
        self.proc.wait()
        lines = self.log.read_text().strip().splitlines()
        return lines[-1] if lines else f"exited with {self.proc.returncode}"

    def turn(self, frames: int) -> None:
        """Time ``frames`` frames now (nothing if the worker failed)."""
        if self.error is None:
            try:
                self.proc.stdin.write(f"{frames}\n")
                self.proc.stdin.flush()
            except BrokenPipeError:
                pass  # it ended; _await reads why
            self.error = self._await("done")

    def finish(self) -> dict:
        """The worker's figures, or its error."""
        if self.error is None:
            self.proc.stdin.close()
            if self.proc.wait(timeout=WORKER_TIMEOUT_S) != 0:
                self.error = self._why()
        if self.error is not None:
            return {"backend": self.backend, "error": self.error}
        self.log.unlink()
        return json.loads(self.target.read_text())


def measure_interleaved(workers: list[_Worker], frames: int, rounds: int,
                        after_round: Callable[[], None] | None = None) -> None:
    """``frames`` timed frames per backend in ``rounds`` turns each; every round all backends in
    turn, the order rotating from round to round; ``after_round`` is called after each."""
    for r in range(rounds):
        for w in workers[r % len(workers):] + workers[:r % len(workers)]:
            w.turn(frames // rounds + (r < frames % rounds))
        if after_round is not None:
            after_round()
        print(f"[bench] round {r + 1}/{rounds} done", file=sys.stderr)


def memory_runs(backends: list[str], artifacts: dict[str, Path], scene: Path, args) -> dict[str, list[float]]:
    """Peak RSS (MB) of ``args.memory_runs - 1`` more processes per backend, one process at a time,
    each running the warm-up and ``args.frames`` frames as the timed one did (a failed one is left out)."""
    peaks: dict[str, list[float]] = {b: [] for b in backends}
    for i in range(1, args.memory_runs):
        for b in backends:
            w = _Worker(b, artifacts[b], scene, args, args.out, tag=f"mem{i}")
            w.turn(args.frames)
            raw = w.finish()
            if "error" not in raw:
                peaks[b].append(raw["peak_rss_mb"])
        print(f"[bench] memory run {i + 1}/{args.memory_runs} done", file=sys.stderr)
    return peaks


def summarise(raw: dict, more_peaks: Sequence[float] = ()) -> dict:
    """Latency statistics per part (ms) and memory (MB) of one backend's raw run; IM (``peak_rss``)
    the median over its process and the ``more_peaks`` of further processes (``peak_rss_runs``)."""
    if "error" in raw:
        return raw
    t = raw["timings_ms"]
    part = {"IGT": [x["rollout"] for x in t]}
    if "baseline_head" in t[0]:
        part.update(IPT=[x["baseline_head"] for x in t],
                    refiners=[x["motion_refiner"] + x["planning_refiner"] for x in t],
                    ATS=[x["ats"] for x in t], frame=[x["total"] for x in t], host=[x["host"] for x in t],
                    rollout_host=[x["rollout_host"] for x in t],
                    dreamer_call=[x["dreamer_step"] / raw["future_steps"] for x in t],
                    fmp_call=[x["future_planner"] / raw["future_steps"] for x in t])
    igt_rounds = [float(np.median([x["rollout"] for x in t if x["round"] == r])) for r in range(raw["rounds"])]
    return {"backend": raw["backend"], "label": BACKENDS[raw["backend"]].label, "threads": raw["threads"],
            "latency_ms": {k: stats(v) for k, v in part.items()}, "IGT_p50_per_round": igt_rounds,
            "memory_mb": {"peak_rss": float(np.median(runs := [raw["peak_rss_mb"], *more_peaks])),
                          "peak_rss_runs": runs, "after_load": raw["rss_loaded_mb"], "at_start": raw["rss_start_mb"]},
            "first_frame_ms": raw.get("first_frame_ms"), "load_seconds": raw.get("load_seconds")}


def ratios(results: dict) -> dict:
    """IGT and IM ratios of every measured pair (row / column) inside this run: IGT the median
    over the rounds of the ratio of the two backends' medians in that round (``IGT_per_round``),
    IM the ratio of their IMs (median peak memories)."""
    ok = {k: v for k, v in results.items() if "error" not in v}
    out = {}
    for a, ra in ok.items():
        for b, rb in ok.items():
            if a != b:
                per_round = [x / y for x, y in zip(ra["IGT_p50_per_round"], rb["IGT_p50_per_round"])]
                out[f"{a} / {b}"] = {"IGT": float(np.median(per_round)), "IGT_per_round": per_round,
                                     "IM": ra["memory_mb"]["peak_rss"] / rb["memory_mb"]["peak_rss"]}
    return out


def run(args: argparse.Namespace) -> int:
    if args.rounds > args.frames:
        raise SparseWorldError(f"--rounds must be between 1 and --frames ({args.frames}), got {args.rounds}")
    args.out.mkdir(parents=True, exist_ok=True)
    scene = args.scene or default_scene()
    if args.soak is not None:
        from sparseworld.bench.soak import run_soak
        report = run_soak(args.artifacts, args.soak, args.out, [scene.parent])
        print(json.dumps(report, indent=1, default=str))
        return 0 if report.get("passed", True) else 1
    if args.fuzz is not None:
        from sparseworld.bench.fuzz import run_fuzz
        report = run_fuzz(args.fuzz, args.seed, args.artifacts, args.out)
        print(json.dumps(report, indent=1, default=str))
        return 0 if report.get("crashes", 0) == 0 else 1
    from sparseworld.bench.machine import bf16_hardware, machine_info, matmul_peaks
    from sparseworld.bench.report import write_report
    from sparseworld.models.cost import stage_flops
    from sparseworld.runtime.manifest import load_manifest

    started = perf_counter()
    manifest = load_manifest(args.artifacts)
    cfg = manifest.config
    machine = machine_info()
    print("[bench] matmul peaks ...", file=sys.stderr)
    before = matmul_peaks(args.threads)
    if "dense-runtime" in args.backends:
        from sparseworld.bench.dense import export_dense
        (args.out / "dense").mkdir(exist_ok=True)
        print("[bench] exporting the dense reference ...", file=sys.stderr)
        export_dense(cfg, args.out / "dense" / "dense.onnx")
    folders = {b: args.out / "dense" if b == "dense-runtime" else args.artifacts for b in args.backends}
    workers = [_Worker(b, folders[b], scene, args, args.out) for b in args.backends]
    # this machine's speed drifts by up to 2.5x within seconds: the peak is the best of the probe
    # before the backends, one after every round and one after the memory runs
    round_probes: list[dict[str, float]] = []
    measure_interleaved(workers, args.frames, args.rounds, lambda: round_probes.append(matmul_peaks(args.threads)))
    raws = {w.backend: w.finish() for w in workers}
    more = memory_runs([b for b, r in raws.items() if "error" not in r], folders, scene, args)
    results = {b: summarise(r, more.get(b, [])) for b, r in raws.items()}
    print("[bench] matmul peaks again ...", file=sys.stderr)
    after = matmul_peaks(args.threads)
    peaks = {k: max(p[k] for p in (before, *round_probes, after)) for k in before}
    sweeps = None
    if not args.no_sweeps:
        from sparseworld.bench.sweeps import run_sweeps
        sweeps = run_sweeps(cfg, args.threads, log=lambda s: print(s, file=sys.stderr))
    flops = stage_flops(cfg)
    report = {"machine": machine, "matmul_peak_gflops": peaks,
               "matmul_peak_probes_gflops": {"before": before, "rounds": round_probes, "after": after},
               "config": cfg.to_dict(),
              "settings": {"frames": args.frames, "warmup": args.warmup, "rounds": args.rounds,
                           "memory_runs": args.memory_runs,
                           "threads": args.threads, "scene": str(scene), "artifacts": str(args.artifacts),
                           "fast_path_topk": (manifest.data.get("fast_path") or {}).get("topk_agents")},
              "flops": flops, "results": results, "ratios": ratios(results), "sweeps": sweeps}
    if "dense-runtime" in results:
        from sparseworld.bench.dense import dense_flops
        report["dense_flops_per_step"] = dense_flops(cfg)
    fast_cfg = manifest.fast_config
    report["fast_path_flops"] = stage_flops(fast_cfg) if fast_cfg else None
    report["roofline"] = roofline(results, flops, report["fast_path_flops"], peaks,
                                  bool(bf16_hardware(machine["flags"])))
    report["targets"] = targets(report)
    report["wall_minutes"] = (perf_counter() - started) / 60.0  # the whole run, sweeps included
    (args.out / "bench.json").write_text(json.dumps(report, indent=1))
    md = write_report(report, args.out)
    print(md.read_text())
    return 0


def roofline(results: dict, flops: dict, fast_flops: dict | None, peaks: dict, bf16: bool = True) -> dict:
    """Achieved GFLOP/s of the dreamer and FMP calls per backend, and % of the matching peak
    (the fast path's calls are counted with the FLOPs of its K-slot graphs). ``bf16``: the CPU
    has bf16 matrix hardware; without it the bf16 probe measures an emulation, no peak, and
    the bf16 path gets no percentage."""
    out = {}
    for backend, r in results.items():
        peak = BACKENDS[backend].peak
        if "error" in r or peak is None:
            continue
        row = {}
        table = fast_flops if backend == "runtime-fast" and fast_flops else flops
        has_peak = bf16 or peak != "torch_bf16"
        for stage, key in (("dreamer_step", "dreamer_call"), ("future_planner", "fmp_call")):
            gflops = table[stage] / (r["latency_ms"][key]["p50"] / 1e3) / 1e9
            row[stage] = {"gflops": gflops, "peak": peak if has_peak else f"{peak} (emulated, no bf16 hardware)",
                          "percent_of_peak": 100 * gflops / peaks[peak] if has_peak else None}
        out[backend] = row
    return out


def targets(report: dict) -> list[dict]:
    """The issue's targets, each with the measured figure and pass / fail."""
    r, rat = report["results"], report["ratios"]
    rows = []

    def add(name, value, ok, unit=""):
        rows.append({"target": name, "measured": value, "unit": unit, "passed": bool(ok)})

    if "runtime-fast / pytorch-eager" in rat:
        v = rat["runtime-fast / pytorch-eager"]["IGT"]
        add("IGT fast path <= 0.25 x PyTorch eager fp32", v, v <= 0.25, "x")
    if "runtime-fast" in r and "error" not in r["runtime-fast"]:
        v = r["runtime-fast"]["latency_ms"]["IGT"]["p50"]
        add("IGT fast path < 100 ms (aim)", v, v < 100, "ms")
    roof = report["roofline"].get("runtime-fp32", {}).get("dreamer_step")
    if roof:
        add("fp32 Sparse Dreamer >= 60% of fp32 matmul peak", roof["percent_of_peak"],
            roof["percent_of_peak"] >= 60, "%")
    for b in ("runtime-fp32", "runtime-fast"):
        if f"{b} / pytorch-eager" in rat:
            v = rat[f"{b} / pytorch-eager"]["IM"]
            add(f"IM {b} <= 0.5 x PyTorch eager", v, v <= 0.5, "x")
    for b in ("runtime-fp32", "runtime-fast"):
        if b in r and "error" not in r[b]:
            lat = r[b]["latency_ms"]
            share = lat["rollout_host"]["p50"] / lat["IGT"]["p50"] * 100
            add(f"host time outside session.run in the rollout ({b}) < 5% of IGT", share, share < 5, "%")
            add(f"ATS < 2 ms per frame ({b})", lat["ATS"]["p50"], lat["ATS"]["p50"] < 2, "ms")
    for b in ("runtime-fp32", "runtime-fast"):
        key = f"dense-runtime / {b}"
        if key in rat:
            add(f"dense / sparse ({b}) IGT >= 5x", rat[key]["IGT"], rat[key]["IGT"] >= 5, "x")
            add(f"dense / sparse ({b}) IM >= 5x", rat[key]["IM"], rat[key]["IM"] >= 5, "x")
    return rows

