"""The Safety-Critical Loss: the torch twin (training) against numpy + python-fcl (inference, ATS).

Both implement one definition (``runtime/safety.py``, ``models/training/scl.py``): the SAV of
a plan step is ``sum over agents with d_k < theta of (theta - d_k) n_k`` with d_k the signed
distance of the oriented boxes and n_k the unit push of the ego away from the agent.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sparseworld.models.training import scl as T  # noqa: E402
from sparseworld.runtime import safety as S  # noqa: E402

EGO_SIZE, OFFSET, THETA = (4.08, 1.85), 1.39, 0.5


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def _random_case(rng: np.random.Generator, k: int = 10):
    """A curving 6-step ego plan and agents scattered around each step's ego box."""
    speed, yaw_rate = rng.uniform(0.5, 12.0), rng.uniform(-0.4, 0.4)
    t = 0.5 * np.arange(1, 7)
    heading = yaw_rate * t
    traj = np.cumsum(0.5 * speed * np.stack([np.cos(heading), np.sin(heading)], -1), axis=0)
    if rng.random() < 0.2:  # a standing ego: a stationary plan, heading 0
        traj = rng.normal(scale=0.05, size=(6, 2))
    ego = S.ego_boxes(traj, EGO_SIZE, OFFSET)
    boxes = np.zeros((6, k, 5))
    boxes[..., 0:2] = ego[:, None, 0:2] + rng.uniform(-6.0, 6.0, (6, k, 2))
    boxes[..., 2] = rng.uniform(-math.pi, math.pi, (6, k))
    boxes[..., 3] = rng.uniform(0.5, 5.0, (6, k))
    boxes[..., 4] = rng.uniform(0.5, 2.2, (6, k))
    mask = rng.random((6, k)) < 0.9
    return traj, boxes, mask


def test_signed_distances_and_directions_agree_with_fcl():
    rng = np.random.default_rng(0)
    counts = {"separated": 0, "close": 0, "overlapping": 0}
    for _ in range(40):
        traj, boxes, _ = _random_case(rng)
        ego = S.ego_boxes(traj, EGO_SIZE, OFFSET)
        for t in range(6):
            e = T.box_corners(_t(ego[t, :2]), _t(ego[t, 2]), _t(ego[t, 3]), _t(ego[t, 4]))
            for b in boxes[t]:
                a = T.box_corners(_t(b[:2]), _t(b[2]), _t(b[3]), _t(b[4]))
                d_t, n_t = T.signed_distance(e, a)
                d_f, n_f = S.signed_distance(S.box_object(ego[t]), S.box_object(b))
                assert d_t.item() == pytest.approx(d_f, abs=1e-4)
                if abs(d_f) > 1e-3:
                    np.testing.assert_allclose(n_t.numpy(), n_f, atol=1e-4)
                counts["overlapping" if d_f < 0 else "close" if d_f < THETA else "separated"] += 1
    assert min(counts.values()) >= 50, counts


def test_sav_and_scl_agree_with_the_runtime_on_the_same_boxes():
    rng = np.random.default_rng(1)
    active = 0
    for _ in range(30):
        traj, boxes, mask = _random_case(rng)
        want = S.sav_vectors(traj, EGO_SIZE, OFFSET, boxes, mask, THETA)
        got = T.sav_vectors(_t(traj), EGO_SIZE, OFFSET, _t(boxes), torch.as_tensor(mask), THETA).numpy()
        np.testing.assert_allclose(got, want, atol=1e-4)
        assert T.safety_critical_loss(_t(got)).item() == pytest.approx(S.scl(want), abs=1e-4)
        active += int((np.linalg.norm(want, axis=-1) > 0).sum())
    assert active > 30  # the cases exercise the loss, not only empty steps
    # batched: the same cases in one call
    cases = [_random_case(rng) for _ in range(4)]
    got = T.sav_vectors(_t(np.stack([c[0] for c in cases])), EGO_SIZE, OFFSET, _t(np.stack([c[1] for c in cases])),
                        torch.as_tensor(np.stack([c[2] for c in cases])), THETA).numpy()
    for g, (traj, boxes, mask) in zip(got, cases):
        np.testing.assert_allclose(g, S.sav_vectors(traj, EGO_SIZE, OFFSET, boxes, mask, THETA), atol=1e-4)


def test_headings_agree_with_the_runtime():
    rng = np.random.default_rng(2)
    traj = np.cumsum(rng.normal(scale=0.3, size=(5, 6, 2)), axis=1)  # short steps keep the heading
    start, yaw0 = rng.normal(size=(5, 2)), rng.uniform(-3, 3, 5)
    np.testing.assert_allclose(T.trajectory_headings(_t(traj)).numpy(), S.trajectory_headings(traj), atol=1e-9)
    np.testing.assert_allclose(T.trajectory_headings(_t(traj), _t(start), _t(yaw0)).numpy(),
                               S.trajectory_headings(traj, start, yaw0), atol=1e-9)
    plans = np.concatenate([traj, 0.1 * traj])  # moving plans and stationary ones
    np.testing.assert_allclose(T.plan_headings(_t(plans)).numpy(), S.plan_headings(plans), atol=1e-9)


def test_plan_headings_follow_the_box_protocol():
    """SparseDrive's get_yaw: central differences; 0 when the plan ends within 0.5 m of its start."""
    creep_back = np.array([[-0.09, 0.01], [-0.08, 0.01], [0.0, 0.0], [0.2, 0.0], [0.4, 0.0], [0.6, 0.0]])
    yaw = S.plan_headings(creep_back)
    assert yaw[0] == pytest.approx(math.atan2(0.01, -0.08))  # from the origin to the second point: backwards
    assert yaw[-1] == pytest.approx(0.0)  # a backward difference at the last point
    assert np.all(S.plan_headings(0.5 * creep_back) == 0.0)  # ends 0.3 m from its start: stationary
    arc = np.stack([np.sin(np.arange(1, 7) / 4), 1 - np.cos(np.arange(1, 7) / 4)], -1) * 10  # radius 10 m
    np.testing.assert_allclose(S.plan_headings(arc)[:-1], np.arange(1, 6) / 4, atol=1e-12)  # the tangent


def test_sav_sees_the_car_behind_a_plan_that_creeps_backwards():
    """The backward creep turns the ego box about its reference point onto the car behind it,
    for the runtime and the loss alike; the loss's gradient stays finite on such short steps."""
    creep_back = np.array([[-0.09, 0.01], [-0.08, 0.01], [0.0, 0.0], [0.2, 0.0], [0.4, 0.0], [0.6, 0.0]])
    behind = np.array([-2.0 - 2.5, 0.0, 0.0, 4.0, 1.9])  # its front 0.5 m behind the reference point
    boxes, mask = np.broadcast_to(behind, (6, 1, 5)).copy(), np.ones((6, 1), bool)
    want = S.sav_vectors(creep_back, EGO_SIZE, OFFSET, boxes, mask, THETA)
    assert want[0, 0] > 1.0 and np.all(want[2:] == 0.0)  # pushed forward at the backward steps only
    traj = _t(creep_back).requires_grad_(True)
    got = T.sav_vectors(traj, EGO_SIZE, OFFSET, _t(boxes), torch.as_tensor(mask), THETA)
    np.testing.assert_allclose(got.detach().numpy(), want, atol=1e-4)
    T.safety_critical_loss(got).backward()
    assert torch.isfinite(traj.grad).all() and traj.grad[0, 0] < 0  # descending moves the first point forward


def _ahead(gap: float) -> np.ndarray:
    """An agent 4 x 2 m straight ahead of the ego box at plan step 1 (ego at (2, 0) heading +x)."""
    front = 2.0 + OFFSET + EGO_SIZE[0] / 2
    return np.array([front + gap + 2.0, 0.0, 0.0, 4.0, 2.0])


def test_known_answers():
    traj = _t([[2.0, 0.0], [4.0, 0.0]])
    boxes = np.zeros((2, 2, 5))
    boxes[:, :, 3:] = 1.0
    boxes[:, :, 0] = 100.0  # far away
    boxes[0, 0] = _ahead(0.2)  # 0.2 m gap: pushed back by 0.3 m
    left = 0.0 + EGO_SIZE[1] / 2 + 1.0 - 0.3  # 2 m wide agent overlapping the ego's left side by 0.3 m
    boxes[1, 1] = [4.0 + OFFSET, left, 0.0, 2.0, 2.0]
    mask = torch.ones(2, 2, dtype=torch.bool)
    v = T.sav_vectors(traj, EGO_SIZE, OFFSET, _t(boxes), mask, THETA)
    torch.testing.assert_close(v, _t([[-0.3, 0.0], [0.0, -0.8]]), atol=1e-9, rtol=0)
    assert T.safety_critical_loss(v).item() == pytest.approx((0.3 + 0.8) / 2)
    # masked agents and far agents give nothing; the loss of an untouched plan is 0
    v0 = T.sav_vectors(traj, EGO_SIZE, OFFSET, _t(boxes), torch.zeros(2, 2, dtype=torch.bool), THETA)
    assert torch.count_nonzero(v0) == 0 and T.safety_critical_loss(v0).item() == 0.0
    assert T.safety_critical_loss(_t([[3.0, 4.0], [0.0, 0.0], [0.0, 0.0]])).item() == pytest.approx(5.0)


def test_the_loss_pushes_the_plan_away_from_the_agent():
    traj = _t([[2.0, 0.0], [4.0, 0.0]]).requires_grad_(True)
    boxes = np.zeros((2, 1, 5))
    boxes[:, 0] = _ahead(0.1)
    mask = torch.ones(2, 1, dtype=torch.bool)
    loss = T.safety_critical_loss(T.sav_vectors(traj, EGO_SIZE, OFFSET, _t(boxes), mask, THETA))
    loss.backward()
    assert torch.isfinite(traj.grad).all()
    assert traj.grad[0, 0] > 0  # descending the gradient moves the ego back, away from the agent ahead
    with torch.no_grad():
        moved = traj - 0.1 * traj.grad
    after = T.safety_critical_loss(T.sav_vectors(moved, EGO_SIZE, OFFSET, _t(boxes), mask, THETA))
    assert after < loss


def test_leaving_out_far_agents_changes_no_sav_nor_gradient(monkeypatch):
    """``near_agents`` prunes only agents that cannot come within theta: a bus whose centre lies far
    ahead but whose rear is 0.2 m from the ego's front stays (its own length counts)."""
    rng = np.random.default_rng(3)
    cases = [_random_case(rng, k=12) for _ in range(16)]
    traj, boxes, mask = (np.stack([c[i] for c in cases]) for i in range(3))
    boxes[:, :, -4:, 0:2] += 60.0  # four agents far from every step of every plan
    ego = S.ego_boxes(traj[0], EGO_SIZE, OFFSET)[0]  # x, y, yaw, length, width at step 1
    ahead = ego[3] / 2 + 0.2 + 8.0
    boxes[0, 0, 0] = [ego[0] + ahead * math.cos(ego[2]), ego[1] + ahead * math.sin(ego[2]), ego[2], 16.0, 2.5]
    boxes[0, 0, 1:, 0:2] += 60.0  # the bus alone near the first step of the first plan
    mask[0, 0, 0] = True

    def savs_and_gradient():
        t = _t(traj).requires_grad_(True)
        v = T.sav_vectors(t, EGO_SIZE, OFFSET, _t(boxes), torch.as_tensor(mask), THETA)
        T.safety_critical_loss(v).sum().backward()
        return v.detach(), t.grad

    centre = _t(np.stack([S.ego_boxes(p, EGO_SIZE, OFFSET)[:, :2] for p in traj]))
    kept, _ = T.near_agents(centre, _t(EGO_SIZE), _t(boxes), torch.as_tensor(mask), THETA)
    assert kept.shape[-2] <= 8  # the far four are gone for every plan
    v, g = savs_and_gradient()
    np.testing.assert_allclose(v[0, 0].numpy(), -0.3 * np.array([math.cos(ego[2]), math.sin(ego[2])]),
                               atol=1e-9)  # the bus pushes the ego back by theta - 0.2
    monkeypatch.setattr(T, "near_agents", lambda c, s, b, m, theta: (b, m))  # no pruning
    v0, g0 = savs_and_gradient()
    torch.testing.assert_close(v, v0, atol=1e-12, rtol=0)
    torch.testing.assert_close(g, g0, atol=1e-12, rtol=0)


def test_every_modes_cost_is_its_scl_under_the_worse_of_two_forecasts():
    """``mode_costs`` (stage 3: the SCL of each plan mode) against the runtime twin, mode by mode."""
    rng = np.random.default_rng(5)
    cases = [[_random_case(rng) for _ in range(3)] for _ in range(4)]  # 4 rows x 3 modes
    traj = np.stack([[m[0] for m in row] for row in cases])  # [4, 3, 6, 2]
    forecasts = [np.stack([row[0][1] for row in cases]), np.stack([row[1][1] for row in cases])]  # [4, 6, 10, 5]
    mask = np.stack([row[2][2] for row in cases])  # [4, 6, 10]
    got = T.mode_costs(_t(traj), _t(np.tile(EGO_SIZE, (4, 1))), _t(np.full(4, OFFSET)),
                       tuple(_t(f) for f in forecasts), torch.as_tensor(mask), THETA).numpy()
    per = np.array([[[S.scl(S.sav_vectors(traj[b, k], EGO_SIZE, OFFSET, f[b], mask[b], THETA)) for k in range(3)]
                     for b in range(4)] for f in forecasts])  # [2 forecasts, 4, 3]
    assert (per.max(0) > 0).sum() >= 6 and (per[0] > per[1]).any() and (per[1] > per[0]).any()  # both forecasts lead
    np.testing.assert_allclose(got, per.max(0), atol=1e-4)
