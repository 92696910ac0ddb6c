"""The ``sparseworld`` command: help everywhere, data check tables and exit codes."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from conftest import NGSIM_TRAIN, NUSCENES, NUSCENES_0061
from sparseworld.cli import build_parser, main
from sparseworld.runtime.scenes import read_pickle, write_scene

SUBCOMMANDS = ["data", "train", "export", "run", "parity", "eval", "bench", "demo"]


@pytest.mark.parametrize("argv", [[c] for c in SUBCOMMANDS] + [["data", "check"], ["data", "sumo"], ["data", "show"]])
def test_every_subcommand_has_help(argv, capsys):
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args(argv + ["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: sparseworld " + " ".join(argv)) and len(text.splitlines()) >= 4


def test_data_check_prints_a_table_for_the_shipped_scenes(capsys):
    assert main(["data", "check", str(NUSCENES), str(NGSIM_TRAIN)]) == 0
    out = capsys.readouterr().out
    assert "scene-0061" in out and "10 scenes (mean)" in out and "67 scenes (mean)" in out
    assert "10 valid, 0 invalid" in out and "67 valid, 0 invalid" in out


def test_data_check_exits_non_zero_and_names_the_bad_scene(tmp_path, capsys):
    shutil.copy(NUSCENES_0061, tmp_path / "good.pkl")
    raw = read_pickle(NUSCENES_0061)
    raw["tracks"]["ego"]["state"]["heading"][3] = float("nan")
    write_scene(raw, tmp_path / "bad.pkl")
    assert main(["data", "check", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "INVALID scene 'scene-0061' (bad.pkl): tracks['ego'].state.heading: non-finite value at valid step 3" in out
    assert "1 valid, 1 invalid" in out


def test_data_check_lists_each_scene_s_notes(tmp_path, capsys):
    raw = read_pickle(NUSCENES_0061)
    next(t for k, t in raw["tracks"].items() if k != "ego")["type"] = "UNSET"
    write_scene(raw, tmp_path / "unset.pkl")
    assert main(["data", "check", str(tmp_path)]) == 0
    assert "note scene-0061: 1 tracks of type UNSET read as OTHER" in capsys.readouterr().out


def test_data_check_on_a_missing_folder(tmp_path, capsys):
    assert main(["data", "check", str(tmp_path / "nope")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_data_show_draws_a_png(tmp_path):
    out = tmp_path / "f.png"
    assert main(["data", "show", str(NUSCENES_0061), "--noise", "camera", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_data_show_refuses_a_time_outside_the_scene_and_makes_the_out_folder(tmp_path, capsys):
    assert main(["data", "show", str(NUSCENES_0061), "--time", "500", "--out", str(tmp_path / "f.png")]) == 1
    assert "--time 500.0: outside the scene's [0, 19.0] s" in capsys.readouterr().err
    out = tmp_path / "new" / "folder" / "f.png"
    assert main(["data", "show", str(NUSCENES_0061), "--time", "3", "--out", str(out)]) == 0 and out.is_file()


def test_data_check_points_at_subfolders_that_hold_the_scenes(tmp_path, capsys):
    (tmp_path / "train").mkdir()
    shutil.copy(NUSCENES_0061, tmp_path / "train")
    assert main(["data", "check", str(tmp_path)]) == 1
    assert "holds no scene files (*.pkl); its subfolders train do: name them" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["export", "--out", "x", "--val-frames", "0"], "argument --val-frames: must be at least 1, got 0"),
    (["export", "--out", "x", "--val-scenes", "-1"], "argument --val-scenes: must be at least 1, got -1"),
    (["export", "--out", "x", "--opset", "12"], "argument --opset: must be at least 17, got 12"),
    (["export", "--out", "x", "--fast-topk", "0"], "argument --fast-topk: must be at least 1, got 0"),
    (["run", "--artifacts", "a", "--scenes", "s", "--out", "o", "--every", "-1"],
     "argument --every: must be at least 0, got -1"),
    (["run", "--artifacts", "a", "--scenes", "s", "--out", "o", "--threads", "0"],
     "argument --threads: must be at least 1, got 0"),
    (["parity", "--artifacts", "a", "--out", "o", "--frames", "0"], "argument --frames: must be at least 1, got 0"),
    (["bench", "--artifacts", "a", "--out", "o", "--memory-runs", "0"], "argument --memory-runs: must be at least 1"),
    (["data", "sumo", "--out", "o", "--scenes", "0"], "argument --scenes: must be at least 1, got 0"),
    (["export", "--out", "x", "--val-frames", "two"], "argument --val-frames: not an integer: 'two'"),
])
def test_counts_out_of_range_are_refused_when_the_options_are_read(argv, message, capsys):
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2 and message in capsys.readouterr().err


def test_export_refuses_more_fast_path_slots_than_the_model_has_before_exporting(tmp_path):
    pytest.importorskip("torch")
    from sparseworld.export.artifacts import export_artifacts
    from sparseworld.runtime.config import get_config
    from sparseworld.runtime.errors import SparseWorldError
    cfg = get_config("tiny")
    with pytest.raises(SparseWorldError, match=r"--fast-topk 65: K must be in \[1, 64\], the agent slots of config "
                                               r"'tiny'"):
        export_artifacts(cfg, {}, tmp_path / "a", [NUSCENES], {}, fast_topk=65)
    with pytest.raises(SparseWorldError, match=r"validation needs at least 1 scene and 1 frame"):
        export_artifacts(cfg, {}, tmp_path / "a", [NUSCENES], {}, val_frames=0)
    assert not (tmp_path / "a").exists()


def test_eval_refuses_weights_no_chosen_predictor_uses(tmp_path, capsys):
    assert main(["eval", "--scenes", str(NUSCENES_0061), "--out", str(tmp_path / "e"), "--artifacts", "x"]) == 1
    assert "--artifacts is for --predictor runtime, which is not among --predictor" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_parity_names_a_missing_checkpoint(tiny_artifacts, tmp_path, capsys):
    missing = tmp_path / "nope.safetensors"
    assert main(["parity", "--artifacts", str(tiny_artifacts[0]), "--checkpoint", str(missing), "--out",
                 str(tmp_path / "p")]) == 1
    assert f"artifact {missing}: checkpoint: not found" in capsys.readouterr().err


def test_run_refuses_a_file_as_its_out_folder(tiny_artifacts, tmp_path, capsys):
    (tmp_path / "f.png").write_bytes(b"x")
    assert main(["run", "--artifacts", str(tiny_artifacts[0]), "--scenes", str(NUSCENES_0061), "--out",
                 str(tmp_path / "f.png")]) == 1
    assert f"--out {tmp_path / 'f.png'}: is a file, not a folder" in capsys.readouterr().err


def test_artifacts_from_other_code_get_a_warning(tiny_artifacts, capsys):
    from sparseworld.cliargs import warn_if_stale
    from sparseworld.runtime.manifest import load_manifest
    manifest = load_manifest(tiny_artifacts[0])
    warn_if_stale(manifest)
    assert capsys.readouterr().err == ""
    manifest.data["versions"] = {**manifest.data["versions"], "sparseworld_source": "ab" * 32}
    warn_if_stale(manifest)
    err = capsys.readouterr().err
    assert err.startswith(f"warning: {manifest.folder} was exported by other code") and "source abababababab" in err


def test_console_script_runs():
    exe = shutil.which("sparseworld", path=str(__import__("pathlib").Path(sys.executable).parent))
    assert exe, "the sparseworld console script is not installed next to this python"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("sparseworld ")


def test_run_streams_a_scene_and_reports_what_did_not_fit(tiny_artifacts, tmp_path, capsys):
    # the tiny model's 64 agent slots cannot hold scene-0061's busiest frames (up to 147 agents in range)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copy(NUSCENES_0061, scenes)
    out = tmp_path / "run"
    assert main(["run", "--artifacts", str(tiny_artifacts[0]), "--scenes", str(scenes), "--out", str(out),
                 "--noise", "oracle", "--every", "20"]) == 0
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(lines) == 39 and {x["scene"] for x in lines} == {"scene-0061"}
    assert all(x["selected"] in x["candidates"] and len(x["plan"]) == 6 for x in lines)
    assert all(x["perception"] == {"missed_agents": 0, "false_positives": 0, "missed_map": 0} for x in lines)  # oracle
    dropped = sum(x["dropped"]["agents"] for x in lines)
    assert dropped > 0 and all(x["agents"] <= 64 for x in lines)
    captured = capsys.readouterr()
    assert f"warning: {dropped} agents and 0 map elements in range did not fit the model's slots" in captured.err
    assert "39 frames of 1 scenes; ATS chose" in captured.out
    assert (out / "scene-0061.gif").read_bytes()[:3] == b"GIF" and len(list(out.glob("*.png"))) == 2
    assert "pictures: 2 PNG files in" in captured.out
    # again into the same folder without pictures: the first run's are gone, not mixed in; others stay
    (out / "IMG_001.png").write_bytes(b"x")
    (out / "holiday.gif").write_bytes(b"x")
    assert main(["run", "--artifacts", str(tiny_artifacts[0]), "--scenes", str(scenes), "--out", str(out),
                 "--noise", "oracle", "--every", "0"]) == 0
    assert sorted(f.name for f in out.glob("*.png")) + sorted(f.name for f in out.glob("*.gif")) == \
        ["IMG_001.png", "holiday.gif"]
    capsys.readouterr()
    # camera-like noise: what it missed and made up is counted per frame and in total
    assert main(["run", "--artifacts", str(tiny_artifacts[0]), "--scenes", str(scenes), "--out", str(out),
                 "--every", "0"]) == 0
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    total = {k: sum(x["perception"][k] for x in lines) for k in ("missed_agents", "false_positives", "missed_map")}
    assert total["missed_agents"] > 0 and total["false_positives"] > 0
    assert (f"perception stand-in: {total['missed_agents']} agents and {total['missed_map']} map elements missed, "
            f"{total['false_positives']} false positives") in capsys.readouterr().out
    # --frames: the first keyframes only, the same results as the full run's first lines
    assert main(["run", "--artifacts", str(tiny_artifacts[0]), "--scenes", str(scenes), "--out", str(out),
                 "--every", "0", "--frames", "3"]) == 0
    first = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [x["step"] for x in first] == [x["step"] for x in lines[:3]]
    assert [x["plan"] for x in first] == [x["plan"] for x in lines[:3]]
    assert "3 frames of 1 scenes" in capsys.readouterr().out


def test_the_export_digest_covers_the_graphs_code_and_not_the_training_code():
    from sparseworld.paths import export_source_files
    names = {f"{p}:{f.name}" for p, f in export_source_files()}
    assert {"sparseworld.models:stages.py", "sparseworld.models:layers.py", "sparseworld.export:onnx_export.py",
            "sparseworld.runtime:contracts.py"} <= names
    assert not {"sparseworld.models:loop.py", "sparseworld.models:losses.py", "sparseworld.runtime:rollout.py"} & names


def test_the_demo_reuses_a_cached_export_only_from_the_same_code(tiny_artifacts, tmp_path):
    # same weights and package version but other model or export code (the forecast mode, say):
    # the cached graphs are stale and are exported again
    from sparseworld.cmd_demo import reusable
    from sparseworld.paths import export_source_digest
    folder = tmp_path / "artifacts-small-random-init-0"
    shutil.copytree(tiny_artifacts[0], folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["versions"]["sparseworld_source"] == export_source_digest()
    assert reusable(folder, None) and not reusable(folder, "0" * 64)  # other weights
    manifest["versions"]["sparseworld_source"] = "0" * 64
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert not reusable(folder, None)
