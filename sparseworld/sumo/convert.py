"""Convert a SUMO network and a recording into a ScenarioNet scene dict."""

from __future__ import annotations

import numpy as np

from .network import Lane, Net
from .simulate import STEP, Recording

TRACK_TYPES = {"pedestrian": "PEDESTRIAN", "bicycle": "CYCLIST"}  # every other vClass is a VEHICLE


def offset(shape: np.ndarray, distance: float) -> np.ndarray:
    """Shift a polyline [N, 2] sideways by `distance` metres (> 0: to its left), mitred at the vertices."""
    seg = np.diff(shape, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    normal = np.stack([-seg[:, 1], seg[:, 0]], axis=1)  # left normal of each segment
    before, after = np.vstack([normal[:1], normal]), np.vstack([normal, normal[-1:]])
    mitre = before + after
    mitre /= np.maximum((mitre * after).sum(axis=1, keepdims=True), 0.3)  # unit offset to both segments
    return shape + distance * mitre


def _xyz(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.zeros(len(xy))]).astype(np.float64)


def _line(kind: str, xy: np.ndarray) -> dict:
    return {"type": kind, "polyline": _xyz(xy)}


def _left_boundary(lane: Lane) -> np.ndarray:
    return offset(lane.shape, lane.width / 2)


def map_features(net: Net) -> dict[str, dict]:
    """Lane centre lines (with entry/exit lanes), lane dividers, centre lines, road edges and crosswalks."""
    lanes = {ln.id: ln for e in net.edges.values() if e.function in ("normal", "internal") for ln in e.road_lanes}
    entry: dict[str, list[str]] = {k: [] for k in lanes}
    exit_: dict[str, list[str]] = {k: [] for k in lanes}
    for c in net.connections:
        if c.from_lane in lanes and c.next_lane in lanes and c.next_lane not in exit_[c.from_lane]:
            exit_[c.from_lane].append(c.next_lane)
            entry[c.next_lane].append(c.from_lane)
    features = {k: {"type": "LANE_SURFACE_STREET", "polyline": _xyz(ln.shape), "entry_lanes": entry[k],
                    "exit_lanes": exit_[k]} for k, ln in lanes.items()}
    opposite = {(e.from_node, e.to_node): e.id for e in net.normal_edges()}
    for edge in net.normal_edges():
        road = edge.road_lanes
        if not road:
            continue
        features[f"{edge.id}_edge_right"] = _line("ROAD_EDGE_BOUNDARY", offset(road[0].shape, -road[0].width / 2))
        for lane in road[:-1]:
            features[f"{lane.id}_divider"] = _line("ROAD_LINE_BROKEN_SINGLE_WHITE", _left_boundary(lane))
        back = opposite.get((edge.to_node, edge.from_node))
        if back is None:
            features[f"{edge.id}_edge_left"] = _line("ROAD_EDGE_BOUNDARY", _left_boundary(road[-1]))
        elif edge.id < back:  # the centre line the two directions share, once
            features[f"{edge.id}_centre"] = _line("ROAD_LINE_SOLID_SINGLE_YELLOW", _left_boundary(road[-1]))
    for edge in net.edges.values():
        if edge.function == "crossing":
            lane = edge.lanes[0]
            outline = np.vstack([_left_boundary(lane), offset(lane.shape, -lane.width / 2)[::-1]])
            features[edge.id] = {"type": "CROSSWALK", "polygon": _xyz(outline),
                                 "polyline": _xyz(np.vstack([outline, outline[:1]]))}
    return features


def tracks(recording: Recording, start: int, length: int) -> dict[str, dict]:
    """ScenarioNet tracks of the agents seen in steps [start, start + length): box centres, zeros where invalid."""
    out = {}
    for aid, tr in recording.tracks.items():
        steps = np.asarray(tr.steps) - start
        keep = (steps >= 0) & (steps < length)
        if not keep.any():
            continue
        idx = steps[keep]
        x, y, angle, speed = np.asarray(tr.states, dtype=np.float64)[keep].T
        heading = np.mod(np.radians(90.0 - angle) + np.pi, 2 * np.pi) - np.pi
        direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        centre = np.stack([x, y], axis=1) - tr.size[0] / 2 * direction  # SUMO gives the front bumper
        state = {"position": np.zeros((length, 3)), "heading": np.zeros(length, np.float32),
                 "velocity": np.zeros((length, 2), np.float32), "valid": np.zeros(length, np.float32)}
        state["position"][idx, :2] = centre
        state["heading"][idx] = heading
        state["velocity"][idx] = speed[:, None] * direction
        state["valid"][idx] = 1.0
        for name, value in zip(("length", "width", "height"), tr.size):
            state[name] = np.zeros((length, 1), np.float32)
            state[name][idx] = value
        kind = TRACK_TYPES.get(tr.vclass, "VEHICLE")
        out[aid] = {"type": kind, "state": state,
                    "metadata": {"type": kind, "object_id": aid, "original_id": aid, "track_length": length,
                                 "original_type": tr.vclass, "dataset": "sumo"}}
    return out


def timestamps(length: int) -> np.ndarray:
    return np.arange(length, dtype=np.float64) * STEP
