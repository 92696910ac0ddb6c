"""``sparseworld eval`` on real nuScenes-mini scenes: outputs, report layout, predictor errors."""
from __future__ import annotations

import json
import shutil

import pytest

from conftest import NUSCENES
from sparseworld.cli import main
from sparseworld.evaluation.report import capacity_cuts, markdown
from sparseworld.runtime.noise import NoiseConfig

TWO_SCENES = ("sd_nuscenes_scene-0061.pkl", "sd_nuscenes_scene-0103.pkl")


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scenes")
    for name in TWO_SCENES:
        shutil.copy(NUSCENES / name, folder / name)
    return folder


@pytest.fixture(scope="module")
def evaluated(two_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    assert main(["eval", "--scenes", str(two_scenes), "--out", str(out)]) == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_eval_writes_metrics_report_and_plot(evaluated):
    out, metrics = evaluated
    assert metrics["setup"]["scenes"] == ["scene-0061", "scene-0103"] and metrics["setup"]["frames"] == 79
    assert list(metrics["methods"]) == ["copy-paste", "projection", "const-vel"]
    assert (out / "forecast_vs_horizon.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    for heading in ("### Agents, NDS", "### Agents, mAP", "### Map, mAP", "## Motion prediction", "## Planning"):
        assert heading in report
    nds = report.split("### Agents, NDS")[1].split("###")[0]
    assert "| method | 0.0 s | 0.5 s | 1.0 s | 1.5 s | 2.0 s | retention 2.0 s |" in nds
    const_vel = next(line for line in nds.splitlines() if line.startswith("| const-vel"))
    assert const_vel.count("**") == 2 * 6  # best at every horizon and in retention
    assert "ped_crossing" in report  # no crosswalks in these scenes: skipped and said so


def test_eval_numbers_make_sense(evaluated):
    methods = evaluated[1]["methods"]
    now = {n: m["forecast"]["agents"][0] for n, m in methods.items()}
    in_2s = {n: m["forecast"]["agents"][-1] for n, m in methods.items()}
    assert all(r["mAP"] == pytest.approx(1.0) and r["NDS"] == pytest.approx(1.0) for r in now.values())  # oracle
    assert in_2s["const-vel"]["NDS"] > in_2s["projection"]["NDS"] > in_2s["copy-paste"]["NDS"]
    assert in_2s["projection"]["mAP"] != in_2s["copy-paste"]["mAP"]  # the ego moves in these scenes
    kept = methods["const-vel"]["forecast"]["retention"]["agents_NDS"][-1]
    assert kept == pytest.approx(100 * in_2s["const-vel"]["NDS"])
    assert methods["const-vel"]["motion"]["car"]["EPA"] > 0.5
    plan = methods["const-vel"]["planning"]
    assert 0.0 < plan["selected"]["L2"]["1s"] < plan["selected"]["L2"]["3s"] < 3.0
    assert methods["copy-paste"]["motion"] is None and methods["copy-paste"]["planning"] is None


def test_camera_noise_degrades_the_inputs_but_not_the_truth(two_scenes, tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(two_scenes / TWO_SCENES[1], one / TWO_SCENES[1])
    assert main(["eval", "--predictor", "copy-paste", "--scenes", str(one), "--out", str(tmp_path / "o"),
                 "--noise", "camera"]) == 0
    result = json.loads((tmp_path / "o" / "metrics.json").read_text())
    now = result["methods"]["copy-paste"]["forecast"]["agents"][0]
    assert result["setup"]["noise"]["miss_rate"] > 0
    assert 0.3 < now["mAP"] < 0.95 and now["mATE"] > 0.05  # noisy detections against exact truth


def test_eager_defaults_to_the_shipped_checkpoint(two_scenes, tmp_path, monkeypatch):
    from sparseworld.evaluation import harness
    from sparseworld.paths import shipped_checkpoint
    asked = {}

    def fake(name, weights):
        asked[name] = weights
        raise harness.PredictorUnavailable("stop here")
    monkeypatch.setattr(harness, "make_predictor", fake)
    assert main(["eval", "--predictor", "eager", "--scenes", str(two_scenes), "--out", str(tmp_path / "o")]) == 2
    assert asked["eager"]["checkpoint"] == shipped_checkpoint("small")


@pytest.mark.parametrize("argv, code, needs", [
    (["--predictor", "copy-paste", "runtime"], 2, "--predictor runtime needs the exported ONNX artifacts"),
    (["--predictor", "eager", "--checkpoint", "model.safetensors"], 1, "model.safetensors: file: checkpoint not found"),
    (["--predictor", "runtime", "--artifacts", "nowhere"], 1, "nowhere/manifest.json: file: missing"),
])
def test_model_predictors_say_what_they_need(argv, code, needs, two_scenes, tmp_path, capsys):
    assert main(["eval", *argv, "--scenes", str(two_scenes), "--out", str(tmp_path / "o")]) == code
    err = capsys.readouterr().err
    assert err.startswith("sparseworld eval: ") and needs in err
    assert not (tmp_path / "o").exists()


def test_eval_on_a_missing_folder_fails_cleanly(tmp_path, capsys):
    assert main(["eval", "--scenes", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_the_report_logs_colliding_plans_frame_by_frame():
    from sparseworld.evaluation.report import _collision_log

    hit = {"frame": "scene-1 at 2.0 s", "candidate": "base", "vad_s": [], "box_s": [2.5, 3.0]}
    methods = {"eager": {"planning": {"base": {}, "selected": {}, "collisions": [
                   hit, {**hit, "candidate": "selected", "vad_s": [3.0], "box_s": [3.0]}]}},
               "copy-paste": {"planning": None}, "const-vel": {"planning": {"selected": {}, "collisions": []}}}
    rows = [line for line in _collision_log(methods) if line.startswith("| eager")]
    assert rows == ["| eager | scene-1 at 2.0 s | – / 2.5, 3 | n/a | n/a | 3 / 3 |"]
    assert _collision_log({"const-vel": methods["const-vel"]}) == []  # no collisions: no section


def test_a_model_method_gets_the_interval_of_its_smallest_forecast_margin(two_scenes):
    """Constant velocity under another name stands in for a model: its map is projection's, so its
    smallest margin is 0 (the map) on every resample too."""
    from sparseworld.evaluation.harness import evaluate
    from sparseworld.evaluation.references import constant_velocity, projection

    predictors = {"projection": projection, "stand-in": constant_velocity}
    methods = evaluate([two_scenes], predictors, progress=False)["methods"]
    assert methods["stand-in"]["forecast_margin_interval"] == [0.0, 0.0]
    assert "forecast_margin_interval" not in methods["projection"]


def test_eval_counts_what_capacity_cuts(two_scenes, tiny_artifacts):
    # frames of 12 map slots leave true map elements out (not scored); the tiny model's 64
    # agent slots cut its inputs in scene-0061's busy frames: both counted, as the frames say
    from sparseworld.evaluation import EvalConfig, evaluate
    from sparseworld.runtime.frames import FrameConfig, build_frame, keyframe_steps
    from sparseworld.runtime.predictor import RuntimePredictor
    from sparseworld.runtime.runtime import Runtime
    from sparseworld.runtime.scenes import load_scene, scene_files
    frame_cfg = FrameConfig(num_map_slots=12)
    runtime = Runtime.from_artifacts(tiny_artifacts[0])
    predictor = RuntimePredictor(runtime)
    results = evaluate([two_scenes], {"tiny": predictor}, EvalConfig(frame=frame_cfg), progress=False)
    frames = [build_frame(s, int(t), frame_cfg) for s in map(load_scene, scene_files(two_scenes))
              for t in keyframe_steps(s, frame_cfg)]
    beyond = results["setup"]["truth_beyond_capacity"]
    assert beyond == {"agents": 0, "map": sum(f.map.dropped for f in frames)} and beyond["map"] > 0
    cut = sum(max(0, int(f.agents.mask.sum()) - runtime.cfg.num_agents) for f in frames)
    assert results["methods"]["tiny"]["inputs_cut"] == {"agents": cut, "map": 0} and cut > 0
    report = markdown(results)
    assert f"- from the ground truth (not scored): 0 agents, {beyond['map']} map elements" in report
    assert f"- from tiny's inputs, to fit its slots: {cut} agents, 0 map elements" in report
    assert [who for who, _ in capacity_cuts(results)] == ["the ground truth (not scored)",
                                                          "tiny's inputs, to fit its slots"]
    # noisy inputs have drops of their own; the same predictor again counts only the new run's cuts
    noisy = evaluate([two_scenes], {"tiny": predictor}, EvalConfig(frame_cfg, NoiseConfig.camera_like(0)),
                     progress=False)
    inputs = [build_frame(s, int(t), frame_cfg, NoiseConfig.camera_like(0))
              for s in map(load_scene, scene_files(two_scenes)) for t in keyframe_steps(s, frame_cfg)]
    assert noisy["setup"]["inputs_beyond_capacity"] == {"agents": 0, "map": sum(f.map.dropped for f in inputs)}
    assert noisy["methods"]["tiny"]["inputs_cut"]["agents"] == sum(
        max(0, int(f.agents.mask.sum()) - runtime.cfg.num_agents) for f in inputs)
    assert "the noisy inputs" in [who for who, _ in capacity_cuts(noisy)]
