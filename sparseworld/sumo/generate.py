"""Generate seeded ScenarioNet scenes with SUMO and write them with a manifest."""

from __future__ import annotations

import json
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import sumo

from . import convert
from .demand import EGO_ID, MANEUVERS, choose_ego_route, write_demand
from .network import build_network, read_net, sample_params
from .simulate import STEP, simulate

SCENE_STEPS = 200  # 20 s at 0.1 s
EGO_DEPART = 25.0  # seconds of warm-up traffic before the ego is inserted
EGO_WARMUP = 10  # steps the ego drives before its recording may start
MAX_EGO_STEPS = 1000  # give up on an attempt if the ego is not through its junction by then
MAX_ATTEMPTS = 6


def make_scene(seed: int, index: int, workdir: Path, lingering: float = 0.0) -> dict:
    """Scene `index` of run `seed`: its own network, traffic and ego maneuver, all derived from both;
    `lingering`: the share of background pedestrians that stand, then stroll (``demand.write_demand``)."""
    scene_seed = seed * 1000 + index
    maneuver = MANEUVERS[(seed + index) % len(MANEUVERS)]
    net_file, route_file = workdir / "scene.net.xml", workdir / "scene.rou.xml"
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([scene_seed, attempt])
        params = sample_params(rng)
        build_network(params, net_file)
        net = read_net(net_file)
        ego = choose_ego_route(net, maneuver, rng)
        demand = write_demand(net, ego, rng, route_file, EGO_DEPART, EGO_DEPART + MAX_EGO_STEPS * STEP,
                              lingering, np.random.default_rng([scene_seed, attempt, 1]))
        sumo_seed = int(rng.integers(2**31 - 1))
        recording = simulate(net_file, route_file, sumo_seed, ego, SCENE_STEPS, EGO_WARMUP,
                             int(EGO_DEPART / STEP) + MAX_EGO_STEPS)
        start = recording.window(SCENE_STEPS, EGO_WARMUP)
        if start is not None:
            break
    else:
        raise RuntimeError(f"scene {index} of seed {seed}: the ego did not get through a junction")
    scenario_id = f"seed{seed}_{index:04d}" + (f"_linger{round(100 * lingering)}" if lingering else "")
    metadata = {
        "dataset": "sumo", "scenario_id": scenario_id, "id": scenario_id, "sdc_id": EGO_ID, "sdc_is_proxy": False,
        "ts": convert.timestamps(SCENE_STEPS), "sample_rate": STEP, "coordinate": "right-handed",
        "metadrive_processed": False, "source": f"sumo {sumo.__version__} netgenerate/sumo, seed {sumo_seed}",
        "license": "generated with Eclipse SUMO (EPL-2.0); data CC0", "ego_maneuver": maneuver,
        "ego_route": list(ego.edges), "ego_junction": ego.junction,
        "ego_junction_type": net.junction_types[ego.junction], "num_traffic_lights": len(net.tls_ids),
        "network": params.as_dict(), "demand": demand, "scene_seed": scene_seed, "attempt": attempt,
        "start_time": round(start * STEP, 1),
    }
    return {"id": scenario_id, "version": "1.0", "length": SCENE_STEPS, "metadata": metadata,
            "tracks": convert.tracks(recording, start, SCENE_STEPS), "dynamic_map_states": {},
            "map_features": convert.map_features(net)}


def generate_scenes(out_dir: str | Path, n_scenes: int, seed: int,
                    progress: Callable[[int], None] | None = None, lingering: float = 0.0) -> list[Path]:
    """Write `n_scenes` scenes `sd_sumo_<scenario_id>.pkl` and a `manifest.json` to `out_dir`; same seed, same bytes.
    `lingering`: the share of background pedestrians that stand where they appear, then stroll
    (0 to 1; default none; their scenario ids end in ``_linger<percent>``)."""
    if seed < 0:
        raise ValueError("seed must be >= 0")
    if not 0.0 <= lingering <= 1.0:
        raise ValueError(f"lingering must be a share between 0 and 1, got {lingering}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths, manifest = [], []
    with tempfile.TemporaryDirectory(prefix="sparseworld_sumo_") as tmp:
        for index in range(n_scenes):
            scene = make_scene(seed, index, Path(tmp), lingering)
            path = out / f"sd_sumo_{scene['id']}.pkl"
            with open(path, "wb") as f:
                pickle.dump(scene, f, protocol=4)
            meta = scene["metadata"]
            manifest.append({"file": path.name, "scenario_id": scene["id"], "dataset": meta["dataset"],
                             "length": scene["length"], "num_tracks": len(scene["tracks"]),
                             "num_map_features": len(scene["map_features"]), "sdc_id": meta["sdc_id"],
                             "sdc_is_proxy": meta["sdc_is_proxy"], "ego_maneuver": meta["ego_maneuver"]})
            paths.append(path)
            if progress is not None:
                progress(1)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return paths
