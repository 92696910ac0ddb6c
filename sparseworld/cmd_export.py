"""``sparseworld export``: trained (or seeded random) stages -> validated ONNX artifacts."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sparseworld.cliargs import at_least
from sparseworld.paths import shipped_checkpoint, shipped_scenes
from sparseworld.runtime.config import CONFIGS
from sparseworld.runtime.errors import ArtifactError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="export each stage to ONNX with a manifest and a validation ladder",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Export the five stages (baseline head, Sparse Dreamer step, Future Motion Planner, motion "
                    "refiner, planning refiner) to one ONNX graph each, check every graph (onnx.checker, static "
                    "shapes, no control flow), run the validation ladder against PyTorch on frames of the "
                    "shipped scenes (per-stage parity, f-step rollout drift, decisions) and write manifest.json "
                    "only if everything passed. Exit status 1 on any failure.",
        epilog="examples:\n  sparseworld export --out out/artifacts                       # the shipped small model\n"
               "  sparseworld export --config paper --random-init --out out/paper --precision int8 --fast-topk 300")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", type=Path, help="a checkpoint from `sparseworld train` (default: the shipped "
                                                     "checkpoint of --config)")
    src.add_argument("--random-init", action="store_true",
                     help="seeded random weights (the benchmarks export the paper config this way)")
    p.add_argument("--config", choices=sorted(CONFIGS), default=None,
                   help="model config (default: the checkpoint's; 'small' for the shipped model)")
    p.add_argument("--out", type=Path, required=True, help="artifact folder (created)")
    p.add_argument("--opset", type=at_least(17), default=None, help="ONNX opset, >= 17 (default 23)")
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32",
                   help="int8 adds dynamically quantized graphs of the heavy stages (default fp32)")
    p.add_argument("--fast-topk", type=at_least(1), default=None, metavar="K",
                   help="also export the fast path: dreamer and FMP on the top-K agent slots (e.g. 300 for the "
                        "paper config; at most the config's agent slots), validated at task level")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-init (default 0)")
    p.add_argument("--scenes", type=Path, nargs="+", default=None,
                   help="scene folders for validation (default: the shipped nuScenes-mini scenes)")
    p.add_argument("--val-scenes", type=at_least(1), default=2, help="validation scenes (default 2)")
    p.add_argument("--val-frames", type=at_least(1), default=6,
                   help="consecutive keyframes per validation scene (default 6)")
    p.set_defaults(func=run)


def load_stages(checkpoint: Path | None, random_init: bool, config: str | None, seed: int):
    """(config, stages, weights record) from a checkpoint, the shipped one, or a seeded init."""
    from sparseworld.models.checkpoint import load_checkpoint
    from sparseworld.models.stages import build_stages
    from sparseworld.runtime.config import get_config
    from sparseworld.runtime.manifest import sha256_file

    if random_init:
        cfg = get_config(config or "small")
        return cfg, build_stages(cfg, seed), {"random_init": seed}
    path = checkpoint or shipped_checkpoint(config or "small")
    if not path.is_file():
        raise ArtifactError(str(path), "checkpoint", "not found" + (
            "" if checkpoint else f": no shipped checkpoint for config '{config or 'small'}'; pass --checkpoint "
                                  "PATH or --random-init"))
    cfg, stages, info = load_checkpoint(path)
    if config and cfg.name != config:
        raise ArtifactError(str(path), "config", f"the checkpoint is config '{cfg.name}', not '{config}'")
    return cfg, stages, {"checkpoint": str(path), "sha256": sha256_file(path), "info": info}


def run(args: argparse.Namespace) -> int:
    from sparseworld.export.artifacts import export_artifacts
    from sparseworld.export.onnx_export import DEFAULT_OPSET

    cfg, stages, weights = load_stages(args.checkpoint, args.random_init, args.config, args.seed)
    scenes = args.scenes or [shipped_scenes() / "nuscenes-mini"]
    result = export_artifacts(cfg, stages, args.out, scenes, weights, opset=args.opset or DEFAULT_OPSET,
                              precision=args.precision, val_scenes=args.val_scenes, val_frames=args.val_frames,
                              fast_topk=args.fast_topk)
    print(result.table)
    if not result.passed:
        print(f"sparseworld export: validation FAILED; no manifest written (see {args.out}/validation_failed.json)",
              file=sys.stderr)
        return 1
    print(f"wrote {args.out}/manifest.json")
    return 0
