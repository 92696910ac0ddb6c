"""Run SUMO (libsumo) and record every vehicle and person from the ego's departure on."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import libsumo
import numpy as np
import sumo

from .demand import EGO_ID, EgoRoute

STEP = 0.1  # seconds per simulation step
_STATE = (libsumo.VAR_POSITION, libsumo.VAR_ANGLE, libsumo.VAR_SPEED)


@dataclass
class Track:
    """One agent: static size and class, and its (x, y, angle, speed) per recorded step."""

    vclass: str
    size: tuple[float, float, float]  # length, width, height
    steps: list[int] = field(default_factory=list)
    states: list[tuple[float, float, float, float]] = field(default_factory=list)


@dataclass
class Recording:
    tracks: dict[str, Track]
    ego_enter: int | None  # first step the ego is inside the maneuver junction
    ego_exit: int | None  # first step on the exit edge after that

    def window(self, length: int, warmup: int) -> int | None:
        """First step of a `length`-step window where the ego exists throughout and drives through the
        junction (centred on it where possible), at least `warmup` steps after the ego's insertion."""
        if self.ego_exit is None:
            return None
        steps = np.asarray(self.tracks[EGO_ID].steps)
        lo, hi = int(steps[0]) + warmup, int(steps[-1]) - length + 1
        start = int(np.clip((self.ego_enter + self.ego_exit - length) // 2, lo, hi))
        inside = (steps >= start) & (steps < start + length)
        ok = lo <= hi and start <= self.ego_enter and self.ego_exit < start + length and inside.sum() == length
        return start if ok else None


def _options(net_file: Path, route_file: Path, seed: int) -> list[str]:
    return [os.path.join(sumo.SUMO_HOME, "bin", "sumo"), "--net-file", str(net_file), "--route-files", str(route_file),
            "--seed", str(seed), "--step-length", str(STEP), "--lanechange.duration", "2",
            "--collision.action", "warn", "--ignore-route-errors", "--max-depart-delay", "20",
            "--no-step-log", "--no-warnings", "--duration-log.disable"]


def _subscribe(domain, agent_id: str, extra: tuple[int, ...], vclass: str) -> Track:
    """Subscribe an agent (libsumo.vehicle or libsumo.person) to its per-step state; read its size once."""
    domain.subscribe(agent_id, _STATE + extra)
    return Track(vclass, (domain.getLength(agent_id), domain.getWidth(agent_id), domain.getHeight(agent_id)))


def simulate(net_file: Path, route_file: Path, seed: int, ego: EgoRoute, length: int, warmup: int,
             max_steps: int) -> Recording:
    """Step until the ego has passed its junction and `length` more steps are recorded (or it arrived)."""
    tracks: dict[str, Track] = {}
    enter = exit_ = None
    junction = f":{ego.junction}_"
    libsumo.start(_options(net_file, route_file, seed))
    try:
        for step in range(1, max_steps + 1):
            libsumo.simulationStep()
            if EGO_ID in tracks:
                vehicles = libsumo.vehicle.getAllSubscriptionResults()
                if EGO_ID not in vehicles:
                    break  # the ego arrived
                for agents in (vehicles, libsumo.person.getAllSubscriptionResults()):
                    for aid, res in agents.items():
                        (x, y), angle, speed = (res[k] for k in _STATE)
                        tracks[aid].steps.append(step)
                        tracks[aid].states.append((x, y, angle, speed))
                road = vehicles[EGO_ID][libsumo.VAR_ROAD_ID]
                if enter is None and road.startswith(junction):
                    enter = step
                elif enter is not None and exit_ is None and road == ego.exit:
                    exit_ = step
                if exit_ is not None and step >= max(exit_, tracks[EGO_ID].steps[0] + warmup) + length:
                    break
            # subscribed after this step's results: agents are recorded from the step after their departure,
            # when SUMO reports their speed (persons depart standing)
            for vid in libsumo.simulation.getDepartedIDList():
                extra = (libsumo.VAR_ROAD_ID,) if vid == EGO_ID else ()
                tracks[vid] = _subscribe(libsumo.vehicle, vid, extra, libsumo.vehicle.getVehicleClass(vid))
            for pid in libsumo.simulation.getDepartedPersonIDList():
                tracks[pid] = _subscribe(libsumo.person, pid, (), "pedestrian")
    finally:
        libsumo.close()
    return Recording({k: t for k, t in tracks.items() if t.steps}, enter, exit_)
