"""Parameters and analytic FLOPs per stage (multiply-adds of matrix products count 2 FLOPs).

The formulas follow the module structure in ``models/`` layer by layer; element-wise work
(norms, activations, softmax) is not counted, as in ``torch.utils.flop_counter``, which a
test checks these numbers against. The benchmarks divide them by measured time.
"""
from __future__ import annotations

from sparseworld.runtime.config import ModelConfig

from .stages import STAGE_CLASSES


def _linear(tokens: int, i: int, o: int) -> int:
    return 2 * tokens * i * o


def _mlp(tokens: int, i: int, o: int, layers: int = 2) -> int:
    h = max(i, o)
    return _linear(tokens, i, h) + (layers - 2) * _linear(tokens, h, h) + _linear(tokens, h, o)


def attention_flops(d: int, lq: int, lk: int, batch: int = 1) -> int:
    """q/k/v/out projections plus the two attention products."""
    return batch * (2 * _linear(lq, d, d) + 2 * _linear(lk, d, d) + 4 * lq * lk * d)


def slot_attention_flops(d: int, queue: int, slots: int) -> int:
    """``layers.slot_attention`` over ``slots`` tokens, each with a queue of ``queue`` keys: the
    projections only (its scores and weighted sums are element-wise)."""
    return slots * (2 * _linear(1, d, d) + 2 * _linear(queue, d, d))


def _ffn(cfg: ModelConfig, tokens: int) -> int:
    return _linear(tokens, cfg.embed_dims, cfg.ffn_dims) + _linear(tokens, cfg.ffn_dims, cfg.embed_dims)


def _agent_anchor(cfg: ModelConfig, tokens: int) -> int:
    d = cfg.embed_dims
    p, s, y = d // 2, d // 8, d // 8
    return _mlp(tokens, 3, p) + _mlp(tokens, 3, s) + _mlp(tokens, 2, y) + _mlp(tokens, 3, d - p - s - y)


def _map_anchor(cfg: ModelConfig, tokens: int) -> int:
    return _mlp(tokens, 2 * cfg.map_points, cfg.embed_dims, layers=3)


def _fourier(cfg: ModelConfig, tokens: int, dims: int) -> int:
    return _linear(tokens, dims * (1 + 2 * cfg.fourier_bands), cfg.embed_dims)


def _core(cfg: ModelConfig, layers: int, context: int) -> int:
    d, a, m, n = cfg.embed_dims, cfg.num_agents, cfg.num_map, cfg.num_instances
    k_a, k_m = min(cfg.topk_agents, a), min(cfg.topk_map, m)
    pos = _agent_anchor(cfg, a + 1 + context * a) + _map_anchor(cfg, m)
    per_layer = (slot_attention_flops(d, context + 1, n) + attention_flops(d, a + 1, k_a + 1)
                 + attention_flops(d, a + 1, k_m + 1) + _ffn(cfg, n))
    return pos + layers * per_layer


def _motion_head(cfg: ModelConfig) -> int:
    d, k, t, a = cfg.embed_dims, cfg.motion_modes, cfg.motion_steps, cfg.num_agents
    return _mlp(k, 2 * t, d) + _mlp(a * k, d, 2 * t) + _mlp(a * k, d, 1)


def _plan_head(cfg: ModelConfig) -> int:
    d, q = cfg.embed_dims, cfg.num_commands * cfg.plan_modes
    return _mlp(q, 2 * cfg.plan_steps, d) + _mlp(q, d, 2 * cfg.plan_steps) + _mlp(q, d, 1) + _mlp(1, d, 3)


def _encoder(cfg: ModelConfig) -> int:
    a, m, d = cfg.num_agents, cfg.num_map, cfg.embed_dims
    return _agent_anchor(cfg, a) + _map_anchor(cfg, m) + _linear(a, 1, d) + _linear(m, 1, d) + _mlp(1, 5, d)


def _dreamer(cfg: ModelConfig) -> int:
    d, a, m, n, p = cfg.embed_dims, cfg.num_agents, cfg.num_map, cfg.num_instances, cfg.plan_steps
    frames = cfg.cache_frames + 1  # the cached ones and the current one (time 0, pose 0)
    embeds = (_agent_anchor(cfg, a + 1) + _map_anchor(cfg, m) + _fourier(cfg, frames, 1) + _fourier(cfg, frames, 3)
              + _fourier(cfg, 1, 2) + _fourier(cfg, p, 2) + _linear(1, cfg.num_commands, d))
    layers = sum(attention_flops(d, n, n) + slot_attention_flops(d, frames, n)
                 + (attention_flops(d, n, n) if i else 0) + attention_flops(d, n, p + 2) + _ffn(cfg, n)
                 for i in range(cfg.decoder_layers))
    heads = _mlp(a, d, 1) + _mlp(a, d, 11) + _mlp(m, d, 1)
    if cfg.map_refine:
        heads += _mlp(m, d, 2 * cfg.map_points)
    return embeds + layers + heads


def _planning_refiner(cfg: ModelConfig) -> int:
    keys = cfg.future_steps * cfg.num_instances
    return (_fourier(cfg, cfg.future_steps, 3)
            + cfg.refiner_layers * (attention_flops(cfg.embed_dims, 1, keys) + _ffn(cfg, 1)) + _plan_head(cfg))


def stage_flops(cfg: ModelConfig) -> dict[str, int]:
    """Analytic FLOPs of one forward pass (batch 1) of each stage."""
    planner = _core(cfg, cfg.planner_layers, cfg.cache_frames) + _plan_head(cfg)
    return {
        "baseline_head": _encoder(cfg) + planner + _motion_head(cfg),
        "dreamer_step": _dreamer(cfg),
        "future_planner": planner,  # its motion head is a training-only auxiliary
        "motion_refiner": _core(cfg, cfg.refiner_layers, cfg.future_steps) + _motion_head(cfg),
        "planning_refiner": _planning_refiner(cfg),
    }


def stage_parameters(cfg: ModelConfig) -> dict[str, int]:
    """Trainable parameters of each stage."""
    return {name: sum(p.numel() for p in cls(cfg).parameters()) for name, cls in STAGE_CLASSES.items()}


def cost_table() -> str:
    """Parameters and GFLOPs per stage for every preset config (``python -m sparseworld.models.cost``)."""
    from sparseworld.runtime.config import CONFIGS
    from sparseworld.tables import format_table

    rows = []
    for name, cfg in CONFIGS.items():
        flops, params = stage_flops(cfg), stage_parameters(cfg)
        for stage in flops:
            rows.append([name, stage, f"{params[stage] / 1e6:.3f}", f"{flops[stage] / 1e9:.3f}"])
    return format_table(["config", "stage", "params (M)", "GFLOPs / call"], rows)


if __name__ == "__main__":
    print(cost_table())
