"""How the cost of the 4-frame generation grows: agent slots, horizon, cached frames, threads.

Each point exports the dreamer and FMP graphs of a config variant (seeded random weights)
and times them by onnxruntime on contract-shaped inputs (half the slots occupied): IGT of
a point = f x (dreamer + FMP), the median of ``repeats`` timed calls of each, after a
warm-up call. Growth exponents are least-squares slopes in log-log space.
"""
from __future__ import annotations

import functools
import tempfile
from dataclasses import replace
from pathlib import Path


from sparseworld.bench.measure import growth_exponent, median_ms
from sparseworld.runtime.config import ModelConfig

AGENT_POINTS = ((100, 50), (300, 75), (900, 100), (1800, 200))  # (agent slots, map slots)
HORIZONS = (1, 2, 4, 8)
CACHE_FRAMES = (1, 2, 4, 8)
THREADS = (1, 2)


def _stage_ms(cfg: ModelConfig, folder: Path, threads: int, repeats: int) -> dict[str, float]:
    """Median ms of one call of the dreamer and of the FMP for ``cfg``."""
    import onnxruntime as ort

    from sparseworld.export.onnx_export import export_stage
    from sparseworld.models.inputs import example_inputs
    from sparseworld.models.stages import STAGE_CLASSES
    from sparseworld.runtime.manifest import FAST_STAGES
    from sparseworld.runtime.sessions import session_options

    out = {}
    for stage in FAST_STAGES:
        path = folder / f"{stage}.onnx"
        if not path.exists():
            export_stage(STAGE_CLASSES[stage](cfg).eval(), cfg, path)
        sess = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
        feeds = {k: v.numpy() for k, v in example_inputs(stage, cfg).items()}
        out[stage] = median_ms(functools.partial(sess.run, None, feeds), repeats)
    return out


def run_sweeps(cfg: ModelConfig, threads: int, repeats: int = 5, log=print) -> dict:
    """All four sweeps around ``cfg`` (the paper config); IGT in ms per point and fitted exponents."""
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)

        def point(name: str, variant: ModelConfig, t: int = threads) -> float:
            folder = root / name
            folder.mkdir(exist_ok=True)
            ms = _stage_ms(variant, folder, t, repeats)
            igt = variant.future_steps * sum(ms.values())
            log(f"[sweep] {name}: IGT {igt:.0f} ms")
            return igt

        agents = [point(f"agents{a}", replace(cfg, num_agents=a, num_map=m)) for a, m in AGENT_POINTS]
        out["agents"] = {"x": [a + m for a, m in AGENT_POINTS], "agent_slots": [a for a, _ in AGENT_POINTS],
                         "igt_ms": agents, "exponent": growth_exponent([a + m for a, m in AGENT_POINTS], agents)}
        base = point("base", cfg)  # graphs do not depend on f: the horizon scales the loop
        per_step = base / cfg.future_steps
        out["horizon"] = {"x": list(HORIZONS), "igt_ms": [per_step * f for f in HORIZONS], "exponent": 1.0,
                          "note": "the graphs do not depend on f; IGT = f x the measured step"}
        cache = [point(f"cache{m}", replace(cfg, cache_frames=m)) for m in CACHE_FRAMES]
        out["cache_frames"] = {"x": list(CACHE_FRAMES), "igt_ms": cache,
                               "exponent": growth_exponent(list(CACHE_FRAMES), cache)}
        thr = [point("base", cfg, t) for t in THREADS]
        out["threads"] = {"x": list(THREADS), "igt_ms": thr, "speedup": thr[0] / thr[-1]}
    return out
