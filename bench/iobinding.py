"""Does onnxruntime's IO binding pay here? ``python -m sparseworld.bench.iobinding --artifacts DIR``.

For every stage graph of an artifacts folder (every precision the export made, the fast
path's graphs included), times ``session.run`` with numpy feeds (what the runtime
does) against ``run_with_iobinding`` with the inputs bound and every output written into a
preallocated buffer, in interleaved rounds on the same random inputs; both must give the
same outputs. The runtime's default session settings, ``--threads`` intra-op threads.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sparseworld.bench.measure import median_ms


def compare(path: Path, threads: int = 2, rounds: int = 3, calls: int = 10) -> dict[str, float]:
    """``{"run_ms", "iobinding_ms", "ratio"}``: medians over ``rounds`` interleaved rounds of
    ``calls`` timed calls each (ratio = IO binding / plain)."""
    import onnxruntime as ort

    from sparseworld.bench.attention import random_feeds
    from sparseworld.runtime.sessions import session_options

    sess = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
    feeds = random_feeds(sess)
    names = [o.name for o in sess.get_outputs()]
    want = sess.run(names, feeds)
    buffers = [np.empty_like(w) for w in want]
    binding = sess.io_binding()
    for name, value in feeds.items():
        binding.bind_cpu_input(name, value)
    for name, buf in zip(names, buffers):
        binding.bind_output(name, "cpu", 0, buf.dtype, buf.shape, buf.ctypes.data)
    sess.run_with_iobinding(binding)
    for name, w, got in zip(names, want, buffers):
        if not np.array_equal(w, got, equal_nan=True):
            raise AssertionError(f"{path.name}: output {name} differs under IO binding")
    plain, bound = [], []
    for _ in range(rounds):
        plain.append(median_ms(lambda: sess.run(names, feeds), calls, warmup=0))
        bound.append(median_ms(lambda: sess.run_with_iobinding(binding), calls, warmup=0))
    run_ms, io_ms = float(np.median(plain)), float(np.median(bound))
    return {"run_ms": run_ms, "iobinding_ms": io_ms, "ratio": io_ms / run_ms}


def graphs(folder: Path) -> list[Path]:
    """The stage graphs listed by the folder's manifest (every precision, then the fast path's)."""
    from sparseworld.runtime.manifest import load_manifest

    data = load_manifest(folder).data
    tables = list(data["stages"].values()) + list((data.get("fast_path") or {}).get("stages", {}).values())
    return [folder / entry["file"] for table in tables for entry in table.values()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artifacts", type=Path, required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--calls", type=int, default=10)
    a = p.parse_args()
    print(f"{'graph':34s} {'run (ms)':>9s} {'IO binding (ms)':>16s} {'ratio':>6s}")
    for path in graphs(a.artifacts):
        r = compare(path, a.threads, a.rounds, a.calls)
        print(f"{path.name:34s} {r['run_ms']:9.2f} {r['iobinding_ms']:16.2f} {r['ratio']:6.2f}")


if __name__ == "__main__":
    main()
