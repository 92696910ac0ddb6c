"""``sparseworld parity``: the exported runtime against the PyTorch eager pipeline, frame by frame."""
from __future__ import annotations

import argparse
from pathlib import Path

from sparseworld.cliargs import NOISE_CHOICES, add_frames_option, noise_config, warn_if_stale
from sparseworld.paths import shipped_checkpoint, shipped_scenes
from sparseworld.runtime.errors import ArtifactError


def default_scenes() -> list[Path]:
    root = shipped_scenes()
    return [root / "nuscenes-mini", root / "ngsim" / "train", root / "ngsim" / "val"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "parity", help="frame-level parity report: exported runtime vs the PyTorch eager pipeline",
        description="Stream every keyframe of the scenes through two runtimes that differ only in their stage "
                    "runner: the exported ONNX artifacts (onnxruntime) and the checkpoint they were exported "
                    "from (PyTorch eager). Reports how often Adaptive Trajectory Selection picks the same "
                    "candidate (bar: 99.9%), the distance between the adjusted plans, and forecast and motion "
                    "differences. Writes parity.json and parity.md; exit status 1 below the bar.")
    p.add_argument("--artifacts", type=Path, required=True, help="artifact folder from `sparseworld export`")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="the checkpoint the artifacts were exported from (default: the shipped one)")
    p.add_argument("--scenes", type=Path, nargs="+", default=None, metavar="SRC",
                   help="folders of ScenarioNet *.pkl scenes, or single *.pkl files (default: every shipped "
                        "scene: nuScenes-mini, NGSIM train and val)")
    p.add_argument("--noise", choices=NOISE_CHOICES, default="camera",
                   help="perception stand-in on the inputs (default camera)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    add_frames_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sparseworld.export.parity import run_parity, write_parity
    from sparseworld.models.predictor import eager_runtime
    from sparseworld.runtime.manifest import sha256_file
    from sparseworld.runtime.runtime import Runtime

    ckpt = args.checkpoint or shipped_checkpoint("small")
    if not ckpt.is_file():
        raise ArtifactError(str(ckpt), "checkpoint", "not found")
    candidate = Runtime.from_artifacts(args.artifacts)
    warn_if_stale(candidate.manifest)
    exported_from = candidate.manifest.data["weights"].get("sha256")
    if exported_from != sha256_file(ckpt):
        raise ArtifactError(str(args.artifacts / "manifest.json"), "weights.sha256",
                            f"the artifacts were not exported from {ckpt}; pass --checkpoint with their checkpoint")
    noise = noise_config(args.noise)
    report = run_parity(eager_runtime(ckpt), candidate, args.scenes or default_scenes(), noise, frames=args.frames)
    setup = {"reference": f"PyTorch eager, {ckpt}", "candidate": f"onnxruntime, {args.artifacts}",
             "noise": args.noise}
    paths = write_parity(report, args.out, setup)
    s = report.summary()
    print(f"same ATS selection on {100 * s['same_selection']:.2f}% of {s['frames']} frames "
          f"({'passed' if s['passed'] else 'FAILED'}); adjusted plans differ by at most {s['plan_m']['max']:.2e} m")
    print("wrote " + ", ".join(map(str, paths)))
    return 0 if report.passed else 1
