"""The dense reference's rollout by onnxruntime, torch-free like the runtime (``dense.py``
defines and exports the model): its benchmark process holds what the runtime's hold,
onnxruntime and numpy, so the two memories compare."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import action_dim
from sparseworld.runtime.sessions import session_options

GRID, HEIGHTS, PATCH = 200, 16, 4
INPUTS = ("occupancy", "past_tokens", "past_mask", "action")
OUTPUTS = ("next_occupancy", "tokens")


def dense_inputs(cfg: ModelConfig) -> dict[str, np.ndarray]:
    """One step's inputs: a random occupancy grid and an empty cache."""
    rng = np.random.default_rng(0)
    tokens = (GRID // PATCH) ** 2
    return {"occupancy": (rng.random((1, HEIGHTS, GRID, GRID)) < 0.05).astype(np.float32),
            "past_tokens": np.zeros((1, cfg.cache_frames, tokens, cfg.embed_dims), np.float32),
            "past_mask": np.zeros((1, cfg.cache_frames, tokens), bool),
            "action": np.zeros((1, action_dim(cfg)), np.float32)}


class DenseRollout:
    """f steps of the dense forecaster by onnxruntime, the token cache rolled on the host."""

    def __init__(self, path: Path, cfg: ModelConfig, threads: int, arena: str = "shared"):
        self.session = ort.InferenceSession(str(path), session_options(threads, arena),
                                            providers=["CPUExecutionProvider"])
        self.cfg = cfg
        self.feeds = dense_inputs(cfg)

    def step(self) -> float:
        """One 4-frame (f) generation; returns its wall time in ms."""
        feeds = {k: v.copy() for k, v in self.feeds.items()}
        t = time.perf_counter()
        for _ in range(self.cfg.future_steps):
            occ, tokens = self.session.run(list(OUTPUTS), feeds)
            feeds["past_tokens"][:, :-1] = feeds["past_tokens"][:, 1:]
            feeds["past_tokens"][:, -1] = tokens
            feeds["past_mask"][:, :-1] = feeds["past_mask"][:, 1:]
            feeds["past_mask"][:, -1] = True
            feeds["occupancy"] = occ
        return (time.perf_counter() - t) * 1e3
