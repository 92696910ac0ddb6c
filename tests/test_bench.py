"""The benchmark harness runs end to end and reports what it claims (no timing assertions)."""
from __future__ import annotations

import json
import time

import pytest

torch = pytest.importorskip("torch")

from sparseworld.bench.measure import growth_exponent, stats  # noqa: E402
from sparseworld.bench.proc import peak_rss_mb, rss_mb  # noqa: E402
from sparseworld.cli import main  # noqa: E402


def test_statistics_and_growth_exponent():
    s = stats([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s["p50"] == 3.0 and s["n"] == 5 and s["p99"] > s["p90"] > s["p50"]
    assert growth_exponent([1, 2, 4, 8], [3, 12, 48, 192]) == pytest.approx(2.0)
    assert 0 < rss_mb() <= peak_rss_mb()


def test_dense_reference_flops_match_the_flop_counter():
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    from sparseworld.bench.dense import DenseForecaster, dense_flops
    from sparseworld.bench.dense_rollout import dense_inputs
    from sparseworld.runtime.config import get_config

    cfg = get_config("tiny")
    model = DenseForecaster(cfg).eval()
    inputs = [torch.from_numpy(v) for v in dense_inputs(cfg).values()]
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        occ, tokens = model(*inputs)
    assert counter.get_total_flops() == dense_flops(cfg)
    assert occ.shape == inputs[0].shape and torch.isfinite(occ).all()


def test_memory_probe_reports_every_phase(tiny_artifacts):
    import re
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "sparseworld.bench.memory", "--artifacts", str(tiny_artifacts[0]),
                          "--frames", "2", "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    for phase in ("interpreter", "imports", "sessions", "scene and frames"):
        assert re.search(rf"^{phase}\s+\d+\.\d\s+\d+\.\d$", out.stdout, re.M), (phase, out.stdout)
    frames = re.findall(r"^frame \d: peak ([\d.]+) MB \(\+([\d.]+) over the ([\d.]+) before it\)", out.stdout, re.M)
    assert len(frames) == 2
    for peak, added, before in frames:  # the peak is the memory before the frame plus what it added
        assert float(added) >= 0 and float(peak) == pytest.approx(float(before) + float(added), abs=0.15)
    held, used = map(float, re.search(r"glibc heap: ([\d.]+) MB held, ([\d.]+) in use", out.stdout).groups())
    assert held >= used > 0
    # the PyTorch eager process, phase by phase: torch is among its imports
    eager = subprocess.run([sys.executable, "-m", "sparseworld.bench.memory", "--artifacts", str(tiny_artifacts[0]),
                            "--frames", "1", "--threads", "1", "--eager"], capture_output=True, text=True, timeout=300)
    assert eager.returncode == 0, eager.stderr
    imports = {o: float(re.search(r"^imports\s+(\d+\.\d)", o, re.M).group(1)) for o in (out.stdout, eager.stdout)}
    assert imports[eager.stdout] > imports[out.stdout] + 50  # torch alone is far more than 50 MB
    assert re.search(r"^stages \(PyTorch\)\s+\d+\.\d\s+\d+\.\d$", eager.stdout, re.M), eager.stdout
    assert len(re.findall(r"^frame 1: peak ", eager.stdout, re.M)) == 1
    bad = subprocess.run([sys.executable, "-m", "sparseworld.bench.memory", "--artifacts", str(tiny_artifacts[0]),
                          "--eager", "--arena", "off"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--arena is the runtime's" in bad.stderr


def test_memory_probe_reports_each_stage_call_of_the_first_frame(tiny_artifacts):
    import re
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "sparseworld.bench.memory", "--artifacts", str(tiny_artifacts[0]),
                          "--frames", "2", "--threads", "1", "--stages", "--arena", "off"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    calls = re.findall(r"^  (\w+) +peak \+([\d.]+) MB over the ([\d.]+) before its call$", out.stdout, re.M)
    names = [c[0] for c in calls]
    steps = names.count("dreamer_step")
    assert steps >= 1 and names == ["baseline_head"] + ["dreamer_step", "future_planner"] * steps + [
        "motion_refiner", "planning_refiner"], out.stdout
    assert "frame 1: per-stage peaks above" in out.stdout  # its own peak is not claimed
    assert len(re.findall(r"^frame 2: peak ", out.stdout, re.M)) == 1


def test_bench_writes_its_report(tiny_artifacts, tmp_path):
    folder = tiny_artifacts[0]
    out = tmp_path / "bench"
    start = time.perf_counter()
    assert main(["bench", "--artifacts", str(folder), "--out", str(out), "--frames", "3", "--rounds", "2",
                 "--warmup", "1", "--no-sweeps", "--memory-runs", "2", "--backends", "pytorch-eager", "runtime-fp32",
                 "runtime-fp32-no-arena", "runtime-fp32-arena"]) == 0
    minutes = (time.perf_counter() - start) / 60.0
    report = json.loads((out / "bench.json").read_text())
    assert 0.5 * minutes < report["wall_minutes"] <= minutes  # the run records its own duration
    for backend in ("pytorch-eager", "runtime-fp32", "runtime-fp32-no-arena", "runtime-fp32-arena"):
        r = report["results"][backend]
        assert "error" not in r, r
        assert r["latency_ms"]["IGT"]["n"] == 3 and r["latency_ms"]["IGT"]["p50"] > 0
        assert r["memory_mb"]["peak_rss"] >= r["memory_mb"]["after_load"] > 0
        raw = json.loads((out / f"raw_{backend}.json").read_text())  # 3 frames in 2 rounds: 2 + 1
        # IM: the median of the timed process's peak and a second process's, which ran the same frames
        second = json.loads((out / f"raw_{backend}.mem1.json").read_text())
        assert len(second["timings_ms"]) == 3
        assert r["memory_mb"]["peak_rss_runs"] == [raw["peak_rss_mb"], second["peak_rss_mb"]]
        assert r["memory_mb"]["peak_rss"] == pytest.approx((raw["peak_rss_mb"] + second["peak_rss_mb"]) / 2)
        assert [t["round"] for t in raw["timings_ms"]] == [0, 0, 1]
        assert r["IGT_p50_per_round"][1] == raw["timings_ms"][2]["rollout"]
    pair = report["ratios"]["runtime-fp32 / pytorch-eager"]
    fp32, eager = (report["results"][b]["IGT_p50_per_round"] for b in ("runtime-fp32", "pytorch-eager"))
    assert pair["IGT_per_round"] == pytest.approx([f / e for f, e in zip(fp32, eager)])
    assert pair["IGT"] == pytest.approx(sum(pair["IGT_per_round"]) / 2)  # the median of two
    # torch is not loaded by the runtime's process: its memory is well below PyTorch's
    assert report["results"]["runtime-fp32"]["memory_mb"]["after_load"] < \
        report["results"]["pytorch-eager"]["memory_mb"]["after_load"]
    assert "runtime-fp32 / pytorch-eager" in report["ratios"]
    assert report["matmul_peak_gflops"]["ort_fp32"] > 0 and report["machine"]["cores"] >= 1
    probes = report["matmul_peak_probes_gflops"]
    assert len(probes["rounds"]) == 2  # one probe after each round
    assert report["matmul_peak_gflops"]["ort_fp32"] == max(p["ort_fp32"] for p in
                                                           (probes["before"], *probes["rounds"], probes["after"]))
    md = (out / "bench.md").read_text()
    assert "| method | representation | IM (MB) | IPT (ms) | IGT (ms) |" in md and "## Targets" in md
    assert f"The run took {report['wall_minutes']:.1f} minutes." in md
    assert "the median over 2 processes per backend" in md and "Peak memory of each process (MB): " in md
    eager, fp32 = (report["results"][b]["memory_mb"]["peak_rss"] for b in ("pytorch-eager", "runtime-fp32"))
    assert report["ratios"]["runtime-fp32 / pytorch-eager"]["IM"] == pytest.approx(fp32 / eager)


def test_roofline_and_pytorch_note_follow_the_cpu():
    """Without bf16 hardware the bf16 probe is an emulation: no percentage of it; the note on
    PyTorch's best path says what this run measured, either way round."""
    from sparseworld.bench.command import ratios, roofline
    from sparseworld.bench.machine import bf16_hardware
    from sparseworld.bench.report import _pytorch_note, above_peak_note

    lat = {"dreamer_call": {"p50": 100.0}, "fmp_call": {"p50": 50.0}}
    results = {"pytorch-compile-bf16": {"latency_ms": {**lat, "IGT": {"p50": 600.0}}},
               "runtime-fp32": {"latency_ms": {**lat, "IGT": {"p50": 300.0}}}}
    flops = {"dreamer_step": 1e10, "future_planner": 5e9}
    peaks = {"torch_bf16": 1.0, "ort_fp32": 200.0}
    assert not bf16_hardware(["avx2"]) and bf16_hardware(["avx2", "amx_bf16"]) == ["amx_bf16"]
    row = roofline(results, flops, None, peaks, bf16=False)
    assert row["pytorch-compile-bf16"]["dreamer_step"]["percent_of_peak"] is None
    assert row["runtime-fp32"]["dreamer_step"]["percent_of_peak"] == pytest.approx(50.0)  # 100 of 200 GFLOP/s
    above = roofline(results, flops, None, peaks)
    assert above["pytorch-compile-bf16"]["dreamer_step"]["percent_of_peak"] > 100
    assert above_peak_note(row) == [] and "Above 100%" in above_peak_note(above)[0]  # the report says so
    # the note reads the run's pair-by-pair ratios (per-round medians), not the backends' p50s
    def note(flags, **rounds):
        for b, r in rounds.items():
            results[b]["IGT_p50_per_round"] = r
            results[b]["memory_mb"] = {"peak_rss": 700.0 if "compile" in b else 200.0}
        return _pytorch_note({"ratios": ratios(results), "machine": {"flags": flags}})

    slow = note(["avx2"], **{"pytorch-compile-bf16": [600.0, 600.0, 600.0], "runtime-fp32": [300.0, 300.0, 300.0]})
    assert "2.0x slower" in slow and "no bf16 matrix hardware" in slow
    # per round 2, 1 and 4: the median 2.0x, where the ratio of the medians would say 3.0x
    fast = note(["amx_bf16"], **{"pytorch-compile-bf16": [150.0, 100.0, 75.0], "runtime-fp32": [300.0, 100.0, 300.0]})
    assert fast.startswith("Where PyTorch is ahead") and "2.0x faster" in fast and "amx_bf16" in fast
    results["runtime-fast"] = {}
    both = note(["amx_bf16"], **{"pytorch-compile-bf16": [150.0] * 3, "runtime-fast": [50.0] * 3})
    assert "fast path (int8 + top-K) generates 3.0x faster than it" in both and "3.5x (fast path) less memory" in both
    assert "2.0x faster than the runtime's fast path" in note([], **{"runtime-fast": [300.0] * 3})


def test_the_attention_probe_times_kernels_that_agree_with_numpy():
    from sparseworld.bench.attention import probe
    from sparseworld.models.layers import QUERY_BLOCK

    found = probe(tokens=2 * QUERY_BLOCK + 9, heads=2, head_dims=8, threads=1, repeats=1)  # blocked: 3 blocks
    assert set(found) == {"torch-sdpa", "ort-attention", "ort-attention-blocked", "ort-mha-masked", "ort-mha-unmasked"}
    for name, r in found.items():
        assert r["ms"] > 0 and r["max_err"] < 1e-5, name


def test_the_iobinding_probe_times_every_graph_with_the_same_outputs(tiny_artifacts):
    from sparseworld.bench.iobinding import compare, graphs

    folder = tiny_artifacts[0]
    files = graphs(folder)
    assert {f.name for f in files} >= {"dreamer_step.onnx", "future_planner.onnx", "baseline_head.onnx"}
    r = compare(files[0], threads=1, rounds=1, calls=1)  # raises if IO binding changed an output
    assert r["run_ms"] > 0 and r["iobinding_ms"] > 0 and r["ratio"] == pytest.approx(r["iobinding_ms"] / r["run_ms"])


def test_bench_reports_a_failing_backend_and_refuses_bad_rounds(tiny_artifacts, tmp_path, capsys):
    """A backend whose process fails is reported with its error and the others still run;
    more rounds than frames is refused before anything is measured."""
    out = tmp_path / "bench"
    assert main(["bench", "--artifacts", str(tiny_artifacts[0]), "--out", str(out), "--frames", "2", "--rounds", "3",
                 "--no-sweeps"]) == 1
    assert "--rounds must be between 1 and --frames (2), got 3" in capsys.readouterr().err and not out.exists()
    # no int8 graphs in the tiny export: the fast path's process fails at load
    assert main(["bench", "--artifacts", str(tiny_artifacts[0]), "--out", str(out), "--frames", "2", "--rounds", "2",
                 "--warmup", "0", "--no-sweeps", "--backends", "runtime-fast", "runtime-fp32"]) == 0
    report = json.loads((out / "bench.json").read_text())
    assert "no int8 graphs" in report["results"]["runtime-fast"]["error"]
    assert report["results"]["runtime-fp32"]["latency_ms"]["IGT"]["n"] == 2 and report["ratios"] == {}
    # the failed backend gets no further memory processes; the other its default two
    assert len(report["results"]["runtime-fp32"]["memory_mb"]["peak_rss_runs"]) == 3
    assert not list(out.glob("raw_runtime-fast.mem*"))
