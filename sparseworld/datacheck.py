"""``sparseworld data check``: validate scene folders and summarise them in a table."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sparseworld.runtime.errors import SparseWorldError
from sparseworld.runtime.frames import FrameConfig, build_frame, keyframe_steps
from sparseworld.runtime.scenes import MAP_FEATURE_CATEGORIES, Scene, load_scene, scene_files
from sparseworld.runtime.spec import AGENT_CLASSES, MAP_CLASSES
from sparseworld.tables import format_table

_AGENT_ABBR = {"VEHICLE": "veh", "PEDESTRIAN": "ped", "CYCLIST": "cyc", "TRAFFIC_CONE": "cone",
               "TRAFFIC_BARRIER": "barr", "OTHER": "other"}
_MAP_ABBR = {"lane": "lane", "divider": "div", "ped_crossing": "xwalk", "boundary": "bound"}


@dataclass
class SceneSummary:
    name: str
    duration: float
    keyframes: int
    agents: np.ndarray  # tracks per AGENT_CLASSES
    map_features: np.ndarray  # features per MAP_FEATURE_CATEGORIES
    agents_per_frame: float  # mean agents in range per keyframe
    map_per_frame: float  # mean map elements in range per keyframe
    dropped: int  # instances beyond slot capacity over all keyframes
    notes: tuple[str, ...]  # Scene.notes: normalisations applied on load, content skipped


def summarise(scene: Scene, cfg: FrameConfig = FrameConfig(ground_truth=False)) -> SceneSummary:
    """Counts of one scene, building every keyframe (offset 0) to prove frames can be built."""
    frames = [build_frame(scene, int(s), cfg) for s in keyframe_steps(scene, cfg)]
    return SceneSummary(
        name=scene.scene_id, duration=scene.duration, keyframes=len(frames),
        agents=np.bincount(np.delete(scene.track_class, scene.sdc_index), minlength=len(AGENT_CLASSES)),
        map_features=np.bincount(scene.map_category, minlength=len(MAP_FEATURE_CATEGORIES)),
        agents_per_frame=float(np.mean([f.agents.count for f in frames])) if frames else 0.0,
        map_per_frame=float(np.mean([f.map.count for f in frames])) if frames else 0.0,
        dropped=sum(f.agents.dropped + f.map.dropped for f in frames), notes=scene.notes,
    )


def check_folders(folders: list[Path], quiet: bool = False) -> int:
    """Print a table per folder; return 1 if any scene (or folder) is invalid, else 0."""
    failures = 0
    for folder in folders:
        try:
            files = scene_files(folder)
        except SparseWorldError as exc:
            print(f"sparseworld data check: error: {exc}", file=sys.stderr)
            failures += 1
            continue
        summaries, errors = [], []
        for f in tqdm(files, desc=f"checking {folder}", unit="scene", leave=False, file=sys.stderr):
            try:
                summaries.append(summarise(load_scene(f)))
            except SparseWorldError as exc:
                errors.append(str(exc))
        print(_table(folder, summaries, quiet))
        if not quiet:
            for r in summaries:
                for note in r.notes:
                    print(f"note {r.name}: {note}")
        for e in errors:
            print(f"INVALID {e}")
        print(f"{folder}: {len(summaries)} valid, {len(errors)} invalid scene(s)\n")
        failures += len(errors)
    return 1 if failures else 0


def _table(folder: Path, rows: list[SceneSummary], quiet: bool) -> str:
    headers = (["scene", "dur s", "frames"] + [_AGENT_ABBR[c] for c in AGENT_CLASSES]
               + [_MAP_ABBR[c] for c in MAP_FEATURE_CATEGORIES] + ["agents/fr", "map/fr", "dropped", "notes"])

    def cells(r: SceneSummary) -> list:
        return ([r.name, r.duration, r.keyframes] + r.agents.tolist() + r.map_features.tolist()
                + [r.agents_per_frame, r.map_per_frame, r.dropped, len(r.notes)])

    n = max(len(rows), 1)
    footer = ([f"{len(rows)} scenes (mean)", sum(r.duration for r in rows) / n, sum(r.keyframes for r in rows) / n]
              + (sum(r.agents for r in rows) / n).round(1).tolist() if rows else [])
    if rows:
        footer += ((sum(r.map_features for r in rows) / n).round(1).tolist()
                   + [np.mean([r.agents_per_frame for r in rows]), np.mean([r.map_per_frame for r in rows]),
                      sum(r.dropped for r in rows), sum(len(r.notes) for r in rows)])
    title = (f"{folder}  (agents: tracks per class besides the ego; map: features per class; "
             f"/fr: instances in range per 2 Hz keyframe, map classes {'/'.join(MAP_CLASSES)})")
    body = format_table(headers, [] if quiet else [cells(r) for r in rows], footer if rows else None)
    return f"{title}\n{body}"
