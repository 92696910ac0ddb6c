"""Global Instance Alignment (GIA), inside the graph.

Cached instances are pre-projected into the next ego frame before the decoder refines
them. In our frames (x forward, y left; see ``runtime/spec.py``), with the next ego pose
``(dx, dy, dyaw)`` expressed in the current ego frame:

- an agent's centre is first advanced by its velocity over dt: ``c_comp = c + V dt``
  (the paper writes ``ce - V dt`` in its own sign convention), then expressed in the next
  ego frame: ``c' = R(-dyaw) (c_comp - (dx, dy))``; its yaw becomes ``yaw - dyaw`` and its
  velocity rotates with the frame, ``V' = R(-dyaw) V``;
- map points get the ego motion only: ``p' = R(-dyaw) (p - (dx, dy))``.
"""
from __future__ import annotations

import torch


def _rotate_back(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``R(-dyaw) v`` for vectors ``v [..., 2]`` (cos, sin broadcast as ``[..., 1]``)."""
    x, y = v[..., 0:1], v[..., 1:2]
    return torch.cat([cos * x + sin * y, -sin * x + cos * y], dim=-1)


def align_agents(anchor: torch.Tensor, ego_motion: torch.Tensor, dt: float) -> torch.Tensor:
    """Agent anchors ``[B, A, 11]`` of the current frame -> pre-projected anchors in the next frame."""
    d = ego_motion[:, None, 0:2]  # [B, 1, 2]
    cos, sin = torch.cos(ego_motion[:, None, 2:3]), torch.sin(ego_motion[:, None, 2:3])  # [B, 1, 1]
    vel = anchor[..., 8:10]
    centre = _rotate_back(anchor[..., 0:2] + vel * dt - d, cos, sin)
    s, c = anchor[..., 6:7], anchor[..., 7:8]
    yaw = torch.cat([s * cos - c * sin, c * cos + s * sin], dim=-1)  # sin, cos of (yaw - dyaw)
    vel_next = _rotate_back(vel, cos, sin)
    return torch.cat([centre, anchor[..., 2:6], yaw, vel_next, anchor[..., 10:11]], dim=-1)


def align_map(anchor: torch.Tensor, ego_motion: torch.Tensor) -> torch.Tensor:
    """Map anchors ``[B, M, 2Q]`` -> the same polylines in the next ego frame (ego motion only)."""
    b, m, w = anchor.shape
    pts = anchor.reshape(b, m, w // 2, 2)
    d = ego_motion[:, None, None, 0:2]
    cos, sin = torch.cos(ego_motion[:, None, None, 2:3]), torch.sin(ego_motion[:, None, None, 2:3])
    return _rotate_back(pts - d, cos, sin).reshape(b, m, w)
