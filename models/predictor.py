"""The PyTorch eager pipeline as a predictor (``sparseworld eval --predictor eager``).

The same frame loop and trajectory selection as the exported runtime, with the stages run
eagerly by :class:`.runner.TorchRunner`.
"""
from __future__ import annotations

from pathlib import Path

from sparseworld.runtime.predictor import RuntimePredictor
from sparseworld.runtime.runtime import Runtime

from .checkpoint import load_checkpoint
from .runner import TorchRunner


def eager_runtime(path: str | Path) -> Runtime:
    """A Runtime whose stages are the checkpoint's PyTorch modules."""
    cfg, stages, _ = load_checkpoint(path)
    return Runtime(cfg, TorchRunner(stages))


def load_predictor(path: str | Path) -> RuntimePredictor:
    return RuntimePredictor(eager_runtime(path))
