"""Checkpoints: the weights of all stages plus the config, in one safetensors file.

safetensors holds tensors only and loads without running code; the config travels as
JSON in the file's metadata, and loading refuses a file without it or with unknown keys.
"""
from __future__ import annotations

import json
from pathlib import Path

from safetensors import safe_open
from safetensors.torch import save_file

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.errors import ArtifactError

from .stages import Stage, build_stages

CHECKPOINT_FORMAT = "sparseworld-checkpoint-1"


def save_checkpoint(path: str | Path, cfg: ModelConfig, stages: dict[str, Stage], info: dict | None = None) -> None:
    """Write every stage's state (``<stage>.<param>``) and the config to ``path``."""
    tensors = {f"{name}.{k}": v.detach().contiguous().clone() for name, s in stages.items()
               for k, v in s.state_dict().items()}
    meta = {"format": CHECKPOINT_FORMAT, "config": json.dumps(cfg.to_dict()), "info": json.dumps(info or {})}
    save_file(tensors, str(path), metadata=meta)


def load_checkpoint(path: str | Path) -> tuple[ModelConfig, dict[str, Stage], dict]:
    """Stages (eval mode) with the checkpoint's weights, its config and its info."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(str(path), "file", "checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # safetensors raises its own error types on corrupt files
        raise ArtifactError(str(path), "safetensors", f"unreadable: {exc}") from exc
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ArtifactError(str(path), "metadata.format", f"is {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    cfg = ModelConfig.from_dict(json.loads(meta["config"]))
    stages = build_stages(cfg)
    for name, stage in stages.items():
        state = {k[len(name) + 1:]: v for k, v in tensors.items() if k.startswith(name + ".")}
        missing, unexpected = stage.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ArtifactError(str(path), f"weights.{name}", f"missing {missing[:3]}, unexpected {unexpected[:3]}")
    return cfg, stages, json.loads(meta.get("info", "{}"))

