"""The artifact manifest: what export wrote, checked before anything is loaded.

``manifest.json`` lists the format version, the package and library versions, the opset,
the model config, and for every stage its ONNX file, sha256 and the full tensor interface
(from ``contracts.py``), plus the validation figures. :func:`load_manifest` refuses a
manifest of another format version, a config with unknown keys, a file outside the
artifact folder, a missing file, a hash mismatch, and an interface that differs from the
contracts of this package.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path

from .config import ModelConfig
from .contracts import CONTRACTS
from .errors import ArtifactError, SparseWorldError

FAST_STAGES = ("dreamer_step", "future_planner")  # the stages the fast path runs on top-K agent slots

MANIFEST = "manifest.json"
FORMAT = "sparseworld-artifacts"
FORMAT_VERSION = 1
PRECISIONS = ("fp32", "int8")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def interface(stage: str, cfg: ModelConfig) -> dict:
    """The manifest's record of a stage's inputs and outputs (from the contracts)."""
    c = CONTRACTS[stage]
    return {"inputs": [t.to_dict(cfg) for t in c.inputs], "outputs": [t.to_dict(cfg) for t in c.outputs]}


@dataclass(frozen=True)
class Manifest:
    folder: Path
    data: dict
    config: ModelConfig
    fast_config: ModelConfig | None = None  # the config of the fast path's K-slot graphs, if exported

    def stage_file(self, stage: str, precision: str = "fp32", fast: bool = False) -> Path:
        table = self.data["fast_path"]["stages"] if fast else self.data["stages"]
        return self.folder / table[precision][stage]["file"]

    @property
    def precisions(self) -> tuple[str, ...]:
        return tuple(self.data["stages"])

    def fast_precisions(self) -> tuple[str, ...]:
        return tuple(self.data.get("fast_path", {}).get("stages", {}))


def load_manifest(folder: str | Path) -> Manifest:
    """Read and check ``folder/manifest.json`` (see the module docstring for what is refused)."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise ArtifactError(str(path), "file", "missing: run `sparseworld export` first (a failed export "
                            "leaves no manifest)")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ArtifactError(str(path), "json", f"unreadable: {exc}") from exc
    return check_manifest(folder, data)


def check_manifest(folder: Path, data: dict) -> Manifest:
    """Check manifest contents against the files in ``folder`` and this package's contracts."""
    path = folder / MANIFEST
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ArtifactError(str(path), "format", f"is {got!r}, expected {FORMAT!r}")
    if data.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(str(path), "format_version", f"is {data.get('format_version')!r}; this runtime reads "
                            f"version {FORMAT_VERSION}: re-export with this package")
    try:
        cfg = ModelConfig.from_dict(data.get("config", {}))
    except (SparseWorldError, TypeError) as exc:
        raise ArtifactError(str(path), "config", str(exc)) from exc
    stages = data.get("stages")
    if not isinstance(stages, dict) or "fp32" not in stages:
        raise ArtifactError(str(path), "stages", "missing the fp32 stages")
    for precision, table in stages.items():
        if precision not in PRECISIONS:
            raise ArtifactError(str(path), f"stages.{precision}", f"unknown precision (expected {PRECISIONS})")
        _check_stages(folder, path, f"stages.{precision}", table, cfg,
                      tuple(CONTRACTS) if precision == "fp32" else ())
    if not isinstance(data.get("versions", {}), dict):
        raise ArtifactError(str(path), "versions", "must map packages to their versions")
    fast, fast_cfg = data.get("fast_path"), None
    if "fast_path" in data:
        if not isinstance(fast, dict) or not isinstance(fast.get("stages", {}), dict):
            raise ArtifactError(str(path), "fast_path", "must be {topk_agents, stages: {precision: stages}}")
        fast_cfg = _fast_config(path, cfg, fast)
        for precision, table in fast.get("stages", {}).items():
            if precision not in PRECISIONS:
                raise ArtifactError(str(path), f"fast_path.stages.{precision}", "unknown precision")
            _check_stages(folder, path, f"fast_path.stages.{precision}", table, fast_cfg, FAST_STAGES)
    return Manifest(folder, data, cfg, fast_cfg)


def _fast_config(path: Path, cfg: ModelConfig, fast: dict) -> ModelConfig:
    k = fast.get("topk_agents")
    if not isinstance(k, int) or not 0 < k <= cfg.num_agents:
        raise ArtifactError(str(path), "fast_path.topk_agents", f"must be an int in [1, {cfg.num_agents}], got {k!r}")
    return replace(cfg, num_agents=k)


def _check_stages(folder: Path, path: Path, where: str, table: dict, cfg: ModelConfig, required: tuple[str, ...]):
    if not isinstance(table, dict):
        raise ArtifactError(str(path), where, f"must map stages to their entries, got {type(table).__name__}")
    missing = [s for s in required if s not in table]
    if missing:
        raise ArtifactError(str(path), where, f"missing stage(s) {missing}")
    unknown = sorted(set(table) - set(CONTRACTS))
    if unknown:
        raise ArtifactError(str(path), where, f"unknown stage(s) {unknown}")
    root = folder.resolve()
    for stage in table:
        entry = table[stage]
        if not isinstance(entry, dict):
            raise ArtifactError(str(path), f"{where}.{stage}", f"must be an entry (file, sha256, interface), got "
                                f"{type(entry).__name__}")
        name = entry.get("file", "")
        if not isinstance(name, str) or not name:
            raise ArtifactError(str(path), f"{where}.{stage}.file", f"must be a file name, got {name!r}")
        file = (folder / name).resolve()
        if Path(name).is_absolute() or root not in file.parents:
            raise ArtifactError(str(path), f"{where}.{stage}.file",
                                f"{name!r} points outside the artifact folder")
        if not file.is_file():
            raise ArtifactError(str(file), "file", f"missing (listed for stage {stage})")
        if sha256_file(file) != entry.get("sha256"):
            raise ArtifactError(str(file), "sha256", "does not match the manifest: the file changed or is corrupt")
        expected = interface(stage, cfg)
        for side in ("inputs", "outputs"):
            specs = entry.get(side, [])
            if not isinstance(specs, list) or not all(isinstance(t, dict) for t in specs):
                raise ArtifactError(str(path), f"{where}.{stage}.{side}", "must be a list of {name, shape, dtype}")
            got = [{k: t.get(k) for k in ("name", "shape", "dtype")} for t in specs]
            want = [{k: t[k] for k in ("name", "shape", "dtype")} for t in expected[side]]
            if got != want:
                extra = (got[len(want):] or None, want[len(got):] or None)  # the lists differ in length
                diff = next(((g, w) for g, w in zip(got, want) if g != w), extra)
                raise ArtifactError(str(path), f"{where}.{stage}.{side}",
                                    f"differs from this package's contract: manifest {diff[0]}, expected {diff[1]}")
