"""bench.md and the plots of a ``sparseworld bench`` run."""
from __future__ import annotations

from pathlib import Path

from sparseworld.bench.machine import bf16_hardware
from sparseworld.bench.worker import BACKENDS
from sparseworld.tables import format_table


def _fmt(x, digits=1):
    return "-" if x is None else f"{x:.{digits}f}"


def _md_table(headers, rows) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_report(report: dict, out: Path) -> Path:
    """Write bench.md (and PNGs) from the figures of bench.json; returns the markdown path."""
    res, m = report["results"], report["machine"]
    lines = ["# sparseworld bench", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, flags {' '.join(m['flags'])}; Python {m['python']}; "
             + ", ".join(f"{k} {v}" for k, v in m["libraries"].items() if v) + ".",
             f"Settings: {report['settings']['frames']} timed frames after {report['settings']['warmup']} warm-up, "
             f"in {report['settings']['rounds']} rounds (every backend in turn in each round), "
             f"{report['settings']['threads']} threads, config `{report['config']['name']}` "
             f"({report['config']['num_agents']} agent + {report['config']['num_map']} map slots, "
             f"{report['config']['future_steps']}-frame generation); each backend in its own process. "
             "Latencies are medians (p50) in ms; IM is the peak resident memory of the process in MB, "
             f"the median over {report['settings'].get('memory_runs', 1)} processes per backend (the timed one "
             "and further ones, one at a time, each running the same frames)."
             f" The run took {report['wall_minutes']:.1f} minutes.", "",
             "## Efficiency (the paper's table layout)", ""]
    rows = []
    for b, r in res.items():
        if "error" in r:
            rows.append([b, BACKENDS[b].representation, "failed", "", r["error"][:80]])
            continue
        lat = r["latency_ms"]
        rows.append([r["label"], BACKENDS[b].representation, _fmt(r["memory_mb"]["peak_rss"], 0),
                     _fmt(lat["IPT"]["p50"]) if "IPT" in lat else "-", _fmt(lat["IGT"]["p50"])])
    lines += [_md_table(["method", "representation", "IM (MB)", "IPT (ms)", "IGT (ms)"], rows), ""]
    runs = [f"{r['label']} {', '.join(_fmt(x, 0) for x in r['memory_mb']['peak_rss_runs'])}"
            for r in res.values() if "error" not in r and len(r["memory_mb"].get("peak_rss_runs", ())) > 1]
    if runs:
        lines += ["Peak memory of each process (MB): " + "; ".join(runs) + ".", ""]
    lines += ["## Every part, every backend", ""]
    rows = []
    for r in res.values():
        if "error" in r:
            continue
        for part, s in r["latency_ms"].items():
            rows.append([r["label"], part, _fmt(s["p50"]), _fmt(s["p90"]), _fmt(s["p99"]), _fmt(s["mean"]),
                         _fmt(s["std"]), s["n"]])
    lines += [_md_table(["backend", "part", "p50", "p90", "p99", "mean", "std", "n"], rows), ""]
    lines += ["## Ratios inside this run (row / column)", "",
              "IGT: the median over the rounds of the ratio of the two backends' median IGT in that round "
              "(each round runs every backend in turn); IM: the ratio of the two IMs (median peak memories).", ""]
    rows = [[k, _fmt(v["IGT"], 2), ", ".join(_fmt(x, 2) for x in v["IGT_per_round"]), _fmt(v["IM"], 2)]
            for k, v in report["ratios"].items()]
    lines += [_md_table(["pair", "IGT ratio", "per round", "IM ratio"], rows), ""]
    peaks, probes = report["matmul_peak_gflops"], report["matmul_peak_probes_gflops"]
    order = [probes["before"], *probes.get("rounds", []), probes["after"]]
    lines += ["## Roofline", "", "Matrix-multiply peaks measured in this run (GFLOP/s, 1024^3, the best of the probes "
              "before the backends, after each round and at the end; each probe in brackets, in that order): "
              + ", ".join(f"{k} {v:.0f} ({' / '.join(f'{p[k]:.0f}' for p in order)})" for k, v in peaks.items())
              + ".", ""]
    rows = [[res[b]["label"], stage, _fmt(v["gflops"]), v["peak"], _fmt(v["percent_of_peak"])]
            for b, row in report["roofline"].items() for stage, v in row.items()]
    lines += [_md_table(["backend", "stage", "achieved GFLOP/s", "peak used", "% of peak"], rows), ""]
    lines += above_peak_note(report["roofline"])
    lines += ["Analytic FLOPs per call (GFLOP): " + ", ".join(f"{k} {v / 1e9:.2f}" for k, v in report["flops"].items())
              + (f"; dense step {report['dense_flops_per_step'] / 1e9:.2f}" if "dense_flops_per_step" in report else "")
              + ".", ""]
    if report.get("sweeps"):
        lines += ["## How cost grows", "", _sweep_plot(report["sweeps"], out), ""]
        sw = report["sweeps"]
        rows = [[name, ", ".join(str(x) for x in s["x"]), ", ".join(f"{v:.0f}" for v in s["igt_ms"]),
                 _fmt(s.get("exponent"), 2) if "exponent" in s else f"speed-up {s['speedup']:.2f}"]
                for name, s in sw.items()]
        lines += [_md_table(["sweep", "points", "IGT (ms)", "growth exponent"], rows), ""]
    lines += ["## Targets", ""]
    rows = [[t["target"], f"{t['measured']:.3g} {t['unit']}", "pass" if t["passed"] else "FAIL"]
            for t in report["targets"]]
    lines += [_md_table(["target", "measured", ""], rows), ""]
    lines += [_pytorch_note(report), ""]
    path = out / "bench.md"
    path.write_text("\n".join(lines))
    print(format_table(["target", "measured", ""], [[t["target"], f"{t['measured']:.3g} {t['unit']}",
                                                     "pass" if t["passed"] else "FAIL"] for t in report["targets"]]))
    return path


def above_peak_note(roofline: dict) -> list[str]:
    """Report lines saying so when a stage ran above its measured peak (none otherwise)."""
    if not any((v["percent_of_peak"] or 0) > 100 for row in roofline.values() for v in row.values()):
        return []
    return ["Above 100%: a stage ran faster than every probe of its peak; the probes fell in slower moments "
            "of the machine, underestimate the peak, and the percentages overstate the efficiency in this run.", ""]


def _pytorch_note(report: dict) -> str:
    """Where PyTorch's own best CPU path stands against the runtime, from this run's pair-by-pair
    ratios (``report["ratios"]``, as the ratio table gives them)."""
    ratios, compiled = report["ratios"], "pytorch-compile-bf16"

    def ratio(a: str, b: str, part: str = "IGT") -> float | None:
        r = ratios.get(f"{a} / {b}")
        return None if r is None else r[part]

    fp32 = ratio("runtime-fp32", compiled)  # above 1: torch.compile + bf16 is faster
    if fp32 is None:
        return ""
    hardware = bf16_hardware(report["machine"]["flags"])
    if fp32 > 1:
        text = (f"Where PyTorch is ahead: torch.compile + bf16 autocast generates {fp32:.1f}x faster than "
                f"the fp32 runtime ({', '.join(hardware) or 'bf16'} kernels; onnxruntime has no bf16 matrix "
                "kernels on CPU).")
    else:  # each ratio read in the direction it is printed (a median of ratios is not 1 / the reverse's)
        text = (f"torch.compile + bf16 autocast generates {ratio(compiled, 'runtime-fp32'):.1f}x slower than the "
                "fp32 runtime: "
                + ("this CPU has no bf16 matrix hardware (no AMX or AVX-512 BF16), so bf16 runs emulated; on "
                   "CPUs with AMX it is PyTorch's fastest CPU path." if not hardware else
                   f"even with {', '.join(hardware)}."))
    fast = ratio(compiled, "runtime-fast")  # above 1: the fast path is faster
    if fast is not None:
        text += (f" The runtime's fast path (int8 + top-K) generates {fast:.1f}x faster than it." if fast > 1
                 else f" It generates {ratio('runtime-fast', compiled):.1f}x faster than the runtime's fast path.")
    less = [f"{m:.1f}x ({name})" for b, name in (("runtime-fp32", "fp32"), ("runtime-fast", "fast path"))
            if (m := ratio(compiled, b, "IM")) is not None]
    return text + (" The runtime buys no torch on the target, " + (f"{' and '.join(less)} less memory than "
                   "torch.compile's process" if less else "less memory") + ", no compile step and no compiler.")


def _sweep_plot(sweeps: dict, out: Path) -> str:
    from sparseworld.bev import pyplot

    plt = pyplot()
    names = [n for n in ("agents", "horizon", "cache_frames", "threads") if n in sweeps]
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.2))
    titles = {"agents": "agent + map slots", "horizon": "horizon f", "cache_frames": "cached frames m",
              "threads": "threads"}
    for ax, name in zip(axes, names):
        s = sweeps[name]
        ax.plot(s["x"], s["igt_ms"], "o-")
        if name != "threads":
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.set_xlabel(titles[name])
        ax.set_ylabel("IGT (ms)")
        ax.set_title(f"{titles[name]}" + (f": slope {s['exponent']:.2f}" if "exponent" in s else ""), fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sweeps.png", dpi=90)
    plt.close(fig)
    return "![sweeps](sweeps.png)"
