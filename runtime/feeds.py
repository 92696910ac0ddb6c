"""Frames -> the named input arrays of the stages (numpy, batch of one)."""
from __future__ import annotations

import numpy as np

from .config import ModelConfig
from .errors import FrameError
from .frames import Frame


def ego_status(frame: Frame) -> np.ndarray:
    """``[vx, vy, ax, ay, yaw_rate]`` of the ego (contracts.EGO_STATUS_FIELDS), ego frame."""
    e = frame.ego
    return np.array([*e.velocity, *e.acceleration, e.yaw_rate], dtype=np.float32)


def frame_feeds(frame: Frame, cfg: ModelConfig) -> dict[str, np.ndarray]:
    """The current-frame inputs of the baseline head (instances, ego status, command)."""
    a, m = frame.agents, frame.map
    if a.mask.shape[0] != cfg.num_agents or m.mask.shape[0] != cfg.num_map:
        raise FrameError("capacity", f"frame has {a.mask.shape[0]} agent / {m.mask.shape[0]} map slots, config "
                         f"'{cfg.name}' expects {cfg.num_agents} / {cfg.num_map} (build it with cfg.frame_config())")
    if m.points.shape[1] != cfg.map_points:
        raise FrameError("map.points", f"{m.points.shape[1]} points per polyline, config expects {cfg.map_points}")
    return {
        "agent_anchor": a.anchors[None], "agent_class": a.cls[None], "agent_score": a.score[None],
        "agent_mask": a.mask[None], "map_anchor": m.points.reshape(1, cfg.num_map, -1),
        "map_class": m.cls[None], "map_score": m.score[None], "map_mask": m.mask[None],
        "ego_status": ego_status(frame)[None], "command": np.array([frame.ego.command], dtype=np.int64),
    }
