"""Host geometry (float64) against closed forms."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import synthetic_scene
from sparseworld.runtime.frames import FrameConfig, build_frame
from sparseworld.runtime.geometry import invert_pose, relative_pose, to_local, to_parent, transform_anchors, wrap_angle
from sparseworld.runtime.scenes import parse_scene


def test_box_moved_and_turned_with_the_ego_lands_where_the_hand_computation_puts_it():
    # Ego at (10, 5) facing +y, turning 45 deg over the 0.5 s keyframe interval while moving
    # (4, 4) m; an agent 10 m ahead facing +y at 3 m/s.
    ego = {"xy": (10.0, 5.0), "yaw": np.pi / 2, "v": (4.0, 4.0), "yaw_rate": np.pi / 4 / 0.5}
    agent = {"xy": (10.0, 15.0), "yaw": np.pi / 2, "v": (0.0, 3.0)}
    scene = parse_scene(synthetic_scene([agent], ego))
    now = build_frame(scene, 0, FrameConfig(ground_truth=False))
    a = now.agents.anchors[0]
    np.testing.assert_allclose(a[[0, 1]], [10.0, 0.0], atol=1e-5)  # straight ahead
    np.testing.assert_allclose(a[[6, 7]], [0.0, 1.0], atol=1e-6)  # same heading as the ego
    np.testing.assert_allclose(a[[8, 9]], [3.0, 0.0], atol=1e-6)  # moving forward in the ego frame
    later = build_frame(scene, 5, FrameConfig(ground_truth=False)).agents.anchors[0]
    # By hand: ego at (12, 7) heading 135 deg, agent at (10, 16.5) heading 90 deg:
    # d = (-2, 9.5); x = cos(135) * -2 + sin(135) * 9.5, y = -sin(135) * -2 + cos(135) * 9.5.
    c = np.sqrt(0.5)
    np.testing.assert_allclose(later[[0, 1]], [c * 2 + c * 9.5, c * 2 - c * 9.5], atol=1e-4)
    np.testing.assert_allclose(np.arctan2(later[6], later[7]), -np.pi / 4, atol=1e-5)
    np.testing.assert_allclose(later[[8, 9]], [3 * c, -3 * c], atol=1e-5)


def test_transform_anchors_matches_the_frames_it_connects():
    ego = {"xy": (0.0, 0.0), "yaw": 0.3, "v": (6.0, 2.0), "yaw_rate": 0.4}
    agents = [{"xy": (8.0, -3.0), "yaw": 1.0, "v": (1.0, 2.0)}, {"xy": (-5.0, 4.0), "yaw": -2.0, "v": (0.0, 0.0)}]
    scene = parse_scene(synthetic_scene(agents, ego))
    f0 = build_frame(scene, 0, FrameConfig(ground_truth=False))
    f1 = build_frame(scene, 5, FrameConfig(ground_truth=False))
    rel = relative_pose(f0.ego.pose, f1.ego.pose)  # frame 1 in frame 0
    # anchors of frame 1 carried into frame 0 equal frame 0's view of the same instants
    carried = transform_anchors(f1.agents.anchors[f1.agents.mask], rel)
    order = np.argsort(f1.agents.track_id[f1.agents.mask])
    world = scene.position[1:, 5, :2]
    np.testing.assert_allclose(carried[order][:, :2], to_local(world, f0.ego.pose), atol=1e-4)
    back = transform_anchors(carried, invert_pose(rel))
    np.testing.assert_allclose(back, f1.agents.anchors[f1.agents.mask], atol=1e-5)


def test_to_local_and_to_parent_are_inverse():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 2)) * 100
    pose = np.array([12.0, -7.0, 2.5])
    np.testing.assert_allclose(to_parent(to_local(pts, pose), pose), pts, atol=1e-9)
    np.testing.assert_allclose(to_local([[12.0 + np.cos(2.5), -7.0 + np.sin(2.5)]], pose), [[1.0, 0.0]], atol=1e-12)


def test_transforms_write_into_a_given_buffer_as_they_would_return():
    rng = np.random.default_rng(1)
    anchors, pts = rng.normal(size=(2, 7, 11)), rng.normal(size=(3, 5, 2)) * 10
    pose = np.array([3.0, -2.0, 0.7])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    buf = np.full_like(anchors[0], np.nan)
    got = transform_anchors(anchors[0], pose, out=buf)
    assert got is buf
    np.testing.assert_array_equal(got, transform_anchors(anchors[0], pose))
    x, y = anchors[0, :, 0], anchors[0, :, 1]  # closed form of the centre
    np.testing.assert_allclose(got[:, :2], np.stack([c * x - s * y + 3.0, s * x + c * y - 2.0], -1), atol=1e-12)
    np.testing.assert_array_equal(got[:, [2, 3, 4, 5, 10]], anchors[0][:, [2, 3, 4, 5, 10]])
    out = np.full_like(pts, np.nan)
    assert to_parent(pts, pose, out=out) is out
    np.testing.assert_allclose(out, to_parent(pts, pose), atol=1e-12)


@pytest.mark.parametrize("a", [0.0, np.pi, -np.pi, 3 * np.pi, -7.5, 100.0])
def test_wrap_angle(a):
    w = wrap_angle(a)
    assert -np.pi <= w < np.pi
    assert np.cos(w) == pytest.approx(np.cos(a)) and np.sin(w) == pytest.approx(np.sin(a))


def test_headings_hold_across_short_steps_and_missing_waypoints():
    from sparseworld.runtime.safety import trajectory_headings

    # from (0, 0): east, east, a missing waypoint (its far-off position must not count), east
    # again from the missing one (no step: kept), then north
    traj = np.array([[[1.0, 0.0], [2.0, 0.0], [50.0, 50.0], [2.0, 1.0], [2.0, 2.0]]])
    valid = np.array([[True, True, False, True, True]])
    got = trajectory_headings(traj, np.zeros((1, 2)), np.array([0.3]), valid=valid)
    np.testing.assert_allclose(got, [[0.0, 0.0, 0.0, 0.0, np.pi / 2]], atol=1e-12)
    # every step shorter than min_step: the start heading throughout
    np.testing.assert_allclose(trajectory_headings(traj, np.zeros((1, 2)), np.array([0.3]), 1.5, valid),
                               np.full((1, 5), 0.3))
    # without the mask the missing waypoint's position turns the heading
    assert not np.allclose(trajectory_headings(traj, np.zeros((1, 2)), np.array([0.3]))[0, 2:4], 0.0)
