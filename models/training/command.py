"""``sparseworld train``: staged training into a safetensors checkpoint."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from sparseworld.paths import shipped_scenes
from sparseworld.runtime.safety import THETA

from . import schedule

# The training scenes of the shipped small model (nuScenes-mini: one or two scenes per map;
# the other five stay out of training for evaluation).
NUSCENES_TRAIN = ("scene-0061", "scene-0103", "scene-0655", "scene-0796", "scene-1077")
SUMO_TRAIN = Path("out/sumo_train")
# the refiners' SUMO scenes: another seed, so scenes the baseline head never saw
SUMO_REFINERS = Path("out/sumo_stage3")


def _sumo_command(folder: Path, seed: int) -> str:
    return f"sparseworld data sumo --out {folder} --scenes 60 --seed {seed}"


SUMO_COMMAND = _sumo_command(SUMO_TRAIN, seed=1)
SUMO_REFINERS_COMMAND = _sumo_command(SUMO_REFINERS, seed=2)


def _sumo_and_ngsim(sumo: Path) -> list[str]:
    """The SUMO scenes of ``sumo`` (keyframe offsets 0 and 2) and the NGSIM train split."""
    return [f"{sumo}@0,2", str(shipped_scenes() / "ngsim" / "train")]


def default_data() -> list[str]:
    """The shipped model's training scenes (stages 1 and 2)."""
    nuscenes = shipped_scenes() / "nuscenes-mini"
    return _sumo_and_ngsim(SUMO_TRAIN) + [str(nuscenes / f"sd_nuscenes_{s}.pkl") for s in NUSCENES_TRAIN]


def default_refiner_data() -> list[str]:
    """The shipped model's stage-3 scenes: the second SUMO set and the NGSIM train split, no
    nuScenes scene (the baseline head trained on those; refiners trained where its errors are
    small did worse on new scenes)."""
    return _sumo_and_ngsim(SUMO_REFINERS)


_DESCRIPTION = """\
Train the five stages in three stages, each with AdamW, warm-up, cosine decay and gradient
clipping, into one safetensors checkpoint (weights + config, loads without running code):

  1 baseline  the baseline head: SparseDrive's winner-take-all motion loss over 6 modes and
              the planning loss over the modes of the ground-truth command, ego status L1
  2 world     Sparse Dreamer + Future Motion Planner, baseline frozen, rolled out for f steps
              as at inference; future agents supervised by track identity (L1), future
              map elements by matched polylines (Chamfer), each one's confidence by the
              share of the AP's distance thresholds its forecast meets (quality focal loss)
  3 refiners  motion and planning refiners, world model frozen, plus the Safety-Critical Loss
              on the selected plan and its expectation over the command's modes

Mode anchors come from k-means over the training trajectories before stage 1. Training
streams every scene keyframe by keyframe with its own Instance Memory Queue, as inference
does. A training state (weights, optimizer, stream positions and memory queues) is saved
every --save-every steps next to --out; --resume continues from it exactly. Deterministic
for a seed and a thread count. Under torchrun every process streams its own share of the
sequences and gradients are averaged (DDP, gloo):

  torchrun --nproc_per_node 2 -m sparseworld train --config tiny ...
"""

_EPILOG = f"""\
data sources: a folder of ScenarioNet *.pkl scenes or one *.pkl file, optionally suffixed
with the keyframe offsets to walk, e.g. out/sumo_train@0,2 (default: all five offsets
0-4 of a 10 Hz scene). Offsets {{0, 2}} see exact inputs (--oracle-offsets), the others the
camera-like perception stand-in with a seed that varies with the offset.

default data: {SUMO_TRAIN}@0,2 (make it with: {SUMO_COMMAND}),
the NGSIM train split and the nuScenes-mini scenes {', '.join(NUSCENES_TRAIN[:3])},
{', '.join(NUSCENES_TRAIN[3:])} (the other five are held out). Default refiner data (stage
3): the SUMO scenes of {SUMO_REFINERS}@0,2, made with another seed, and the NGSIM train
split, without the nuScenes scenes: the refiners learn to correct the baseline head's
errors, and on scenes it trained on those are smaller than on new ones. Default validation
(model selection: each stage keeps its weights with the lowest validation loss, each
refiner those with the lowest of its own losses; never trained on): the NGSIM val split.

retrain the shipped model (63 minutes on 2 CPU cores, bit for bit: checkpoints/README.md):
  {SUMO_COMMAND}
  {SUMO_REFINERS_COMMAND}
  sparseworld train --config small --out checkpoints/small.safetensors --threads 2
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("train", help="train the PyTorch stages on real and SUMO scenes",
                       description=_DESCRIPTION, epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("model and data")
    g.add_argument("--config", default="small", choices=("tiny", "small", "paper"),
                   help="model size (runtime/config.py; default small)")
    g.add_argument("--data", nargs="+", default=None, metavar="SRC",
                   help="training scenes: folders or *.pkl files, each optionally SRC@offsets (default: see below)")
    g.add_argument("--refiner-data", nargs="+", default=None, metavar="SRC",
                   help="stage 3's training scenes, in the same form (default: see below with the default "
                        "--data; the --data scenes when --data is given)")
    g.add_argument("--val", nargs="*", default=None, metavar="SRC",
                   help="validation scenes for model selection (default: the NGSIM val split; none: --val)")
    g.add_argument("--cache", type=Path, default=Path(schedule.CACHE),
                   help=f"where built training frames are cached (default {schedule.CACHE})")
    g.add_argument("--oracle-offsets", nargs="*", type=int, default=list(schedule.ORACLE_OFFSETS), metavar="K",
                   help="keyframe offsets built with exact inputs; the others get camera-like noise "
                        f"(default {_listed(schedule.ORACLE_OFFSETS)})")
    s = p.add_argument_group("schedule")
    s.add_argument("--stages", nargs="+", type=int, default=[1, 2, 3], choices=(1, 2, 3),
                   help="stages to run, in order (default 1 2 3)")
    s.add_argument("--steps", nargs=3, type=int, default=list(schedule.STEPS), metavar=("S1", "S2", "S3"),
                   help=f"optimizer steps of stages 1, 2, 3 (default {_listed(schedule.STEPS)})")
    s.add_argument("--batch", nargs="+", type=int, default=list(schedule.BATCH), metavar="B",
                   help=f"rows per process and step: one value, or one per stage (default {_listed(schedule.BATCH)})")
    s.add_argument("--lr", nargs="+", type=float, default=list(schedule.LR), metavar="LR",
                   help=f"peak learning rate: one value, or one per stage (default {_listed(schedule.LR)})")
    s.add_argument("--weight-decay", type=float, default=schedule.WEIGHT_DECAY,
                   help=f"AdamW weight decay (default {schedule.WEIGHT_DECAY:g})")
    s.add_argument("--clip", type=float, default=schedule.CLIP, help=f"gradient norm clip (default {schedule.CLIP:g})")
    s.add_argument("--warmup", type=int, default=schedule.WARMUP,
                   help=f"linear warm-up steps of each stage (default {schedule.WARMUP})")
    s.add_argument("--loss-weight", nargs="+", default=[], metavar="NAME=W",
                   help="override loss weights, e.g. --loss-weight scl=0.3 (names: the fields of "
                        "losses.LossWeights)")
    s.add_argument("--freeze", nargs="+", default=[], metavar="PREFIX",
                   help="keep the parameters whose name (stage.module..., as in the checkpoint) starts with "
                        "PREFIX as the stage starts them, e.g. motion_refiner.motion (the refined motion's head, "
                        "copied from the baseline head)")
    s.add_argument("--theta", type=float, default=THETA,
                   help=f"safety margin of the Safety-Critical Loss, m (default {THETA})")
    s.add_argument("--val-every", type=int, default=schedule.VAL_EVERY,
                   help=f"validate at each stage's start (its warm start), every N steps and at its end, and keep "
                        f"each module's best-validated weights (default {schedule.VAL_EVERY}; 0: at start and "
                        "end only)")
    o = p.add_argument_group("output and runs")
    o.add_argument("--out", type=Path, default=None,
                   help="checkpoint to write (default out/train/CONFIG.safetensors)")
    o.add_argument("--state", type=Path, default=None,
                   help="training state for --resume (default: next to --out, *.train-state.safetensors)")
    o.add_argument("--save-every", type=int, default=schedule.SAVE_EVERY,
                   help=f"steps between training-state saves (default {schedule.SAVE_EVERY})")
    o.add_argument("--log-every", type=int, default=schedule.LOG_EVERY,
                   help=f"steps per entry of the loss history (default {schedule.LOG_EVERY})")
    o.add_argument("--resume", type=Path, default=None, metavar="STATE",
                   help="continue an interrupted run exactly from its training state")
    o.add_argument("--init", type=Path, default=None, metavar="CKPT",
                   help="start from a checkpoint's weights (e.g. --init small.safetensors --stages 3)")
    o.add_argument("--seed", nargs="+", type=int, default=list(schedule.SEEDS), metavar="S",
                   help="seed of the data order: one value, or one per stage; stage 1's also seeds the initial "
                        f"weights and the mode anchors (default {_listed(schedule.SEEDS)})")
    o.add_argument("--threads", type=int, default=None,
                   help="torch threads per process (default: all cores divided by the processes)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _listed(values: tuple) -> str:
    return " ".join(f"{v:g}" for v in values)


def _per_stage(values: list, name: str) -> tuple:
    if len(values) == 1:
        return tuple(values) * 3
    if len(values) != 3:
        raise SystemExit(f"sparseworld train: {name} takes one value or three (one per stage)")
    return tuple(values)


def _loss_weights(pairs: list[str]):
    from dataclasses import fields, replace

    from .losses import LossWeights
    names = {f.name for f in fields(LossWeights)}
    changes = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if name not in names or not value:
            raise SystemExit(f"sparseworld train: --loss-weight {pair!r}: expected NAME=W with NAME one of "
                             f"{', '.join(sorted(names))}")
        try:
            changes[name] = float(value)
        except ValueError:
            raise SystemExit(f"sparseworld train: --loss-weight {pair!r}: {value!r} is not a number") from None
    return replace(LossWeights(), **changes)


def run(args: argparse.Namespace) -> int:
    from .loop import Trainer, TrainConfig, init_distributed

    d = init_distributed()
    threads = args.threads or max(1, (os.cpu_count() or 1) // d.world)
    out = args.out or Path("out/train") / f"{args.config}.safetensors"
    if args.resume:
        trainer = Trainer.resume(args.resume, out, threads=threads, progress=not args.no_progress, d=d)
    else:
        data = args.data or default_data()
        default_refiners = args.refiner_data is None and args.data is None and 3 in args.stages
        refiner_data = args.refiner_data or (default_refiner_data() if default_refiners else [])
        needed = [(SUMO_TRAIN, SUMO_COMMAND, "--data")] if args.data is None else []
        if default_refiners:
            needed.append((SUMO_REFINERS, SUMO_REFINERS_COMMAND, "--refiner-data"))
        for folder, command, option in needed:
            if not folder.is_dir():
                raise SystemExit(f"sparseworld train: the default {option} includes SUMO scenes in {folder}; make "
                                 f"them first: {command} (or pass {option})")
        val = [str(shipped_scenes() / "ngsim" / "val")] if args.val is None else args.val
        tc = TrainConfig(config=args.config, data=tuple(data), refiner_data=tuple(refiner_data), val=tuple(val),
                         stages=tuple(args.stages), steps=tuple(args.steps), batch=_per_stage(args.batch, "--batch"),
                         lr=_per_stage(args.lr, "--lr"), weight_decay=args.weight_decay, warmup=args.warmup,
                         clip=args.clip, seed=_per_stage(args.seed, "--seed"),
                         oracle_offsets=tuple(args.oracle_offsets), theta=args.theta,
                         val_every=args.val_every, log_every=args.log_every, save_every=args.save_every,
                         cache=str(args.cache), weights=_loss_weights(args.loss_weight), freeze=tuple(args.freeze))
        trainer = Trainer(tc, out, state_path=args.state, init=args.init, threads=threads,
                          progress=not args.no_progress, d=d)
    path = trainer.run()
    if d.main:
        last = {}
        for h in trainer.history:
            last[h["stage"]] = h
        for stage, h in sorted(last.items()):
            shown = ", ".join(f"{k} {v:.3f}" for k, v in h.items() if k not in ("stage", "step", "lr", "seconds"))
            print(f"stage {stage} step {h['step']}: {shown}")
        print(f"wrote {path} ({trainer.elapsed / 60:.1f} min, {d.world} process(es)); training state "
              f"{trainer.state_path}", file=sys.stdout)
    return 0
