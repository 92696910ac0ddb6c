"""SparseDrive-style motion planner: layers over instance tokens, motion and planning heads.

Tokens of a frame are laid out ``[agents (A), map (M), ego (1)]`` (N = A + M + 1). Each
planner layer does, in order:

1. temporal attention of every token over its own queue (the token itself plus the same
   slot in L cached or predicted frames);
2. agent-agent attention: agent and ego tokens attend the top-k agents (by confidence,
   fixed k) plus the ego;
3. agent-map attention: agent and ego tokens attend the top-k map elements plus a learned
   null token (so that a frame with no map gives no fully masked row);
4. FFN.
"""
from __future__ import annotations

import torch
from torch import nn

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.spec import ANCHOR_COS, ANCHOR_SIN, ANCHOR_XY

from .encoders import AgentAnchorEncoder, MapAnchorEncoder, ego_anchor
from .layers import FFN, AttentionBlock, gather_tokens, mlp, slot_attention, slot_context, zero_last


def _unicycle(speed: float, yaw_rate: float, steps: int, dt: float) -> torch.Tensor:
    """Positions ``[steps, 2]`` of constant speed and yaw rate from the origin, heading +x."""
    t = torch.arange(1, steps + 1, dtype=torch.float64) * dt
    if abs(yaw_rate) < 1e-9:
        return torch.stack([speed * t, torch.zeros_like(t)], -1).float()
    r = speed / yaw_rate
    return torch.stack([r * torch.sin(yaw_rate * t), r * (1 - torch.cos(yaw_rate * t))], -1).float()


def forecast_trajectory(now_xy: torch.Tensor, future_xy: torch.Tensor, steps: int) -> torch.Tensor:
    """Each agent's forecast positions ``future_xy [B, f, A, 2]`` (one per rollout step, after
    ``now_xy [B, A, 2]``) continued at the last step's displacement to ``steps`` positions:
    ``[B, A, steps, 2]``."""
    f = future_xy.shape[1]
    path = future_xy.transpose(1, 2)  # [B, A, f, 2]
    step = path[:, :, -1] - (now_xy if f == 1 else path[:, :, -2])  # [B, A, 2]
    ahead = torch.arange(1, steps - f + 1, dtype=path.dtype, device=path.device)[:, None]  # [steps - f, 1]
    return torch.cat([path, path[:, :, -1:] + ahead * step[:, :, None]], 2)


def default_motion_anchors(cfg: ModelConfig) -> torch.Tensor:
    """Agent mode anchors ``[K, T, 2]`` in the agent's heading frame, until k-means replaces them."""
    table = [(0.0, 0.0), (3.0, 0.0), (8.0, 0.0), (14.0, 0.0), (6.0, 0.35), (6.0, -0.35)]
    modes = [table[i % len(table)] for i in range(cfg.motion_modes)]
    return torch.stack([_unicycle(v, w, cfg.motion_steps, cfg.dt) for v, w in modes])


def default_plan_anchors(cfg: ModelConfig) -> torch.Tensor:
    """Ego mode anchors ``[C, Kp, P, 2]`` per command (right, left, straight), until k-means replaces them."""
    speeds = torch.linspace(1.0, 14.0, cfg.plan_modes).tolist()
    per_cmd = {"right": -0.3, "left": 0.3, "straight": 0.0}
    return torch.stack([torch.stack([_unicycle(v, w, cfg.plan_steps, cfg.dt) for v in speeds])
                        for w in per_cmd.values()])


class PlannerLayer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, h = cfg.embed_dims, cfg.num_heads
        self.temporal = AttentionBlock(d, h)
        self.agent_agent = AttentionBlock(d, h)
        self.agent_map = AttentionBlock(d, h)
        self.ffn = FFN(d, cfg.ffn_dims)


class PlannerCore(nn.Module):
    """The motion planner's layers over a frame's tokens with an L-frame temporal context."""

    def __init__(self, cfg: ModelConfig, layers: int, context: int):
        super().__init__()
        d = cfg.embed_dims
        self.cfg = cfg
        self.agent_pos = AgentAnchorEncoder(d)
        self.map_pos = MapAnchorEncoder(d, 2 * cfg.map_points)
        self.context_time = nn.Parameter(torch.zeros(context + 1, d))  # [self, oldest .. newest]
        self.null_key = nn.Parameter(torch.zeros(1, 1, d))
        self.layers = nn.ModuleList(PlannerLayer(cfg) for _ in range(layers))

    def forward(self, agent_anchor, agent_feature, agent_score, agent_mask, map_anchor, map_feature, map_score,
                map_mask, ego_feature, ego_status, ctx_feature, ctx_agent_anchor, ctx_mask):
        """Returns tokens ``[B, N, D]`` after the layers. ``ctx_*``: ``[B, L, N, D]``, ``[B, L, A, 11]``,
        ``[B, L, N]``."""
        cfg = self.cfg
        b, a, m = agent_anchor.shape[0], cfg.num_agents, cfg.num_map
        d = cfg.embed_dims
        ego_pos = self.agent_pos(ego_anchor(cfg, ego_status[:, 0:2]))[:, None]  # [B, 1, D]
        pos = torch.cat([self.agent_pos(agent_anchor), self.map_pos(map_anchor), ego_pos], 1)  # [B, N, D]
        x = torch.cat([agent_feature, map_feature, ego_feature[:, None]], 1)  # [B, N, D]
        ones = torch.ones_like(agent_mask[:, :1])
        # temporal context of each slot: itself, then its L frames (oldest first), with a per-index embedding
        ctx_len = ctx_feature.shape[1]
        ctx_pos = torch.cat([self.agent_pos(ctx_agent_anchor),
                             torch.zeros(b, ctx_len, m + 1, d, dtype=x.dtype)], 2)  # [B, L, N, D]
        context = slot_context(ctx_feature, ctx_pos + self.context_time[1:, None, :], ctx_mask)
        self_pos = pos + self.context_time[0]
        # fixed-k selections by confidence; empty slots rank last and are masked
        k_a, k_m = min(cfg.topk_agents, a), min(cfg.topk_map, m)
        agent_rank = torch.where(agent_mask, agent_score, -1.0)
        top_a = torch.topk(agent_rank, k_a, dim=1).indices  # [B, k_a]
        top_m = torch.topk(torch.where(map_mask, map_score, -1.0), k_m, dim=1).indices
        aa_keep = torch.cat([torch.gather(agent_mask, 1, top_a), ones], 1)
        am_keep = torch.cat([torch.gather(map_mask, 1, top_m), ones], 1)
        null = self.null_key.expand(b, -1, -1)
        for layer in self.layers:
            x = slot_attention(layer.temporal, x, pos, self_pos, context)
            x_agents, x_map, x_ego = x[:, :a], x[:, a:a + m], x[:, a + m:]
            q = torch.cat([x_agents, x_ego], 1)  # agent and ego queries [B, A+1, D]
            q_pos = torch.cat([pos[:, :a], pos[:, a + m:]], 1)
            keys = torch.cat([gather_tokens(x[:, :a], top_a), x_ego], 1)
            key_pos = torch.cat([gather_tokens(pos[:, :a], top_a), pos[:, a + m:]], 1)
            q = layer.agent_agent(q, q_pos, keys, key_pos, aa_keep)
            keys = torch.cat([gather_tokens(x_map, top_m), null], 1)
            key_pos = torch.cat([gather_tokens(pos[:, a:a + m], top_m), torch.zeros_like(null)], 1)
            q = layer.agent_map(q, q_pos, keys, key_pos, am_keep)
            x = layer.ffn(torch.cat([q[:, :a], x_map, q[:, a:]], 1))
        return x


class MotionHead(nn.Module):
    """Per agent and mode: refine a mode anchor (agent heading frame) and score it."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, k, t = cfg.embed_dims, cfg.motion_modes, cfg.motion_steps
        self.register_buffer("anchors", default_motion_anchors(cfg))  # [K, T, 2]
        self.mode_embed = mlp(2 * t, d)
        self.reg = zero_last(mlp(d, 2 * t))  # untrained: the mode anchors
        self.cls = mlp(d, 1)
        self.shape = (k, t)

    def forward(self, feature: torch.Tensor, anchor: torch.Tensor,
                forecast: tuple[torch.Tensor, torch.Tensor] | None = None):
        """feature ``[B, A, D]``, anchor ``[B, A, 11]`` -> motion ``[B, A, K, T, 2]`` (ego frame),
        probabilities ``[B, A, K]``.

        ``forecast``: (trajectories ``[B, A, T, 2]`` in the ego frame, known ``[B, A]``), the
        motion refiner's: each known agent's own forecast takes the place of its least likely
        mode (which keeps its score, so the most likely modes are the learned ones; among equally
        likely modes the last; with one mode, the forecast is the motion).
        """
        k, t = self.shape
        q = feature[:, :, None] + self.mode_embed(self.anchors.reshape(k, 2 * t))  # [B, A, K, D]
        local = self.anchors + self.reg(q).reshape(*q.shape[:3], t, 2)  # [B, A, K, T, 2]
        s, c = anchor[..., ANCHOR_SIN, None, None], anchor[..., ANCHOR_COS, None, None]  # [B, A, 1, 1]
        x, y = local[..., 0], local[..., 1]
        motion = torch.stack([c * x - s * y, s * x + c * y], -1) + anchor[..., None, None, ANCHOR_XY]
        score = torch.softmax(self.cls(q)[..., 0], dim=-1)
        if forecast is not None:
            trajs, known = forecast
            least = k - 1 - score.flip(-1).argmin(-1)  # [B, A]; ties: the last mode (the most likely is the first)
            take = (least[..., None] == torch.arange(k, device=least.device)) & known[..., None]  # [B, A, K]
            motion = torch.where(take[..., None, None], trajs[:, :, None], motion)
        return motion, score


class PlanHead(nn.Module):
    """Per command and mode: refine an ego anchor and score it; ego status; the action condition."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.embed_dims
        self.cfg = cfg
        self.register_buffer("anchors", default_plan_anchors(cfg))  # [C, Kp, P, 2]
        self.register_buffer("command_eye", torch.eye(cfg.num_commands), persistent=False)
        self.mode_embed = mlp(2 * cfg.plan_steps, d)
        self.command_embed = nn.Embedding(cfg.num_commands, d)
        self.reg = zero_last(mlp(d, 2 * cfg.plan_steps))  # untrained: the mode anchors
        self.cls = mlp(d, 1)
        self.status = mlp(d, 3)

    def forward(self, ego: torch.Tensor, ego_status: torch.Tensor, command: torch.Tensor):
        """ego ``[B, D]`` -> plan ``[B, C, Kp, P, 2]``, scores ``[B, C, Kp]``, status ``[B, 3]``, action ``[B, Z]``."""
        cfg = self.cfg
        c, kp, p = cfg.num_commands, cfg.plan_modes, cfg.plan_steps
        q = (ego[:, None, None] + self.mode_embed(self.anchors.reshape(c, kp, 2 * p))
             + self.command_embed.weight[:, None])  # [B, C, Kp, D]
        plan = self.anchors + self.reg(q).reshape(-1, c, kp, p, 2)
        score = torch.softmax(self.cls(q)[..., 0], dim=-1)
        # action condition: the best mode of the given command
        pick = command[:, None, None].expand(-1, 1, kp)
        cmd_score = torch.gather(score, 1, pick)[:, 0]  # [B, Kp]
        best = cmd_score.argmax(-1)  # [B]
        flat = plan.reshape(-1, c * kp, 2 * p)
        traj = torch.gather(flat, 1, (command * kp + best)[:, None, None].expand(-1, 1, 2 * p))[:, 0]  # [B, 2P]
        action = torch.cat([ego_status[:, 0:2], traj, self.command_eye[command]], -1)
        return plan, score, self.status(ego), action

