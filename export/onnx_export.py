"""One stage -> one ONNX graph, checked.

Exporter: pinned to ``torch.onnx.export(..., dynamo=True)`` (the torch.export-based
exporter). At opset 23 it turns ``scaled_dot_product_attention`` into ONNX ``Attention``
ops, which measured fastest and leanest in fp32 here (about 10% faster and 25% less
memory than the TorchScript exporter at opset 17), and recent torch made it the default
anyway; pinning it explicitly keeps exports stable across torch releases. Weights are
stored inline (``external_data=False``; every stage is far below 2 GB), so each stage is
one self-contained file, and the same checkpoint exports to byte-identical files.
"""
from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections import Counter
from pathlib import Path

import onnx
from onnx import numpy_helper
import torch

from sparseworld.models.inputs import example_inputs
from sparseworld.models.stages import Stage
from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import CONTRACTS
from sparseworld.runtime.errors import ArtifactError
from sparseworld.runtime.manifest import FORMAT_VERSION

EXPORTER = "torch.onnx.export(dynamo=True)"
DEFAULT_OPSET = 23
MIN_OPSET = 17
_FORBIDDEN_OPS = ("If", "Loop", "Scan")


def check_opset(opset: int, where: str) -> None:
    """Refuse an opset below ``MIN_OPSET``."""
    if opset < MIN_OPSET:
        raise ArtifactError(where, "opset", f"{opset} < {MIN_OPSET}: LayerNormalization needs opset 17")


def export_stage(module: Stage, cfg: ModelConfig, path: Path, opset: int = DEFAULT_OPSET) -> onnx.ModelProto:
    """Export ``module`` to ``path`` (batch of one, static shapes), tag it, and check it."""
    check_opset(opset, str(path))
    contract = CONTRACTS[module.name]
    inputs = example_inputs(module.name, cfg)
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), quiet_logs("torch.onnx", "onnxscript"):
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), tuple(inputs.values()), str(path), input_names=list(contract.input_names),
                          output_names=list(contract.output_names), opset_version=opset, dynamo=True,
                          external_data=False, optimize=True, verbose=False)
    model = onnx.load(str(path))
    fold_weight_transposes(model)
    del model.metadata_props[:]
    for key, value in (("sparseworld.stage", module.name), ("sparseworld.manifest_format", str(FORMAT_VERSION)),
                       ("sparseworld.config", cfg.name)):
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    check_graph(path, module.name, cfg, opset)
    return model


def fold_weight_transposes(model: onnx.ModelProto) -> int:
    """Store transposed each weight the graph only reads through a ``Transpose`` (a layer applied
    twice, e.g. a slot attention's key projection of the token and of its cached frames, makes
    the exporter emit one shared transpose), so that every weight MatMul reads a constant: the
    int8 pass quantizes only those. Returns how many were folded."""
    weights = {w.name: w for w in model.graph.initializer}
    reads = Counter(i for n in model.graph.node for i in n.input)
    folded = [n for n in model.graph.node if n.op_type == "Transpose" and reads[n.input[0]] == 1
              and n.input[0] in weights]
    for node in folded:
        weight = weights[node.input[0]]
        array = numpy_helper.to_array(weight)
        perm = next((list(a.ints) for a in node.attribute if a.name == "perm"), list(range(array.ndim))[::-1])
        model.graph.initializer.remove(weight)
        model.graph.initializer.append(numpy_helper.from_array(array.transpose(perm), node.output[0]))
        model.graph.node.remove(node)
    return len(folded)


@contextlib.contextmanager
def quiet_logs(*loggers: str):
    """Silence informational log lines of the exporter and quantizer ("" is the root logger)."""
    saved = [(logging.getLogger(n or None), logging.getLogger(n or None).level) for n in loggers]
    for lg, _ in saved:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in saved:
            lg.setLevel(level)


def _ops(graph: onnx.GraphProto):
    for node in graph.node:
        yield node.op_type
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from _ops(attr.g)


def check_graph(path: Path, stage: str, cfg: ModelConfig, min_opset: int = MIN_OPSET) -> None:
    """Full onnx checks and shape inference; static dims equal to the contract; no control flow."""
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ArtifactError(str(path), "onnx.checker", str(exc).splitlines()[0]) from exc
    model = onnx.load(str(path))
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < min_opset:
        raise ArtifactError(str(path), "opset", f"{opset} < {min_opset}")
    found = sorted({op for op in _ops(model.graph) if op in _FORBIDDEN_OPS}
                   | {op for f in model.functions for op in _ops(f) if op in _FORBIDDEN_OPS})
    if found:
        raise ArtifactError(str(path), "nodes", f"control flow {found} in the graph (static graphs only)")
    contract = CONTRACTS[stage]
    for side, specs, values in (("input", contract.inputs, model.graph.input),
                                ("output", contract.outputs, model.graph.output)):
        for spec, value in zip(specs, values):
            dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in value.type.tensor_type.shape.dim]
            if value.name != spec.name or dims != list(spec.resolve(cfg)):
                raise ArtifactError(str(path), f"{side} {value.name}", f"shape {dims}, the contract says "
                                    f"{spec.name} {list(spec.resolve(cfg))}")
