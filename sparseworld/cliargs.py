"""Argument types and checks the subcommands share."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable


def at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= ``low`` (argparse names the option when it refuses one)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value
    return parse


def add_frames_option(p: argparse.ArgumentParser) -> None:
    """``--frames N``: only the first N keyframes of each scene (a quick look; default: all)."""
    p.add_argument("--frames", type=at_least(1), default=None, metavar="N",
                   help="only the first N keyframes of each scene (default: all)")


NOISE_CHOICES = ("oracle", "camera")


def noise_config(name: str, seed: int = 0):
    """The perception stand-in a ``--noise`` choice names: exact boxes, or camera-like noise."""
    from sparseworld.runtime.noise import NoiseConfig
    return NoiseConfig.camera_like(seed) if name == "camera" else NoiseConfig()


def output_folder(path: Path) -> Path:
    """``path`` as a folder to write into (created), or a clear error if a file is in the way."""
    from sparseworld.runtime.errors import SparseWorldError
    if path.exists() and not path.is_dir():
        raise SparseWorldError(f"--out {path}: is a file, not a folder")
    path.mkdir(parents=True, exist_ok=True)
    return path


def export_is_current(manifest) -> bool:
    """Were the artifacts exported by this installation's package version and model and export
    code (``paths.export_source_digest``)?"""
    from sparseworld import __version__
    from sparseworld.paths import export_source_digest
    versions = manifest.data.get("versions", {})
    return versions.get("sparseworld") == __version__ and versions.get("sparseworld_source") == export_source_digest()


def warn_if_stale(manifest) -> None:
    """Warn (stderr) when :func:`export_is_current` says no: the artifacts run, but are not what
    this code would export."""
    versions = manifest.data.get("versions", {})
    if not export_is_current(manifest):
        print(f"warning: {manifest.folder} was exported by other code than this installation's (sparseworld "
              f"{versions.get('sparseworld')}, source {str(versions.get('sparseworld_source'))[:12]}); "
              "`sparseworld export` again to run what this code exports", file=sys.stderr)
