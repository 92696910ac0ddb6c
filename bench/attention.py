"""Masked self-attention at the paper's token count, kernel by kernel: ``python -m sparseworld.bench.attention``.

Times one ``[1, H, N, Dh]`` self-attention with a key mask (the dreamer's shape: 1,001
tokens, 8 heads of 32) four ways, each checked against numpy for the same output:

- ``ort-attention``: onnxruntime running the one opset-23 ``Attention`` node that the exporter
  writes for ``scaled_dot_product_attention``;
- ``ort-attention-blocked``: the same in query blocks (``models.layers.masked_attention``,
  what the runtime's graphs contain);
- ``torch-sdpa``: PyTorch's fused CPU kernel;
- ``ort-mha-masked`` / ``ort-mha-unmasked``: onnxruntime's ``com.microsoft.MultiHeadAttention``
  with the key mask as ``key_padding_mask``, and without any mask (not what the model
  computes; the kernel's best case).

With ``--artifacts DIR`` it also profiles ``DIR/dreamer_step.onnx`` with onnxruntime's own
profiler and reports the share of kernel time per operator type.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import io
import json
import tempfile
import warnings
from pathlib import Path

import numpy as np

from sparseworld.bench.measure import median_ms


def _reference(q, k, v, keep):
    scores = q @ k.transpose(0, 1, 3, 2) / np.sqrt(q.shape[-1]) + np.where(keep, 0.0, -1e9)[:, None, None]
    w = np.exp(scores - scores.max(-1, keepdims=True))
    return (w / w.sum(-1, keepdims=True)) @ v


def _mha_model(b: int, n: int, d: int, heads: int, masked: bool):
    from onnx import TensorProto, helper
    ins = [helper.make_tensor_value_info(x, TensorProto.FLOAT, [b, n, d]) for x in "qkv"]
    if masked:
        ins.append(helper.make_tensor_value_info("m", TensorProto.INT32, [b, n]))
    node = helper.make_node("MultiHeadAttention", ["q", "k", "v", "", "m" if masked else ""], ["o"],
                            domain="com.microsoft", num_heads=heads)
    graph = helper.make_graph([node], "mha", ins, [helper.make_tensor_value_info("o", TensorProto.FLOAT, [b, n, d])])
    opsets = [helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)]
    return helper.make_model(graph, opset_imports=opsets)


def probe(tokens: int = 1001, heads: int = 8, head_dims: int = 32, threads: int = 2, repeats: int = 10,
          seed: int = 0, kept: float = 0.1) -> dict[str, dict[str, float]]:
    """``{kernel: {"ms": median, "max_err": vs numpy}}`` for one masked self-attention whose keys
    are kept with probability ``kept`` (the benchmark scene occupies about 10% of the slots)."""
    import onnxruntime as ort
    import torch
    import torch.nn.functional as F

    from sparseworld.models.layers import key_bias, masked_attention
    from sparseworld.runtime.sessions import session_options

    rng = np.random.default_rng(seed)
    q, k, v = (rng.standard_normal((1, heads, tokens, head_dims)).astype(np.float32) for _ in range(3))
    keep = rng.random((1, tokens)) < kept
    keep[:, 0] = True
    ref = _reference(q, k, v, keep)
    torch.set_num_threads(threads)
    tq, tk, tv, tkeep = map(torch.from_numpy, (q, k, v, keep))
    out = {}

    def sdpa(q_, k_, v_, keep_):
        return F.scaled_dot_product_attention(q_, k_, v_, attn_mask=key_bias(keep_, q_.shape[2]))

    with torch.no_grad():
        got = sdpa(tq, tk, tv, tkeep).numpy()
        out["torch-sdpa"] = {"ms": median_ms(lambda: sdpa(tq, tk, tv, tkeep), repeats),
                             "max_err": float(np.abs(got - ref).max())}

    class Graph(torch.nn.Module):
        def __init__(self, fn):
            super().__init__()
            self.fn = fn

        def forward(self, q_, k_, v_, keep_):
            return self.fn(q_, k_, v_, keep_)

    opts = session_options(threads)
    from sparseworld.export.onnx_export import DEFAULT_OPSET, quiet_logs
    for name, fn in (("ort-attention", sdpa), ("ort-attention-blocked", masked_attention)):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "attention.onnx"
            with contextlib.redirect_stdout(io.StringIO()), quiet_logs("torch.onnx", "onnxscript"), \
                    warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the exporter's deprecation notices
                torch.onnx.export(Graph(fn).eval(), (tq, tk, tv, tkeep), str(path), dynamo=True,
                                  opset_version=DEFAULT_OPSET, verbose=False)
            sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        feeds = dict(zip([i.name for i in sess.get_inputs()], (q, k, v, keep)))
        got = sess.run(None, feeds)[0]
        out[name] = {"ms": median_ms(functools.partial(sess.run, None, feeds), repeats),
                     "max_err": float(np.abs(got - ref).max())}

    packed = [x.transpose(0, 2, 1, 3).reshape(1, tokens, heads * head_dims) for x in (q, k, v)]
    for name, masked in (("ort-mha-masked", True), ("ort-mha-unmasked", False)):
        model = _mha_model(1, tokens, heads * head_dims, heads, masked)
        sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
        feeds = dict(zip("qkv", packed))
        if masked:
            feeds["m"] = keep.astype(np.int32)
        got = sess.run(None, feeds)[0].reshape(1, tokens, heads, head_dims).transpose(0, 2, 1, 3)
        want = ref if masked else _reference(q, k, v, np.ones_like(keep))
        out[name] = {"ms": median_ms(functools.partial(sess.run, None, feeds), repeats),
                     "max_err": float(np.abs(got - want).max())}
    return out


def random_feeds(sess, seed: int = 0) -> dict[str, np.ndarray]:
    """Inputs for every input of an onnxruntime session: masks mostly True, non-negative floats, zero ints."""
    rng = np.random.default_rng(seed)
    feeds = {}
    for i in sess.get_inputs():
        shape = [d if isinstance(d, int) else 1 for d in i.shape]
        if "bool" in i.type:
            feeds[i.name] = rng.random(shape) < 0.8
        elif "int" in i.type:
            feeds[i.name] = np.zeros(shape, np.int64)
        else:
            feeds[i.name] = np.abs(rng.standard_normal(shape)).astype(np.float32) * 0.1
    return feeds


def profile_graph(path: Path, threads: int = 2, calls: int = 3) -> dict[str, float]:
    """Share (%) of onnxruntime kernel time per operator type over ``calls`` runs of a graph on
    random inputs (masks mostly True, times non-negative)."""
    import onnxruntime as ort

    from sparseworld.runtime.sessions import session_options
    opts = session_options(threads)
    opts.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        opts.profile_file_prefix = str(Path(tmp) / "profile")
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        feeds = random_feeds(sess)
        for _ in range(calls):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"]
    total = sum(per_op.values()) or 1
    return {op: 100.0 * t / total for op, t in per_op.most_common()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tokens", type=int, default=1001)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--kept", type=float, default=0.1,
                   help="share of unmasked keys (default: 0.1, as in the bench scene)")
    p.add_argument("--artifacts", type=Path, default=None, help="also profile DIR/dreamer_step.onnx")
    a = p.parse_args()
    print(f"masked self-attention, 1 x 8 heads x {a.tokens} tokens x 32, {a.kept:.0%} of the keys kept, "
          f"{a.threads} threads (median ms):")
    for name, r in probe(a.tokens, threads=a.threads, repeats=a.repeats, kept=a.kept).items():
        print(f"  {name:21s} {r['ms']:8.2f} ms   max error vs numpy {r['max_err']:.1e}")
    if a.artifacts:
        print(f"{a.artifacts / 'dreamer_step.onnx'}: kernel time per operator type")
        for op, share in list(profile_graph(a.artifacts / "dreamer_step.onnx", a.threads).items())[:6]:
            print(f"  {op:20s} {share:5.1f}%")


if __name__ == "__main__":
    main()
