"""A dense reference: a BEV occupancy forecaster at the paper's comparison scale.

200 x 200 cells x 16 height bins (Drive-OccWorld's grid), 0.5 m cells. To compare
representations rather than architectures, it uses the sparse model's own decoder
family at the paper config's width: the occupancy grid is patchified (4 x 4 cells, the 16
height bins as channels) into 50 x 50 = 2,500 BEV tokens, each layer does self-attention
over all tokens, temporal attention of each token over its cached frames, cross-attention
on the action condition, and an FFN (3 layers, 256-d, 8 heads, FFN 1024, m = 4 cached
frames), and a transposed convolution decodes the next occupancy. It is untrained: the
benchmark measures cost, not accuracy. It is exported with the same exporter and run by
the same onnxruntime session settings as the runtime, in a process without torch
(``dense_rollout.py``), as the runtime's are.
"""
from __future__ import annotations

import contextlib
import io
import warnings
from pathlib import Path

import torch
from torch import nn

from sparseworld.bench.dense_rollout import GRID, HEIGHTS, INPUTS, OUTPUTS, PATCH, dense_inputs
from sparseworld.export.onnx_export import quiet_logs
from sparseworld.models.cost import attention_flops, slot_attention_flops
from sparseworld.models.layers import FFN, AttentionBlock, slot_attention, slot_context
from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import action_dim



class DenseForecaster(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.tokens = (GRID // PATCH) ** 2
        self.embed = nn.Conv2d(HEIGHTS, d, PATCH, stride=PATCH)
        self.pos = nn.Parameter(torch.zeros(1, self.tokens, d))
        self.time = nn.Parameter(torch.zeros(cfg.cache_frames + 1, d))
        self.action = nn.Linear(action_dim(cfg), d)
        self.layers = nn.ModuleList(nn.ModuleList([AttentionBlock(d, cfg.num_heads), AttentionBlock(d, cfg.num_heads),
                                                   AttentionBlock(d, cfg.num_heads), FFN(d, cfg.ffn_dims)])
                                    for _ in range(cfg.decoder_layers))
        self.decode = nn.ConvTranspose2d(d, HEIGHTS, PATCH, stride=PATCH)

    def forward(self, occupancy, past_tokens, past_mask, action):
        b, d = occupancy.shape[0], self.pos.shape[-1]
        side = GRID // PATCH
        x = self.embed(occupancy).flatten(2).transpose(1, 2) + self.pos  # [B, T, D]
        ctx_pos = self.time[1:, None, :].expand(-1, self.tokens, -1)[None].expand(b, -1, -1, -1)
        context = slot_context(past_tokens, ctx_pos, past_mask)
        act = self.action(action)[:, None]  # [B, 1, D]
        act_keep = torch.ones_like(act[..., 0], dtype=torch.bool)
        keep = torch.ones_like(x[..., 0], dtype=torch.bool)
        zeros = torch.zeros_like(x)
        for self_attn, temporal, cross, ffn in self.layers:
            x = self_attn(x, self.pos, x, self.pos, keep)
            x = slot_attention(temporal, x, zeros, zeros + self.time[0], context)
            x = cross(x, zeros, act, torch.zeros_like(act), act_keep)
            x = ffn(x)
        grid = x.transpose(1, 2).reshape(b, d, side, side)
        return torch.sigmoid(self.decode(grid)), x


def export_dense(cfg: ModelConfig, path: Path, opset: int = 23) -> Path:
    """Export the dense forecaster (seeded random weights) to ``path``."""
    torch.manual_seed(0)
    model = DenseForecaster(cfg).eval()
    inputs = dense_inputs(cfg)
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), quiet_logs("torch.onnx", "onnxscript"):
        warnings.simplefilter("ignore")
        torch.onnx.export(model, tuple(torch.from_numpy(v) for v in inputs.values()), str(path),
                          input_names=list(INPUTS), output_names=list(OUTPUTS), opset_version=opset, dynamo=True,
                          external_data=False, optimize=True, verbose=False)
    return path


def dense_flops(cfg: ModelConfig) -> int:
    """Analytic FLOPs of one dense step (matrix products, as models/cost.py counts)."""
    d, t, m = cfg.embed_dims, (GRID // PATCH) ** 2, cfg.cache_frames
    per_layer = (attention_flops(d, t, t) + slot_attention_flops(d, m + 1, t) + attention_flops(d, t, 1)
                 + 4 * t * d * cfg.ffn_dims)
    conv = 2 * t * HEIGHTS * PATCH * PATCH * d
    return int(2 * conv + cfg.decoder_layers * per_layer + 2 * action_dim(cfg) * d)
