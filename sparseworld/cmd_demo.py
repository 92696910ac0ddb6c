"""``sparseworld demo``: the main job on a fresh clone.

Shipped checkpoint -> export into a cache folder (reused while its manifest names the same
checkpoint hash, package version and export source code) -> run on the shipped nuScenes-mini scenes -> summary
(per-stage latency, ATS choices, collisions avoided) and the paths of the pictures.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sparseworld.cliargs import at_least, export_is_current, noise_config
from sparseworld.paths import cache_dir, shipped_checkpoint, shipped_scenes


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="the main job: export the shipped model, run it on the shipped scenes, summarise",
        description="Export the shipped trained checkpoint (cached under $SPARSEWORLD_CACHE, else "
                    "$XDG_CACHE_HOME/sparseworld or ~/.cache/sparseworld, and reused while it matches), stream the "
                    "shipped nuScenes-mini scenes through "
                    "the torch-free runtime, and print per-stage latency, trajectory-selection choices, collisions "
                    "avoided and the paths of the pictures.")
    p.add_argument("--scenes", type=Path, nargs="+", default=None, metavar="SRC",
                   help="folders of ScenarioNet *.pkl scenes, or single *.pkl files (default: the shipped "
                        "nuScenes-mini scenes)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--every", type=at_least(0), default=8, help="draw every N-th frame (0: no pictures; default 8)")
    p.set_defaults(func=run)


def reusable(folder: Path, digest: str | None) -> bool:
    """Does ``folder`` hold a valid export of the weights ``digest`` (None: seeded random weights)
    by this package version and export source code?"""
    from sparseworld.runtime.errors import SparseWorldError
    from sparseworld.runtime.manifest import load_manifest
    try:
        m = load_manifest(folder)
        same = m.data["weights"].get("sha256") == digest if digest else m.data["weights"].get("random_init") == 0
        return same and export_is_current(m)
    except (SparseWorldError, KeyError, json.JSONDecodeError):
        return False


def cached_artifacts(checkpoint: Path | None, log=lambda s: print(s, file=sys.stderr)) -> Path:
    """Export ``checkpoint`` (None: the small config with seeded random weights) into the cache,
    unless :func:`reusable` finds an export of it there."""
    from sparseworld.runtime.errors import SparseWorldError
    from sparseworld.runtime.manifest import MANIFEST, sha256_file

    digest = sha256_file(checkpoint) if checkpoint else None
    folder = cache_dir() / (f"artifacts-{digest[:16]}" if digest else "artifacts-small-random-init-0")
    if reusable(folder, digest):
        log(f"reusing the export in {folder}")
        return folder
    from sparseworld.cmd_export import load_stages
    from sparseworld.export.artifacts import export_artifacts

    log(f"exporting {checkpoint or 'the small config (random weights)'} into {folder} (once; later runs reuse it)")
    cfg, stages, weights = load_stages(checkpoint, checkpoint is None, "small", 0)
    result = export_artifacts(cfg, stages, folder, [shipped_scenes() / "nuscenes-mini"], weights, log=log)
    print(result.table, file=sys.stderr)
    if not result.passed or not (folder / MANIFEST).exists():
        raise SparseWorldError(f"the export of {checkpoint} failed validation (see {folder})")
    return folder


def run(args: argparse.Namespace) -> int:
    from sparseworld.cmd_run import print_summary, stream
    from sparseworld.runtime.runtime import Runtime

    checkpoint = shipped_checkpoint("small")
    if not checkpoint.is_file():
        print(f"sparseworld demo: WARNING: no shipped checkpoint at {checkpoint}; running the small config with "
              "seeded random weights (the pipeline is real, its decisions are not trained)", file=sys.stderr)
        checkpoint = None
    runtime = Runtime.from_artifacts(cached_artifacts(checkpoint))
    scenes = args.scenes or [shipped_scenes() / "nuscenes-mini"]
    print_summary(stream(runtime, scenes, args.out, args.every, noise_config("camera")))
    return 0
