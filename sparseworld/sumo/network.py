"""Road networks: sample netgenerate parameters, build a net.xml and read its lanes back."""

from __future__ import annotations

import os
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sumo

DEFAULT_LANE_WIDTH = 3.2  # SUMO's width for lanes without a width attribute
KINDS = ("grid", "arterial", "spider")


@dataclass(frozen=True)
class NetParams:
    """netgenerate settings of one scene (small on purpose: a few junctions)."""

    kind: str
    lanes: int
    speed: float
    nx: int = 0  # grid junctions along x / y
    ny: int = 0
    x_length: float = 0.0
    y_length: float = 0.0
    arms: int = 0  # spider
    circles: int = 0
    radius: float = 0.0
    attach_length: float = 60.0
    tls_cycle: int = 60  # seconds

    def as_dict(self) -> dict:
        """Plain dict of the parameters that apply to this kind."""
        keys = ("nx", "ny", "x_length", "y_length") if self.kind != "spider" else ("arms", "circles", "radius")
        d = {"kind": self.kind, "lanes": self.lanes, "speed": self.speed, "attach_length": self.attach_length,
             "tls_cycle": self.tls_cycle}
        d.update({k: getattr(self, k) for k in keys})
        return d


def sample_params(rng: np.random.Generator) -> NetParams:
    """Draw a network: a 2-3 x 2-3 urban grid, a long 3-lane arterial grid or a spider."""
    kind = KINDS[int(rng.choice(3, p=[0.45, 0.35, 0.2]))]
    common = {"attach_length": float(rng.integers(5, 8) * 10), "tls_cycle": int(rng.integers(4, 7) * 10)}
    if kind == "grid":
        return NetParams(kind, lanes=int(rng.integers(2, 4)), speed=13.89, nx=int(rng.integers(2, 4)),
                         ny=int(rng.integers(2, 4)), x_length=float(rng.integers(7, 13) * 10),
                         y_length=float(rng.integers(7, 13) * 10), **common)
    if kind == "arterial":
        return NetParams(kind, lanes=3, speed=16.67, nx=4, ny=2, x_length=float(rng.integers(11, 16) * 10),
                         y_length=float(rng.integers(6, 10) * 10), **common)
    return NetParams(kind, lanes=2, speed=13.89, arms=int(rng.integers(4, 7)), circles=2,
                     radius=float(rng.integers(7, 10) * 10), **common)


def build_network(params: NetParams, path: Path) -> None:
    """Run netgenerate: traffic lights, sidewalks, crosswalks, no U-turn connections."""
    if params.kind == "spider":
        shape = ["--spider", "--spider.arm-number", str(params.arms), "--spider.circle-number", str(params.circles),
                 "--spider.space-radius", str(params.radius), "--spider.attach-length", str(params.attach_length)]
    else:
        shape = ["--grid", "--grid.x-number", str(params.nx), "--grid.y-number", str(params.ny),
                 "--grid.x-length", str(params.x_length), "--grid.y-length", str(params.y_length),
                 "--grid.attach-length", str(params.attach_length)]
    cmd = [os.path.join(sumo.SUMO_HOME, "bin", "netgenerate"), *shape,
           "--default.lanenumber", str(params.lanes), "--default.speed", str(params.speed),
           "--tls.guess", "--tls.cycle.time", str(params.tls_cycle), "--crossings.guess",
           "--sidewalks.guess", "--sidewalks.guess.max-speed", "20", "--no-turnarounds", "--output-file", str(path)]
    subprocess.run(cmd, check=True, capture_output=True, env={**os.environ, "SUMO_HOME": sumo.SUMO_HOME})


@dataclass
class Lane:
    id: str
    edge: str
    index: int
    width: float
    shape: np.ndarray  # [N, 2] lane centre line
    pedestrian_only: bool


@dataclass
class Edge:
    id: str
    function: str  # 'normal', 'internal', 'crossing' or 'walkingarea'
    from_node: str = ""
    to_node: str = ""
    lanes: list[Lane] = field(default_factory=list)

    @property
    def road_lanes(self) -> list[Lane]:
        """Lanes for vehicles (not sidewalks), right to left."""
        return [lane for lane in self.lanes if not lane.pedestrian_only]

    @property
    def length(self) -> float:
        shape = self.lanes[0].shape
        return float(np.linalg.norm(np.diff(shape, axis=0), axis=1).sum())


@dataclass(frozen=True)
class Connection:
    from_edge: str
    to_edge: str
    from_lane: str
    next_lane: str  # the internal lane it runs through, else the target lane


@dataclass
class Net:
    edges: dict[str, Edge]
    connections: list[Connection]
    junction_types: dict[str, str]
    tls_ids: list[str]

    def normal_edges(self) -> list[Edge]:
        return [e for e in self.edges.values() if e.function == "normal"]

    def neighbours(self) -> dict[str, set[str]]:
        """Junction -> the junctions it shares an edge with."""
        nb: dict[str, set[str]] = {}
        for e in self.normal_edges():
            nb.setdefault(e.from_node, set()).add(e.to_node)
            nb.setdefault(e.to_node, set()).add(e.from_node)
        return nb


def _shape(text: str) -> np.ndarray:
    pts = np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()], dtype=np.float64)
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
    return pts[keep]


def read_net(path: Path) -> Net:
    """Parse the parts of a SUMO net.xml the scenes use."""
    root = ET.parse(path).getroot()
    edges: dict[str, Edge] = {}
    for e in root.iter("edge"):
        edge = Edge(e.get("id"), e.get("function", "normal"), e.get("from", ""), e.get("to", ""))
        for ln in e.iter("lane"):
            edge.lanes.append(Lane(ln.get("id"), edge.id, int(ln.get("index")),
                                   float(ln.get("width", DEFAULT_LANE_WIDTH)), _shape(ln.get("shape")),
                                   ln.get("allow") == "pedestrian"))
        edges[edge.id] = edge
    connections = []
    for c in root.iter("connection"):
        src, dst = edges.get(c.get("from")), edges.get(c.get("to"))
        if src is None or dst is None or "walkingarea" in (src.function, dst.function):
            continue
        from_lane = f"{src.id}_{c.get('fromLane')}"
        connections.append(Connection(src.id, dst.id, from_lane, c.get("via") or f"{dst.id}_{c.get('toLane')}"))
    junction_types = {j.get("id"): j.get("type") for j in root.iter("junction") if j.get("type") != "internal"}
    return Net(edges, connections, junction_types, [t.get("id") for t in root.iter("tlLogic")])
