"""Bird's-eye-view pictures of frames (matplotlib; install ``sparseworld[viz]``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from sparseworld.runtime.frames import Frame
from sparseworld.runtime.spec import AGENT_CLASSES, MAP_CLASSES

_MAP_COLOURS = {"divider": "tab:orange", "ped_crossing": "tab:blue", "boundary": "tab:red"}
_AGENT_COLOURS = {"VEHICLE": "navy", "PEDESTRIAN": "tab:green", "CYCLIST": "tab:purple",
                  "TRAFFIC_CONE": "tab:orange", "TRAFFIC_BARRIER": "tab:brown", "OTHER": "tab:gray"}


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError("pictures need matplotlib: pip install 'sparseworld[viz]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _box(ax, x, y, yaw, length, width, **style):
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * [length / 2, width / 2]
    pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.plot(pts[:, 0], pts[:, 1], **style)
    ax.plot([x, x + c * length / 2], [y, y + s * length / 2], **style)  # heading tick


def draw_frame(frame: Frame, path: str | Path, title: str | None = None) -> Path:
    """Draw a frame (ego frame, x forward up the page is right): map, agents, ego and its future."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    m = frame.map
    for pts, c in zip(m.points[m.mask], m.cls[m.mask]):
        ax.plot(pts[:, 0], pts[:, 1], color=_MAP_COLOURS[MAP_CLASSES[c]], lw=1.5)
    a = frame.agents
    for anc, c, sc in zip(a.anchors[a.mask], a.cls[a.mask], a.score[a.mask]):
        l, w = np.exp(anc[3:5])
        _box(ax, anc[0], anc[1], np.arctan2(anc[6], anc[7]), l, w,
             color=_AGENT_COLOURS[AGENT_CLASSES[c]], lw=1.0, alpha=float(np.clip(sc, 0.3, 1.0)))
    e = frame.ego
    _box(ax, e.center_offset, 0.0, 0.0, e.size[0], e.size[1], color="black", lw=2.0)
    if frame.gt is not None and frame.gt.ego_future_mask.any():
        fut = frame.gt.ego_future[frame.gt.ego_future_mask]
        ax.plot(fut[:, 0], fut[:, 1], "k.--", lw=1.0, label="ego future (3 s)")
    for name, colour in _MAP_COLOURS.items():
        ax.plot([], [], color=colour, label=name)
    ax.set_aspect("equal")
    ax.set_xlim(-50, 50)
    ax.set_ylim(-50, 50)
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or f"{frame.scene_id} t={frame.timestamp:.1f} s: {a.count} agents, {m.count} map elements")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
