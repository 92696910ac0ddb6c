"""The five exported stages, each an ``nn.Module`` with the tensor interface of ``runtime/contracts.py``.

Every ``forward`` takes the contract's inputs as positional arguments in contract order
and returns its outputs as a tuple in contract order (tests check both against the
contract).
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import CONTRACTS, StageContract
from sparseworld.runtime.spec import ANCHOR_XY

from .dreamer import SparseDreamer
from .encoders import InstanceEncoder
from .layers import FFN, AttentionBlock, FourierEmbed
from .planner import MotionHead, PlanHead, PlannerCore, forecast_trajectory


def _split(x: torch.Tensor, cfg: ModelConfig):
    a, m = cfg.num_agents, cfg.num_map
    return x[:, :a], x[:, a:a + m], x[:, a + m]


class Stage(nn.Module):
    """A stage knows its contract."""

    name: str

    @property
    def contract(self) -> StageContract:
        return CONTRACTS[self.name]


class BaselineHead(Stage):
    """Instance encoder + motion planner on the current frame (history as temporal context)."""

    name = "baseline_head"

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = InstanceEncoder(cfg)
        self.core = PlannerCore(cfg, cfg.planner_layers, cfg.cache_frames)
        self.motion = MotionHead(cfg)
        self.plan = PlanHead(cfg)

    def forward(self, agent_anchor, agent_class, agent_score, agent_mask, map_anchor, map_class, map_score, map_mask,
                ego_status, command, past_feature, past_agent_anchor, past_mask):
        agent_f, map_f, ego_f = self.encoder(agent_anchor, agent_class, agent_score, map_anchor, map_class,
                                             map_score, ego_status)
        x = self.core(agent_anchor, agent_f, agent_score, agent_mask, map_anchor, map_f, map_score, map_mask,
                      ego_f, ego_status, past_feature, past_agent_anchor, past_mask)
        agent_f, map_f, ego_f = _split(x, self.cfg)
        return (agent_f, map_f, ego_f, *self.motion(agent_f, agent_anchor), *self.plan(ego_f, ego_status, command))


class FuturePlanner(Stage):
    """The Future Motion Planner: the motion planner (own weights) on predicted instances.

    Its forward gives features and plans (the contract): at inference only the plan, as the next
    action condition, is used. ``motion`` is an auxiliary head that training applies to the
    returned agent features (it supervises them with the agents' recorded futures); the exported
    graph leaves it out.
    """

    name = "future_planner"

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.core = PlannerCore(cfg, cfg.planner_layers, cfg.cache_frames)
        self.motion = MotionHead(cfg)
        self.plan = PlanHead(cfg)

    def forward(self, agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                map_mask, ego_feature, ego_status, command, past_feature, past_agent_anchor, past_mask):
        x = self.core(agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                      map_mask, ego_feature, ego_status, past_feature, past_agent_anchor, past_mask)
        agent_f, map_f, ego_f = _split(x, self.cfg)
        return (agent_f, map_f, ego_f, *self.plan(ego_f, ego_status, command))


class DreamerStep(Stage):
    """One Sparse Dreamer step, I_t -> I_t+1."""

    name = "dreamer_step"

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.dreamer = SparseDreamer(cfg)

    def forward(self, agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                map_mask, ego_feature, action, ego_motion, past_feature, past_mask, past_time, past_pose):
        return self.dreamer(agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                            map_mask, ego_feature, action, ego_motion, past_feature, past_mask, past_time, past_pose)


class MotionRefiner(Stage):
    """Motion prediction re-run with the future instances I_1..I_f as temporal context; with
    ``ModelConfig.forecast_mode`` each agent's own forecast of the rollout, continued to the
    motion horizon, is one of its modes (``MotionHead``)."""

    name = "motion_refiner"

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.core = PlannerCore(cfg, cfg.refiner_layers, cfg.future_steps)
        self.motion = MotionHead(cfg)

    def forward(self, agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                map_mask, ego_feature, ego_status, future_feature, future_mask, future_agent_anchor, *,
                learned_only: bool = False):
        """``learned_only``: the learned modes alone, without the forecast mode (what training fits:
        winner-take-all over them; the forecast, which has no weights, joins them at inference;
        README, Training)."""
        x = self.core(agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                      map_mask, ego_feature, ego_status, future_feature, future_agent_anchor, future_mask)
        forecast = None if learned_only else self.forecast(agent_anchor, agent_mask, future_agent_anchor, future_mask)
        return self.motion(x[:, :self.cfg.num_agents], agent_anchor, forecast)

    def forecast(self, agent_anchor, agent_mask, future_agent_anchor, future_mask):
        """``MotionHead``'s forecast mode: (each agent's forecast continued to the motion horizon,
        known = the agent is here now and in every future frame), or None with ``ModelConfig.forecast_mode`` off."""
        if not self.cfg.forecast_mode:
            return None
        a = self.cfg.num_agents
        return (forecast_trajectory(agent_anchor[..., ANCHOR_XY], future_agent_anchor[..., ANCHOR_XY],
                                    self.cfg.motion_steps), agent_mask & future_mask[:, :, :a].all(1))


class PlanningRefiner(Stage):
    """The ego feature cross-attends the future instance features (layer-normalised with
    ``ModelConfig.plan_memory_norm``), then the planning head."""

    name = "planning_refiner"

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.cfg = cfg
        self.step_embed = nn.Parameter(torch.zeros(cfg.future_steps, d))
        self.pose_embed = FourierEmbed(3, d, cfg.fourier_bands, scale=50.0)
        self.cross = nn.ModuleList(AttentionBlock(d, cfg.num_heads) for _ in range(cfg.refiner_layers))
        self.ffn = nn.ModuleList(FFN(d, cfg.ffn_dims) for _ in range(cfg.refiner_layers))
        self.plan = PlanHead(cfg)

    def forward(self, ego_feature, ego_status, command, future_feature, future_mask, future_pose):
        b, f, n, d = future_feature.shape
        keys = future_feature.reshape(b, f * n, d)
        if self.cfg.plan_memory_norm:
            keys = F.layer_norm(keys, (d,))
        frame_pos = self.step_embed + self.pose_embed(future_pose)  # [B, f, D]
        key_pos = frame_pos[:, :, None].expand(-1, -1, n, -1).reshape(b, f * n, d)
        keep = future_mask.reshape(b, f * n)
        x = ego_feature[:, None]
        pos = torch.zeros_like(x)
        for cross, ffn in zip(self.cross, self.ffn):
            x = ffn(cross(x, pos, keys, key_pos, keep))
        return self.plan(x[:, 0], ego_status, command)


STAGE_CLASSES: dict[str, type[Stage]] = {c.name: c for c in
                                         (BaselineHead, DreamerStep, FuturePlanner, MotionRefiner, PlanningRefiner)}


def build_stages(cfg: ModelConfig, seed: int = 0) -> dict[str, Stage]:
    """All five stages, initialised deterministically from ``seed``, in eval mode."""
    torch.manual_seed(seed)
    return {name: STAGE_CLASSES[name](cfg).eval() for name in CONTRACTS}
