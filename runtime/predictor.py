"""The runtime as a predictor of the evaluation harness (``sparseworld eval --predictor runtime``)."""
from __future__ import annotations

from pathlib import Path

from .frames import Frame, resize_frame
from .predictions import Prediction
from .runtime import Runtime, to_prediction


class RuntimePredictor:
    """Frames in scene order -> Predictions; resets at every new scene; fits frames to the model's slots."""

    def __init__(self, runtime: Runtime):
        self.runtime = runtime
        self.scene: str | None = None
        self.cut = {"agents": 0, "map": 0}  # instances cut to fit the model's slots, over all frames

    def __call__(self, frame: Frame) -> Prediction:
        if frame.scene_id != self.scene:
            self.runtime.reset()
            self.scene = frame.scene_id
        cfg = self.runtime.cfg
        fitted = resize_frame(frame, cfg.num_agents, cfg.num_map)
        self.cut["agents"] += fitted.agents.dropped - frame.agents.dropped
        self.cut["map"] += fitted.map.dropped - frame.map.dropped
        return to_prediction(fitted, self.runtime.step(fitted))


def load_predictor(path: str | Path) -> RuntimePredictor:
    """A predictor running exported artifacts (fp32) from ``path``."""
    return RuntimePredictor(Runtime.from_artifacts(path))
