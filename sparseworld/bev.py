"""Bird's-eye-view pictures of frames (matplotlib; install ``sparseworld[viz]``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from sparseworld.runtime.frames import Frame
from sparseworld.runtime.spec import AGENT_CLASSES, MAP_CLASSES

_MAP_COLOURS = {"divider": "tab:orange", "ped_crossing": "tab:blue", "boundary": "tab:red"}
_AGENT_COLOURS = {"VEHICLE": "navy", "PEDESTRIAN": "tab:green", "CYCLIST": "tab:purple",
                  "TRAFFIC_CONE": "tab:orange", "TRAFFIC_BARRIER": "tab:brown", "OTHER": "tab:gray"}


def pyplot():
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


def _draw_scene(ax, frame: Frame) -> None:
    """Map elements, agent boxes (fainter with lower score) and the ego box of a frame."""
    m = frame.map
    for pts, c in zip(m.points[m.mask], m.cls[m.mask]):
        ax.plot(pts[:, 0], pts[:, 1], color=_MAP_COLOURS[MAP_CLASSES[c]], lw=1.5)
    a = frame.agents
    for anc, c, sc in zip(a.anchors[a.mask], a.cls[a.mask], a.score[a.mask]):
        length, width = np.exp(anc[3:5])
        _box(ax, anc[0], anc[1], np.arctan2(anc[6], anc[7]), length, width,
             color=_AGENT_COLOURS[AGENT_CLASSES[c]], lw=1.0, alpha=float(np.clip(sc, 0.3, 1.0)))
    e = frame.ego
    _box(ax, e.center_offset, 0.0, 0.0, e.size[0], e.size[1], color="black", lw=2.0)


def _finish(fig, ax, path: str | Path, limits, title: str, dpi: int) -> Path:
    ax.set_aspect("equal")
    ax.set_xlim(*limits[:2])
    ax.set_ylim(*limits[2:])
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def draw_frame(frame: Frame, path: str | Path, title: str | None = None) -> Path:
    """Draw a frame (ego frame, x forward up the page is right): map, agents, ego and its future."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    _draw_scene(ax, frame)
    if frame.gt is not None and frame.gt.ego_future_mask.any():
        fut = frame.gt.ego_future[frame.gt.ego_future_mask]
        ax.plot(fut[:, 0], fut[:, 1], "k.--", lw=1.0, label="ego future (3 s)")
    for name, colour in _MAP_COLOURS.items():
        ax.plot([], [], color=colour, label=name)
    return _finish(fig, ax, path, (-50, 50, -50, 50), title or f"{frame.scene_id} t={frame.timestamp:.1f} s: "
                   f"{frame.agents.count} agents, {frame.map.count} map elements", dpi=90)

_CANDIDATE_COLOURS = {"base": "tab:gray", "future": "tab:cyan", "refined": "tab:olive"}


def draw_step(frame: Frame, result, path: str | Path) -> Path:
    """Draw one runtime step: agents and map now, forecasts fading with time, refined motion
    (best mode bold), the three ego candidates with collisions marked, the selected plan."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    f = result.forecast_agents.mask.shape[0]
    for h in range(f):
        alpha = 0.5 * (1 - h / f) + 0.1
        fm = result.forecast_map
        for pts in fm.points[h][fm.mask[h]]:
            ax.plot(pts[:, 0], pts[:, 1], color="0.6", lw=0.8, alpha=alpha)
        fa = result.forecast_agents
        for anc in fa.anchors[h][fa.mask[h]]:
            length, width = np.exp(anc[3:5])
            _box(ax, anc[0], anc[1], np.arctan2(anc[6], anc[7]), length, width, color="tab:purple", lw=0.6, alpha=alpha)
    _draw_scene(ax, frame)
    a, motion = frame.agents, result.motion_refined
    for i in np.flatnonzero(a.mask & (a.score >= 0.3)):
        best = int(motion.scores[i].argmax())
        for k, traj in enumerate(motion.trajs[i]):
            ax.plot(traj[:, 0], traj[:, 1], color="tab:pink", lw=1.2 if k == best else 0.3,
                    alpha=0.9 if k == best else 0.3)
    sel = result.selection
    for name, cand in sel.candidates.items():
        traj = cand.trajectory
        ax.plot(traj[:, 0], traj[:, 1], ".-", color=_CANDIDATE_COLOURS[name], lw=1.2,
                label=f"{name}: SCL {cand.scl:.2f}{' collides' if cand.collides else ''}")
        hit = traj[cand.collision_steps]
        ax.plot(hit[:, 0], hit[:, 1], "x", color="red", ms=9, mew=2)
    ax.plot(sel.adjusted[:, 0], sel.adjusted[:, 1], "o-", color="black", lw=2.0, ms=3,
            label=f"selected: {sel.selected} + adjustment")
    return _finish(fig, ax, path, (-30, 50, -40, 40), f"{frame.scene_id} t={frame.timestamp:.1f} s: {a.count} agents, "
                   f"forecasts to {f * 0.5:.1f} s (fading), motion of the refiner", dpi=80)


def write_gif(pngs: list[Path], path: str | Path, ms_per_frame: int = 400) -> Path:
    """An animated GIF of PNG pictures (Pillow, which matplotlib brings)."""
    from PIL import Image

    frames = [Image.open(p).convert("P", palette=Image.ADAPTIVE) for p in pngs]
    path = Path(path)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=ms_per_frame, loop=0)
    return path
