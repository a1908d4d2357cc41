"""Fixed-step ODE solvers for the flow ODE dx/dt = v(x, t) (eq. 2), from t = 0 to t = 1.

Plain torch. ``velocity_fn(x, t)`` takes ``x`` of shape (B, ...) and ``t`` of shape (B,).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, Tensor], Tensor]


def euler_step(velocity_fn: VelocityFn, x: Tensor, t: Tensor, dt: float) -> Tensor:
    """One explicit Euler step: x + dt v(x, t). One function evaluation."""
    return x + dt * velocity_fn(x, t)


def rk4_step(velocity_fn: VelocityFn, x: Tensor, t: Tensor, dt: float) -> Tensor:
    """One classic fourth-order Runge-Kutta step, eqs. (13)-(17). Four function evaluations."""
    k1 = velocity_fn(x, t) * dt
    k2 = velocity_fn(x + k1 / 2, t + dt / 2) * dt
    k3 = velocity_fn(x + k2 / 2, t + dt / 2) * dt
    k4 = velocity_fn(x + k3, t + dt) * dt
    return x + (k1 + 2 * k2 + 2 * k3 + k4) / 6


STEPPERS = {"euler": euler_step, "rk4": rk4_step}
NFE_PER_STEP = {"euler": 1, "rk4": 4}


def integrate(
    velocity_fn: VelocityFn,
    x0: Tensor,
    *,
    method: str = "rk4",
    num_steps: int = 30,
    t_start: float = 0.0,
    t_end: float = 1.0,
    return_trajectory: bool = False,
) -> Tensor:
    """Integrate from ``x0`` at ``t_start`` to ``t_end`` with ``num_steps`` equal steps.

    Returns the end state, or with ``return_trajectory`` all ``num_steps + 1`` states
    stacked on a new leading axis.
    """
    if method not in STEPPERS:
        raise ValueError(f"Unknown solver {method!r}; choose one of {sorted(STEPPERS)}")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    step = STEPPERS[method]
    dt = (t_end - t_start) / num_steps
    x = x0
    trajectory = [x0]
    # All step start times at once (the same values as t_start + n * dt per step), one per sample.
    times = torch.tensor([t_start + n * dt for n in range(num_steps)], device=x0.device, dtype=x0.dtype)
    times = times[:, None].expand(num_steps, x0.shape[0])
    for n in range(num_steps):
        x = step(velocity_fn, x, times[n], dt)
        if return_trajectory:
            trajectory.append(x)
    return torch.stack(trajectory) if return_trajectory else x
