"""Shared fixtures: the shipped real scenes and helpers to alter them."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from sparseworld.paths import shipped_scenes
from sparseworld.runtime.scenes import read_pickle

# Source prepended to a subprocess's code to make `import torch` fail there.
# Prepended to a subprocess's code: torch cannot be imported, and every attempt is recorded in
# BLOCKED (an import tried and swallowed by ``except ImportError`` is caught too).
BLOCK_TORCH = """
import importlib.abc, sys
BLOCKED = []
class BlockTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            BLOCKED.append(name)
            raise ImportError("torch is made unimportable for this test")
sys.meta_path.insert(0, BlockTorch())
"""

SCENES = shipped_scenes()
NUSCENES = SCENES / "nuscenes-mini"
NGSIM_TRAIN = SCENES / "ngsim" / "train"
NUSCENES_0061 = NUSCENES / "sd_nuscenes_scene-0061.pkl"


def distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distances ``[n]`` of points ``[n, 2]`` to the polyline ``[q, 2]`` (closed form, for checks)."""
    a, ab = line[:-1], line[1:] - line[:-1]
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(-1)


@pytest.fixture(scope="session")
def raw_nuscenes() -> dict:
    """The raw dict of a shipped nuScenes scene (copy it before altering)."""
    if not NUSCENES_0061.exists():
        pytest.fail(f"shipped scenes not found at {SCENES}: set SPARSEWORLD_SCENES or check out ../shared")
    return read_pickle(NUSCENES_0061)


@pytest.fixture
def raw(raw_nuscenes) -> dict:
    return copy.deepcopy(raw_nuscenes)


@pytest.fixture(scope="session")
def tiny_artifacts(tmp_path_factory):
    """The tiny config (seeded random weights) exported once per session: (folder, stages, export result)."""
    pytest.importorskip("torch")
    from sparseworld.export.artifacts import export_artifacts
    from sparseworld.models.stages import build_stages
    from sparseworld.runtime.config import get_config

    cfg = get_config("tiny")
    out = tmp_path_factory.mktemp("artifacts")
    stages = build_stages(cfg, seed=0)
    result = export_artifacts(cfg, stages, out, [NUSCENES], {"random_init": 0}, val_scenes=1, val_frames=4,
                              log=lambda s: None)
    return out, stages, result


def shipped_files() -> list[Path]:
    return sorted(SCENES.glob("**/*.pkl"))


def synthetic_scene(agents: list[dict], ego: dict, T: int = 11, dt: float = 0.1,
                    map_features: dict | None = None, scene_id: str = "synthetic") -> dict:
    """A raw ScenarioNet dict with straight-line tracks.

    ``ego`` and each agent: ``{"xy": (x, y), "yaw": rad, "v": (vx, vy), "type": "VEHICLE",
    "size": (l, w, h)}``; positions advance by v * dt per step; headings stay constant
    unless ``"yaw_rate"`` is given.
    """

    def track(tid: str, a: dict) -> dict:
        t = np.arange(T) * dt
        xy = np.asarray(a["xy"], float) + np.outer(t, a.get("v", (0.0, 0.0)))
        length, width, height = a.get("size", (4.5, 1.9, 1.6))
        return {"type": a.get("type", "VEHICLE"), "metadata": {"type": a.get("type", "VEHICLE"), "object_id": tid},
                "state": {"position": np.concatenate([xy, np.zeros((T, 1))], 1),
                          "heading": (a.get("yaw", 0.0) + a.get("yaw_rate", 0.0) * t).astype(np.float32),
                          "velocity": np.tile(np.asarray(a.get("v", (0.0, 0.0)), np.float32), (T, 1)),
                          "valid": np.ones(T, np.float32), "length": np.full((T, 1), length, np.float32),
                          "width": np.full((T, 1), width, np.float32),
                          "height": np.full((T, 1), height, np.float32)}}

    tracks = {"ego": track("ego", ego)}
    tracks.update({f"a{i}": track(f"a{i}", a) for i, a in enumerate(agents)})
    return {"id": scene_id, "version": "1.0", "length": T, "dynamic_map_states": {},
            "metadata": {"dataset": "synthetic", "scenario_id": scene_id, "id": scene_id, "sdc_id": "ego",
                         "ts": np.arange(T) * dt, "sample_rate": dt},
            "tracks": tracks, "map_features": map_features or {}}
