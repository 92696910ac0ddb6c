"""``sparseworld export``: all stages -> ONNX files, the validation ladder, then the manifest.

The manifest is written last and only when every check passed, atomically; a failed
export removes any previous manifest and writes ``validation_failed.json`` instead, so a
half-written or failed folder never looks valid to the runtime.
"""
from __future__ import annotations

import json
import os
import platform
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import onnx

from sparseworld import installed_versions
from sparseworld.models.runner import TorchRunner
from sparseworld.models.stages import STAGE_CLASSES, Stage
from sparseworld.paths import export_source_digest
from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.errors import SparseWorldError
from sparseworld.runtime.manifest import (FAST_STAGES, FORMAT, FORMAT_VERSION, MANIFEST, check_manifest, interface,
                                          sha256_file)
from sparseworld.runtime.sessions import OrtRunner
from sparseworld.tables import format_table

from .onnx_export import DEFAULT_OPSET, EXPORTER, check_opset, export_stage
from .validate import LadderReport, run_ladder, validation_sequences

FAILED = "validation_failed.json"


@dataclass
class ExportResult:
    passed: bool
    folder: Path
    reports: dict[str, LadderReport]
    table: str


def _versions() -> dict[str, str]:
    return {"python": platform.python_version(), "sparseworld_source": export_source_digest(),
            **installed_versions(("sparseworld", "torch", "onnx", "onnxruntime", "onnxscript", "numpy"))}


def _stage_entry(folder: Path, file: str, stage: str, cfg: ModelConfig) -> dict:
    path = folder / file
    model = onnx.load(str(path))
    return {"file": file, "sha256": sha256_file(path), "bytes": path.stat().st_size,
            "nodes": len(model.graph.node), **interface(stage, cfg)}


def _check_settings(cfg: ModelConfig, out: Path, opset: int, val_scenes: int, val_frames: int,
                    fast_topk: int | None) -> None:
    """Refuse settings that would export nothing valid, before any graph is exported."""
    check_opset(opset, str(out))
    if val_scenes < 1 or val_frames < 1:
        raise SparseWorldError(f"validation needs at least 1 scene and 1 frame (--val-scenes {val_scenes}, "
                               f"--val-frames {val_frames}): a ladder over no frames validates nothing")
    if fast_topk is not None and not 1 <= fast_topk <= cfg.num_agents:
        raise SparseWorldError(f"--fast-topk {fast_topk}: K must be in [1, {cfg.num_agents}], the agent slots of "
                               f"config '{cfg.name}'")


def export_artifacts(cfg: ModelConfig, stages: dict[str, Stage], out: Path, scenes: list[Path], weights: dict,
                     opset: int = DEFAULT_OPSET, precision: str = "fp32", val_scenes: int = 2, val_frames: int = 6,
                     fast_topk: int | None = None,
                     log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> ExportResult:
    """Export, check and validate every stage into ``out``; see the module docstring.

    ``fast_topk=K`` also exports the dreamer and FMP for K agent slots (same weights) for
    the runtime's fast path (``runtime/fastpath.py``), validated at task level.
    """
    _check_settings(cfg, out, opset, val_scenes, val_frames, fast_topk)
    out.mkdir(parents=True, exist_ok=True)
    for stale in (out / MANIFEST, out / FAILED):
        stale.unlink(missing_ok=True)
    entries = {}
    for stage, module in stages.items():
        file = f"{stage}.onnx"
        log(f"[{stage}] export -> {out / file}")
        export_stage(module, cfg, out / file, opset)
        log(f"[{stage}] check: onnx.checker (full), static shapes, no control flow: ok")
        entries[stage] = _stage_entry(out, file, stage, cfg)
    data = {"format": FORMAT, "format_version": FORMAT_VERSION, "versions": _versions(), "exporter": EXPORTER,
            "opset": opset, "config": cfg.to_dict(), "weights": weights, "stages": {"fp32": entries}}
    if fast_topk:
        fast_stages = _fast_stages(cfg, stages, fast_topk)
        data["fast_path"] = {"topk_agents": fast_topk,
                             "stages": {"fp32": _export_fast(cfg, fast_stages, out, fast_topk, opset, log)}}
    if precision == "int8":
        from .quantize import quantize_stages
        data["stages"]["int8"] = {stage: _stage_entry(out, file, stage, cfg)
                                  for stage, file in quantize_stages(out, entries, log).items()}
        if fast_topk:
            fast_cfg = replace(cfg, num_agents=fast_topk)
            fast = data["fast_path"]["stages"]
            fast["int8"] = {stage: _stage_entry(out, file, stage, fast_cfg)
                            for stage, file in quantize_stages(out, fast["fp32"], log).items()}
    manifest = check_manifest(out, data)
    log(f"[validate] {val_scenes} scene(s) x {val_frames} frames from {', '.join(map(str, scenes))}")
    sequences = validation_sequences(cfg, scenes, val_scenes, val_frames)
    reference = TorchRunner(stages)
    precisions = ["fp32"] + (["int8"] if precision == "int8" else [])
    reports = {p: run_ladder(cfg, reference, OrtRunner(manifest, p), sequences, p) for p in precisions}
    for p in precisions if fast_topk else []:
        reports[f"fast-{p}"] = run_ladder(cfg, reference, OrtRunner(manifest, p, fast=True), sequences, f"fast-{p}",
                                          fast_k=fast_topk, fast_reference=TorchRunner(fast_stages))
    data["validation"] = {p: r.to_dict() for p, r in reports.items()}
    passed = all(r.passed for r in reports.values())
    target = out / (MANIFEST if passed else FAILED)
    tmp = target.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, target)
    return ExportResult(passed, out, reports, _closing_table(data, reports))


def _fast_stages(cfg: ModelConfig, stages: dict[str, Stage], k: int) -> dict[str, Stage]:
    """The dreamer and FMP rebuilt for k agent slots with the same weights."""
    fast_cfg = replace(cfg, num_agents=k)
    out = {}
    for stage in FAST_STAGES:
        out[stage] = STAGE_CLASSES[stage](fast_cfg).eval()
        out[stage].load_state_dict(stages[stage].state_dict())
    return out


def _export_fast(cfg: ModelConfig, fast_stages: dict[str, Stage], out: Path, k: int, opset: int, log) -> dict:
    """The K-slot dreamer and FMP exported."""
    fast_cfg = replace(cfg, num_agents=k)
    entries = {}
    for stage, module in fast_stages.items():
        file = f"{stage}.top{k}.onnx"
        log(f"[{stage}] fast path: export for the top {k} agent slots -> {out / file}")
        export_stage(module, fast_cfg, out / file, opset)
        entries[stage] = _stage_entry(out, file, stage, fast_cfg)
    return entries


def _closing_table(data: dict, reports: dict[str, LadderReport]) -> str:
    rows = []
    tables = [(p, t) for p, t in data["stages"].items()]
    tables += [(f"fast-{p}", t) for p, t in data.get("fast_path", {}).get("stages", {}).items()]
    for precision, table in tables:
        rep = reports[precision]
        for stage, e in table.items():
            s = rep.stage_summary(stage)
            rows.append([stage, precision, e["file"], f"{e['bytes'] / 1024:.0f}", e["nodes"], f"{s['max_abs']:.1e}",
                         f"{s['min_cosine']:.7f}", "pass" if s["passed"] else "FAIL"])
    text = format_table(["stage", "prec", "file", "KiB", "nodes", "max abs", "min cos", "parity"], rows)
    lines = [text, ""]
    for precision, rep in reports.items():
        drift = " / ".join(", ".join(f"{d:.1e}" for d in ds) for ds in (rep.drift_agents, rep.drift_map))
        drift += f" ({rep.map_steps_apart} map steps after the plans parted left out)" if rep.map_steps_apart else ""
        agree = ", ".join(f"{k} {v:.1%}" for k, v in rep.agreement.items())
        fmap = rep.forecast_map
        ties = sum(rep.near_ties.values())
        agree += f" ({ties} near-tie plan choices not gated)" if ties else ""
        lines.append(f"{precision}: rollout drift per step (agents / map, m): {drift}; decisions: {agree}; "
                     f"forecast mAP {100 * fmap['candidate']:.1f} (PyTorch {100 * fmap['reference']:.1f}); "
                     f"{rep.frames} frames -> {'PASS' if rep.passed else 'FAIL'}")
        lines += [f"  FAIL {f}" for f in rep.failures]
    return "\n".join(lines)

