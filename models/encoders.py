"""Instance encoders: anchors (and class, confidence) -> D-dim features and position embeddings."""
from __future__ import annotations

import math

import torch
from torch import nn

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.spec import ANCHOR_LOG_SIZE, ANCHOR_SIN_COS, ANCHOR_VEL, ANCHOR_XYZ

from .layers import mlp


class AgentAnchorEncoder(nn.Module):
    """SparseDrive's anchor encoder: position, size, yaw and velocity in separate branches, concatenated.

    ``[..., 11] -> [..., D]`` with D/2 for position, D/8 size, D/8 yaw, D/4 velocity.
    """

    def __init__(self, dims: int):
        super().__init__()
        p, s, y = dims // 2, dims // 8, dims // 8
        self.pos, self.size, self.yaw = mlp(3, p), mlp(3, s), mlp(2, y)
        self.vel = mlp(3, dims - p - s - y)

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.pos(anchor[..., ANCHOR_XYZ] / 10.0), self.size(anchor[..., ANCHOR_LOG_SIZE]),
                          self.yaw(anchor[..., ANCHOR_SIN_COS]), self.vel(anchor[..., ANCHOR_VEL] / 5.0)], dim=-1)


class MapAnchorEncoder(nn.Module):
    """A 20-point polyline ``[..., 40]`` -> ``[..., D]``."""

    def __init__(self, dims: int, width: int):
        super().__init__()
        self.net = mlp(width, dims, layers=3)

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        return self.net(anchor / 10.0)


def ego_anchor(cfg: ModelConfig, velocity: torch.Tensor) -> torch.Tensor:
    """The fixed ego anchor (box at the origin, heading +x) with the ego's velocity: ``[B, 11]``."""
    b = velocity.shape[0]
    const = torch.tensor([0.0, 0.0, 0.0, math.log(cfg.ego_length), math.log(cfg.ego_width),
                          math.log(cfg.ego_height), 0.0, 1.0], dtype=velocity.dtype)
    return torch.cat([const.expand(b, -1), velocity, torch.zeros_like(velocity[:, :1])], dim=-1)


class InstanceEncoder(nn.Module):
    """Current-frame instances -> features: anchor encoding + class embedding + confidence.

    The ego instance is a learned feature plus an encoding of the ego status.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.agent_anchor = AgentAnchorEncoder(d)
        self.map_anchor = MapAnchorEncoder(d, 2 * cfg.map_points)
        self.agent_class = nn.Embedding(cfg.num_agent_classes, d)
        self.map_class = nn.Embedding(cfg.num_map_classes, d)
        self.agent_score = nn.Linear(1, d)
        self.map_score = nn.Linear(1, d)
        self.ego = nn.Parameter(torch.zeros(d))
        self.ego_status = mlp(5, d)

    def forward(self, agent_anchor, agent_class, agent_score, map_anchor, map_class, map_score, ego_status):
        agent = (self.agent_anchor(agent_anchor) + self.agent_class(agent_class)
                 + self.agent_score(agent_score[..., None]))
        map_ = self.map_anchor(map_anchor) + self.map_class(map_class) + self.map_score(map_score[..., None])
        ego = self.ego + self.ego_status(ego_status)
        return agent, map_, ego
