"""sparseworld: an exported inference runtime for a sparse world model for end-to-end driving.

Subpackages: ``sparseworld.runtime`` (torch-free embedded runtime), ``sparseworld.models``
(PyTorch stages), ``sparseworld.export`` (ONNX export), ``sparseworld.bench`` (benchmarks),
``sparseworld.sumo`` (training scenes from the SUMO simulator); ``sparseworld.cli`` is the
``sparseworld`` command.
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sparseworld")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"


def installed_versions(distributions: tuple[str, ...]) -> dict[str, str | None]:
    """The installed version of each distribution, None where it is not installed."""
    out: dict[str, str | None] = {}
    for name in distributions:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out
