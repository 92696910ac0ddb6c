"""Seeded ScenarioNet scenes from the SUMO traffic simulator (urban grids, arterials, pedestrians, an ego maneuver)."""

try:
    import libsumo  # noqa: F401
    import sumo  # noqa: F401
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("sparseworld.sumo needs Eclipse SUMO: pip install 'sparseworld[sumo]'") from err

from .generate import generate_scenes

__all__ = ["generate_scenes"]
