"""Where the project's shipped files are found."""
from __future__ import annotations

import hashlib
import importlib.util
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
    """Where derived artifacts are cached: $SPARSEWORLD_CACHE, else $XDG_CACHE_HOME (default ~/.cache)/sparseworld."""
    env = os.environ.get("SPARSEWORLD_CACHE")
    return Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sparseworld"


def _package_root(package: str) -> Path:
    """The folder of ``package``, found without importing it."""
    return Path(importlib.util.find_spec(package).submodule_search_locations[0])


def export_source_files() -> list[tuple[str, Path]]:
    """(package, file) of the code an export is made from: every module of ``sparseworld.models``
    but its training code, of ``sparseworld.export``, and the runtime's contracts, config and
    spec (found without importing them)."""
    files = [(p, f) for p in ("sparseworld.models", "sparseworld.export") for root in [_package_root(p)]
             for f in sorted(root.rglob("*.py")) if "training" not in f.relative_to(root).parts]
    return files + [("sparseworld.runtime", _package_root("sparseworld.runtime") / n)
                    for n in ("contracts.py", "config.py", "spec.py")]


def export_source_digest() -> str:
    """sha256 of :func:`export_source_files` (names and contents). An export made by other code,
    under the same package version, is stale."""
    h = hashlib.sha256()
    for package, f in export_source_files():
        h.update(f"{package}/{f.relative_to(_package_root(package)).as_posix()}\n".encode())
        h.update(f.read_bytes())
    return h.hexdigest()
