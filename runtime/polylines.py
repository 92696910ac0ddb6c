"""Vectorised polyline clipping to an axis-aligned BEV rectangle, arc-length resampling, and
point-to-polyline distances.

Polylines travel as one concatenated point array plus offsets (``points[off[i]:off[i+1]]``
is polyline ``i``), so that a whole map is clipped and resampled without Python loops.
"""
from __future__ import annotations

import numpy as np


def clip_polylines(points: np.ndarray, offsets: np.ndarray, bounds: tuple[float, float, float, float]):
    """Clip polylines to ``bounds = (x_min, x_max, y_min, y_max)`` (Liang-Barsky per segment).

    A polyline that leaves and re-enters the rectangle becomes several pieces.
    Returns ``(seg_start [K, 2], seg_end [K, 2], piece [K], source [P])``: the clipped
    segments in order, the piece index of each segment, and for each piece the index of
    the polyline it came from.
    """
    n_lines = len(offsets) - 1
    line_of_point = np.repeat(np.arange(n_lines), np.diff(offsets))
    same_line = line_of_point[1:] == line_of_point[:-1]  # segment i joins point i and i+1
    a, b = points[:-1][same_line], points[1:][same_line]
    seg_line = line_of_point[:-1][same_line]
    d = b - a
    x_min, x_max, y_min, y_max = bounds
    # Liang-Barsky: p * t <= q for the four edges.
    p = np.stack([-d[:, 0], d[:, 0], -d[:, 1], d[:, 1]], axis=1)
    q = np.stack([a[:, 0] - x_min, x_max - a[:, 0], a[:, 1] - y_min, y_max - a[:, 1]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = q / p
    parallel = p == 0
    outside = (parallel & (q < 0)).any(axis=1)
    t0 = np.where(~parallel & (p < 0), r, 0.0).max(axis=1)
    t1 = np.where(~parallel & (p > 0), r, 1.0).min(axis=1)
    t0, t1 = np.maximum(t0, 0.0), np.minimum(t1, 1.0)
    keep = ~outside & (t1 > t0)
    start = a + t0[:, None] * d
    end = a + t1[:, None] * d
    # A new piece starts where the previous kept segment is not its clipped-free predecessor.
    idx = np.flatnonzero(keep)
    cont = np.zeros(len(idx), dtype=bool)
    if len(idx) > 1:
        prev, cur = idx[:-1], idx[1:]
        cont[1:] = (cur == prev + 1) & (seg_line[cur] == seg_line[prev]) & (t1[prev] >= 1.0) & (t0[cur] <= 0.0)
    piece = np.cumsum(~cont) - 1
    source = seg_line[idx][~cont]
    return start[idx], end[idx], piece, source


def resample_pieces(seg_start: np.ndarray, seg_end: np.ndarray, piece: np.ndarray, num_points: int):
    """Resample each piece (a run of segments) to ``num_points`` points equally spaced by arc length.

    Returns ``(points [P, num_points, 2], length [P])``.
    """
    n_pieces = int(piece[-1]) + 1 if len(piece) else 0
    if n_pieces == 0:
        return np.zeros((0, num_points, 2)), np.zeros(0)
    seg_len = np.linalg.norm(seg_end - seg_start, axis=1)
    cum_end = np.cumsum(seg_len)  # global arc length at each segment's end
    first = np.searchsorted(piece, np.arange(n_pieces))  # first segment of each piece
    cum_start = cum_end[first] - seg_len[first]
    length = np.bincount(piece, weights=seg_len, minlength=n_pieces)
    s = cum_start[:, None] + np.linspace(0.0, 1.0, num_points)[None, :] * length[:, None]  # [P, n]
    seg = np.searchsorted(cum_end, s, side="left")
    last = np.append(first[1:], len(piece)) - 1
    seg = np.clip(seg, first[:, None], last[:, None])  # stay inside the piece (rounding at the ends)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (s - (cum_end[seg] - seg_len[seg])) / seg_len[seg]
    u = np.clip(np.nan_to_num(u), 0.0, 1.0)[..., None]
    pts = seg_start[seg] + u * (seg_end[seg] - seg_start[seg])
    return pts, length


def point_to_polyline(points: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """Distances ``[K, n]`` from the points ``[K, n, 2]`` to the polylines ``[K, q, 2]`` (pairwise per K)."""
    a, b = lines[:, None, :-1], lines[:, None, 1:]  # [K, 1, q-1, 2]
    ab = b - a
    p = points[:, :, None, :]  # [K, n, 1, 2]
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0.0, 1.0)  # [K, n, q-1]
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1).min(-1)
