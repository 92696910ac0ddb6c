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

SUBCOMMANDS = ["data", "train", "export", "run", "eval", "bench", "demo"]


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
    dropped = sum(x["dropped"]["agents"] for x in lines)
    assert dropped > 0 and all(x["agents"] <= 64 for x in lines)
    captured = capsys.readouterr()
    assert f"warning: {dropped} agents and 0 map elements in range did not fit the model's slots" in captured.err
    assert "39 frames of 1 scenes; ATS chose" in captured.out
    assert (out / "scene-0061.gif").read_bytes()[:3] == b"GIF" and len(list(out.glob("*.png"))) == 2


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
