"""Where the project's shipped files are found."""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def shipped_scenes() -> Path:
    """The shipped real scenes: $SPARSEWORLD_SCENES, else ``../shared/data/scenarios`` of the checkout."""
    env = os.environ.get("SPARSEWORLD_SCENES")
    if env:
        return Path(env)
    for root in (REPO, Path.cwd()):
        if (root.parent / "shared" / "data" / "scenarios").is_dir():
            return root.parent / "shared" / "data" / "scenarios"
    return Path("../shared/data/scenarios")


def shipped_checkpoint(config: str = "small") -> Path:
    """The trained checkpoint shipped in the checkout for ``config`` (may not exist for every config)."""
    return REPO / "checkpoints" / f"{config}.safetensors"


def cache_dir() -> Path:
    """Where derived artifacts are cached: $SPARSEWORLD_CACHE, else ~/.cache/sparseworld."""
    env = os.environ.get("SPARSEWORLD_CACHE")
    return Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sparseworld"
