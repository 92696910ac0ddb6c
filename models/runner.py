"""The PyTorch eager backend of the runtime's frame loop (``runtime.rollout.Pipeline``)."""
from __future__ import annotations

import numpy as np
import torch

from sparseworld.runtime.contracts import CONTRACTS

from .stages import Stage


class TorchRunner:
    """Runs the stages eagerly: numpy feeds in, numpy outputs out, as the ONNX sessions do."""

    def __init__(self, stages: dict[str, Stage]):
        self.stages = stages

    def run(self, stage: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        contract = CONTRACTS[stage]
        args = [torch.from_numpy(np.ascontiguousarray(feeds[name])) for name in contract.input_names]
        with torch.inference_mode():
            out = self.stages[stage](*args)
        return {name: o.numpy() for name, o in zip(contract.output_names, out)}
