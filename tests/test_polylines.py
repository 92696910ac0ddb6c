"""Polyline clipping to the BEV range and arc-length resampling."""
from __future__ import annotations

import numpy as np

from conftest import distance_to_polyline

from sparseworld.runtime.polylines import clip_polylines, resample_pieces


def test_resampled_polyline_stays_on_the_original_line():
    rng = np.random.default_rng(1)
    line = np.cumsum(rng.normal(size=(15, 2)) * 3, axis=0)
    start, end, piece, _ = clip_polylines(line, np.array([0, 15]), (-1e6, 1e6, -1e6, 1e6))
    pts, length = resample_pieces(start, end, piece, 20)
    assert pts.shape == (1, 20, 2)
    assert distance_to_polyline(pts[0], line).max() < 1e-9
    np.testing.assert_allclose(pts[0, [0, -1]], line[[0, -1]], atol=1e-9)
    assert length[0] == np.linalg.norm(np.diff(line, axis=0), axis=1).sum()
    # equally spaced along the arc: every step covers length / 19 of the line
    arc = np.array([_arc_position(p, line) for p in pts[0]])
    np.testing.assert_allclose(np.diff(arc), length[0] / 19, atol=1e-9)


def _arc_position(p, line):
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    for i, (a, b) in enumerate(zip(line[:-1], line[1:])):
        t = np.dot(p - a, b - a) / np.dot(b - a, b - a)
        if -1e-9 <= t <= 1 + 1e-9 and np.linalg.norm(a + t * (b - a) - p) < 1e-9:
            return seg[:i].sum() + t * seg[i]
    raise AssertionError("point not on line")


def test_clipping_cuts_at_the_boundary_and_splits_re_entering_lines():
    bounds = (-30.0, 30.0, -15.0, 15.0)
    straight = np.array([[-40.0, 0.0], [40.0, 0.0]])
    u_turn = np.array([[0.0, 10.0], [50.0, 10.0], [50.0, -10.0], [0.0, -10.0]])  # leaves and re-enters
    outside = np.array([[-40.0, 20.0], [40.0, 20.0]])
    pts = np.concatenate([straight, u_turn, outside])
    start, end, piece, source = clip_polylines(pts, np.array([0, 2, 6, 8]), bounds)
    res, length = resample_pieces(start, end, piece, 20)
    assert source.tolist() == [0, 1, 1]  # the U becomes two pieces, the outside line none
    np.testing.assert_allclose(res[0, [0, -1]], [[-30, 0], [30, 0]])
    np.testing.assert_allclose(res[1, [0, -1]], [[0, 10], [30, 10]])
    np.testing.assert_allclose(res[2, [0, -1]], [[30, -10], [0, -10]])
    np.testing.assert_allclose(length, [60, 30, 30])
