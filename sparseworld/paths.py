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
