"""Export of the tiny config: graphs, manifest, determinism, the validation ladder, broken artifacts."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from conftest import NUSCENES  # noqa: E402
from sparseworld.export.artifacts import FAILED, export_artifacts  # noqa: E402
from sparseworld.export.onnx_export import export_stage  # noqa: E402
from sparseworld.export.validate import RecordingRunner, run_ladder, validation_sequences  # noqa: E402
from sparseworld.models.runner import TorchRunner  # noqa: E402
from sparseworld.models.stages import build_stages  # noqa: E402
from sparseworld.runtime.config import get_config  # noqa: E402
from sparseworld.runtime.contracts import CONTRACTS  # noqa: E402
from sparseworld.runtime.errors import ArtifactError  # noqa: E402
from sparseworld.runtime.manifest import MANIFEST, check_manifest, load_manifest, sha256_file  # noqa: E402
from sparseworld.runtime.rollout import Pipeline  # noqa: E402
from sparseworld.runtime.sessions import OrtRunner  # noqa: E402

CFG = get_config("tiny")


@pytest.fixture(scope="module")
def exported(tiny_artifacts):
    return tiny_artifacts


@pytest.fixture(scope="module")
def sequences():
    return validation_sequences(CFG, [NUSCENES], scenes=1, frames=4)


def test_export_passes_the_ladder_and_writes_the_manifest(exported):
    out, _, result = exported
    assert result.passed, result.table
    manifest = load_manifest(out)
    v = manifest.data["validation"]["fp32"]
    assert v["passed"] and v["drift_agents_m"][-1] <= 1e-3
    assert all(frac == 1.0 for frac in v["agreement"].values())
    assert set(manifest.data["stages"]["fp32"]) == set(CONTRACTS)
    for key in ("torch", "onnx", "onnxruntime", "sparseworld"):
        assert manifest.data["versions"][key]
    assert "baseline_head" in result.table and "pass" in result.table


def test_every_graph_is_static_tagged_and_free_of_control_flow(exported):
    out, _, _ = exported
    for stage in CONTRACTS:
        model = onnx.load(str(out / f"{stage}.onnx"))
        onnx.checker.check_model(model, full_check=True)
        ops = {n.op_type for n in model.graph.node}
        assert not ops & {"If", "Loop", "Scan"}
        assert "LayerNormalization" in ops
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        meta = {p.key: p.value for p in model.metadata_props}
        assert meta["sparseworld.stage"] == stage and meta["sparseworld.manifest_format"] == "1"
        for value in list(model.graph.input) + list(model.graph.output):
            assert all(d.HasField("dim_value") for d in value.type.tensor_type.shape.dim), value.name


def test_manifest_lists_every_input_the_runtime_feeds(exported, sequences):
    out, stages, _ = exported
    manifest = load_manifest(out)
    recorder = RecordingRunner(TorchRunner(stages))
    pipe = Pipeline(CFG, recorder)
    for frame in sequences[0][:2]:
        pipe.step(frame)
    seen = {}
    for stage, feeds, _ in recorder.calls:
        seen[stage] = [{"name": k, "shape": list(v.shape), "dtype": str(v.dtype)} for k, v in feeds.items()]
    for stage, entry in manifest.data["stages"]["fp32"].items():
        listed = [{k: t[k] for k in ("name", "shape", "dtype")} for t in entry["inputs"]]
        assert seen[stage] == listed, stage
        assert all(t["meaning"] and t["frame"] for t in entry["inputs"] + entry["outputs"])
    # the manifest round-trips
    again = check_manifest(out, json.loads((out / MANIFEST).read_text()))
    assert again.config == CFG


def test_export_is_byte_identical(tmp_path):
    stages = build_stages(CFG, seed=0)
    for stage in ("planning_refiner", "dreamer_step"):
        export_stage(stages[stage], CFG, tmp_path / "a.onnx")
        export_stage(build_stages(CFG, seed=0)[stage], CFG, tmp_path / "b.onnx")
        assert sha256_file(tmp_path / "a.onnx") == sha256_file(tmp_path / "b.onnx"), stage


def _copy(out, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(out, dst)
    return dst, json.loads((dst / MANIFEST).read_text())


def test_a_perturbed_weight_fails_validation(exported, tmp_path, sequences):
    out, stages, _ = exported
    dst, data = _copy(out, tmp_path)
    path = dst / "dreamer_step.onnx"
    model = onnx.load(str(path))
    weights = {i for n in model.graph.node if n.op_type in ("MatMul", "Gemm") for i in n.input}
    init = max((t for t in model.graph.initializer if t.name in weights), key=lambda t: np.prod(t.dims))
    w = onnx.numpy_helper.to_array(init).copy()
    w.flat[0] += 0.5  # one weight of the largest matrix
    init.CopyFrom(onnx.numpy_helper.from_array(w, init.name))
    onnx.save(model, str(path))
    data["stages"]["fp32"]["dreamer_step"]["sha256"] = sha256_file(path)
    report = run_ladder(CFG, TorchRunner(stages), OrtRunner(check_manifest(dst, data)), sequences)
    assert not report.passed
    assert any(f.startswith("dreamer_step.") for f in report.failures)
    assert not any(f.startswith("baseline_head.") for f in report.failures)


def test_reduced_paths_leave_out_map_drift_once_the_rollout_plans_part(exported, sequences):
    """Map GIA follows the predicted ego motion: a reduced path whose FMP plans 5 cm further is
    not charged map drift after that step (counted instead), and its plan choices still agree."""
    _, stages, _ = exported
    p = CFG.plan_steps

    class Further:
        def __init__(self, runner):
            self.runner = runner

        def run(self, stage, feeds):
            out = self.runner.run(stage, feeds)
            if stage == "future_planner":
                out = {**out, "action": out["action"].copy()}
                out["action"][0, 2:2 + 2 * p:2] += 0.05  # every waypoint 5 cm further ahead
            return out

    reference = TorchRunner(stages)
    report = run_ladder(CFG, reference, Further(TorchRunner(stages)), sequences, precision="int8")
    frames = sum(map(len, sequences))
    assert report.map_steps_apart == frames * (CFG.future_steps - 1)  # every step after the first FMP plan
    assert report.drift_map[1:] == [0.0] * (CFG.future_steps - 1)
    assert report.agreement["rollout plan mode"] == 1.0
    exact = run_ladder(CFG, reference, Further(TorchRunner(stages)), sequences)
    assert exact.map_steps_apart == 0 and not exact.passed  # fp32 is held to everything


def test_failed_export_leaves_no_manifest(tmp_path, monkeypatch):
    import sparseworld.export.artifacts as artifacts

    class Broken:
        def __init__(self, *a, **k):
            self.inner = OrtRunner(*a, **k)

        def run(self, stage, feeds):
            out = self.inner.run(stage, feeds)
            return {k: v + 1.0 if v.dtype == np.float32 else v for k, v in out.items()}

    monkeypatch.setattr(artifacts, "OrtRunner", Broken)
    (tmp_path / MANIFEST).write_text("{}")  # a previous export's manifest must not survive
    result = export_artifacts(CFG, build_stages(CFG), tmp_path, [NUSCENES], {"random_init": 0}, val_scenes=1,
                              val_frames=2, log=lambda s: None)
    assert not result.passed and "FAIL" in result.table
    assert not (tmp_path / MANIFEST).exists() and (tmp_path / FAILED).exists()
    with pytest.raises(ArtifactError, match="manifest.json: file: missing"):
        load_manifest(tmp_path)


@pytest.mark.parametrize("breakage,match", [
    ("hash", r"dreamer_step\.onnx: sha256: does not match"),
    ("version", r"manifest\.json: format_version: is 99"),
    ("missing_stage", r"manifest\.json: stages\.fp32: missing stage\(s\) \['motion_refiner'\]"),
    ("input_names", r"manifest\.json: stages\.fp32\.baseline_head\.inputs: differs"),
    ("outside", r"manifest\.json: stages\.fp32\.planning_refiner\.file: '\.\./x\.onnx' points outside"),
    ("truncated", r"future_planner\.onnx: onnx: onnxruntime cannot load it"),
    ("config_key", r"manifest\.json: config: model config: unknown keys \['bogus'\]"),
    ("entry", r"manifest\.json: stages\.fp32\.dreamer_step: must be an entry \(file, sha256, interface\), got str"),
    ("table", r"manifest\.json: stages\.fp32: must map stages to their entries, got list"),
    ("file_type", r"manifest\.json: stages\.fp32\.planning_refiner\.file: must be a file name, got 7"),
    ("specs", r"manifest\.json: stages\.fp32\.dreamer_step\.outputs: must be a list of \{name, shape, dtype\}"),
    ("versions", r"manifest\.json: versions: must map packages to their versions"),
    ("fast_null", r"manifest\.json: fast_path: must be \{topk_agents, stages"),
])
def test_broken_artifacts_are_refused_naming_file_and_field(exported, tmp_path, breakage, match):
    out, _, _ = exported
    dst, data = _copy(out, tmp_path)
    fp32 = data["stages"]["fp32"]
    if breakage == "hash":
        (dst / "dreamer_step.onnx").write_bytes((dst / "dreamer_step.onnx").read_bytes() + b"\0")
    elif breakage == "version":
        data["format_version"] = 99
    elif breakage == "missing_stage":
        del fp32["motion_refiner"]
    elif breakage == "input_names":
        fp32["baseline_head"]["inputs"][0]["name"] = "anchors"
    elif breakage == "outside":
        fp32["planning_refiner"]["file"] = "../x.onnx"
    elif breakage == "truncated":
        blob = (dst / "future_planner.onnx").read_bytes()
        (dst / "future_planner.onnx").write_bytes(blob[: len(blob) // 3])
        fp32["future_planner"]["sha256"] = sha256_file(dst / "future_planner.onnx")
    elif breakage == "config_key":
        data["config"]["bogus"] = 1
    elif breakage == "entry":
        fp32["dreamer_step"] = "x"
    elif breakage == "table":
        data["stages"]["fp32"] = list(fp32)
    elif breakage == "file_type":
        fp32["planning_refiner"]["file"] = 7
    elif breakage == "specs":
        fp32["dreamer_step"]["outputs"] = ["next_agent_anchor"]
    elif breakage == "versions":
        data["versions"] = "1.0"
    elif breakage == "fast_null":
        data["fast_path"] = None
    (dst / MANIFEST).write_text(json.dumps(data))
    with pytest.raises(ArtifactError, match=match):
        OrtRunner(load_manifest(dst))


def test_long_attention_is_exported_in_query_blocks_with_the_same_output(tmp_path):
    """Over 2 * QUERY_BLOCK queries the graph holds one Attention node per block; PyTorch runs
    one fused call; both give the same output."""
    import contextlib
    import io

    import onnx
    import onnxruntime as ort
    import torch

    from sparseworld.export.onnx_export import DEFAULT_OPSET, quiet_logs
    from sparseworld.models.layers import QUERY_BLOCK, Attention
    from sparseworld.runtime.sessions import session_options

    torch.manual_seed(0)
    attn = Attention(16, 2).eval()
    n = 2 * QUERY_BLOCK + 9
    x = torch.randn(1, n, 16)
    keep = torch.rand(1, n) < 0.2
    keep[:, 0] = True
    path = tmp_path / "attention.onnx"
    with contextlib.redirect_stdout(io.StringIO()), quiet_logs("torch.onnx", "onnxscript"):
        torch.onnx.export(attn, (x, x, x, keep), str(path), dynamo=True, opset_version=DEFAULT_OPSET, verbose=False)
    assert sum(node.op_type == "Attention" for node in onnx.load(str(path)).graph.node) == 3
    sess = ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])
    got = sess.run(None, dict(zip([i.name for i in sess.get_inputs()], (x.numpy(), x.numpy(), x.numpy(),
                                                                       keep.numpy()))))[0]
    with torch.no_grad():
        np.testing.assert_allclose(got, attn(x, x, x, keep).numpy(), atol=1e-5)


def test_fast_path_export_validates_its_k_slot_graphs_and_the_runtime_runs_it(tmp_path):
    """--fast-topk: the K-slot graphs are exported, rung 1 compares them with the K-slot PyTorch
    modules on a real fast rollout's inputs (exactly, fp32), and Runtime(fast_path=True) runs it."""
    from sparseworld.runtime.frames import build_frame, keyframe_steps
    from sparseworld.runtime.runtime import Runtime
    from sparseworld.runtime.scenes import load_scene

    k = 16
    result = export_artifacts(CFG, build_stages(CFG, seed=0), tmp_path, [NUSCENES], {"random_init": 0},
                              val_scenes=1, val_frames=3, fast_topk=k, log=lambda s: None)
    assert result.passed, result.table
    manifest = load_manifest(tmp_path)
    fast = manifest.data["validation"]["fast-fp32"]
    assert fast["passed"]
    for stage in ("dreamer_step", "future_planner"):
        assert fast["stages"][stage]["max_abs"] <= 1e-4 and fast["stages"][stage]["min_cosine"] >= 0.99999
        assert manifest.data["fast_path"]["stages"]["fp32"][stage]["inputs"][0]["shape"][1] == k
    rt = Runtime.from_artifacts(tmp_path, threads=1, fast_path=True)
    scene = load_scene(sorted(NUSCENES.glob("*.pkl"))[0])
    for step in keyframe_steps(scene)[:2]:
        r = rt.step(build_frame(scene, int(step), CFG.frame_config(ground_truth=False)))
        assert np.isfinite(r.plan).all() and r.forecast_agents.anchors.shape[1] == CFG.num_agents


def test_weights_read_through_a_shared_transpose_are_stored_transposed():
    """A weight two MatMuls read through one Transpose (what the exporter emits for a layer applied
    twice) becomes a transposed initializer both read directly; the outputs are unchanged."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from sparseworld.export.onnx_export import fold_weight_transposes

    w = np.arange(12, dtype=np.float32).reshape(3, 4)
    nodes = [helper.make_node("Transpose", ["w"], ["wt"], perm=[1, 0]),
             helper.make_node("MatMul", ["a", "wt"], ["y1"]), helper.make_node("MatMul", ["b", "wt"], ["y2"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT, [2, 4]) for n in "ab"],
                              [helper.make_tensor_value_info(n, TensorProto.FLOAT, [2, 3]) for n in ("y1", "y2")],
                              [numpy_helper.from_array(w, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    feeds = {"a": np.ones((2, 4), np.float32), "b": np.arange(8, dtype=np.float32).reshape(2, 4)}
    before = ort.InferenceSession(model.SerializeToString()).run(None, feeds)
    assert fold_weight_transposes(model) == 1
    assert [n.op_type for n in model.graph.node] == ["MatMul", "MatMul"]
    assert [i.name for i in model.graph.initializer] == ["wt"] and list(model.graph.initializer[0].dims) == [4, 3]
    after = ort.InferenceSession(model.SerializeToString()).run(None, feeds)
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)


def test_every_weight_matmul_of_an_exported_stage_reads_a_constant(exported):
    """So that the int8 pass can quantize them all (it skips a MatMul whose weight is computed)."""
    folder = exported[0]
    for stage in ("baseline_head", "dreamer_step", "future_planner", "motion_refiner"):
        model = onnx.load(str(folder / f"{stage}.onnx"))
        weights = {w.name for w in model.graph.initializer}
        transposed = [n.name for n in model.graph.node if n.op_type == "Transpose" and n.input[0] in weights]
        assert not transposed, (stage, transposed)
