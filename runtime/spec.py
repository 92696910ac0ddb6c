"""Constants of the sparse scene representation, declared once.

Axis convention of the ego frame: origin at the ego's reference point (the rear axle for
nuScenes, the box centre elsewhere), x forward along the ego heading, y to the left,
z up; headings counter-clockwise from +x, in radians.
"""
from __future__ import annotations

# Keyframe rate of the paper (SparseDrive / nuScenes keyframes): 2 Hz.
KEYFRAME_DT = 0.5

# Fixed capacities of the sparse scene (SparseDrive: 900 agent anchors, 100 map anchors).
NUM_AGENT_SLOTS = 900
NUM_MAP_SLOTS = 100
MAP_POINTS = 20  # points per map polyline -> 40-d map anchors

# SparseDrive's 11-d agent anchor layout.
AGENT_ANCHOR_FIELDS = ("x", "y", "z", "log_l", "log_w", "log_h", "sin_yaw", "cos_yaw", "vx", "vy", "vz")
AGENT_ANCHOR_DIM = len(AGENT_ANCHOR_FIELDS)


def _fields(*names: str) -> slice:
    """The slice of the consecutive agent-anchor fields ``names``."""
    i = AGENT_ANCHOR_FIELDS.index(names[0])
    if AGENT_ANCHOR_FIELDS[i:i + len(names)] != names:
        raise ValueError(f"agent anchor fields {names} are not consecutive in {AGENT_ANCHOR_FIELDS}")
    return slice(i, i + len(names))


ANCHOR_XY = _fields("x", "y")
ANCHOR_XYZ = _fields("x", "y", "z")
ANCHOR_LOG_SIZE = _fields("log_l", "log_w", "log_h")
ANCHOR_SIN_COS = _fields("sin_yaw", "cos_yaw")
ANCHOR_SIN, ANCHOR_COS = AGENT_ANCHOR_FIELDS.index("sin_yaw"), AGENT_ANCHOR_FIELDS.index("cos_yaw")
ANCHOR_VXY = _fields("vx", "vy")
ANCHOR_VEL = _fields("vx", "vy", "vz")

# Agent classes (ScenarioNet track types, in this order).
AGENT_CLASSES = ("VEHICLE", "PEDESTRIAN", "CYCLIST", "TRAFFIC_CONE", "TRAFFIC_BARRIER", "OTHER")

# Map classes in MapTR / SparseDrive order.
MAP_CLASSES = ("divider", "ped_crossing", "boundary")

# Horizons of the ground truth and the models.
MOTION_STEPS = 12  # agent motion: 12 x 0.5 s = 6 s
PLAN_STEPS = 6  # ego plan: 6 x 0.5 s = 3 s
FORECAST_STEPS = 4  # future instance frames: 0.5 .. 2.0 s

# Driving commands, in VAD's one-hot order.
COMMANDS = ("right", "left", "straight")
# A command turns when the ego's lateral offset at the end of its future reaches this (VAD).
COMMAND_LATERAL_THRESHOLD = 2.0

# The nuScenes ego pose is the rear axle; the box centre lies this far ahead of it
# (Renault Zoe: length 4.084 m, rear overhang about 0.65 m -> 4.084 / 2 - 0.65).
NUSCENES_REAR_AXLE_TO_CENTER = 1.39
