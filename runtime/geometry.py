"""Planar rigid transforms in float64 (host geometry of the runtime).

A pose is ``(x, y, yaw)``: the position of a frame's origin and the heading of its x axis,
expressed in a parent frame. ``to_local(points, pose)`` expresses parent-frame points in
the pose's frame; ``relative_pose(a, b)`` is pose ``b`` expressed in frame ``a``.
"""
from __future__ import annotations

import numpy as np

from .spec import AGENT_ANCHOR_FIELDS

_X, _Y, _SIN, _COS = (AGENT_ANCHOR_FIELDS.index(k) for k in ("x", "y", "sin_yaw", "cos_yaw"))
_VX, _VY = AGENT_ANCHOR_FIELDS.index("vx"), AGENT_ANCHOR_FIELDS.index("vy")


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def rotation(yaw: float) -> np.ndarray:
    """2x2 rotation matrix by ``yaw`` (counter-clockwise)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_local(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` of the parent frame expressed in the frame of ``pose``."""
    pose = np.asarray(pose, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - pose[:2]) @ rotation(pose[2])


def to_parent(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` of the frame of ``pose`` expressed in its parent frame."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ rotation(pose[2]).T + pose[:2]


def rotate(vectors: np.ndarray, yaw: float) -> np.ndarray:
    """Vectors ``[..., 2]`` rotated by ``yaw``."""
    return np.asarray(vectors, dtype=np.float64) @ rotation(yaw).T


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` (in the parent frame) expressed in the frame of pose ``a``; shape [3]."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.concatenate([to_local(b[:2], a), [float(wrap_angle(b[2] - a[2]))]])


def transform_anchors(anchors: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Agent anchors ``[..., 11]`` of the frame of ``pose`` expressed in its parent frame.

    Centres are moved and rotated, (sin, cos) of the yaw and the velocity rotated; sizes
    and heights are unchanged. Use ``invert_pose`` for the opposite direction.
    """
    out = np.array(anchors, dtype=np.float64)
    out[..., [_X, _Y]] = to_parent(out[..., [_X, _Y]], pose)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    sin, cos = out[..., _SIN].copy(), out[..., _COS].copy()
    out[..., _SIN] = s * cos + c * sin  # sin(yaw + dyaw)
    out[..., _COS] = c * cos - s * sin  # cos(yaw + dyaw)
    out[..., [_VX, _VY]] = rotate(out[..., [_VX, _VY]], pose[2])
    return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """The pose of the parent frame expressed in the frame of ``pose``."""
    return relative_pose(pose, np.zeros(3))



def compose_pose(pose: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """The pose ``rel`` (given in the frame of ``pose``) expressed in the parent frame of ``pose``."""
    pose, rel = np.asarray(pose, dtype=np.float64), np.asarray(rel, dtype=np.float64)
    return np.concatenate([to_parent(rel[:2], pose), [float(wrap_angle(pose[2] + rel[2]))]])
