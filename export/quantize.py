"""int8 graphs of the heavy stages (onnxruntime dynamic quantization).

Recipe: signed int8 weights, per channel, in the reduced 7-bit range, ``MatMul`` nodes
only (quantizing other op types breaks the opset-23 ``Attention`` op), with the output
heads (regression, classification, motion and plan heads) left in fp32: they carried most
of the error when quantized. Unsigned weights miss the AMX kernel. The reduced range is for
CPUs without VNNI (AVX2, AVX-512F): their kernels sum u8 x s8 products pairwise into
saturating int16 (``vpmaddubsw``), which full-range weights overflow; on an AVX2-only AMD
EPYC the paper model's baseline-head features came out at cosine 0.988 to fp32 with full
range and 0.9999 with the reduced one. VNNI / AMX kernels accumulate in int32 either way,
so one graph serves every x86 CPU. Geometry (GIA, anchors) has no MatMul and stays fp32.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import onnx
from onnxruntime.quantization import QuantType, quantize_dynamic

from .onnx_export import quiet_logs

# the quantize_dynamic options of every int8 graph (the benchmarks' int8 peak probe uses them too)
QUANTIZE_OPTIONS = {"op_types_to_quantize": ["MatMul"], "per_channel": True, "reduce_range": True,
                    "weight_type": QuantType.QInt8}
HEAVY_STAGES = ("baseline_head", "dreamer_step", "future_planner", "motion_refiner")
# module scopes whose MatMuls stay fp32
FP32_SCOPES = ("dreamer.agent_reg", "dreamer.map_reg", "dreamer.agent_cls", "dreamer.map_cls", "motion", "plan")


def _scopes(node: onnx.NodeProto) -> list[str]:
    for p in node.metadata_props:
        if p.key == "pkg.torch.onnx.name_scopes":
            return [s.strip(" '") for s in p.value.strip("[]").split(",")]
    return []


def head_matmuls(model: onnx.ModelProto) -> list[str]:
    """Names of the MatMul nodes inside the output heads."""
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and any(s in FP32_SCOPES for s in _scopes(n))]


def quantize_stages(folder: Path, fp32_entries: dict, log: Callable[[str], None]) -> dict[str, str]:
    """Write an ``.int8.onnx`` twin of each heavy stage among ``fp32_entries``; returns stage -> file name."""
    out = {}
    for stage in (s for s in HEAVY_STAGES if s in fp32_entries):
        src = folder / fp32_entries[stage]["file"]
        dst = src.with_name(src.name.replace(".onnx", ".int8.onnx"))
        keep = head_matmuls(onnx.load(str(src)))
        with quiet_logs(""):
            quantize_dynamic(str(src), str(dst), nodes_to_exclude=keep, **QUANTIZE_OPTIONS)
        log(f"[{stage}] int8: MatMul weights quantized per channel (7-bit range), {len(keep)} head MatMuls kept fp32")
        out[stage] = dst.name
    return out
