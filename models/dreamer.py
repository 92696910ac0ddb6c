"""The Sparse Dreamer, one step: Global Instance Alignment, then the SparseWorld decoder.

Decoder layer (N layers): self-attention over all tokens of the frame; temporal
cross-attention of each instance over its own slot in the m cached frames (slots are
re-associated by track id on the host) and itself, with a time embedding and a
relative-position embedding of each frame's ego pose; (after the first layer)
cross-attention on the embeddings of the pre-projected anchors; cross-attention on the
Fourier-embedded action condition; FFN. Heads: confidence and anchor refinement, whose
last layers start at zero, so that an untrained dreamer forecasts by GIA alone (agents:
constant velocity plus ego motion; map: ego motion, edge-cut polylines continued into
the view, ``gia.continue_map``). An instance's confidence is a learned change of its
current confidence's logit (instances stay as sure as they were unless the decoder learns
otherwise; training asks of an agent's the quality of its forecast). With
``ModelConfig.map_refine`` off there is no map refinement head: forecast map polylines are
GIA's, and the decoder learns their confidence.
"""
from __future__ import annotations

import torch
from torch import nn

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.spec import ANCHOR_SIN_COS

from .encoders import AgentAnchorEncoder, MapAnchorEncoder, ego_anchor
from .gia import align_agents, align_map, continue_map, with_fields
from .layers import FFN, AttentionBlock, FourierEmbed, mlp, slot_attention, slot_context, zero_last


def _logit(score: torch.Tensor) -> torch.Tensor:
    """The logit of a confidence, clamped to [1e-3, 1 - 1e-3] (a sure input stays finite)."""
    p = score.clamp(1e-3, 1.0 - 1e-3)
    return torch.log(p) - torch.log1p(-p)


class DecoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig, anchor_attention: bool):
        super().__init__()
        d, h = cfg.embed_dims, cfg.num_heads
        self.self_attn = AttentionBlock(d, h)
        self.temporal = AttentionBlock(d, h)
        self.anchor = AttentionBlock(d, h) if anchor_attention else None
        self.action = AttentionBlock(d, h)
        self.ffn = FFN(d, cfg.ffn_dims)


class SparseDreamer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, bands = cfg.embed_dims, cfg.fourier_bands
        self.cfg = cfg
        self.agent_pos = AgentAnchorEncoder(d)
        self.map_pos = MapAnchorEncoder(d, 2 * cfg.map_points)
        self.time_embed = FourierEmbed(1, d, bands, scale=4.0 * cfg.dt * max(cfg.cache_frames, 1))
        self.pose_embed = FourierEmbed(3, d, bands, scale=50.0)
        self.velocity_embed = FourierEmbed(2, d, bands, scale=30.0)
        self.waypoint_embed = FourierEmbed(2, d, bands, scale=60.0)
        self.waypoint_step = nn.Parameter(torch.zeros(cfg.plan_steps, d))
        self.command_embed = nn.Linear(cfg.num_commands, d)
        self.layers = nn.ModuleList(DecoderLayer(cfg, anchor_attention=i > 0) for i in range(cfg.decoder_layers))
        self.agent_cls = zero_last(mlp(d, 1))  # a change of the agent's confidence logit
        self.agent_reg = zero_last(mlp(d, 11))
        self.map_cls = zero_last(mlp(d, 1))  # a change of the element's confidence logit
        self.map_reg = zero_last(mlp(d, 2 * cfg.map_points)) if cfg.map_refine else None

    def _action_tokens(self, action: torch.Tensor) -> torch.Tensor:
        """The action condition as P + 2 tokens: velocity, each waypoint, command."""
        p = self.cfg.plan_steps
        vel = self.velocity_embed(action[:, 0:2])[:, None]  # [B, 1, D]
        wps = self.waypoint_embed(action[:, 2:2 + 2 * p].reshape(-1, p, 2)) + self.waypoint_step  # [B, P, D]
        cmd = self.command_embed(action[:, 2 + 2 * p:])[:, None]
        return torch.cat([vel, wps, cmd], 1)

    def forward(self, agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                map_mask, ego_feature, action, ego_motion, past_feature, past_mask, past_time, past_pose):
        cfg = self.cfg
        a, m = cfg.num_agents, cfg.num_map
        n = a + m + 1
        # Global Instance Alignment: pre-project the current instances into the next ego frame
        agents_gia = align_agents(agent_anchor, ego_motion, cfg.dt)  # [B, A, 11]
        q = cfg.map_points
        map_now = map_anchor.reshape(-1, m, q, 2)
        map_gia = continue_map(map_now, align_map(map_anchor, ego_motion).reshape(-1, m, q, 2), ego_motion,
                               cfg.frame_config().map_range).reshape(-1, m, 2 * q)  # [B, M, 2Q]
        ego_next = ego_anchor(cfg, action[:, 0:2])
        pos = torch.cat([self.agent_pos(agents_gia), self.map_pos(map_gia), self.agent_pos(ego_next)[:, None]], 1)
        ones = torch.ones_like(agent_mask[:, :1])
        mask = torch.cat([agent_mask, map_mask, ones], 1)  # [B, N]
        x = torch.cat([agent_feature, map_feature, ego_feature[:, None]], 1)  # [B, N, D]
        # memory: each slot's m cached frames, with a time and a relative-pose embedding per frame
        frame_pos = self.time_embed(past_time[..., None]) + self.pose_embed(past_pose)  # [B, m, D]
        context = slot_context(past_feature, frame_pos[:, :, None].expand(-1, -1, n, -1), past_mask)
        self_pos = pos + self.time_embed(torch.zeros_like(past_time[:, :1, None])) + self.pose_embed(
            torch.zeros_like(past_pose[:, :1]))  # the current frame: time 0, pose 0
        act = self._action_tokens(action)
        act_keep = torch.ones_like(act[..., 0], dtype=torch.bool)
        zeros = torch.zeros_like(act)
        for layer in self.layers:
            x = layer.self_attn(x, pos, x, pos, mask)
            x = slot_attention(layer.temporal, x, pos, self_pos, context)
            if layer.anchor is not None:
                x = layer.anchor(x, pos, pos, torch.zeros_like(pos), mask)
            x = layer.action(x, pos, act, zeros, act_keep)
            x = layer.ffn(x)
        x_agent, x_map, x_ego = x[:, :a], x[:, a:a + m], x[:, a + m]
        anchor = agents_gia + self.agent_reg(x_agent)
        yaw = anchor[..., ANCHOR_SIN_COS]
        anchor = with_fields(anchor, (ANCHOR_SIN_COS, yaw / yaw.norm(dim=-1, keepdim=True).clamp_min(1e-6)))
        agent_score_next = torch.sigmoid(self.agent_cls(x_agent)[..., 0] + _logit(agent_score))
        map_next = map_gia if self.map_reg is None else map_gia + self.map_reg(x_map)
        map_score_next = torch.sigmoid(self.map_cls(x_map)[..., 0] + _logit(map_score))
        return anchor, x_agent, agent_score_next, map_next, x_map, map_score_next, x_ego
