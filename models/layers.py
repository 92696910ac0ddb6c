"""Export-friendly building blocks: masked attention, FFN, MLPs, Fourier embeddings.

Attention is written with ``scaled_dot_product_attention`` and an additive float mask
with a large finite negative (never -inf), so that a row whose keys are all masked gives
finite (uniform) weights instead of NaN; every stage also keeps at least one valid key
per row by construction (the token itself, the ego, or a learned null token).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

MASKED = -1e9  # additive attention bias of a masked key
# Exported graphs split an attention of more than 2 * QUERY_BLOCK queries over as many keys
# (the dreamer's self-attentions) into blocks of QUERY_BLOCK query rows: onnxruntime's
# Attention kernel holds every head's full score matrix, and in blocks it needs a fraction of
# the memory at 1,001 tokens and ran faster on the earlier Xeon (on the AVX2 EPYC: within the
# noise; ``python -m sparseworld.bench.attention``). Few keys
# (the planners' top-k attentions) gain nothing from blocks. PyTorch's fused kernel is not blocked.
QUERY_BLOCK = 256


def key_bias(mask: torch.Tensor, queries: int) -> torch.Tensor:
    """Bool key mask ``[B, Lk]`` (True = attend) -> additive bias ``[B, 1, Lq, Lk]``.

    Expanded over the queries because onnxruntime's ``Attention`` op does not broadcast them.
    """
    return torch.where(mask, 0.0, MASKED)[:, None, None, :].expand(-1, 1, queries, -1)


def masked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
    """Scaled dot-product attention of ``[B, H, Lq, Dh]`` queries over keys kept by ``key_mask [B, Lk]``;
    in query blocks when exporting a large one (see ``QUERY_BLOCK``)."""
    lq = q.shape[2]
    if torch.onnx.is_in_onnx_export() and min(lq, k.shape[2]) > 2 * QUERY_BLOCK:
        return torch.cat([F.scaled_dot_product_attention(qb, k, v, attn_mask=key_bias(key_mask, qb.shape[2]))
                          for qb in q.split(QUERY_BLOCK, dim=2)], 2)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=key_bias(key_mask, lq))


class Attention(nn.Module):
    """Multi-head attention over masked keys (queries ``[B, Lq, D]``, keys ``[B, Lk, D]``)."""

    def __init__(self, dims: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.out = (nn.Linear(dims, dims) for _ in range(4))

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                key_mask: torch.Tensor) -> torch.Tensor:
        b, lq, d = query.shape
        lk = key.shape[1]
        h = self.heads
        q = self.q(query).reshape(b, lq, h, d // h).transpose(1, 2)  # [B, H, Lq, Dh]
        k = self.k(key).reshape(b, lk, h, d // h).transpose(1, 2)  # [B, H, Lk, Dh]
        v = self.v(value).reshape(b, lk, h, d // h).transpose(1, 2)
        o = masked_attention(q, k, v, key_mask)  # [B, H, Lq, Dh]
        return self.out(o.transpose(1, 2).reshape(b, lq, d))


class AttentionBlock(nn.Module):
    """Pre-norm residual attention: ``x + attn(norm(x) + pos, key + key_pos, key)``."""

    def __init__(self, dims: int, heads: int):
        super().__init__()
        self.norm = nn.LayerNorm(dims)
        self.attn = Attention(dims, heads)

    def forward(self, x, pos, key, key_pos, key_mask):
        q = self.norm(x) + pos
        return x + self.attn(q, key + key_pos, key, key_mask)


class FFN(nn.Module):
    """Pre-norm residual feed-forward block."""

    def __init__(self, dims: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dims), nn.Linear(dims, hidden), nn.ReLU(), nn.Linear(hidden, dims))

    def forward(self, x):
        return x + self.net(x)


def zero_init(layer: nn.Linear) -> nn.Linear:
    """Zero a linear layer's weight and bias (a residual branch or head that starts silent)."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def zero_last(head: nn.Sequential) -> nn.Sequential:
    """``head`` with its last linear layer zeroed (:func:`zero_init`)."""
    zero_init(head[-1])
    return head


def mlp(in_dims: int, out_dims: int, hidden: int | None = None, layers: int = 2) -> nn.Sequential:
    """SparseDrive's linear-ReLU-LayerNorm stack, ending in a plain linear layer."""
    hidden = hidden or max(in_dims, out_dims)
    mods: list[nn.Module] = []
    d = in_dims
    for _ in range(layers - 1):
        mods += [nn.Linear(d, hidden), nn.ReLU(), nn.LayerNorm(hidden)]
        d = hidden
    mods.append(nn.Linear(d, out_dims))
    return nn.Sequential(*mods)


class FourierEmbed(nn.Module):
    """Fourier features of a value vector, then a linear map (NeRF / Drive-OccWorld style).

    ``v / scale`` is expanded into ``[v, sin(2^k pi v), cos(2^k pi v)]`` for ``k < bands``.
    """

    def __init__(self, in_dims: int, out_dims: int, bands: int, scale: float):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(bands)) * math.pi / scale, persistent=False)
        self.scale = scale
        self.proj = nn.Linear(in_dims * (1 + 2 * bands), out_dims)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        x = v[..., None] * self.freqs  # [..., in, bands]
        feats = torch.cat([v / self.scale, torch.sin(x).flatten(-2), torch.cos(x).flatten(-2)], dim=-1)
        return self.proj(feats)


def gather_tokens(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows ``idx [B, k]`` of ``x [B, L, D]`` -> ``[B, k, D]`` (static k, exports as GatherElements)."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


def slot_context(ctx: torch.Tensor, ctx_pos: torch.Tensor, ctx_mask: torch.Tensor):
    """A per-slot temporal context ``[B, L, N, D]`` (positions likewise, mask ``[B, L, N]``), flattened
    once for every layer: values ``[B*N, L, D]``, keys (values plus positions) ``[B*N, L, D]`` and
    the mask ``[B*N, L]``."""
    b, length, n, d = ctx.shape
    return (ctx.transpose(1, 2).reshape(b * n, length, d), (ctx + ctx_pos).transpose(1, 2).reshape(b * n, length, d),
            ctx_mask.transpose(1, 2).reshape(b * n, length))


def slot_attention(block: AttentionBlock, x: torch.Tensor, pos: torch.Tensor, self_pos: torch.Tensor,
                   context) -> torch.Tensor:
    """Each token ``x [B, N, D]`` attends its own queue: itself, then its slot in every context frame.

    ``block``'s math (pre-norm query, keys = token + position, values = token, softmax over
    masked keys) written out for a queue of 1 + L keys, without concatenating the queue: the
    context's keys and values are projected once per layer and no ``[B*N, 1 + L, D]`` copies
    are made (they were most of the stages' peak memory). The token itself is always a valid
    key, so no row is fully masked (an empty cache included). The context is projected as
    ``[B*N*L, D]`` rows: on the 3-D view, torch.compile (inductor, frozen weights) made each
    projection a ``bmm`` over the weight copied once per slot (bench/README.md).
    """
    b, n, d = x.shape
    value, key, keep = context
    attn = block.attn
    h = attn.heads
    rows, length = value.shape[:2]
    q = attn.q(block.norm(x) + pos).reshape(rows, 1, h, d // h) * (d // h) ** -0.5  # [B*N, 1, H, Dh]
    scores = torch.cat([(q * attn.k(x + self_pos).reshape(rows, 1, h, d // h)).sum(-1),
                        (q * attn.k(key.flatten(0, 1)).reshape(rows, length, h, d // h)).sum(-1)], 1)  # [B*N, 1+L, H]
    bias = torch.cat([torch.zeros_like(keep[:, :1], dtype=x.dtype), torch.where(keep, 0.0, MASKED)], 1)
    p = torch.softmax(scores + bias[..., None], dim=1)[..., None]  # [B*N, 1+L, H, 1]
    out = (p[:, 0] * attn.v(x).reshape(rows, h, d // h)
           + (p[:, 1:] * attn.v(value.flatten(0, 1)).reshape(rows, length, h, d // h)).sum(1))
    return x + attn.out(out.reshape(b, n, d))
