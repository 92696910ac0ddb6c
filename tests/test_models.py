"""The PyTorch stages: contracts, GIA geometry, masking, empty caches, FLOPs, a real frame."""
from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import NUSCENES_0061  # noqa: E402
from sparseworld.models.cost import stage_flops, stage_parameters  # noqa: E402
from sparseworld.models.gia import align_agents, align_map, continue_map, with_fields  # noqa: E402
from sparseworld.models.inputs import example_inputs  # noqa: E402
from sparseworld.models.stages import STAGE_CLASSES, build_stages  # noqa: E402
from sparseworld.runtime import load_scene  # noqa: E402
from sparseworld.runtime.config import CONFIGS, get_config  # noqa: E402
from sparseworld.runtime.contracts import CONTRACTS  # noqa: E402
from sparseworld.runtime.feeds import frame_feeds  # noqa: E402
from sparseworld.runtime.frames import build_frame  # noqa: E402
from sparseworld.runtime.geometry import invert_pose, transform_anchors  # noqa: E402


@pytest.fixture(scope="module", params=list(CONFIGS))
def built(request):
    cfg = CONFIGS[request.param]
    return cfg, build_stages(cfg, seed=0)


def test_gia_against_the_closed_form():
    # agent at (10, 0) heading +y at 5 m/s; ego turns at 0.2 rad/s and drives 4 m along its arc in 0.5 s
    dt, dyaw = 0.5, 0.2 * 0.5
    r = 4.0 / dyaw
    dx, dy = r * math.sin(dyaw), r * (1 - math.cos(dyaw))
    anchor = torch.tensor([[[10.0, 0.0, 0.5, 1.5, 0.6, 0.4, 1.0, 0.0, 0.0, 5.0, 0.0]]])
    motion = torch.tensor([[dx, dy, dyaw]])
    out = align_agents(anchor, motion, dt)[0, 0]
    c, s = math.cos(dyaw), math.sin(dyaw)
    px, py = 10.0 - dx, 2.5 - dy  # advanced by V dt, relative to the new ego position
    expected_xy = [c * px + s * py, -s * px + c * py]
    torch.testing.assert_close(out[:2], torch.tensor(expected_xy), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[6:8], torch.tensor([math.sin(math.pi / 2 - dyaw), math.cos(math.pi / 2 - dyaw)]),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(out[8:10], torch.tensor([5 * s, 5 * c]), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[2:6], anchor[0, 0, 2:6])  # z and size unchanged
    # a static map point moves with the ego motion only
    pts = torch.tensor([[[5.0, 3.0] * 2]])
    mx, my = 5.0 - dx, 3.0 - dy
    torch.testing.assert_close(align_map(pts, motion)[0, 0, :2], torch.tensor([c * mx + s * my, -s * mx + c * my]),
                               atol=1e-5, rtol=0)
    # the graph's GIA and the host's float64 geometry agree
    advanced = anchor[0].double().numpy().copy()
    advanced[:, 0:2] += advanced[:, 8:10] * dt
    host = transform_anchors(advanced, invert_pose(np.array([dx, dy, dyaw])))
    np.testing.assert_allclose(out.numpy(), host[0], atol=1e-5)


def test_with_fields_replaces_only_the_named_fields():
    from sparseworld.runtime.spec import AGENT_ANCHOR_DIM, ANCHOR_SIN_COS, ANCHOR_VEL, ANCHOR_XY

    anchor = torch.arange(2 * AGENT_ANCHOR_DIM, dtype=torch.float32).reshape(2, AGENT_ANCHOR_DIM)
    xy, yaw, vel = torch.full((2, 2), -1.0), torch.full((2, 2), -2.0), torch.full((2, 3), -3.0)
    expected = anchor.clone()
    expected[:, ANCHOR_XY], expected[:, ANCHOR_SIN_COS], expected[:, ANCHOR_VEL] = xy, yaw, vel
    torch.testing.assert_close(with_fields(anchor, (ANCHOR_XY, xy), (ANCHOR_SIN_COS, yaw), (ANCHOR_VEL, vel)),
                               expected, rtol=0, atol=0)  # first and last fields included
    expected = anchor.clone()
    expected[:, ANCHOR_SIN_COS] = yaw
    torch.testing.assert_close(with_fields(anchor, (ANCHOR_SIN_COS, yaw)), expected, rtol=0, atol=0)


PATCH = (-30.0, 30.0, -15.0, 15.0)


def _line(x0: float, x1: float, y0: float, y1: float, q: int = 20) -> torch.Tensor:
    return torch.stack([torch.linspace(x0, x1, q), torch.linspace(y0, y1, q)], -1)


def _continued(lines: list[torch.Tensor], motion: list[float]) -> torch.Tensor:
    cur = torch.stack(lines)[None]  # [1, M, Q, 2]
    em = torch.tensor([motion])
    aligned = align_map(cur.reshape(1, len(lines), -1), em).reshape(cur.shape)
    return continue_map(cur, aligned, em, PATCH)[0]


def test_map_gia_continues_edge_cut_polylines_into_the_next_patch():
    """Closed forms, ego 5 m forward: a lane line cut at the front edge (x = 30) goes on straight
    to the next patch's front edge (x' = 30), evenly resampled; its back end (now behind the
    patch) does not move; an element ending inside the patch, one ending on the side edge
    running along it, and any element while the ego stands still are left as they are."""
    lane, inner = _line(-30.0, 30.0, 2.0, 2.0), _line(-10.0, 10.0, -5.0, -5.0)
    slanted = _line(0.0, 30.0, 0.0, 6.0)  # reaches the front edge at 11.3 deg
    out = _continued([lane, inner, slanted], [5.0, 0.0, 0.0])
    torch.testing.assert_close(out[0], _line(-35.0, 30.0, 2.0, 2.0), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[1], inner - torch.tensor([5.0, 0.0]), atol=1e-5, rtol=0)  # untouched
    # slanted: its end moves from x' = 25 to x' = 30 along its own direction (1 m of y per 5 m of x)
    torch.testing.assert_close(out[2, -1], torch.tensor([30.0, 7.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[2, 0], torch.tensor([-5.0, 0.0]), atol=1e-4, rtol=0)
    gaps = (out[2, 1:] - out[2, :-1]).norm(dim=-1)
    torch.testing.assert_close(gaps, gaps.mean().expand_as(gaps), atol=1e-4, rtol=0)
    # the ego turning in place: no displacement, no reach, nothing changed
    still = _continued([lane, slanted], [0.0, 0.0, 0.3])
    aligned = align_map(torch.stack([lane, slanted])[None].reshape(1, 2, -1), torch.tensor([[0.0, 0.0, 0.3]]))
    torch.testing.assert_close(still, aligned.reshape(2, 20, 2), atol=1e-5, rtol=0)
    # a bent element keeps its corner; the points slide along it in proportion
    bent = torch.cat([_line(0.0, 10.0, 0.0, 0.0, 11), _line(10.0, 10.0, 1.0, 9.0, 9)])  # an L up to y = 9
    b = _continued([bent + torch.tensor([10.0, 6.0])], [0.0, 2.0, 0.0])[0]  # ends on the edge y = 15, ego 2 m left
    torch.testing.assert_close(b[-1], torch.tensor([20.0, 15.0]), atol=1e-4, rtol=0)  # grown by the 2 m it moved
    want = torch.tensor([20.0, 4.0 + 10 * 21 / 19 - 10.0])  # 21 m, was 19
    torch.testing.assert_close(b[10], want, atol=1e-4, rtol=0)
    # continuous: an end just inside the tolerance band grows by a sliver, not by the full reach
    near = _continued([_line(0.0, 29.5 + 1e-3, 0.0, 0.0)], [3.0, 0.0, 0.0])[0]  # 0.499 m from the edge
    assert 0.0 < near[-1, 0].item() - (29.5 + 1e-3 - 3.0) < 0.01
    # reach: at most twice the displacement (an end nearly parallel to the edge it crosses: 5 m to it)
    grazing = _line(0.0, 20.0, 13.0, 15.0)  # cut at the side edge y = 15, heading 5.7 deg off the x axis
    g = _continued([grazing], [0.0, 0.5, 0.0])[0]
    assert (g[-1] - (grazing[-1] - torch.tensor([0.0, 0.5]))).norm() == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("stage", list(CONTRACTS))
def test_forward_signature_is_the_contract(stage):
    # the positional parameters, which export feeds; keyword-only ones (training's options) are not inputs
    params = [n for n, p in inspect.signature(STAGE_CLASSES[stage].forward).parameters.items()
              if p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD][1:]
    assert tuple(params) == CONTRACTS[stage].input_names


def _perturb_padding(stage: str, inputs: dict, seed: int) -> dict:
    """Change every input entry that belongs to a masked (empty) slot."""
    g = torch.Generator().manual_seed(seed)
    out = dict(inputs)
    masks = {"agent": inputs.get("agent_mask"), "map": inputs.get("map_mask")}
    for spec in CONTRACTS[stage].inputs:
        name, t = spec.name, inputs[spec.name]
        if spec.dtype == "bool" or name in ("command", "ego_status", "action", "ego_motion", "ego_feature"):
            continue
        if name.startswith(("past_", "future_")):
            prefix = name.split("_")[0]
            mask = inputs.get(f"{prefix}_mask")
            if mask is None or len(spec.shape) < 3 or spec.shape[2] not in ("N", "A"):
                continue
            mask = mask if spec.shape[2] == "N" else mask[:, :, :t.shape[2]]
        else:
            mask = masks[name.split("_")[0]]
        if t.dtype == torch.int64:
            noise = torch.randint(0, 3, t.shape, generator=g)
        else:
            noise = torch.randn(t.shape, generator=g) * 3
        pad = ~mask.reshape(*mask.shape, *([1] * (t.dim() - mask.dim())))
        out[name] = torch.where(pad, noise.to(t.dtype), t)
    return out


def _valid_parts(stage: str, outputs, inputs) -> list[torch.Tensor]:
    """Each output restricted to occupied slots (agent- or map-indexed outputs), or whole."""
    parts = []
    for spec, o in zip(CONTRACTS[stage].outputs, outputs):
        if len(spec.shape) > 1 and spec.shape[1] == "A":
            parts.append(o[inputs["agent_mask"]])
        elif len(spec.shape) > 1 and spec.shape[1] == "M":
            parts.append(o[inputs["map_mask"]])
        else:
            parts.append(o)
    return parts


@pytest.mark.parametrize("stage", list(CONTRACTS))
def test_stage_contract_padding_and_empty_cache(built, stage):
    cfg, stages = built
    module = stages[stage]
    inputs = example_inputs(stage, cfg, seed=1)
    with torch.no_grad():
        outputs = module(*inputs.values())
        assert len(outputs) == len(CONTRACTS[stage].outputs)
        for spec, o in zip(CONTRACTS[stage].outputs, outputs):
            assert tuple(o.shape) == spec.resolve(cfg) and o.numpy().dtype == spec.dtype, spec.name
            assert torch.isfinite(o).all(), spec.name
        # masked slots (current, cached, future) do not influence occupied ones
        perturbed = module(*_perturb_padding(stage, inputs, seed=2).values())
        for a, b in zip(_valid_parts(stage, outputs, inputs), _valid_parts(stage, perturbed, inputs)):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
        # an all-padding frame and cache (the first frame of an empty scene) stays finite
        empty = example_inputs(stage, cfg, seed=3, fill=0.0)
        for o in module(*empty.values()):
            assert torch.isfinite(o).all()


def test_padding_perturbation_is_seen_by_an_unmasked_check(built):
    """Guard for the test above: the same perturbation applied to *all* slots does change outputs."""
    cfg, stages = built
    inputs = example_inputs("dreamer_step", cfg, seed=1, fill=1.0)
    inputs["agent_mask"][:] = False
    changed = _perturb_padding("dreamer_step", inputs, seed=2)
    inputs["agent_mask"][:] = True
    with torch.no_grad():
        a = stages["dreamer_step"](*inputs.values())[0]
        b = stages["dreamer_step"](*changed.values())[0]
    assert not torch.allclose(a, b)


def _prior_motion(modes: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
    """An untrained motion head's answer: the mode anchors ``[K, T, 2]`` (agent heading frame)
    rotated into each agent's heading and moved to its centre (``anchor [A, 11]``) -> ``[A, K, T, 2]``."""
    s, c = anchor[:, 6, None, None], anchor[:, 7, None, None]
    x, y = modes[None, ..., 0], modes[None, ..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1) + anchor[:, None, None, 0:2]


def test_untrained_heads_start_from_their_priors():
    """Untrained, the dreamer keeps every confidence (as GIA keeps the boxes) and the planner's
    heads return their mode anchors: a random-init model forecasts like the references."""
    cfg = get_config("tiny")
    stages = build_stages(cfg, seed=0)
    inputs = example_inputs("dreamer_step", cfg, seed=1)
    head_in = example_inputs("baseline_head", cfg, seed=1)
    with torch.no_grad():
        dream = dict(zip(CONTRACTS["dreamer_step"].output_names, stages["dreamer_step"](*inputs.values())))
        head = dict(zip(CONTRACTS["baseline_head"].output_names, stages["baseline_head"](*head_in.values())))
    for name in ("agent_score", "map_score"):
        torch.testing.assert_close(dream[f"next_{name}"], inputs[name].clamp(1e-3, 1 - 1e-3))
    plan_head, motion_head = stages["baseline_head"].plan, stages["baseline_head"].motion
    torch.testing.assert_close(head["plan"][0], plan_head.anchors)
    torch.testing.assert_close(head["motion"][0], _prior_motion(motion_head.anchors, head_in["agent_anchor"][0]))


def _random_stage(name: str, **switches):
    """The tiny config with ``switches`` set, and its stage ``name`` with random weights."""
    from dataclasses import replace
    cfg = replace(get_config("tiny"), **switches)
    stage = build_stages(cfg)[name]
    torch.manual_seed(0)
    with torch.no_grad():
        for prm in stage.parameters():
            prm.normal_(0.0, 0.2)
    return cfg, stage


@pytest.mark.parametrize("map_refine", [False, True])
def test_map_refine_switch(map_refine):
    # off: the forecast map is Global Instance Alignment's whatever the decoder's weights; on:
    # trained (here: random) weights move it
    cfg, step = _random_stage("dreamer_step", map_refine=map_refine)
    feeds = example_inputs("dreamer_step", cfg)
    with torch.no_grad():
        out = dict(zip(CONTRACTS["dreamer_step"].output_names, step(*feeds.values())))
    q, m = cfg.map_points, cfg.num_map
    now = feeds["map_anchor"].reshape(-1, m, q, 2)
    gia = continue_map(now, align_map(feeds["map_anchor"], feeds["ego_motion"]).reshape(-1, m, q, 2),
                       feeds["ego_motion"], cfg.frame_config().map_range).reshape(-1, m, 2 * q)
    assert (step.dreamer.map_reg is None) == (not map_refine)
    assert torch.equal(out["next_map_anchor"], gia) == (not map_refine)


@pytest.mark.parametrize("norm", [False, True])
def test_plan_memory_norm_makes_the_planning_refiner_blind_to_the_future_features_scale(norm):
    # on: the future instance features are layer-normalised before the cross-attention, so scaling
    # them (the world model's features run 30-250x the ego feature's norm) changes nothing
    cfg, refiner = _random_stage("planning_refiner", plan_memory_norm=norm)
    feeds = example_inputs("planning_refiner", cfg)
    scaled = {**feeds, "future_feature": feeds["future_feature"] * 50.0}
    with torch.no_grad():
        got, want = (refiner(*f.values())[0] for f in (scaled, feeds))
    assert torch.allclose(got, want, atol=1e-4, rtol=1e-4) == norm


def test_a_config_from_before_plan_memory_norm_reads_as_without_it():
    # checkpoints made before the switch keep the graph they were trained with
    from sparseworld.runtime.config import ModelConfig
    old = {k: v for k, v in get_config("tiny").to_dict().items() if k != "plan_memory_norm"}
    assert get_config("tiny").plan_memory_norm and not ModelConfig.from_dict(old).plan_memory_norm


def test_analytic_flops_match_the_flop_counter():
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    for name in ("tiny", "small"):
        cfg = get_config(name)
        analytic = stage_flops(cfg)
        for stage, module in build_stages(cfg).items():
            with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
                module(*example_inputs(stage, cfg).values())
            assert analytic[stage] == counter.get_total_flops(), (name, stage)


def test_parameter_counts():
    cfg = get_config("tiny")
    stages = build_stages(cfg)
    assert stage_parameters(cfg) == {k: sum(p.numel() for p in m.parameters()) for k, m in stages.items()}
    paper = stage_flops(get_config("paper"))
    assert paper["dreamer_step"] > 10 * stage_flops(cfg)["dreamer_step"]


def test_baseline_head_on_a_real_nuscenes_frame():
    cfg = get_config("small")
    scene = load_scene(NUSCENES_0061)
    frame = build_frame(scene, 50, cfg.frame_config())
    history = {s.name: np.zeros(s.resolve(cfg), s.dtype) for s in CONTRACTS["baseline_head"].inputs
               if s.name.startswith("past_")}  # an empty cache (first frame): zeros, masks False
    feeds = {**frame_feeds(frame, cfg), **history}
    assert tuple(feeds) == CONTRACTS["baseline_head"].input_names
    head = build_stages(cfg)["baseline_head"]
    with torch.no_grad():
        out = dict(zip(CONTRACTS["baseline_head"].output_names, head(*(torch.from_numpy(v) for v in feeds.values()))))
    valid = torch.from_numpy(frame.agents.mask)
    assert valid.sum() == frame.agents.count > 20
    for v in out.values():
        assert torch.isfinite(v).all()
    # untrained, the motion is each mode anchor rotated into the agent's heading, from its centre
    anchor = torch.from_numpy(frame.agents.anchors)[valid]
    torch.testing.assert_close(out["motion"][0, valid], _prior_motion(head.motion.anchors, anchor))
    torch.testing.assert_close(out["motion_score"][0, valid].sum(-1), torch.ones(int(valid.sum())))
    assert out["action"].shape == (1, 2 + 2 * cfg.plan_steps + cfg.num_commands)
    assert out["action"][0, -cfg.num_commands:].argmax() == frame.ego.command


def test_slot_attention_is_the_block_over_each_tokens_concatenated_queue():
    """The written-out slot attention (no [B*N, 1+L, D] copies) against the attention block run on
    each token's queue laid out explicitly (itself, then its slot in the L frames), masked keys
    included."""
    from sparseworld.models.layers import AttentionBlock, slot_attention, slot_context

    torch.manual_seed(0)
    b, n, d, length = 2, 7, 32, 3
    block = AttentionBlock(d, 4)
    x, pos, self_pos = torch.randn(3, b, n, d)
    ctx, ctx_pos = torch.randn(2, b, length, n, d)
    mask = torch.rand(b, length, n) > 0.4
    mask[0, :, 0] = False  # a token with an empty queue attends itself alone
    got = slot_attention(block, x, pos, self_pos, slot_context(ctx, ctx_pos, mask))
    queue = torch.cat([x[:, None], ctx], 1).transpose(1, 2).reshape(b * n, 1 + length, d)
    queue_pos = torch.cat([self_pos[:, None], ctx_pos], 1).transpose(1, 2).reshape(b * n, 1 + length, d)
    keep = torch.cat([torch.ones(b, 1, n, dtype=torch.bool), mask], 1).transpose(1, 2).reshape(b * n, 1 + length)
    want = block(x.reshape(b * n, 1, d), pos.reshape(b * n, 1, d), queue, queue_pos, keep).reshape(b, n, d)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    alone = block(x[:1, :1], pos[:1, :1], x[:1, :1], self_pos[:1, :1], torch.ones(1, 1, dtype=torch.bool))
    torch.testing.assert_close(got[:1, :1], alone, atol=1e-5, rtol=1e-5)


def test_the_shipped_checkpoint_is_the_small_preset():
    # one source of truth: a preset change without a new checkpoint (or the reverse) fails here
    from sparseworld.models.checkpoint import load_checkpoint
    from sparseworld.paths import shipped_checkpoint
    cfg, stages, _ = load_checkpoint(shipped_checkpoint())
    assert cfg == get_config("small") and not cfg.map_refine
    assert stages["dreamer_step"].dreamer.map_reg is None


@pytest.mark.parametrize("f", [1, 3])
def test_forecast_trajectory_continues_the_last_step_against_the_closed_form(f):
    from sparseworld.models.planner import forecast_trajectory
    now = torch.tensor([[[1.0, -2.0], [0.0, 0.0]]])  # [B=1, A=2, 2]
    step = torch.tensor([[[0.5, 0.25], [-1.0, 0.0]]])
    future = torch.stack([now + (j + 1) * step for j in range(f)], 1)  # [1, f, A, 2]: constant velocity
    future[:, :f - 1] += 7.0  # only the last step (and the one before it, or now) sets the continuation
    if f > 1:
        future[:, -2] = future[:, -1] - step
    got = forecast_trajectory(now, future, 12)
    assert got.shape == (1, 2, 12, 2)
    torch.testing.assert_close(got[:, :, :f], future.transpose(1, 2))
    want = now[:, :, None] + torch.arange(f + 1, 13.0)[:, None] * step[:, :, None]
    torch.testing.assert_close(got[:, :, f:], want)


def test_forecast_mode_takes_the_least_likely_mode_of_known_agents():
    from dataclasses import replace

    from sparseworld.models.layers import zero_init
    from sparseworld.models.planner import forecast_trajectory
    from sparseworld.runtime.spec import ANCHOR_XY
    cfg, on = _random_stage("motion_refiner")
    off = STAGE_CLASSES["motion_refiner"](replace(cfg, forecast_mode=False))
    off.load_state_dict(on.state_dict())
    feeds = example_inputs("motion_refiner", cfg, seed=1)
    # what the mode should hold, from the inputs: the agents' x, y now and in the f frames; known:
    # occupied now and in every future frame
    trajs = forecast_trajectory(feeds["agent_anchor"][..., ANCHOR_XY], feeds["future_agent_anchor"][..., ANCHOR_XY],
                                cfg.motion_steps)
    known = feeds["agent_mask"] & feeds["future_mask"][:, :, :cfg.num_agents].all(1)
    assert known.any() and not known.all()
    with torch.no_grad():
        (m_on, s_on), (m_off, s_off) = on(**feeds), off(**feeds)
    assert torch.equal(s_on, s_off)  # scores are the learned modes'
    take = torch.nn.functional.one_hot(s_off.argmin(-1), cfg.motion_modes).bool() & known[..., None]
    assert torch.equal(m_on[take], trajs[known])
    assert torch.equal(m_on[~take], m_off[~take])
    # equally likely modes (a silent score head): the forecast takes the last, the first stays the most likely
    with torch.no_grad():
        zero_init(on.motion.cls[-1])
        m_tie, s_tie = on(**feeds)
    assert torch.equal(m_tie[:, :, -1][known], trajs[known]) and s_tie.argmax(-1).eq(0).all()


def test_slot_attention_projects_its_context_as_rows():
    """Guard of the torch.compile fix (bench/README.md): the context's key and value
    projections take ``[B*N*L, D]`` rows; on the ``[B*N, L, D]`` view inductor (frozen weights)
    made each a ``bmm`` over the weight copied once per slot."""
    from sparseworld.models.layers import AttentionBlock, slot_attention, slot_context

    torch.manual_seed(0)
    b, n, d, length = 1, 5, 16, 3
    block = AttentionBlock(d, 2)
    seen = []
    for lin in (block.attn.k, block.attn.v):
        lin.register_forward_hook(lambda m, args, out: seen.append(tuple(args[0].shape)))
    x, pos, self_pos = torch.randn(3, b, n, d)
    ctx, ctx_pos = torch.randn(2, b, length, n, d)
    slot_attention(block, x, pos, self_pos, slot_context(ctx, ctx_pos, torch.ones(b, length, n, dtype=torch.bool)))
    assert seen.count((b * n * length, d)) == 2  # keys and values of the context, as rows
    assert (b * n, length, d) not in seen


@pytest.mark.parametrize("change, message", [
    ({"num_heads": 5}, "embed_dims 32 not divisible by num_heads 5"),
    ({"future_steps": 9}, r"future_steps must be in \[1, 8\]"),
    ({"future_steps": 3, "motion_steps": 2}, r"motion_steps \(2\) must be at least future_steps \(3\)"),
    ({"topk_map": 0}, "topk_agents, topk_map and cache_frames must be >= 1"),
])
def test_model_config_names_what_is_wrong(change, message):
    from dataclasses import replace

    from sparseworld.runtime.errors import SparseWorldError
    with pytest.raises(SparseWorldError, match=message):
        replace(get_config("tiny"), **change)
