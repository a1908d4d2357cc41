"""RK4 is 4th order and Euler 1st order on an ODE with a known solution (eqs. 13-17)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_trajfm.core.solvers import NFE_PER_STEP, integrate


def field(x, t):
    """dx/dt = cos(t) x + t, a time-dependent linear ODE."""
    return torch.cos(t)[:, None] * x + t[:, None]


def exact(x0: float, t: float) -> float:
    # x(t) = e^{sin t} (x0 + int_0^t s e^{-sin s} ds); the integral numerically (Simpson, fine grid)
    s = np.linspace(0.0, t, 20001)
    f = s * np.exp(-np.sin(s))
    integral = (s[1] - s[0]) / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())
    return math.exp(math.sin(t)) * (x0 + integral)


def observed_order(method: str, steps=(2, 4, 8, 16)) -> float:
    x0 = torch.tensor([[0.7], [-1.3]], dtype=torch.float64)
    truth = torch.tensor([[exact(0.7, 1.0)], [exact(-1.3, 1.0)]], dtype=torch.float64)
    errors = [float((integrate(field, x0, method=method, num_steps=n) - truth).abs().max()) for n in steps]
    slope = np.polyfit(np.log([1.0 / n for n in steps]), np.log(errors), 1)[0]
    return float(slope)


def test_rk4_is_fourth_order():
    assert observed_order("rk4") == pytest.approx(4.0, abs=0.3)


def test_euler_is_first_order():
    assert observed_order("euler", steps=(8, 16, 32, 64)) == pytest.approx(1.0, abs=0.15)


def test_rk4_beats_euler_at_equal_function_evaluations():
    x0 = torch.tensor([[0.7]], dtype=torch.float64)
    truth = exact(0.7, 1.0)
    nfe = 40
    err_rk4 = abs(float(integrate(field, x0, method="rk4", num_steps=nfe // NFE_PER_STEP["rk4"])) - truth)
    err_euler = abs(float(integrate(field, x0, method="euler", num_steps=nfe)) - truth)
    assert err_rk4 < err_euler / 1000


def test_constant_field_is_exact_in_one_step():
    x0 = torch.randn(3, 16, 7)
    v = torch.randn(3, 16, 7)
    for method in ("euler", "rk4"):
        out = integrate(lambda x, t: v, x0, method=method, num_steps=1)
        assert torch.allclose(out, x0 + v, atol=1e-6)


def test_trajectory_and_time_grid():
    seen = []

    def record(x, t):
        seen.append(float(t[0]))
        return torch.ones_like(x)

    traj = integrate(record, torch.zeros(1, 1), method="rk4", num_steps=2, return_trajectory=True)
    assert traj.shape == (3, 1, 1) and torch.allclose(traj[:, 0, 0], torch.tensor([0.0, 0.5, 1.0]))
    assert seen == [0.0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1.0]


def test_bad_solver_arguments():
    with pytest.raises(ValueError, match="Unknown solver"):
        integrate(field, torch.zeros(1, 1), method="heun")
    with pytest.raises(ValueError, match="num_steps"):
        integrate(field, torch.zeros(1, 1), num_steps=0)
