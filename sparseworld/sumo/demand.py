"""Traffic demand: the ego route through one intersection, background vehicles, cyclists and pedestrians."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import count
from pathlib import Path

import numpy as np

from .network import Edge, Net

MANEUVERS = ("left", "right", "straight")
# turn angle (degrees, counter-clockwise) from the approach's end to the exit's start, per maneuver
_ANGLES = {"left": (60.0, 150.0), "right": (-150.0, -60.0), "straight": (-15.0, 15.0)}
EGO_ID = "ego"

# (id, vClass, length, width, height, extra attributes). jmCrossingGap: vehicles cross a crosswalk when
# pedestrians walking towards them are 4 m away (SUMO's 10 m default stalls turns for long at busy crossings).
VTYPES = (
    ("ego", "passenger", 4.6, 1.9, 1.5, 'speedDev="0" jmCrossingGap="4"'),
    ("car", "passenger", 4.5, 1.8, 1.5, 'speedDev="0.1" jmCrossingGap="4"'),
    ("van", "delivery", 6.0, 2.1, 2.4, 'speedDev="0.1" jmCrossingGap="4"'),
    ("bike", "bicycle", 1.7, 0.65, 1.7, 'speedDev="0.15" jmCrossingGap="4"'),
)
PED_TYPE = ("ped", "pedestrian", 0.4, 0.6, 1.75, 'speedDev="0.15"')
_VEHICLE_MIX = (("car", 0.8), ("van", 0.07), ("bike", 0.13))
# lingering pedestrians (``write_demand(lingering=...)``): they stand still this long (s) where they
# appear, then stroll to their destination at this share of the walking speed: the standing and
# slow pedestrians of real streets that SUMO's walkers (waiting to cross or at walking speed) lack
LINGER_SPEED_FACTOR = (0.15, 0.6)
LINGER_STOP_S = (10.0, 60.0)


@dataclass(frozen=True)
class EgoRoute:
    edges: tuple[str, ...]
    junction: str  # the intersection the maneuver happens at
    approach: str  # edge into the junction
    exit: str  # edge out of it


def _heading(shape: np.ndarray) -> float:
    dx, dy = shape[-1] - shape[0]
    return float(np.degrees(np.arctan2(dy, dx)))


def _turns(net: Net) -> dict[tuple[str, str], float]:
    """(from edge, to edge) -> turn angle in degrees (> 0: left), for the edges vehicles drive on."""
    road = {e.id for e in net.normal_edges() if e.road_lanes}
    turns: dict[tuple[str, str], float] = {}
    for c in net.connections:
        if c.from_edge in road and c.to_edge in road and (c.from_edge, c.to_edge) not in turns:
            a, b = net.edges[c.from_edge].road_lanes[0].shape, net.edges[c.to_edge].road_lanes[0].shape
            turns[c.from_edge, c.to_edge] = (_heading(b[:2]) - _heading(a[-2:]) + 180.0) % 360.0 - 180.0
    return turns


def _dead_ends(net: Net) -> set[str]:
    return {j for j, nb in net.neighbours().items() if len(nb) <= 1}


def choose_ego_route(net: Net, maneuver: str, rng: np.random.Generator) -> EgoRoute:
    """Pick a turn of the wanted kind, preferring signalised junctions and exits into the network (a
    longer drive after the turn); the route goes on straight around it.

    Maneuvers are told apart by the turn angle, not SUMO's turn direction: on a spider net SUMO calls a
    36 degree bend 'straight'."""
    turns, dead = _turns(net), _dead_ends(net)
    lo, hi = _ANGLES[maneuver]
    options = [(a, b) for (a, b), deg in turns.items() if lo <= deg <= hi and net.edges[a].to_node not in dead]
    if not options:
        raise RuntimeError(f"network has no '{maneuver}' turn")

    def rank(turn: tuple[str, str]) -> tuple[bool, bool]:
        a, b = net.edges[turn[0]], net.edges[turn[1]]
        return net.junction_types[a.to_node] != "traffic_light", b.to_node in dead

    best = min(map(rank, options))
    options = [turn for turn in options if rank(turn) == best]
    approach, exit_ = options[int(rng.integers(len(options)))]

    lo, hi = _ANGLES["straight"]
    before = [a for (a, b), deg in turns.items() if b == approach and lo <= deg <= hi]
    edges = before[:1] + [approach, exit_]
    for _ in range(2):  # go on straight for up to two more blocks
        nxt = [b for (a, b), deg in turns.items() if a == edges[-1] and lo <= deg <= hi]
        if not nxt:
            break
        edges.append(nxt[0])
    return EgoRoute(tuple(edges), net.edges[approach].to_node, approach, exit_)


def _poisson_times(rng: np.random.Generator, rate: float, t0: float, t1: float) -> np.ndarray:
    return np.sort(rng.uniform(t0, t1, rng.poisson(rate * (t1 - t0))))


def write_demand(net: Net, ego: EgoRoute, rng: np.random.Generator, path: Path, ego_depart: float,
                 t_end: float, lingering: float = 0.0, linger_rng: np.random.Generator | None = None) -> dict:
    """Write a SUMO route file; returns the demand parameters (densities, counts) for the metadata.

    ``lingering``: the share of the background pedestrians (not those sent across the ego's
    junction) that stand still where they appear (``LINGER_STOP_S``; a random start at 10-90%
    of the edge), then stroll (``LINGER_SPEED_FACTOR`` times the walking speed), drawn from
    ``linger_rng`` so that without them (0, the default) the file is the same as before.
    """
    if lingering and linger_rng is None:
        raise ValueError("lingering pedestrians need linger_rng")
    dead = _dead_ends(net)
    road = [e for e in net.normal_edges() if e.road_lanes]
    walk = [e for e in net.normal_edges() if len(e.road_lanes) < len(e.lanes)]
    sources = [e for e in road if e.from_node in dead] or road
    sinks = [e for e in road if e.to_node in dead] or road
    veh_density = float(rng.uniform(5.0, 20.0))  # vehicles per km of lane at the start
    ped_density = float(rng.uniform(10.0, 30.0))  # pedestrians per km of sidewalk at the start
    lane_km = sum(e.length * len(e.road_lanes) for e in road) / 1000.0
    walk_km = sum(e.length for e in walk) / 1000.0
    mix_ids, mix_p = zip(*_VEHICLE_MIX)
    entries: list[tuple[float, str]] = []  # (depart, xml), sorted by depart before writing
    vehicle_ids, person_ids = count(), count()
    linger_ids = count()

    def trip(t: float, frm: Edge, pos: str) -> None:
        to = sinks[int(rng.integers(len(sinks)))]
        if to.id == frm.id or to.to_node == frm.from_node:
            return
        vtype = mix_ids[int(rng.choice(len(mix_ids), p=mix_p))]
        entries.append((t, f'    <trip id="v{next(vehicle_ids)}" type="{vtype}" depart="{t:.1f}" from="{frm.id}" '
                           f'to="{to.id}" departLane="best" departPos="{pos}" departSpeed="max"/>\n'))

    def person(t: float, frm: Edge, to: Edge, pos: str, may_linger: bool = False) -> None:
        if to.id == frm.id:
            return
        attrs, plan = "", f'<walk from="{frm.id}" to="{to.id}" arrivalPos="random"/>'
        if may_linger and lingering and linger_rng.random() < lingering:  # stands where it appears, then strolls
            next(linger_ids)
            attrs = f' speedFactor="{linger_rng.uniform(*LINGER_SPEED_FACTOR):.2f}"'
            sidewalk = next(lane for lane in frm.lanes if lane.pedestrian_only)
            if pos == "random":
                pos = f"{frm.length * linger_rng.uniform(0.1, 0.9):.1f}"
            plan = (f'<stop lane="{sidewalk.id}" endPos="{pos}" duration="{linger_rng.uniform(*LINGER_STOP_S):.1f}"/>'
                    + plan)
        entries.append((t, f'    <person id="p{next(person_ids)}" type="ped"{attrs} depart="{t:.1f}" '
                           f'departPos="{pos}">{plan}</person>\n'))

    inner = [e for e in road if e.to_node not in dead]  # no U-turns: a vehicle on a sink edge cannot go elsewhere
    for _ in range(round(veh_density * lane_km)):
        trip(0.0, inner[int(rng.integers(len(inner)))], "random_free")
    for src in sources:
        for t in _poisson_times(rng, veh_density * len(src.road_lanes) / 400.0, 0.0, t_end):
            trip(float(t), src, "base")
    n_walkers = round(ped_density * walk_km)
    for t in np.r_[np.zeros(n_walkers), _poisson_times(rng, n_walkers / 90.0, 0.0, t_end)]:
        a, b = rng.integers(len(walk), size=2)
        person(float(t), walk[a], walk[b], "random", may_linger=True)
    # pedestrians that cross at the ego's intersection while it gets there
    into = [e for e in walk if e.to_node == ego.junction]
    out = [e for e in walk if e.from_node == ego.junction]
    for t in np.sort(rng.uniform(ego_depart - 20.0, ego_depart + 20.0, int(rng.integers(4, 9)))):
        frm, to = into[int(rng.integers(len(into)))], out[int(rng.integers(len(out)))]
        if to.to_node != frm.from_node:
            person(float(t), frm, to, f"{frm.length * rng.uniform(0.3, 0.9):.1f}")
    entries.append((ego_depart, f'    <vehicle id="{EGO_ID}" type="ego" depart="{ego_depart:.1f}" departLane="best" '
                                f'departSpeed="max"><route edges="{" ".join(ego.edges)}"/></vehicle>\n'))

    types = "".join(f'    <vType id="{i}" vClass="{c}" length="{ln}" width="{w}" height="{h}" {x}/>\n'
                    for i, c, ln, w, h, x in (*VTYPES, PED_TYPE))
    body = "".join(xml for _, xml in sorted(entries, key=lambda e: e[0]))  # stable: ties keep their order
    path.write_text(f"<routes>\n{types}{body}</routes>\n")
    return {"vehicle_density_per_lane_km": round(veh_density, 2), "pedestrian_density_per_km": round(ped_density, 2),
            "num_planned_trips": next(vehicle_ids), "num_planned_persons": next(person_ids),
            **({"lingering_share": lingering, "num_lingering_persons": next(linger_ids)} if lingering else {})}
