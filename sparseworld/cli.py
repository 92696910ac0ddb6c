"""The ``sparseworld`` command: data, train, export, run, parity, eval, bench, demo.

Each subcommand imports what it needs when it runs, so ``sparseworld --help`` and the
torch-free subcommands work on a runtime-only install.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sparseworld import __version__, cmd_demo, cmd_export, cmd_parity, cmd_run
from sparseworld.bench import command as bench_command
from sparseworld.cliargs import NOISE_CHOICES, at_least, noise_config
from sparseworld.paths import shipped_checkpoint
from sparseworld.runtime.errors import SparseWorldError

_EPILOG = """\
typical flow:
  sparseworld data check DIR          validate ScenarioNet scenes, print a summary table
  sparseworld data sumo --out DIR     generate training scenes with the SUMO simulator
  sparseworld train ...               train the stages (PyTorch)
  sparseworld export ...              export each stage to ONNX with a manifest
  sparseworld run ...                 stream scenes through the torch-free runtime
  sparseworld parity ...              the runtime against PyTorch eager, frame by frame
  sparseworld eval ...                the paper's result tables on real scenes
  sparseworld bench ...               the paper's efficiency table, measured here
"""


def _add_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="check, generate and look at scenes",
                       description="Scenes in the ScenarioNet format: validate them, generate more "
                                   "with SUMO, draw a frame.")
    dsub = p.add_subparsers(dest="data_command", metavar="{check,sumo,show}", required=True)

    c = dsub.add_parser("check", help="load every scene of the folders and print a summary table",
                        description="Load every *.pkl scene of each folder with the restricted unpickler, "
                                    "validate it, build its 2 Hz keyframes, and print one row per scene "
                                    "(duration, keyframes, agents by class, map features by class, "
                                    "instances per frame in range), then each scene's notes: what was "
                                    "normalised on load (e.g. catch-all types read as ours) and what was "
                                    "skipped (e.g. stop signs, traffic lights). Exits 1 if any scene is invalid.")
    c.add_argument("folders", nargs="+", type=Path, help="folders of ScenarioNet *.pkl scenes")
    c.add_argument("--quiet", action="store_true", help="print only the totals and the errors (no rows, no notes)")
    c.set_defaults(func=_cmd_data_check)

    s = dsub.add_parser("sumo", help="generate ScenarioNet scenes with the SUMO traffic simulator",
                        description="Generate urban grid and arterial scenes with SUMO (several lanes, "
                                    "traffic lights, crosswalks, pedestrians; an ego that turns left, right "
                                    "or goes straight). Seeded: the same seed writes the same files. "
                                    "Needs: pip install 'sparseworld[sumo]'.")
    s.add_argument("--out", type=Path, required=True, help="output folder (created)")
    s.add_argument("--scenes", type=at_least(1), default=20, help="number of scenes (default 20)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--lingering-pedestrians", type=float, default=0.0, metavar="SHARE",
                   help="share of the background pedestrians that stand still for 10-60 s where they "
                        "appear, then stroll at 0.15-0.6x walking speed, as real pedestrians do and "
                        "SUMO's walkers do not (default 0: none, and a seed's files are as before the "
                        "option existed; otherwise the scenario ids end in _linger<percent>)")
    s.set_defaults(func=_cmd_data_sumo)

    v = dsub.add_parser("show", help="draw one frame of a scene as a bird's-eye-view PNG",
                        description="Build the ego-frame observation of one keyframe and draw it "
                                    "(map elements, agent boxes, ego and its 3 s future). "
                                    "Needs: pip install 'sparseworld[viz]'.")
    v.add_argument("scene", type=Path, help="a ScenarioNet *.pkl scene")
    v.add_argument("--time", type=float, default=None,
                   help="seconds into the scene, within its duration; the nearest keyframe is drawn (default: the "
                        "middle)")
    v.add_argument("--noise", choices=NOISE_CHOICES, default="oracle",
                   help="perception stand-in: exact boxes, or camera-like noise (default oracle)")
    v.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    v.add_argument("--out", type=Path, default=Path("frame.png"), help="PNG path (default frame.png)")
    v.set_defaults(func=_cmd_data_show)


def _cmd_data_check(args: argparse.Namespace) -> int:
    from sparseworld.datacheck import check_folders
    return check_folders(args.folders, quiet=args.quiet)


def _cmd_data_sumo(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sparseworld.sumo import generate_scenes
    try:
        with tqdm(total=args.scenes, desc="sumo scenes", unit="scene") as bar:
            files = generate_scenes(args.out, args.scenes, args.seed, progress=bar.update,
                                    lingering=args.lingering_pedestrians)
    except ValueError as exc:  # generate_scenes checks --seed and --lingering-pedestrians
        raise SparseWorldError(str(exc)) from exc
    print(f"wrote {len(files)} scenes to {args.out}")
    return 0


def _cmd_data_show(args: argparse.Namespace) -> int:
    import numpy as np

    from sparseworld.bev import draw_frame
    from sparseworld.runtime.frames import build_frame, keyframe_steps
    from sparseworld.runtime.scenes import load_scene
    scene = load_scene(args.scene)
    steps = keyframe_steps(scene)
    if args.time is None:
        step = int(steps[len(steps) // 2])
    elif not 0.0 <= args.time <= scene.duration:
        raise SparseWorldError(f"--time {args.time}: outside the scene's [0, {scene.duration:.1f}] s")
    else:
        step = int(steps[np.argmin(np.abs(scene.ts[steps] - args.time))])
    noise = noise_config(args.noise, args.seed)
    path = draw_frame(build_frame(scene, step, noise=noise), args.out)
    print(f"wrote {path}")
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    from sparseworld.evaluation.harness import MODEL_PREDICTORS, PREDICTOR_NAMES
    from sparseworld.evaluation.references import REFERENCES
    p = sub.add_parser("eval", help="the paper's result tables (forecasting, motion, planning) on real scenes",
                       description="Run predictors on every 2 Hz keyframe of the scenes and score them against the "
                                   "exact ground truth: future instance forecasting at 0-2 s (agents: nuScenes "
                                   "mAP and NDS; map: MapTR AP; retention), motion (minADE, minFDE, miss rate, "
                                   "EPA) and planning (L2, collision rates under VAD's and SparseDrive's "
                                   "protocols). Writes metrics.json, report.md (methods as rows, best in bold) "
                                   "and a PNG of score against horizon. Needs: pip install 'sparseworld[viz]'.")
    p.add_argument("--predictor", nargs="+", choices=PREDICTOR_NAMES, default=list(REFERENCES), metavar="NAME",
                   help=f"one or more of {', '.join(PREDICTOR_NAMES)} (default: the references "
                        f"{' '.join(REFERENCES)}); {' and '.join(MODEL_PREDICTORS)} need trained models")
    p.add_argument("--scenes", nargs="+", type=Path, required=True, metavar="SRC",
                   help="folders of ScenarioNet *.pkl scenes, or single *.pkl files")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--noise", choices=NOISE_CHOICES, default="oracle",
                   help="perception stand-in on the predictors' inputs; the ground truth stays exact "
                        "(default oracle)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="trained checkpoint for --predictor eager (default: the shipped one)")
    p.add_argument("--artifacts", type=Path, default=None, help="exported artifacts folder for --predictor runtime")
    p.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    from sparseworld.evaluation import EvalConfig, evaluate, write_report
    from sparseworld.evaluation.harness import PredictorUnavailable, make_predictor
    from sparseworld.evaluation.report import capacity_cuts
    from sparseworld.runtime.frames import FrameConfig
    from sparseworld.runtime.predictions import FORECAST_HORIZONS
    from sparseworld.tables import format_table
    frame_cfg = FrameConfig()
    for option, predictor in (("checkpoint", "eager"), ("artifacts", "runtime")):
        if getattr(args, option) is not None and predictor not in args.predictor:
            raise SparseWorldError(f"--{option} is for --predictor {predictor}, which is not among "
                                   f"--predictor {' '.join(args.predictor)}")
    weights = {"checkpoint": args.checkpoint or shipped_checkpoint("small"), "artifacts": args.artifacts}
    try:
        predictors = {n: make_predictor(n, weights) for n in dict.fromkeys(args.predictor)}
    except PredictorUnavailable as exc:
        print(f"sparseworld eval: error: {exc}", file=sys.stderr)
        return 2
    noise = noise_config(args.noise, args.seed)
    results = evaluate(args.scenes, predictors, EvalConfig(frame_cfg, noise))
    paths = write_report(results, args.out)
    heads = [f"{what} {t:.1f}s" for what in ("NDS", "map") for t in FORECAST_HORIZONS]
    rows = [[name] + [("-" if r[key] is None else f"{r[key]:.3f}") for part, key in (("agents", "NDS"), ("map", "mAP"))
                      for r in m["forecast"][part]] for name, m in results["methods"].items()]
    print(format_table(["method", *heads], rows))
    for who, n in capacity_cuts(results):
        if n["agents"] or n["map"]:
            print(f"warning: capacity cut {n['agents']} agents and {n['map']} map elements from {who}; "
                  "see report.md", file=sys.stderr)
    print(f"{results['setup']['frames']} keyframes in {results['setup']['seconds']:.1f} s; wrote "
          + ", ".join(str(p) for p in paths))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sparseworld", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_EPILOG,
        description="SparseWorld: a sparse world model for end-to-end driving, exported and run "
                    "without PyTorch.")
    parser.add_argument("--version", action="version", version=f"sparseworld {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    from sparseworld.models.training.command import add_parser as _add_train  # torch-free until it runs
    _add_data(sub)
    _add_train(sub)
    cmd_export.add_parser(sub)
    cmd_run.add_parser(sub)
    cmd_parity.add_parser(sub)
    _add_eval(sub)
    bench_command.add_parser(sub)
    cmd_demo.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    command = " ".join(filter(None, (args.command, getattr(args, "data_command", None))))
    try:
        return int(args.func(args) or 0)
    except (SparseWorldError, ImportError) as exc:
        print(f"sparseworld {command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
