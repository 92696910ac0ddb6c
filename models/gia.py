"""Global Instance Alignment (GIA), inside the graph.

Cached instances are pre-projected into the next ego frame before the decoder refines
them. In our frames (x forward, y left; see ``runtime/spec.py``), with the next ego pose
``(dx, dy, dyaw)`` expressed in the current ego frame:

- an agent's centre is first advanced by its velocity over dt: ``c_comp = c + V dt``
  (the paper writes ``ce - V dt`` in its own sign convention), then expressed in the next
  ego frame: ``c' = R(-dyaw) (c_comp - (dx, dy))``; its yaw becomes ``yaw - dyaw`` and its
  velocity rotates with the frame, ``V' = R(-dyaw) V``;
- map points get the ego motion only: ``p' = R(-dyaw) (p - (dx, dy))``; polylines the
  patch edge cut are then continued straight into the next patch (``continue_map``).
"""
from __future__ import annotations

import torch

from sparseworld.runtime.spec import ANCHOR_SIN_COS, ANCHOR_VXY, ANCHOR_XY


def with_fields(anchor: torch.Tensor, *fields: tuple[slice, torch.Tensor]) -> torch.Tensor:
    """``anchor [..., 11]`` with the fields at each ``(slice, value)`` replaced (slices of
    ``runtime.spec``, in layout order); one concatenation, so it exports as Slice + Concat."""
    pieces, at = [], 0
    for where, value in fields:
        pieces += [anchor[..., at:where.start], value] if where.start > at else [value]
        at = where.stop
    if at < anchor.shape[-1]:
        pieces.append(anchor[..., at:])
    return torch.cat(pieces, -1)


def _rotate_back(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``R(-dyaw) v`` for vectors ``v [..., 2]`` (cos, sin broadcast as ``[..., 1]``)."""
    x, y = v[..., 0:1], v[..., 1:2]
    return torch.cat([cos * x + sin * y, -sin * x + cos * y], dim=-1)


def align_agents(anchor: torch.Tensor, ego_motion: torch.Tensor, dt: float) -> torch.Tensor:
    """Agent anchors ``[B, A, 11]`` of the current frame -> pre-projected anchors in the next frame."""
    d = ego_motion[:, None, 0:2]  # [B, 1, 2]
    cos, sin = torch.cos(ego_motion[:, None, 2:3]), torch.sin(ego_motion[:, None, 2:3])  # [B, 1, 1]
    vel = anchor[..., ANCHOR_VXY]
    centre = _rotate_back(anchor[..., ANCHOR_XY] + vel * dt - d, cos, sin)
    s, c = anchor[..., ANCHOR_SIN_COS].split(1, dim=-1)  # [..., 1] each
    yaw = torch.cat([s * cos - c * sin, c * cos + s * sin], dim=-1)  # sin, cos of (yaw - dyaw)
    return with_fields(anchor, (ANCHOR_XY, centre), (ANCHOR_SIN_COS, yaw), (ANCHOR_VXY, _rotate_back(vel, cos, sin)))


def align_map(anchor: torch.Tensor, ego_motion: torch.Tensor) -> torch.Tensor:
    """Map anchors ``[B, M, 2Q]`` -> the same polylines in the next ego frame (ego motion only)."""
    b, m, w = anchor.shape
    pts = anchor.reshape(b, m, w // 2, 2)
    d = ego_motion[:, None, None, 0:2]
    cos, sin = torch.cos(ego_motion[:, None, None, 2:3]), torch.sin(ego_motion[:, None, None, 2:3])
    return _rotate_back(pts - d, cos, sin).reshape(b, m, w)


def continue_map(current: torch.Tensor, aligned: torch.Tensor, ego_motion: torch.Tensor,
                 bounds: tuple[float, float, float, float], edge_tol: float = 0.5, reach: float = 2.0) -> torch.Tensor:
    """Map GIA's second half: polylines cut by the patch edge continue straight into the view.

    ``current [B, M, Q, 2]``: polylines in the current frame, ``aligned``: the same in the
    next frame. An end on the current patch edge (``bounds`` = x_min, x_max, y_min, y_max, as
    the frame builder cuts the map) that is still inside the next patch is extended along its
    end segment to the next patch's edge, by at most ``reach`` times the ego's displacement
    (an ego standing still extends nothing); an end up to ``edge_tol`` inside the edge by a
    share falling linearly to zero, so the result is continuous in its inputs. The points
    then slide along the longer polyline in proportion to their arc length, so an element
    that does not grow is left exactly as it is. The map analogue of constant velocity: a
    lane line the patch cut ahead is expected to go on.
    """
    lo, hi = current.new_tensor(bounds[0::2]), current.new_tensor(bounds[1::2])  # (x_min, y_min), (x_max, y_max)
    ends_now = torch.stack([current[..., 0, :], current[..., -1, :]], -2)  # [B, M, 2, 2] first, last
    to_edge_now = torch.minimum((ends_now - lo).abs(), (hi - ends_now).abs()).min(-1).values  # [B, M, 2]
    share = (1.0 - to_edge_now / edge_tol).clamp(0.0, 1.0)
    ends = torch.stack([aligned[..., 0, :], aligned[..., -1, :]], -2)
    out = torch.stack([aligned[..., 0, :] - aligned[..., 1, :], aligned[..., -1, :] - aligned[..., -2, :]], -2)
    out = out / _length(out)[..., None]  # unit outward directions
    inside = ((ends >= lo) & (ends <= hi)).all(-1)
    flat = out.abs() < 1e-6
    step = torch.where(flat, torch.ones_like(out), out)
    to_edge = torch.where(flat, torch.full_like(out, 1e6), torch.where(out > 0, hi - ends, lo - ends) / step)
    cap = reach * torch.sqrt((ego_motion[:, 0:2] ** 2).sum(-1))[:, None, None]  # [B, 1, 1]
    length = share * torch.where(inside, torch.minimum(to_edge.min(-1).values.clamp_min(0.0), cap),
                                 torch.zeros_like(share))  # [B, M, 2]: first, last
    new_ends = ends + length[..., None] * out
    arc = arc_lengths(aligned)  # [B, M, Q]
    grown = arc[..., -1:] + length.sum(-1, keepdim=True)
    at = arc * (grown / arc[..., -1:])  # proportional positions on the longer polyline, from its new start
    return along(torch.cat([new_ends[..., 0:1, :], aligned, new_ends[..., 1:2, :]], -2), at)


def _length(v: torch.Tensor) -> torch.Tensor:
    """Lengths ``[...]`` of vectors ``[..., 2]``, at least 1e-6 (no division by zero)."""
    # (a clamp, not "+ eps": the ONNX exporter folds a tiny added constant away)
    return torch.sqrt((v * v).sum(-1).clamp_min(1e-12))


def _segments(vertices: torch.Tensor) -> torch.Tensor:
    """Segment lengths ``[..., V-1]`` of polylines ``[..., V, 2]``, at least 1e-6."""
    return _length(vertices[..., 1:, :] - vertices[..., :-1, :])


def arc_lengths(vertices: torch.Tensor) -> torch.Tensor:
    """Arc length ``[..., V]`` of each vertex of polylines ``[..., V, 2]`` from the first."""
    seg = _segments(vertices)
    return torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1)


def along(vertices: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
    """Points at arc lengths ``at [..., K]`` along polylines ``[..., V, 2]`` (clamped to their ends)."""
    seg = _segments(vertices)  # [..., V-1], never zero (float32 cumulative sums can make a difference of them zero)
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1)  # [..., V]
    idx = ((cum[..., None, :-1] <= at[..., :, None]).sum(-1) - 1).clamp(0, seg.shape[-1] - 1)  # segment of each
    frac = ((at - cum.gather(-1, idx)) / seg.gather(-1, idx)).clamp(0.0, 1.0)
    xy = idx[..., None].expand(*idx.shape, 2)
    p0, p1 = vertices.gather(-2, xy), vertices.gather(-2, xy + 1)
    return p0 + frac[..., None] * (p1 - p0)
