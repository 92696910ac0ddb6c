"""Layout rules: the runtime is torch-free, and everything installs under ``sparseworld.``."""
from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import BLOCK_TORCH, NUSCENES_0061

ROOT = Path(__file__).resolve().parent.parent
RUNTIME_DEPS = {"numpy", "onnxruntime", "fcl"}

def test_runtime_imports_and_works_without_torch():
    code = BLOCK_TORCH + f"""
try:
    import torch
except ImportError:
    pass
else:
    raise SystemExit("the torch blocker does not work")
assert BLOCKED == ["torch"]
BLOCKED.clear()
import sparseworld.runtime as rt
from sparseworld.runtime.frames import build_frame
from sparseworld.runtime.noise import NoiseConfig
frame = build_frame(rt.load_scene({str(NUSCENES_0061)!r}), 50, noise=NoiseConfig.camera_like())
assert not BLOCKED, f"torch imports tried: {{BLOCKED}}"
print("agents", frame.agents.count)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) > 0


def test_the_benchmark_worker_of_the_dense_reference_runs_without_torch():
    """The dense reference's process must hold what the runtime's hold, or its memory (IM) would
    count torch's (it did: about 225 MB)."""
    code = BLOCK_TORCH + """
from pathlib import Path
from sparseworld.bench import worker
try:  # everything up to loading the graph (a torch import would raise ImportError here)
    worker.load_dense(Path("/nonexistent"), 1)
except ImportError:
    raise
except Exception as exc:
    assert "dense.onnx" in str(exc), exc
else:
    raise SystemExit("load_dense did not fail on a missing dense.onnx")
assert not BLOCKED, f"torch imports tried: {BLOCKED}"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("path", sorted((ROOT / "runtime").glob("**/*.py")), ids=lambda p: p.name)
def test_runtime_imports_only_numpy_onnxruntime_fcl(path):
    third_party = _imports(path) - set(sys.stdlib_module_names) - {"__future__"}
    assert third_party <= RUNTIME_DEPS, f"{path.name} imports {sorted(third_party - RUNTIME_DEPS)}"


def test_wheel_installs_everything_under_sparseworld(tmp_path):
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
                          "-q", "-w", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    wheel = next(tmp_path.glob("sparseworld-*.whl"))
    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert tops == {"sparseworld", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    names = zipfile.ZipFile(wheel).namelist()
    for pkg in ("runtime", "models", "export", "bench"):
        assert f"sparseworld/{pkg}/__init__.py" in names


def test_cli_works_on_a_runtime_only_install():
    """No torch, onnx, safetensors or matplotlib: --help and `data check` still work."""
    code = BLOCK_TORCH.replace('name == "torch" or name.startswith("torch.")',
                               'name.split(".")[0] in ("torch", "onnx", "safetensors", "matplotlib")') + f"""
from sparseworld.cli import main
try:
    main(["--help"])
except SystemExit as done:
    assert done.code == 0
else:
    raise SystemExit("--help did not exit")
assert main(["data", "check", {str(NUSCENES_0061.parent)!r}, "--quiet"]) == 0
assert not any(m.split(".")[0] in ("torch", "onnx", "matplotlib") for m in sys.modules)
assert not BLOCKED, f"imports tried: {{BLOCKED}}"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")
