"""``sparseworld bench``: the paper's efficiency table, measured side by side in one run.

Every backend runs in its own process (``bench/worker.py``) so that one backend's memory
does not colour another's; ratios are computed pair by pair inside the run, since this
machine's speed drifts. Writes ``bench.json`` (every figure with units and settings),
``bench.md`` (the paper's table first, then backends, roofline, sweeps, targets) and PNGs.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from sparseworld.bench.measure import stats
from sparseworld.bench.worker import BACKENDS

DEFAULT_BACKENDS = ("pytorch-eager", "pytorch-compile-bf16", "runtime-fp32", "runtime-fp32-no-arena",
                    "runtime-fp32-arena", "runtime-fast", "dense-runtime")
LABELS = {"pytorch-eager": "PyTorch eager fp32", "pytorch-compile-bf16": "PyTorch torch.compile + bf16 autocast",
          "runtime-fp32": "runtime fp32 (onnxruntime, one shared arena)",
          "runtime-fp32-no-arena": "runtime fp32, arena off",
          "runtime-fp32-arena": "runtime fp32, an arena per stage + memory patterns",
          "runtime-fast": "runtime fast path (int8 + top-K)", "dense-runtime": "dense occupancy reference (runtime)"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help="the paper's efficiency table, measured on this machine",
        description="Measure memory (IM: peak RSS per process), the baseline head (IPT), the 4-frame generation "
                    "(IGT: Sparse Dreamer + FMP per step, cache updates included), refiners, ATS and the whole "
                    "frame for PyTorch eager, torch.compile + bf16, the runtime (fp32 with one shared arena, the "
                    "arena off, an arena per stage; fast path) and a "
                    "dense occupancy reference, each in its own process; the machine's matmul peaks and achieved "
                    "GFLOP/s; sweeps over agent slots, horizon, cached frames and threads. Export the artifacts "
                    "first: sparseworld export --config paper --random-init --precision int8 --fast-topk 300 --out DIR. "
                    "--soak N and --fuzz N run the long-run and bad-input benchmarks instead.")
    p.add_argument("--artifacts", type=Path, required=True, help="artifact folder (paper config for the table)")
    p.add_argument("--out", type=Path, required=True, help="report folder (created)")
    p.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(DEFAULT_BACKENDS), metavar="NAME",
                   help=f"subset of {', '.join(BACKENDS)}")
    p.add_argument("--frames", type=int, default=20, help="timed frames per backend (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed frames first (default 3)")
    p.add_argument("--threads", type=int, default=2, help="intra-op threads (default 2)")
    p.add_argument("--no-sweeps", action="store_true", help="skip the scaling sweeps")
    p.add_argument("--scene", type=Path, default=None, help="scene whose frames are used (default scene-0061)")
    p.add_argument("--soak", type=int, default=None, metavar="N", help="instead: stream N frames through one runtime")
    p.add_argument("--fuzz", type=int, default=None, metavar="N", help="instead: N generated bad inputs")
    p.add_argument("--seed", type=int, default=0, help="seed of --fuzz (default 0)")
    p.set_defaults(func=run)


def _worker(backend: str, artifacts: Path, scene: Path, args, out: Path) -> dict:
    target = out / f"raw_{backend}.json"
    cmd = [sys.executable, "-m", "sparseworld.bench.worker", "--backend", backend, "--artifacts", str(artifacts),
           "--scene", str(scene), "--frames", str(args.frames), "--warmup", str(args.warmup),
           "--threads", str(args.threads), "--out", str(target)]
    print(f"[bench] {LABELS[backend]} ...", file=sys.stderr)
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if done.returncode != 0:
        return {"backend": backend, "error": done.stderr.strip().splitlines()[-1] if done.stderr else "failed"}
    return json.loads(target.read_text())


def summarise(raw: dict) -> dict:
    """Latency statistics per part (ms) and memory (MB) of one backend's raw run."""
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
    return {"backend": raw["backend"], "label": LABELS[raw["backend"]], "threads": raw["threads"],
            "latency_ms": {k: stats(v) for k, v in part.items()},
            "memory_mb": {"peak_rss": raw["peak_rss_mb"], "after_load": raw["rss_loaded_mb"],
                          "at_start": raw["rss_start_mb"]},
            "first_frame_ms": raw.get("first_frame_ms"), "load_seconds": raw.get("load_seconds")}


def ratios(results: dict) -> dict:
    """IGT and IM ratios of every measured pair (row / column, medians), inside this run."""
    ok = {k: v for k, v in results.items() if "error" not in v}
    out = {}
    for a, ra in ok.items():
        for b, rb in ok.items():
            if a != b:
                out[f"{a} / {b}"] = {"IGT": ra["latency_ms"]["IGT"]["p50"] / rb["latency_ms"]["IGT"]["p50"],
                                     "IM": ra["memory_mb"]["peak_rss"] / rb["memory_mb"]["peak_rss"]}
    return out


def run(args: argparse.Namespace) -> int:
    from sparseworld.paths import shipped_scenes

    args.out.mkdir(parents=True, exist_ok=True)
    scene = args.scene or shipped_scenes() / "nuscenes-mini" / "sd_nuscenes_scene-0061.pkl"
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
    results = {}
    for backend in args.backends:
        folder = args.out / "dense" if backend == "dense-runtime" else args.artifacts
        results[backend] = summarise(_worker(backend, folder, scene, args, args.out))
    # this machine's speed drifts: the peak is the best of a probe before and one after the backends
    print("[bench] matmul peaks again ...", file=sys.stderr)
    after = matmul_peaks(args.threads)
    peaks = {k: max(before[k], after[k]) for k in before}
    sweeps = None
    if not args.no_sweeps:
        from sparseworld.bench.sweeps import run_sweeps
        sweeps = run_sweeps(cfg, args.threads, log=lambda s: print(s, file=sys.stderr))
    flops = stage_flops(cfg)
    report = {"machine": machine, "matmul_peak_gflops": peaks,
              "matmul_peak_probes_gflops": {"before": before, "after": after}, "config": cfg.to_dict(),
              "settings": {"frames": args.frames, "warmup": args.warmup, "threads": args.threads,
                           "scene": str(scene), "artifacts": str(args.artifacts),
                           "fast_path_topk": (manifest.data.get("fast_path") or {}).get("topk_agents")},
              "flops": flops, "results": results, "ratios": ratios(results), "sweeps": sweeps}
    if "dense-runtime" in results:
        from sparseworld.bench.dense import dense_flops
        report["dense_flops_per_step"] = dense_flops(cfg)
    fast_cfg = manifest.fast_config
    report["fast_path_flops"] = stage_flops(fast_cfg) if fast_cfg else None
    report["roofline"] = roofline(results, flops, report["fast_path_flops"], peaks, bool(bf16_hardware(machine["flags"])))
    report["targets"] = targets(report)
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
    peak_of = {"pytorch-eager": "torch_fp32", "pytorch-compile-bf16": "torch_bf16", "runtime-fp32": "ort_fp32",
               "runtime-fp32-no-arena": "ort_fp32", "runtime-fp32-arena": "ort_fp32", "runtime-fast": "ort_int8"}
    for backend, r in results.items():
        if "error" in r or "dreamer_call" not in r["latency_ms"]:
            continue
        row = {}
        table = fast_flops if backend == "runtime-fast" and fast_flops else flops
        peak = peak_of[backend]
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
        add("fp32 Sparse Dreamer >= 60% of fp32 matmul peak", roof["percent_of_peak"], roof["percent_of_peak"] >= 60, "%")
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

