"""The machine a benchmark ran on, and its own limits (matrix-multiply peaks) measured in the same run."""
from __future__ import annotations

import functools
import os
import platform

import numpy as np

from sparseworld import installed_versions
from sparseworld.bench.measure import call_seconds

_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def machine_info() -> dict:
    """CPU model and the flags that matter here, cores, Python and library versions, BLAS env."""
    model, flags = platform.processor(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and not model.strip():
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    libs = installed_versions(("sparseworld", "numpy", "onnxruntime", "onnx", "torch", "python-fcl"))
    return {"cpu": model, "flags": [f for f in _FLAGS if f in flags], "cores": os.cpu_count(),
            "python": platform.python_version(), "libraries": libs,
            "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_CORETYPE") if k in os.environ}}


BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # CPU flags of bf16 matrix hardware


def bf16_hardware(flags: list[str]) -> list[str]:
    """The CPU's bf16 matrix hardware among its ``flags`` (AMX, AVX-512 BF16; empty: none, and
    PyTorch's bf16 runs emulated, far below its fp32)."""
    return [f for f in BF16_FLAGS if f in flags]


def _best_rate(fn, flops: float, repeats: int = 20) -> float:
    fn()  # warm-up
    best = min(call_seconds(fn) for _ in range(repeats))
    return flops / best / 1e9


def matmul_peaks(threads: int, n: int = 1024) -> dict[str, float]:
    """GFLOP/s of an n x n x n matrix product with the kernels each path uses: onnxruntime fp32
    MatMul, onnxruntime int8 (the graph ``quantize_dynamic`` makes of a MatMul with a constant
    weight, with the options of the runtime's int8 graphs), and torch fp32 / bf16 (bf16 uses AMX
    where present; see :func:`bf16_hardware`)."""
    import tempfile
    from pathlib import Path

    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper
    from onnxruntime.quantization import quantize_dynamic

    from sparseworld.export.onnx_export import quiet_logs
    from sparseworld.export.quantize import QUANTIZE_OPTIONS
    from sparseworld.runtime.sessions import session_options

    flops = 2.0 * n ** 3
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    g = helper.make_graph([helper.make_node("MatMul", ["a", "w"], ["c"])], "mm",
                          [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
                          [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
                          [numpy_helper.from_array(rng.standard_normal((n, n)).astype(np.float32), "w")])
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        fp32, int8 = Path(tmp) / "mm.onnx", Path(tmp) / "mm.int8.onnx"
        onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(fp32))
        with quiet_logs(""):  # the quantizer's advice to pre-process a one-MatMul graph
            quantize_dynamic(str(fp32), str(int8), **QUANTIZE_OPTIONS)
        for name, path in (("ort_fp32", fp32), ("ort_int8", int8)):
            sess = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
            out[name] = _best_rate(functools.partial(sess.run, None, {"a": a}), flops)
    import torch  # the benchmarks need the training extra (the int8 options come from export/)
    torch.set_num_threads(threads)
    for name, dt in (("torch_fp32", torch.float32), ("torch_bf16", torch.bfloat16)):
        a = torch.randn(n, n, dtype=dt)
        out[name] = _best_rate(functools.partial(torch.mm, a, a), flops)
    return out
