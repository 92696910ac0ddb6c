"""Reliability and security: fuzzed bad input, frame checks, overflow, faults, threads, determinism, soak, scan.

Broken artifacts (hash, format version, missing stage, input names, '../' path, truncated
ONNX) are refused in tests/test_export.py, a pickle that would run a command in
tests/test_scenes.py.
"""
from __future__ import annotations

import ast
import copy
import hashlib
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import NUSCENES_0061
from sparseworld.runtime import FrameError, NoiseConfig, build_frame, keyframe_steps, load_scene
from sparseworld.runtime.checks import MAX_POSITION
from sparseworld.runtime.config import get_config
from sparseworld.runtime.errors import ConcurrentUseError, RuntimeFault
from sparseworld.runtime.frames import FrameConfig

CFG = get_config("tiny")
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def scene():
    return load_scene(NUSCENES_0061)


@pytest.fixture(scope="module")
def frames(scene):
    fcfg = CFG.frame_config(ground_truth=False)
    return [build_frame(scene, int(s), fcfg, NoiseConfig.camera_like()) for s in keyframe_steps(scene)[:8]]


def _runtime(folder, threads=1):
    from sparseworld.runtime.runtime import Runtime

    return Runtime.from_artifacts(folder, threads=threads)


def _digest(result) -> str:
    h = hashlib.sha256()
    sel = result.selection
    arrays = [result.plan, result.future_pose, result.forecast_agents.anchors, result.forecast_agents.score,
              result.forecast_map.points, result.motion_base.trajs, result.motion_base.scores,
              result.motion_refined.trajs, result.motion_refined.scores,
              *(c.trajectory for c in sel.candidates.values()), *(c.sav for c in sel.candidates.values())]
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(sel.selected.encode())
    return h.hexdigest()


def _run(rt, frames) -> list[str]:
    rt.reset()
    return [_digest(rt.step(f)) for f in frames]


# --------------------------------------------------------------------------------------
# fuzzing


def test_a_few_hundred_fuzzed_inputs_give_typed_outcomes_and_no_crash(tiny_artifacts, tmp_path):
    from sparseworld.bench.fuzz import run_fuzz

    report = run_fuzz(cases=400, seed=1, artifacts=tiny_artifacts[0], out=tmp_path, log=lambda s: None)
    assert report["cases"] == 400 and sum(report["targets"].values()) == 400
    assert all(report["targets"][t] > 50 for t in ("loader", "builder", "step"))
    assert report["crashes"] == 0, report["examples"]["crash"]
    assert report["unexpected"] == 0, report["examples"]["unexpected"]
    assert report["passed"] and (tmp_path / "fuzz.json").is_file()
    kinds = set(report["errors_by_kind"])
    assert {"SceneError:pickle", "FrameError:timestamp"} <= kinds
    assert any(k.startswith("FrameError:agents.anchors.") for k in kinds)
    assert any("dropped" in k for k in report["handled_by_kind"])


# --------------------------------------------------------------------------------------
# frame checks: each fault a FrameError naming the field


def _occupied(f) -> int:
    return int(np.flatnonzero(f.agents.mask)[0])


def _set(obj, name, value):
    setattr(obj, name, value)


_FAULTS = {  # name: (mutation of a frame whose slots 0 and 1 hold tracks 7 and 8, expected message)
    "nan_anchor": (lambda f: f.agents.anchors.__setitem__((_occupied(f), 0), np.nan),
        r"agents\.anchors\.x: nan in occupied slot"),
    "inf_velocity": (lambda f: f.agents.anchors.__setitem__((_occupied(f), 8), np.inf),
        r"agents\.anchors\.vx: inf"),
    "tiny_size": (lambda f: f.agents.anchors.__setitem__((_occupied(f), 3), np.log(1e-3)),  # finite, 1 mm
        r"agents\.anchors\.log_l: -6\.9\d* in occupied slot \d+: log size outside \[ln 0\.01, ln 100\]"),
    "huge_size": (lambda f: f.agents.anchors.__setitem__((_occupied(f), 4), 30.0),
        r"agents\.anchors\.log_w: .*outside"),
    "bad_sincos": (lambda f: f.agents.anchors.__setitem__((_occupied(f), slice(6, 8)), 0.0),
        r"sin_yaw,cos_yaw"),
    "too_fast": (lambda f: f.agents.anchors.__setitem__((_occupied(f), slice(8, 10)), 80.0),
        r"agents\.anchors\.vx,vy: .*speed above 100 m/s"),
    "vertical_speed": (lambda f: f.agents.anchors.__setitem__((_occupied(f), 10), -150.0),
        r"agents\.anchors\.vz: -150 .*outside \[-100, 100\] m/s"),
    "huge_coordinate": (lambda f: f.agents.anchors.__setitem__((_occupied(f), 1), 2 * MAX_POSITION),
        r"agents\.anchors\.y: .*outside"),
    "nan_score": (lambda f: f.agents.score.__setitem__(_occupied(f), np.nan),
        r"agents\.score: nan in occupied slot \d+: must be a confidence in \[0, 1\]"),
    "anchors_float64": (lambda f: _set(f.agents, "anchors", f.agents.anchors.astype(np.float64)),
        r"agents\.anchors: dtype float64, expected float32"),
    "anchors_shape": (lambda f: _set(f.agents, "anchors", f.agents.anchors[:, :10].copy()),
        r"agents\.anchors: shape \[64, 10\], expected \[S, 11\]"),
    "cls_out_of_range": (lambda f: f.agents.cls.__setitem__(_occupied(f), 6),
        r"agents\.cls: 6 in occupied slot \d+: class outside \[0, 5\]"),
    "duplicate_track_ids": (lambda f: f.agents.track_id.__setitem__(slice(0, 2), 42),
        r"agents\.track_id: track id 42 in occupied slots \[0, 1\]"),
    "list_not_array": (lambda f: _set(f.agents, "mask", f.agents.mask.tolist()),
        r"agents\.mask: is list, expected a numpy array"),
    "nan_map_point": (lambda f: f.map.points.__setitem__((int(np.flatnonzero(f.map.mask)[0]), 3, 1), np.nan),
        r"map\.points: point 3"),
    "map_points_per_line": (lambda f: _set(f.map, "points", np.zeros((CFG.num_map, 7, 2), np.float32)),
        r"map\.points: shape \[16, 7, 2\]"),
    "map_class": (lambda f: f.map.cls.__setitem__(int(np.flatnonzero(f.map.mask)[0]), 3),
        r"map\.cls: 3 in occupied slot \d+: class outside \[0, 2\]"),
    "nan_pose": (lambda f: f.ego.pose.__setitem__(0, np.nan),
        r"ego\.pose\.x: non-finite"),
    "heading_far_outside": (lambda f: f.ego.pose.__setitem__(2, 57.3),
        r"ego\.pose\.yaw: 57\.3 rad outside \[-2 pi, 2 pi\]"),
    "pose_float32": (lambda f: _set(f.ego, "pose", f.ego.pose.astype(np.float32)),
        r"ego\.pose: dtype float32, expected float64"),
    "zero_ego_size": (lambda f: f.ego.size.__setitem__(0, 0.0),
        r"ego\.size\.length: 0 m outside"),
    "negative_ego_size": (lambda f: f.ego.size.__setitem__(1, -1.8),
        r"ego\.size\.width: -1\.8 m outside \[0\.01, 100\] m"),
    "command_outside": (lambda f: _set(f.ego, "command", 3),
        r"ego\.command: 3 outside \[0, 2\] \(0: right, 1: left, 2: straight\)"),
    "command_float": (lambda f: _set(f.ego, "command", 1.0),
        r"ego\.command: is float"),
    "nan_timestamp": (lambda f: _set(f, "timestamp", float("nan")),
        r"timestamp: non-finite"),
    "huge_speed": (lambda f: _set(f.ego, "velocity", np.array([1e4, 0.0])),
        r"ego\.velocity: speed 10000 m/s above 100 m/s"),
}


@pytest.mark.parametrize("fault", list(_FAULTS))
def test_each_frame_fault_is_a_frame_error_naming_the_field(tiny_artifacts, frames, fault):
    rt = _runtime(tiny_artifacts[0])
    mutate, match = _FAULTS[fault]
    frame = copy.deepcopy(frames[0])
    frame.agents.track_id[:2] = [7, 8]  # two tracked agents in the first slots
    mutate(frame)
    with pytest.raises(FrameError, match=match):
        rt.step(frame)
    assert rt.pipeline.history.count == 0  # refused before anything was cached


def test_not_a_frame_is_refused(tiny_artifacts):
    rt = _runtime(tiny_artifacts[0])
    for bad in (None, {"agents": 1}):
        with pytest.raises(FrameError, match=r"frame: frame: is .*, expected runtime\.frames\.Frame"):
            rt.step(bad)


def test_a_refused_frame_changes_nothing(tiny_artifacts, frames):
    rt, ref = _runtime(tiny_artifacts[0]), _runtime(tiny_artifacts[0])
    expected = _run(ref, frames[:3])
    rt.reset()
    got = [_digest(rt.step(frames[0]))]
    with pytest.raises(FrameError, match="timestamp: .* does not follow"):  # a repeated timestamp
        rt.step(frames[0])
    bad = copy.deepcopy(frames[1])
    bad.map.points[0, 0, 0] = np.inf
    with pytest.raises(FrameError, match="map.points"):
        rt.step(bad)
    got += [_digest(rt.step(frames[1])), _digest(rt.step(frames[2]))]
    assert got == expected


# --------------------------------------------------------------------------------------
# documented handlings: overflow, fewer slots, stale padding, empty sets


def test_overflow_keeps_the_highest_scores_and_counts_the_rest(tiny_artifacts, scene):
    rt = _runtime(tiny_artifacts[0])
    step = int(keyframe_steps(scene)[5])
    big = build_frame(scene, step, FrameConfig(ground_truth=False), NoiseConfig.camera_like())  # 900 / 100 slots
    assert big.agents.count > CFG.num_agents
    before = copy.deepcopy(big)
    r = rt.step(big)
    assert r.dropped == {"agents": big.agents.count - CFG.num_agents, "map": max(0, big.map.count - CFG.num_map)}
    assert r.handled["agents.dropped"] == r.dropped["agents"]
    np.testing.assert_array_equal(r.input_slots["agents"], np.arange(CFG.num_agents))  # sorted by score: the first
    np.testing.assert_array_equal(r.forecast_agents.track_id[0], big.agents.track_id[:CFG.num_agents])
    assert np.isfinite(r.plan).all()
    for name in ("anchors", "score", "mask", "track_id"):  # the caller's frame is untouched
        np.testing.assert_array_equal(getattr(big.agents, name), getattr(before.agents, name))

    shuffled = copy.deepcopy(big)
    perm = np.random.default_rng(0).permutation(len(shuffled.agents.mask))
    for name in ("anchors", "cls", "track_id", "score", "mask"):
        setattr(shuffled.agents, name, getattr(shuffled.agents, name)[perm])
    shuffled.timestamp += 0.5
    r2 = rt.step(shuffled)
    kept = r2.input_slots["agents"]
    assert len(kept) == CFG.num_agents and (np.diff(kept) > 0).all()  # original order
    s = shuffled.agents.score
    assert shuffled.agents.mask[kept].all() and s[kept].min() >= np.sort(s[shuffled.agents.mask])[-CFG.num_agents]
    assert r2.dropped["agents"] == r.dropped["agents"]


def test_fewer_slots_and_stale_padding_are_handled_without_changing_the_result(tiny_artifacts, frames):
    clean = _run(_runtime(tiny_artifacts[0]), frames[:2])
    rt = _runtime(tiny_artifacts[0])
    first = copy.deepcopy(frames[0])
    free = np.flatnonzero(~first.agents.mask)
    first.agents.anchors[free[0]] = np.nan  # garbage in empty slots never reaches the graphs
    first.agents.track_id[free[1]] = first.agents.track_id[first.agents.mask][0]
    first.map.score[np.flatnonzero(~first.map.mask)[0]] = np.inf
    r1 = rt.step(first)
    assert r1.handled == {"agents.padding_reset": 2, "map.padding_reset": 1}
    second = copy.deepcopy(frames[1])
    n = int(np.flatnonzero(second.agents.mask)[-1]) + 1  # keep every occupied slot
    for name in ("anchors", "cls", "track_id", "score", "mask"):
        setattr(second.agents, name, getattr(second.agents, name)[:n].copy())
    r2 = rt.step(second)
    assert r2.handled == {"agents.padded": CFG.num_agents - n} and r2.input_slots == {}
    assert [_digest(r1), _digest(r2)] == clean


def test_no_agents_and_no_map_give_finite_plans(tiny_artifacts, frames):
    rt = _runtime(tiny_artifacts[0])
    for i, (agents, maps) in enumerate([(False, True), (True, False), (False, False)]):
        f = copy.deepcopy(frames[i])
        for keep, s in ((agents, f.agents), (maps, f.map)):
            if not keep:
                for name, v in vars(s).items():
                    if isinstance(v, np.ndarray):
                        v[...] = -1 if name == "track_id" else 0
        r = rt.step(f)
        assert r.handled == {} and np.isfinite(r.plan).all() and np.isfinite(r.forecast_agents.anchors).all()
    f = copy.deepcopy(frames[3])  # zero slots at all: padded to the capacity
    for s in (f.agents, f.map):
        for name, v in vars(s).items():
            if isinstance(v, np.ndarray):
                setattr(s, name, v[:0].copy())
    r = rt.step(f)
    assert r.handled == {"agents.padded": CFG.num_agents, "map.padded": CFG.num_map} and np.isfinite(r.plan).all()


# --------------------------------------------------------------------------------------
# never a NaN in a returned plan


class _Poison:
    """Wraps a runner; when armed, one stage's output becomes NaN (or the stage raises)."""

    def __init__(self, inner, stage, output=None, raise_it=False):
        self.inner, self.stage, self.output, self.raise_it, self.armed = inner, stage, output, raise_it, False

    def run(self, stage, feeds):
        if self.armed and stage == self.stage and self.raise_it:
            raise RuntimeError("onnxruntime failed in a way nobody foresaw")
        out = self.inner.run(stage, feeds)
        if self.armed and stage == self.stage:
            out = {**out, self.output: np.full_like(out[self.output], np.nan)}
        return out


@pytest.mark.parametrize("stage,output,raise_it,match", [
    ("future_planner", "action", False, r"stage future_planner \(rollout step 1\): action: \d+ non-finite"),
    ("planning_refiner", "action", False, r"stage planning_refiner: action"),
    ("baseline_head", None, True, r"stage frame loop: RuntimeError: onnxruntime failed"),
])
def test_non_finite_or_failing_stage_is_a_runtime_fault_and_resets_the_cache(tiny_artifacts, frames, stage, output,
                                                                             raise_it, match):
    rt = _runtime(tiny_artifacts[0])
    poison = _Poison(rt.pipeline.runner, stage, output, raise_it)
    rt.pipeline.runner = poison
    rt.step(frames[0])
    poison.armed = True
    with pytest.raises(RuntimeFault, match=match):
        rt.step(frames[1])
    assert rt.pipeline.history.count == 0 and rt.pipeline.last_time is None
    poison.armed = False
    r = rt.step(frames[2])
    assert r.reset.startswith("previous step failed") and np.isfinite(r.plan).all()
    assert rt.step(frames[3]).reset is None  # reported once


# --------------------------------------------------------------------------------------
# threads and determinism


class _Gate:
    """Wraps a runner; when armed, the next baseline head call waits until released."""

    def __init__(self, inner):
        self.inner, self.armed = inner, False
        self.entered, self.release = threading.Event(), threading.Event()

    def run(self, stage, feeds):
        if self.armed and stage == "baseline_head":
            self.armed = False
            self.entered.set()
            self.release.wait(60)
        return self.inner.run(stage, feeds)


def test_concurrent_calls_on_one_runtime_fail_clearly_and_corrupt_nothing(tiny_artifacts, frames):
    expected = _run(_runtime(tiny_artifacts[0]), frames[:3])
    rt = _runtime(tiny_artifacts[0])
    gate = _Gate(rt.pipeline.runner)
    rt.pipeline.runner = gate
    got = [_digest(rt.step(frames[0]))]
    gate.armed = True
    box = {}
    worker = threading.Thread(target=lambda: box.setdefault("r", rt.step(frames[1])))
    worker.start()
    assert gate.entered.wait(60)
    with pytest.raises(ConcurrentUseError, match=r"Runtime\.step: refused, another step\(\) or reset\(\)"):
        rt.step(frames[2])
    with pytest.raises(ConcurrentUseError, match=r"Runtime\.reset: refused"):
        rt.reset()
    gate.release.set()
    worker.join(60)
    got += [_digest(box["r"]), _digest(rt.step(frames[2]))]
    assert got == expected


def test_independent_runtimes_in_one_process_match_one_alone(tiny_artifacts, frames):
    alone = _run(_runtime(tiny_artifacts[0]), frames[:5])
    runtimes = [_runtime(tiny_artifacts[0]) for _ in range(3)]
    interleaved = [[] for _ in runtimes]
    for f in frames[:5]:  # one thread, taking turns
        for rt, out in zip(runtimes, interleaved):
            out.append(_digest(rt.step(f)))
    assert all(out == alone for out in interleaved)
    results, barrier = {}, threading.Barrier(len(runtimes))

    def worker(i, rt):
        barrier.wait()
        results[i] = _run(rt, frames[:5])

    threads = [threading.Thread(target=worker, args=(i, rt)) for i, rt in enumerate(runtimes)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert [results[i] for i in range(len(runtimes))] == [alone] * len(runtimes)


def test_every_arena_mode_gives_the_same_rollout(tiny_artifacts, frames):
    from sparseworld.runtime.runtime import Runtime
    from sparseworld.runtime.sessions import ARENA_MODES

    alone = _run(_runtime(tiny_artifacts[0]), frames[:3])  # the default: one arena shared by the stages
    for arena in ARENA_MODES:
        assert _run(Runtime.from_artifacts(tiny_artifacts[0], threads=1, arena=arena), frames[:3]) == alone, arena
    with pytest.raises(ValueError, match=r"arena must be one of \('shared', 'off', 'session'\), got True"):
        Runtime.from_artifacts(tiny_artifacts[0], arena=True)


def test_session_options_of_each_arena_mode():
    from sparseworld.runtime.sessions import session_options

    for arena, on, pattern, env in (("shared", True, False, True), ("off", False, False, False),
                                    ("session", True, True, False)):
        o = session_options(1, arena)
        assert (o.enable_cpu_mem_arena, o.enable_mem_pattern) == (on, pattern), arena
        if env:
            assert o.get_session_config_entry("session.use_env_allocators") == "1"
        else:
            with pytest.raises(RuntimeError, match="does not have configuration"):
                o.get_session_config_entry("session.use_env_allocators")


_DETERMINISM = """
import hashlib, sys
import numpy as np
from sparseworld.runtime import NoiseConfig, build_frame, keyframe_steps, load_scene
from sparseworld.runtime.runtime import Runtime
rt = Runtime.from_artifacts(sys.argv[1], threads=int(sys.argv[2]))
scene = load_scene(sys.argv[3])
fcfg = rt.cfg.frame_config(ground_truth=False)
h = hashlib.sha256()
for s in keyframe_steps(scene)[:5]:
    r = rt.step(build_frame(scene, int(s), fcfg, NoiseConfig.camera_like()))
    for a in (r.plan, r.future_pose, r.forecast_agents.anchors, r.forecast_agents.score, r.forecast_map.points,
              r.motion_base.trajs, r.motion_refined.trajs, r.motion_refined.scores):
        h.update(np.ascontiguousarray(a).tobytes())
print(h.hexdigest())
"""


def test_outputs_are_bitwise_identical_in_two_separate_processes(tiny_artifacts):
    digests = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _DETERMINISM, str(tiny_artifacts[0]), "1", str(NUSCENES_0061)],
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        digests.append(out.stdout.strip())
    assert len(digests[0]) == 64 and digests[0] == digests[1]


# --------------------------------------------------------------------------------------
# long runs


def test_a_short_soak_reports_memory_latency_and_the_curve(tiny_artifacts, tmp_path):
    from sparseworld.bench.soak import run_soak

    report = run_soak(tiny_artifacts[0], 60, tmp_path, [NUSCENES_0061], warmup=10, log=lambda s: None)
    assert report["frames"] == 60 and report["warmup"] == 10 and report["window"] == 25
    assert report["errors"] == {} and report["nonfinite_plans"] == 0 and report["resets"] >= 1
    assert np.isfinite(report["rss_growth_mb_per_1000"]) and report["rss_mb"]["end"] > 0
    lat = report["latency_ms"]
    assert 0 < lat["first"]["p50"] <= lat["first"]["p99"] and lat["last"]["frames"] == [35, 60]
    passed = report["passed"]
    assert set(passed) == {"memory", "latency", "no_errors", "all"} and passed["no_errors"] is True
    assert passed["all"] == (passed["memory"] and passed["latency"] and passed["no_errors"])
    assert Path(report["png"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert Path(report["json"]).is_file()


# --------------------------------------------------------------------------------------
# security: nothing unpickles, evals or torch.loads untrusted data


_PACKAGES = ("runtime", "models", "export", "bench", "sparseworld")
_UNPICKLE = {"load", "loads", "Unpickler"}
_PICKLE_MODULES = {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "joblib"}


def _violations(source: str, rel: str) -> list[str]:
    """Unsafe deserialisation or evaluation in one module (see the test below); modules imported
    under another name (``import pickle as pk``) are followed by their real name."""
    found = []
    tree = ast.parse(source)
    alias = {a.asname: a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names if a.asname}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module in _PICKLE_MODULES:
            names = {a.name for a in node.names} & _UNPICKLE
            if names and rel != "runtime/scenes.py":
                found.append(f"{rel}:{node.lineno}: from {node.module} import {sorted(names)}")
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in {"dill", "cloudpickle", "joblib", "shelve", "marshal"}:
                    found.append(f"{rel}:{node.lineno}: import {a.name}")
        if isinstance(node, ast.ClassDef) and rel != "runtime/scenes.py":
            for base in node.bases:
                if isinstance(base, ast.Attribute) and base.attr == "Unpickler":
                    found.append(f"{rel}:{node.lineno}: subclass of {ast.unparse(base)}")
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if isinstance(func, ast.Name) and func.id in {"eval", "exec"}:
            found.append(f"{rel}:{node.lineno}: {func.id}()")
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
            mod, attr = alias.get(func.value.id, func.value.id), func.attr
            if mod in _PICKLE_MODULES and attr in _UNPICKLE and rel != "runtime/scenes.py":
                found.append(f"{rel}:{node.lineno}: {mod}.{attr}()")
            if mod == "torch" and attr == "load":
                kw = {k.arg: k.value for k in node.keywords}
                ok = isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True
                if not ok:
                    found.append(f"{rel}:{node.lineno}: torch.load without weights_only=True")
            if mod == "numpy" and attr == "load":
                kw = {k.arg: k.value for k in node.keywords}
                if isinstance(kw.get("allow_pickle"), ast.Constant) and kw["allow_pickle"].value is True:
                    found.append(f"{rel}:{node.lineno}: numpy.load(allow_pickle=True)")
    return found


def test_the_scanner_finds_each_kind_of_violation():
    planted = "\n".join([
        "import pickle, torch, numpy as np", "from pickle import loads", "x = pickle.load(f)",
        "class U(pickle.Unpickler): pass", "eval(s)", "exec(s)", "torch.load(p)", "torch.load(p, weights_only=False)",
        "np.load(p, allow_pickle=True)", "import pickle as pk", "pk.loads(b)",
        "torch.load(p, weights_only=True)", "model.eval()", ""])  # the last two are fine
    found = _violations(planted, "models/x.py")
    assert sorted(int(v.split(":")[1]) for v in found) == [2, 3, 4, 5, 6, 7, 8, 9, 11], found
    assert _violations("import pickle\nclass R(pickle.Unpickler): pass\nR(b).load()\n", "runtime/scenes.py") == []


def test_nothing_unpickles_evals_or_torch_loads_untrusted_data():
    files = [p for pkg in _PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))]
    assert len(files) > 30
    found = [v for p in files for v in _violations(p.read_text(), p.relative_to(REPO).as_posix())]
    assert found == []
    # the one unpickler: restricted, and the only way scenes are read
    scenes = (REPO / "runtime" / "scenes.py").read_text()
    assert "class _RestrictedUnpickler(pickle.Unpickler)" in scenes and "def find_class" in scenes
