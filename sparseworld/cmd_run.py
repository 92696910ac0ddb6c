"""``sparseworld run``: stream scenes through the torch-free runtime; results and pictures."""
from __future__ import annotations

import argparse
import glob
import json
import re
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from sparseworld.cliargs import NOISE_CHOICES, add_frames_option, at_least, noise_config, output_folder, warn_if_stale


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="stream scenes through the torch-free runtime",
        description="Stream every 2 Hz keyframe of every scene through the exported runtime (onnxruntime, no "
                    "torch): rollout, refiners and Adaptive Trajectory Selection. Writes results.jsonl (one line "
                    "per frame: candidates with SCL and collisions, the selected and adjusted plan, timings), "
                    "a bird's-eye-view PNG every --every frames and an animated GIF per scene.")
    p.add_argument("--artifacts", type=Path, required=True, help="folder written by `sparseworld export`")
    p.add_argument("--scenes", type=Path, nargs="+", required=True, metavar="SRC",
                   help="folders of ScenarioNet *.pkl scenes, or single *.pkl files")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder (created; a previous run's results.jsonl there is replaced, and the "
                        "pictures of its scenes and of these)")
    p.add_argument("--every", type=at_least(0), default=4, help="draw every N-th frame (0: no pictures; default 4)")
    p.add_argument("--noise", choices=NOISE_CHOICES, default="camera",
                   help="perception stand-in for the runtime's inputs (default camera)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--threads", type=at_least(1), default=None,
                   help="onnxruntime intra-op threads (default: all cores)")
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32", help="graphs to run (default fp32)")
    add_frames_option(p)
    p.set_defaults(func=run)


def frame_record(frame, result) -> dict:
    """One JSON line of results for a frame."""
    sel = result.selection
    return {
        "scene": frame.scene_id, "step": frame.step, "time": round(frame.timestamp, 3),
        "agents": frame.agents.count, "map": frame.map.count,
        "dropped": {"agents": frame.agents.dropped, "map": frame.map.dropped},
        "perception": vars(frame.perception),
        "selected": sel.selected, "all_collide": sel.all_collide, "adjusted_collides": sel.adjusted_collides,
        "candidates": {n: {"scl": round(c.scl, 4), "collides": c.collides,
                           "collision_steps": np.flatnonzero(c.collision_steps).tolist()}
                       for n, c in sel.candidates.items()},
        "plan": np.round(sel.adjusted, 3).tolist(),
        "timings_ms": {k: round(v, 2) for k, v in result.timings_ms.items()},
        "reset": result.reset,
    }


def _frame_png(out: Path, scene_id: str, frame: int) -> Path:
    return out / f"{scene_id}_{frame:03d}.png"


def _scene_gif(out: Path, scene_id: str) -> Path:
    return out / f"{scene_id}.gif"


def _remove_pictures(out: Path, scene_ids: list[str]) -> None:
    """Remove the pictures a run writes (``_frame_png``, ``_scene_gif``) for these scenes and for
    those of the run whose ``results.jsonl`` is in ``out``: another run's are not mixed in."""
    done = out / "results.jsonl"
    if done.is_file():
        try:
            scene_ids = [*scene_ids, *{json.loads(line)["scene"] for line in done.read_text().splitlines()}]
        except (ValueError, KeyError, TypeError):
            pass  # not a results file of this command: only the current scenes' pictures go
    for sid in set(scene_ids):
        frame = re.compile(rf"{re.escape(sid)}_\d{{3,}}\.png")  # _frame_png's names
        for f in [*out.glob(f"{glob.escape(sid)}_*.png"), _scene_gif(out, sid)]:
            if f.is_file() and (f.suffix == ".gif" or frame.fullmatch(f.name)):
                f.unlink()


def stream(runtime, folders: list[Path], out: Path, every: int, noise, progress: bool = True,
           frames: int | None = None) -> dict:
    """Run every keyframe (``frames``: the first ones) of every scene; returns a summary (counts,
    latencies, paths)."""
    from tqdm import tqdm

    from sparseworld.runtime.frames import build_frame, keyframe_steps
    from sparseworld.runtime.scenes import load_scene, scene_files

    files = [f for d in folders for f in scene_files(d)]
    scenes = [load_scene(f) for f in files]
    output_folder(out)
    _remove_pictures(out, [s.scene_id for s in scenes])
    fcfg = runtime.cfg.frame_config(ground_truth=False)
    steps = [keyframe_steps(s, fcfg)[:frames] for s in scenes]
    choices, timings, gifs, pngs_all = Counter(), [], [], []
    avoided = all_collide = 0
    dropped = Counter()  # instances in range beyond the model's slots (the lowest scores are cut)
    perceived = Counter()  # what the perception stand-in missed or made up
    with open(out / "results.jsonl", "w") as log, \
            tqdm(total=sum(map(len, steps)), desc="run", unit="frame", disable=not progress, file=sys.stderr) as bar:
        for scene, scene_steps in zip(scenes, steps):
            runtime.reset()
            pngs = []
            for j, step in enumerate(scene_steps):
                frame = build_frame(scene, int(step), fcfg, noise)
                result = runtime.step(frame)
                dropped.update(agents=frame.agents.dropped, map=frame.map.dropped)
                perceived.update(vars(frame.perception))
                log.write(json.dumps(frame_record(frame, result)) + "\n")
                sel = result.selection
                choices[sel.selected] += 1
                avoided += sel.candidates["refined"].collides and not sel.candidates[sel.selected].collides
                all_collide += sel.all_collide
                timings.append(result.timings_ms)
                if every and j % every == 0:
                    from sparseworld.bev import draw_step
                    pngs.append(draw_step(frame, result, _frame_png(out, scene.scene_id, j)))
                bar.update()
            if len(pngs) > 1:
                from sparseworld.bev import write_gif
                gifs.append(write_gif(pngs, _scene_gif(out, scene.scene_id)))
            pngs_all += pngs
    keys = list(timings[0]) if timings else []
    latency = {k: float(np.median([t[k] for t in timings])) for k in keys}
    return {"frames": len(timings), "scenes": len(scenes), "choices": dict(choices),
            "collisions_avoided": int(avoided), "all_collide": int(all_collide),
            "dropped": {"agents": dropped["agents"], "map": dropped["map"]}, "perception": dict(perceived),
            "median_ms": latency, "results": out / "results.jsonl", "gifs": gifs, "pngs": pngs_all}


def print_summary(summary: dict) -> None:
    from sparseworld.tables import format_table

    rows = [[k, f"{v:.2f}"] for k, v in summary["median_ms"].items()]
    print(format_table(["stage", "median ms"], rows))
    print(f"{summary['frames']} frames of {summary['scenes']} scenes; ATS chose "
          + ", ".join(f"{k} {v}" for k, v in sorted(summary["choices"].items()))
          + f"; collisions avoided (refined plan collided, selected did not): {summary['collisions_avoided']}; "
            f"frames where every candidate collided: {summary['all_collide']}")
    p = summary["perception"]
    if any(p.values()):
        print(f"perception stand-in: {p['missed_agents']} agents and {p['missed_map']} map elements missed, "
              f"{p['false_positives']} false positives (per frame: 'perception' in results.jsonl)")
    if any(summary["dropped"].values()):
        print(f"warning: {summary['dropped']['agents']} agents and {summary['dropped']['map']} map elements in range "
              "did not fit the model's slots (per frame: 'dropped' in results.jsonl)", file=sys.stderr)
    print(f"results: {summary['results']}")
    if summary["pngs"]:
        print(f"pictures: {len(summary['pngs'])} PNG files in {summary['results'].parent}")
    for g in summary["gifs"]:
        print(f"animation: {g}")


def run(args: argparse.Namespace) -> int:
    from sparseworld.runtime.runtime import Runtime

    runtime = Runtime.from_artifacts(args.artifacts, threads=args.threads, precision=args.precision)
    warn_if_stale(runtime.manifest)
    noise = noise_config(args.noise, args.seed)
    print_summary(stream(runtime, args.scenes, args.out, args.every, noise, frames=args.frames))
    return 0
