"""onnxruntime sessions of the exported stages, checked against the manifest at load."""
from __future__ import annotations

import functools

import numpy as np
import onnxruntime as ort

from .contracts import CONTRACTS
from .errors import ArtifactError
from .manifest import FAST_STAGES, Manifest

_ORT_TYPES = {"float32": "tensor(float)", "int64": "tensor(int64)", "bool": "tensor(bool)"}


# onnxruntime memory for the stages' intermediate tensors: "shared" (default) one arena in
# onnxruntime's environment that every stage session allocates from, "off" malloc per tensor,
# "session" each session's own arena with memory patterns (onnxruntime's own default)
ARENA_MODES = ("shared", "off", "session")


@functools.cache
def _register_shared_arena() -> None:
    """Register the shared CPU arena with onnxruntime's environment, once per process; only
    sessions created with ``session.use_env_allocators`` use it."""
    info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, -1, -1, -1))  # onnxruntime's arena defaults


def session_options(threads: int | None = None, arena: str = "shared") -> ort.SessionOptions:
    """Sequential execution, full graph optimisation, ``threads`` intra-op threads (None: all cores).

    Sequential because the stages' independent branches are small: in a probe on a 2-core CPU
    onnxruntime's parallel mode (2 inter-op threads, 1 or 2 intra-op) ran the fast path's
    dreamer slower than sequential execution.

    ``arena`` (one of ``ARENA_MODES``): where intermediate tensors live. Measured on the paper
    config (``sparseworld bench``: runtime-fp32, -no-arena and -arena): one arena shared by the
    stages has the lowest peak memory at the same latency (within noise); malloc per tensor leaves the freed
    tensors of one stage as heap holes the next cannot always reuse; per-session arenas with
    memory patterns each keep their stage's peak.
    """
    if arena not in ARENA_MODES:
        raise ValueError(f"arena must be one of {ARENA_MODES}, got {arena!r}")
    opts = ort.SessionOptions()
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = threads or 0
    opts.inter_op_num_threads = 1
    opts.enable_cpu_mem_arena = arena != "off"
    opts.enable_mem_pattern = arena == "session"
    if arena == "shared":
        _register_shared_arena()
        opts.add_session_config_entry("session.use_env_allocators", "1")
    opts.log_severity_level = 3
    # denormals flushed to zero: masked attention keys (bias -1e9) otherwise drive the int8 and
    # fp32 kernels into slow denormal arithmetic
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    # each stage has its own intra-op pool; without this its threads keep spinning after a run
    # and steal the cores from the next stage (figures: README, the runtime)
    opts.add_session_config_entry("session.force_spinning_stop", "1")
    return opts


class OrtRunner:
    """One onnxruntime session per stage; a stage without a graph of ``precision`` falls back to fp32."""

    def __init__(self, manifest: Manifest, precision: str = "fp32", threads: int | None = None, arena: str = "shared",
                 fast: bool = False):
        """``fast``: the dreamer and FMP graphs of the fast path (top-K agent slots; see fastpath.py)."""
        where = manifest.folder / "manifest.json"
        if precision not in manifest.precisions:
            raise ArtifactError(str(where), "stages", f"no {precision} graphs (have {list(manifest.precisions)}); "
                                f"export with --precision {precision}")
        if fast and precision not in manifest.fast_precisions():
            raise ArtifactError(str(where), "fast_path", f"no {precision} fast-path graphs; export with --fast-topk K"
                                + (" --precision int8" if precision == "int8" else ""))
        opts = session_options(threads, arena)
        self.sessions: dict[str, ort.InferenceSession] = {}
        self.files: dict[str, str] = {}
        for stage, contract in CONTRACTS.items():
            use_fast = fast and stage in FAST_STAGES
            cfg = manifest.fast_config if use_fast else manifest.config
            table = manifest.data["fast_path"]["stages"] if use_fast else manifest.data["stages"]
            p = precision if stage in table[precision] else "fp32"
            file = manifest.stage_file(stage, p, use_fast)
            try:
                sess = ort.InferenceSession(str(file), opts, providers=["CPUExecutionProvider"])
            except Exception as exc:  # onnxruntime raises its own exception types
                raise ArtifactError(str(file), "onnx", f"onnxruntime cannot load it: {exc}") from exc
            for side, specs, nodes in (("input", contract.inputs, sess.get_inputs()),
                                       ("output", contract.outputs, sess.get_outputs())):
                got = [(n.name, list(n.shape), n.type) for n in nodes]
                want = [(t.name, list(t.resolve(cfg)), _ORT_TYPES[t.dtype]) for t in specs]
                if got != want:
                    diff = next(((g, w) for g, w in zip(got, want) if g != w), (got, want))
                    raise ArtifactError(str(file), f"{side}s", f"graph has {diff[0]}, the contract says {diff[1]}")
            self.sessions[stage] = sess
            self.files[stage] = str(file)
        self.output_names = {s: list(c.output_names) for s, c in CONTRACTS.items()}

    def run(self, stage: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.sessions[stage].run(self.output_names[stage], feeds)
        return dict(zip(self.output_names[stage], out))
