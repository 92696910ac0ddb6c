"""Example inputs for a stage, generated from its contract (tests, export, benchmarks)."""
from __future__ import annotations

import torch

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import CONTRACTS, dims
from sparseworld.runtime.spec import ANCHOR_SIN_COS

def example_inputs(stage: str, cfg: ModelConfig, batch: int = 1, seed: int = 0,
                   fill: float = 0.5) -> dict[str, torch.Tensor]:
    """Random, valid inputs of a stage: masks True with probability ``fill`` (0: all padding)."""
    g = torch.Generator().manual_seed(seed)
    d = dims(cfg, batch)
    upper = {"agent_class": cfg.num_agent_classes, "map_class": cfg.num_map_classes, "command": cfg.num_commands}
    out = {}
    for spec in CONTRACTS[stage].inputs:
        shape = spec.resolve(cfg, batch)
        if spec.dtype == "bool":
            t = torch.rand(shape, generator=g) < fill
            if spec.name.endswith("mask") and shape[-1] == d["N"]:
                t[..., -1] = True  # the ego token of a frame is always there
        elif spec.dtype == "int64":
            t = torch.randint(0, upper[spec.name], shape, generator=g)
        elif spec.name.endswith("score"):
            t = torch.rand(shape, generator=g)
        elif spec.name.endswith("time"):
            t = torch.arange(shape[-1], 0, -1).float().expand(shape) * cfg.dt
        else:
            t = torch.randn(shape, generator=g)
            if spec.name.endswith("agent_anchor"):  # unit (sin, cos) of the yaw
                yaw = t[..., ANCHOR_SIN_COS]
                t[..., ANCHOR_SIN_COS] = yaw / yaw.norm(dim=-1, keepdim=True)
        out[spec.name] = t
    return out
