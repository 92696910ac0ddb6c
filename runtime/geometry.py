"""Planar rigid transforms in float64 (host geometry of the runtime).

A pose is ``(x, y, yaw)``: the position of a frame's origin and the heading of its x axis,
expressed in a parent frame. ``to_local(points, pose)`` expresses parent-frame points in
the pose's frame; ``relative_pose(a, b)`` is pose ``b`` expressed in frame ``a``.
"""
from __future__ import annotations

import numpy as np

from .spec import ANCHOR_SIN_COS, ANCHOR_VXY, ANCHOR_XY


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


def to_parent(points: np.ndarray, pose: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Points ``[..., 2]`` of the frame of ``pose`` expressed in its parent frame (into ``out``, a
    float64 array of their shape other than ``points``, if given)."""
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = rotation(pose[2]).T
    if out is None:
        return np.asarray(points, dtype=np.float64) @ rot_t + pose[:2]
    np.matmul(points, rot_t, out=out)
    _translate(out, pose)
    return out


def _translate(points: np.ndarray, pose: np.ndarray) -> None:
    """``points [..., 2] += pose[:2]`` in place, without a temporary (a broadcast in-place add
    copies its operand: numpy cannot prove the overlap harmless)."""
    points[..., 0] += pose[0]
    points[..., 1] += pose[1]


def rotate(vectors: np.ndarray, yaw: float) -> np.ndarray:
    """Vectors ``[..., 2]`` rotated by ``yaw``."""
    return np.asarray(vectors, dtype=np.float64) @ rotation(yaw).T


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` (in the parent frame) expressed in the frame of pose ``a``; shape [3]."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.concatenate([to_local(b[:2], a), [float(wrap_angle(b[2] - a[2]))]])


def transform_anchors(anchors: np.ndarray, pose: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Agent anchors ``[..., 11]`` of the frame of ``pose`` expressed in its parent frame.

    Centres are moved and rotated, (sin, cos) of the yaw and the velocity rotated; sizes
    and heights are unchanged. ``out``: a float64 array of the anchors' shape, other than
    ``anchors``, to write into (the frame loop's buffers). Use ``invert_pose`` for the opposite
    direction.
    """
    src = np.asarray(anchors, dtype=np.float64)
    out = np.empty_like(src) if out is None else out
    out[...] = src  # sizes, heights, vz
    pose = np.asarray(pose, dtype=np.float64)
    rot = rotation(pose[2])
    np.matmul(src[..., ANCHOR_XY], rot.T, out=out[..., ANCHOR_XY])
    _translate(out[..., ANCHOR_XY], pose)
    np.matmul(src[..., ANCHOR_SIN_COS], rot, out=out[..., ANCHOR_SIN_COS])  # (sin, cos)(yaw + dyaw)
    np.matmul(src[..., ANCHOR_VXY], rot.T, out=out[..., ANCHOR_VXY])
    return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """The pose of the parent frame expressed in the frame of ``pose``."""
    return relative_pose(pose, np.zeros(3))


def compose_pose(pose: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """The pose ``rel`` (given in the frame of ``pose``) expressed in the parent frame of ``pose``."""
    pose, rel = np.asarray(pose, dtype=np.float64), np.asarray(rel, dtype=np.float64)
    return np.concatenate([to_parent(rel[:2], pose), [float(wrap_angle(pose[2] + rel[2]))]])
