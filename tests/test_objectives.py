"""Each loss of the paper against hand-computed values on tiny analytic velocity fields."""

from __future__ import annotations

import math

import pytest
import torch

from lerobot_trajfm.core import objectives as obj


def scalar(value: float) -> torch.Tensor:
    """A (B=1, H=1, D=1) action."""
    return torch.tensor([[[value]]], dtype=torch.float64)


def times(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def field_identity(x, t, row):
    """v(x, t) = x."""
    return x.clone()


def field_time(x, t, row):
    """v(x, t) = t (broadcast over the action)."""
    return t[..., None, None].expand_as(x).clone()


def run(objective, field):
    return float(obj.evaluate_objective(objective, field))


# ----------------------------------------------------------------------------------------------
# Exact straight-line field: zero loss everywhere
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def random_pair():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(6, 16, 4, generator=g, dtype=torch.float64)
    x1 = torch.randn(6, 16, 4, generator=g, dtype=torch.float64)
    return x0, x1


def exact_field(x0, x1):
    def v(x, t, row):
        return (x1 - x0)[row]

    return v


def test_exact_field_gives_zero_for_every_term(random_pair):
    x0, x1 = random_pair
    g = torch.Generator().manual_seed(1)
    v = exact_field(x0, x1)
    b = x0.shape[0]
    t0, t1 = obj.sample_segment_times(3, b, generator=g)
    losses = obj.evaluate_objectives(
        {
            "cfm": obj.consistency_fm_loss(x0, x1, obj.sample_cfm_times(b, 5e-3, generator=g).double()),
            "rect": obj.rectified_flow_loss(x0, x1, obj.sample_uniform_times(b, generator=g).double()),
            "multistep": obj.multistep_consistency_loss(x0, x1, t0.double(), t1.double()),
            "vel": obj.velocity_smoothness_loss(x0, x1, obj.sample_smoothness_times(5, b, generator=g).double()),
            "action": obj.action_endpoint_loss(x0, x1),
        },
        v,
    )
    for name, value in losses.items():
        assert float(value) == pytest.approx(0.0, abs=1e-20), name


def test_wrong_field_gives_positive_loss(random_pair):
    x0, x1 = random_pair
    zero = lambda x, t, row: torch.zeros_like(x)  # noqa: E731
    assert run(obj.rectified_flow_loss(x0, x1, times(*[0.3] * 6)), zero) > 0.1
    assert run(obj.action_endpoint_loss(x0, x1), zero) > 0.1


# ----------------------------------------------------------------------------------------------
# Hand-computed values
# ----------------------------------------------------------------------------------------------
def test_rectified_flow_hand_value():
    # x0 = 0, x1 = 1, t = 0.5, v = x -> v(x_t) = 0.5, target 1: (0.5 - 1)^2
    assert run(obj.rectified_flow_loss(scalar(0.0), scalar(1.0), times(0.5)), field_identity) == pytest.approx(0.25)


def test_multistep_hand_value():
    # v = x; 4 Euler steps of h = (0.6 - 0.2) / 4 from x_{0.2} = 0.2: x_S = 0.2 * 1.1^4
    x0, x1 = scalar(0.0), scalar(1.0)
    t0, t1 = times(0.2)[None], times(0.6)[None]
    got = run(obj.multistep_consistency_loss(x0, x1, t0, t1, num_steps=4), field_identity)
    displacement = 0.2 * 1.1**4 - 0.2
    assert got == pytest.approx((displacement - 0.4) ** 2)


def test_multistep_averages_segments():
    x0, x1 = scalar(0.0), scalar(1.0)
    t0, t1 = times(0.2, 0.0)[:, None], times(0.6, 1.0)[:, None]  # K = 2 segments, B = 1
    got = run(obj.multistep_consistency_loss(x0, x1, t0, t1, num_steps=4), field_identity)
    first = (0.2 * 1.1**4 - 0.2 - 0.4) ** 2
    second = (0.0 - 1.0) ** 2  # starts at x0 = 0, v = x keeps it at 0
    assert got == pytest.approx((first + second) / 2)


def test_velocity_smoothness_hand_value():
    # v = t at 5 times spaced 0.2 apart: each consecutive difference is 0.2
    t = obj.sample_smoothness_times(5, 1, generator=torch.Generator().manual_seed(3)).double()
    assert torch.allclose(t[1:] - t[:-1], torch.full((4, 1), 0.2, dtype=torch.float64))
    assert run(obj.velocity_smoothness_loss(scalar(0.0), scalar(1.0), t), field_time) == pytest.approx(0.04)


def test_action_endpoint_hand_value():
    # v = x; 5 Euler steps of 0.2 from x0 = 1: 1.2^5, target x1 = 0
    assert run(obj.action_endpoint_loss(scalar(1.0), scalar(0.0), num_steps=5), field_identity) == pytest.approx(
        1.2**10
    )


def test_consistency_fm_hand_values():
    x0, x1 = scalar(0.0), scalar(1.0)
    zero = lambda x, t, row: torch.zeros_like(x)  # noqa: E731
    # t = 0.1: r = 0.8 < 1, tau = 1/3; v = 0 so f_t = x_t = 0.1 and f_r = x_r = 0.8
    assert run(obj.consistency_fm_loss(x0, x1, times(0.1)), zero) == pytest.approx(0.49)
    # t = 0.5: r clamps to 1, so f_r is the exact path point at tau(0.5) = 2/3
    assert run(obj.consistency_fm_loss(x0, x1, times(0.5)), zero) == pytest.approx((0.5 - 2 / 3) ** 2)
    # v = x at t = 0.1: f_t = 0.1 + (1/3 - 0.1) 0.1, f_r = 0.8 + (1/3 - 0.8) 0.8, plus alpha (0.1 - 0.8)^2
    ft = 0.1 + (1 / 3 - 0.1) * 0.1
    fr = 0.8 + (1 / 3 - 0.8) * 0.8
    expected = (ft - fr) ** 2 + 0.8 * (0.1 - 0.8) ** 2
    assert run(obj.consistency_fm_loss(x0, x1, times(0.1)), field_identity) == pytest.approx(expected)


def test_consistency_fm_velocity_mask_of_the_reference_codes():
    x0, x1 = scalar(0.0), scalar(1.0)
    ft = 0.1 + (1 / 3 - 0.1) * 0.1
    # delta = 0.7: r = 0.8 leaves t = 0.1's segment (tau - t = 0.233 < 0.707), so the mask drops the
    # velocity term and only the position term is left
    masked = obj.consistency_fm_loss(x0, x1, times(0.1), velocity_mask=True)
    assert run(masked, field_identity) == pytest.approx((ft - (0.8 + (1 / 3 - 0.8) * 0.8)) ** 2)
    # delta = 0.1: r = 0.2 stays inside (0.233 > 0.101): the velocity term counts, mask or not
    for mask in (True, False):
        loss = obj.consistency_fm_loss(x0, x1, times(0.1), delta=0.1, velocity_mask=mask)
        fr = 0.2 + (1 / 3 - 0.2) * 0.2
        assert run(loss, field_identity) == pytest.approx((ft - fr) ** 2 + 0.8 * (0.1 - 0.2) ** 2)


def test_consistency_fm_stop_gradient_target():
    x0, x1 = scalar(0.0), scalar(1.0)
    theta = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    seen = []

    def field(x, t, row):
        v = theta * x
        seen.append((x.shape[0], v.requires_grad))
        return v

    loss = obj.evaluate_objective(obj.consistency_fm_loss(x0, x1, times(0.1)), field)
    loss.backward()
    # the t branch with autograd, the r branch (a fixed target) in a second call without it
    assert seen == [(1, True), (1, False)] and theta.grad.abs() > 0
    # without the stop-gradient both branches share one call with autograd
    seen.clear()
    value = obj.evaluate_objective(obj.consistency_fm_loss(x0, x1, times(0.1), stop_gradient_target=False), field)
    assert seen == [(2, True)] and float(value.detach()) == pytest.approx(float(loss.detach()))


def test_segment_end():
    t = torch.tensor([0.005, 0.2, 1 / 3, 0.5, 0.9, 1.0])
    assert torch.allclose(obj.segment_end(t, 3), torch.tensor([1 / 3, 1 / 3, 1 / 3, 2 / 3, 1.0, 1.0]))


def test_time_samplers_ranges():
    g = torch.Generator().manual_seed(0)
    t = obj.sample_cfm_times(10000, 0.3, generator=g)
    assert t.min() >= 0.3 and t.max() <= 1.0
    t0, t1 = obj.sample_segment_times(3, 1000, generator=g)
    assert t0.shape == (3, 1000) and bool((t0 <= t1).all())
    s = obj.sample_smoothness_times(5, 1000, generator=g)
    assert bool((s[1:] > s[:-1]).all()) and s.min() >= 0 and s.max() < 1


# ----------------------------------------------------------------------------------------------
# Gradients through the rollout, masking, batching
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("steps", [1, 4, 7])
def test_multistep_gradient_flows_through_every_step(steps):
    # v = theta x: x_S = x_s (1 + h theta)^S. The exact derivative of the loss needs the
    # chain through all S steps; detaching x between steps would give S * (...) terms instead.
    x0, x1 = scalar(0.0), scalar(1.0)
    a, b = 0.2, 0.6
    h = (b - a) / steps
    theta = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    loss = obj.evaluate_objective(
        obj.multistep_consistency_loss(x0, x1, times(a)[None], times(b)[None], num_steps=steps),
        lambda x, t, row: theta * x,
    )
    loss.backward()
    th = 0.7
    residual = a * ((1 + h * th) ** steps - 1) - (b - a)
    expected = 2 * residual * a * steps * (1 + h * th) ** (steps - 1) * h
    assert float(theta.grad) == pytest.approx(expected, rel=1e-10)
    if steps > 1:
        # the truncated (per-step detached) gradient would be different
        truncated = 2 * residual * sum(a * (1 + h * th) ** s * h for s in range(steps))
        assert not math.isclose(float(theta.grad), truncated, rel_tol=1e-6)


def test_action_endpoint_gradient_flows_through_every_step():
    theta = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    loss = obj.evaluate_objective(obj.action_endpoint_loss(scalar(1.0), scalar(0.0), num_steps=5), lambda x, t, row: theta * x)
    loss.backward()
    # L = (1 + 0.2 theta)^10 -> dL/dtheta = 10 (1 + 0.2 theta)^9 0.2
    assert float(theta.grad) == pytest.approx(10 * 1.1**9 * 0.2)


def test_padded_actions_are_excluded(random_pair):
    x0, x1 = random_pair
    valid = torch.ones(x1.shape[:2], dtype=torch.bool)
    valid[:, 10:] = False
    garbage = x1.clone()
    garbage[:, 10:] = 1e6
    zero = lambda x, t, row: torch.zeros_like(x)  # noqa: E731
    t = times(*[0.4] * x1.shape[0])
    masked = run(obj.rectified_flow_loss(x0, garbage, t, valid=valid), zero)
    reference = run(obj.rectified_flow_loss(x0[:, :10], x1[:, :10], t), zero)
    assert masked == pytest.approx(reference)
    # and the same for a rollout term
    masked = run(obj.action_endpoint_loss(x0, garbage, valid=valid), zero)
    assert masked == pytest.approx(run(obj.action_endpoint_loss(x0[:, :10], x1[:, :10]), zero))


def test_lockstep_batching_matches_separate_runs_and_batches_calls(random_pair):
    x0, x1 = random_pair
    b = x0.shape[0]
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 32), torch.nn.Tanh(), torch.nn.Linear(32, 4)).double()
    calls = []

    def field(x, t, row):
        calls.append(x.shape[0])
        inp = torch.cat([x, t[..., None, None].expand(*x.shape[:-1], 1)], dim=-1)
        return net(inp)

    g = torch.Generator().manual_seed(5)
    t_cfm = obj.sample_cfm_times(b, 5e-3, generator=g).double()
    t_rect = obj.sample_uniform_times(b, generator=g).double()
    t0, t1 = (t.double() for t in obj.sample_segment_times(3, b, generator=g))
    t_vel = obj.sample_smoothness_times(5, b, generator=g).double()

    def objectives():
        return {
            "cfm": obj.consistency_fm_loss(x0, x1, t_cfm),
            "rect": obj.rectified_flow_loss(x0, x1, t_rect),
            "multistep": obj.multistep_consistency_loss(x0, x1, t0, t1, num_steps=4),
            "vel": obj.velocity_smoothness_loss(x0, x1, t_vel),
            "action": obj.action_endpoint_loss(x0, x1, num_steps=5),
        }

    together = obj.evaluate_objectives(objectives(), field)
    # 5 rounds: (2 + 1 + 3 + 5 + 1) copies of the batch (B = 6), L_CFM's stop-gradient target
    # copy in a call of its own without autograd, then multistep (3) + action (1) three times,
    # then action alone
    assert calls == [11 * b, b, 4 * b, 4 * b, 4 * b, b]
    calls.clear()
    for name, objective in objectives().items():
        alone = obj.evaluate_objective(objective, field)
        assert float(alone.detach()) == pytest.approx(float(together[name].detach()), rel=1e-12), name
    assert sum(calls) == 25 * b


def test_total_loss_weights():
    terms = {"loss_cfm": torch.tensor(1.0), "loss_rect": torch.tensor(2.0), "loss_vel": torch.tensor(3.0)}
    weights = {"loss_cfm": 1.0, "loss_rect": 1.0, "loss_multistep": 0.5, "loss_vel": 0.1}
    assert float(obj.total_loss(terms, weights)) == pytest.approx(1 + 2 + 0.3)


def test_rows_map_queries_to_their_observation():
    """Each query row carries the index of the batch sample it belongs to."""
    x0 = torch.zeros(4, 2, 1, dtype=torch.float64)
    x1 = torch.arange(4, dtype=torch.float64)[:, None, None].expand(4, 2, 1).clone()
    seen = []

    def field(x, t, row):
        seen.append(row.clone())
        return (x1 - x0)[row]  # needs the right row to be exact

    t0, t1 = torch.zeros(3, 2, dtype=torch.float64), torch.ones(3, 2, dtype=torch.float64)
    # a prefix of the batch (b = 2) works too
    loss = obj.evaluate_objectives(
        {
            "ms": obj.multistep_consistency_loss(x0[:2], x1[:2], t0, t1),
            "rect": obj.rectified_flow_loss(x0, x1, torch.full((4,), 0.5, dtype=torch.float64)),
        },
        field,
    )
    assert float(loss["ms"]) == 0.0 and float(loss["rect"]) == 0.0
    assert seen[0].tolist() == [0, 1] * 3 + [0, 1, 2, 3]


def test_select_rows_is_indexing_with_a_deterministic_backward():
    # 32 samples x 192 features picked 11 times: 67584 elements, above the size from which torch's
    # CPU backward of source[row] adds with parallel atomics (nondeterministic with > 1 thread)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        g = torch.Generator().manual_seed(0)
        source = torch.randn(32, 192, generator=g).requires_grad_(True)
        row = torch.arange(32).repeat(11)
        upstream = torch.randn(len(row), 192, generator=g)

        def gradient():
            source.grad = None
            out = obj.select_rows(source, row)
            (out * upstream).sum().backward()
            return out.detach(), source.grad.clone()

        out, first = gradient()
        assert torch.equal(out, source.detach()[row])  # the forward is plain indexing, bit for bit
        torch.testing.assert_close(first, upstream.view(11, 32, 192).sum(0))  # each sample sums its picks
        for _ in range(20):
            assert torch.equal(gradient()[1], first)
    finally:
        torch.set_num_threads(threads)
