"""Training objectives of Trajectory-Consistent Flow Matching, one function per equation.

Paper: "Trajectory-Consistent Flow Matching for Robust Visuomotor Policy Learning",
sections III (L_CFM, eqs. 4-5) and V (L_rect eq. 7, L_multistep eqs. 8-10, L_vel eq. 11,
L_action and the total, eq. 12). Plain torch; nothing here knows about LeRobot.

How an objective is written
---------------------------
Each objective is a *coroutine* (a generator function). It builds the points at which it
needs the velocity field, ``yield``s them as a query ``(x, t)`` and receives
``v_theta(x, t)`` back; when it has what it needs it ``return``s its scalar loss. Queries
have a leading "copies" axis: ``x`` is ``(M, b, H, D)`` and ``t`` is ``(M, b)``: M copies of
the first ``b`` samples of the batch (an objective may work on a prefix of the batch). A query
may add a third element, one bool per copy, False for copies that are fixed targets
(stop-gradient): those are evaluated without autograd (``torch.no_grad``), which gives the same
values without storing activations or back-propagating through their rows.

This keeps every equation readable as a few lines of math and still lets
:func:`evaluate_objectives` run all terms in lockstep: queries issued in the same round
are flattened and concatenated into one network call, together with the batch row each
query row belongs to, so the whole paper objective costs 5 rounds of batched calls (12B, 4B, 4B, 4B and 1B
samples at the paper's settings; the first round is one call with gradient for 11B and one
without for L_CFM's B stop-gradient targets) instead of about 25 sequential ones, and the
observation is encoded once. Gradients flow through every query, including all steps of
the rollouts.

All losses are mean squared errors averaged over valid (non-padded) action steps and the
action dimension; ``valid`` is a ``(B, H)`` mask (1 = real action, 0 = padding).
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import Any

import torch
from torch import Tensor

# A velocity query is (x of shape (M, b, H, D), t of shape (M, b)), optionally with a third
# element: M bools, False for copies that are stop-gradient targets.
Query = tuple[Tensor, Tensor] | tuple[Tensor, Tensor, tuple[bool, ...]]
Objective = Generator[Query, Tensor, Tensor]
# velocity_fn(x (N, H, D), t (N,), row (N,)) -> v (N, H, D); row[i] is the batch sample (the
# observation) that query row i belongs to.
VelocityFn = Callable[[Tensor, Tensor, Tensor], Tensor]


def select_rows(source: Tensor, row: Tensor) -> Tensor:
    """``source[row]`` along dim 0 (e.g. each query row's observation condition), with a
    deterministic backward pass on every device.

    The gradient of a gather sums the query rows that picked the same sample. torch's backward of
    advanced indexing (``source[row]``) does that on CPU with parallel atomic adds once the result
    has 32768 elements or more and torch runs more than one thread, so two identical training steps
    differ in the last bits and a seeded training drifts apart from its own rerun (with a 32-sample
    batch and a 384-wide condition, trajfm's first round of queries, 4B rows at aux_batch_fraction
    0.25 and 11B at 1, crosses that size; Consistency FM's B or 2B rows do not). ``index_select``'s
    backward adds serially on CPU (the same bits as advanced indexing's serial path) but with
    atomics on CUDA, where advanced indexing sorts first: each device gets its deterministic one
    (see ``torch.use_deterministic_algorithms``).
    """
    if source.device.type == "cpu":
        return source.index_select(0, row)
    return source[row]


# --------------------------------------------------------------------------------------
# Path (eq. 1) and helpers
# --------------------------------------------------------------------------------------
def interpolate(x0: Tensor, x1: Tensor, t: Tensor) -> Tensor:
    """Linear path x_t = (1 - t) x0 + t x1 (eq. 1). ``t`` broadcasts over the last 2 dims."""
    t = t[..., None, None]
    return (1.0 - t) * x0 + t * x1


REDUCTIONS = ("mean", "none")


def masked_mse(prediction: Tensor, target: Tensor, valid: Tensor | None = None, reduction: str = "mean") -> Tensor:
    """Mean of squared errors over the action dimension and all valid action steps.

    ``prediction`` and ``target`` are ``(..., B, H, D)``; ``valid`` is ``(B, H)`` or None.
    ``reduction="mean"``: one scalar, averaged over every valid element of the batch.
    ``reduction="none"``: ``(B,)``, sample b's own mean over its valid steps (and the leading
    copy axes); a sample with no valid step gets 0. The mean of these per-sample values is
    the scalar whenever every sample has the same number of valid steps (always without padding).
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    err = (prediction - target).pow(2).mean(dim=-1)  # (..., B, H)
    if reduction == "none":
        per_sample = err.movedim(-2, 0).reshape(err.shape[-2], -1, err.shape[-1])  # (B, copies, H)
        if valid is None:
            return per_sample.mean(dim=(1, 2))
        weight = valid.to(err.dtype)[:, None, :].expand_as(per_sample)
        return (per_sample * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp_min(1.0)
    if valid is None:
        return err.mean()
    weight = valid.to(err.dtype).expand_as(err)
    return (err * weight).sum() / weight.sum().clamp_min(1.0)


def segment_end(t: Tensor, num_segments: int) -> Tensor:
    """tau(t): the end s_k of the segment of [0, 1] (K equal segments) that contains t."""
    boundaries = torch.linspace(0.0, 1.0, num_segments + 1, device=t.device, dtype=t.dtype)
    index = torch.searchsorted(boundaries, t.contiguous(), side="left").clamp(min=1, max=num_segments)
    return boundaries[index]


# --------------------------------------------------------------------------------------
# Time samplers (the distributions each equation states)
# --------------------------------------------------------------------------------------
def sample_cfm_times(batch: int, eps: float, *, device=None, generator=None) -> Tensor:
    """t ~ U[eps, 1] for L_CFM (section III)."""
    return torch.rand(batch, device=device, generator=generator) * (1.0 - eps) + eps


def sample_uniform_times(batch: int, *, device=None, generator=None) -> Tensor:
    """t ~ U(0, 1) for L_rect (eq. 7)."""
    return torch.rand(batch, device=device, generator=generator)


def sample_segment_times(
    num_segments: int, batch: int, *, device=None, generator=None
) -> tuple[Tensor, Tensor]:
    """K independent pairs t0 < t1 drawn from [0, 1] for L_multistep (eq. 8), each (K, B)."""
    pair = torch.rand(2, num_segments, batch, device=device, generator=generator)
    t0, t1 = pair.min(dim=0).values, pair.max(dim=0).values
    return t0, t1


def sample_smoothness_times(num_points: int, batch: int, *, device=None, generator=None) -> Tensor:
    """S sorted, evenly spaced times on [0, 1) with a random offset, (S, B), for L_vel (eq. 11).

    t_i = (i + u) / S with u ~ U[0, 1): spacing 1/S, the whole interval is covered.
    """
    offset = torch.rand(batch, device=device, generator=generator)
    index = torch.arange(num_points, device=offset.device, dtype=offset.dtype)[:, None]
    return (index + offset[None, :]) / num_points


# --------------------------------------------------------------------------------------
# The five objectives
# --------------------------------------------------------------------------------------
def consistency_fm_loss(
    x0: Tensor,
    x1: Tensor,
    t: Tensor,
    *,
    num_segments: int = 3,
    delta: float = 0.7,
    alpha: float = 0.8,
    stop_gradient_target: bool = True,
    velocity_mask: bool = False,
    valid: Tensor | None = None,
    reduction: str = "mean",
) -> Objective:
    """L_CFM, eqs. (4)-(5): Consistency Flow Matching with K segments.

    r = min(t + delta, 1); both x_t and x_r are stepped (Euler, eq. 4) to tau(t), the end of
    t's segment, and must agree in position and (weighted by alpha) in velocity.
    Where r reaches the boundary 1 its Euler step is replaced by the exact path point at tau(t)
    (as in the Consistency-FM and FlowPolicy code). The r branch is a stop-gradient target with
    ``stop_gradient_target`` (Consistency-FM's code evaluates it under ``no_grad``; FlowPolicy's
    code backpropagates through it: ``stop_gradient_target=False``).

    ``velocity_mask``: both reference codes apply the velocity term only where
    ``tau(t) - t > 1.01 * delta`` (r inside t's segment); the paper's eq. (5) has no such mask, so
    it is off by default. With the paper's delta = 0.7 > 1/K the mask switches the velocity term
    off everywhere.
    """
    r = (t + delta).clamp(max=1.0)
    tau = segment_end(t, num_segments)
    xt, xr = interpolate(x0, x1, t), interpolate(x0, x1, r)
    v = yield torch.stack([xt, xr]), torch.stack([t, r]), (True, not stop_gradient_target)
    vt, vr = v[0], v[1]
    if stop_gradient_target:
        vr = vr.detach()
    ft = xt + (tau - t)[:, None, None] * vt
    fr = xr + (tau - r)[:, None, None] * vr
    at_boundary = (r >= 1.0)[:, None, None]
    fr = torch.where(at_boundary, interpolate(x0, x1, tau), fr)
    if velocity_mask:  # no velocity term (and no gradient from it) where r leaves t's segment
        vt = torch.where(((tau - t) > 1.01 * delta)[:, None, None], vt, vr)
    return masked_mse(ft, fr, valid, reduction) + alpha * masked_mse(vt, vr, valid, reduction)


def rectified_flow_loss(
    x0: Tensor, x1: Tensor, t: Tensor, *, valid: Tensor | None = None, reduction: str = "mean"
) -> Objective:
    """L_rect, eq. (7): regress v_theta(x_t, t) onto the constant target u* = x1 - x0 (eq. 6)."""
    xt = interpolate(x0, x1, t)
    v = yield xt[None], t[None]
    return masked_mse(v[0], x1 - x0, valid, reduction)


def multistep_consistency_loss(
    x0: Tensor,
    x1: Tensor,
    t0: Tensor,
    t1: Tensor,
    *,
    num_steps: int = 4,
    valid: Tensor | None = None,
    reduction: str = "mean",
) -> Objective:
    """L_multistep, eqs. (8)-(10): S Euler steps from x_{t0} must reproduce (t1 - t0)(x1 - x0).

    ``t0``, ``t1`` are (K, B): K independent segments per sample, averaged. The gradient
    flows through all S steps (no detach anywhere in the rollout).
    """
    x_start = interpolate(x0[None], x1[None], t0)  # (K, B, H, D)
    h = (t1 - t0) / num_steps  # (K, B)
    x = x_start
    for s in range(num_steps):
        v = yield x, t0 + s * h
        x = x + h[..., None, None] * v
    target = (t1 - t0)[..., None, None] * (x1 - x0)[None]
    return masked_mse(x - x_start, target, valid, reduction)


def velocity_smoothness_loss(
    x0: Tensor, x1: Tensor, t: Tensor, *, valid: Tensor | None = None, reduction: str = "mean"
) -> Objective:
    """L_vel, eq. (11): mean squared difference of consecutive velocities at S sorted times.

    ``t`` is (S, B), sorted along S; all points lie on the same path (x0, x1) per sample.
    """
    x = interpolate(x0[None], x1[None], t)  # (S, B, H, D)
    v = yield x, t
    return masked_mse(v[1:], v[:-1], valid, reduction)


def action_endpoint_loss(
    x0: Tensor, x1: Tensor, *, num_steps: int = 5, valid: Tensor | None = None, reduction: str = "mean"
) -> Objective:
    """L_action (section V-E): an S_act-step Euler rollout from x0 to t = 1 must land on x1."""
    h = 1.0 / num_steps
    x = x0
    for s in range(num_steps):
        t = torch.full(x0.shape[:1], s * h, device=x0.device, dtype=x0.dtype)
        v = yield x[None], t[None]
        x = x + h * v[0]
    return masked_mse(x, x1, valid, reduction)


def total_loss(terms: dict[str, Tensor], weights: dict[str, float], *, batch_size: int | None = None) -> Tensor:
    """Eq. (12): L = L_CFM + lambda_r L_rect + lambda_c L_multistep + lambda_v L_vel + lambda_a L_action.

    ``weights`` maps a term's name to its lambda (L_CFM's weight is 1). Terms absent from
    ``terms`` (removed because their lambda is 0) contribute nothing.

    Scalar terms give the scalar loss. Per-sample terms (``reduction="none"``, shape (b,))
    give the per-sample loss (B,) with ``B = batch_size``. A term computed on the first
    b < B samples only (``aux_batch_fraction`` < 1) contributes ``(B / b) * lambda * term``
    to each of those b rows and 0 to the other rows: the inverse of the chance that a row of
    a shuffled batch is in the subset. So the mean of the per-sample losses equals the
    scalar loss, and a sample-weighted mean stays an unbiased estimate of the weighted loss.
    """
    loss = None
    for name, value in terms.items():
        contribution = weights.get(name, 1.0) * value
        if value.ndim == 1 and batch_size is not None and value.shape[0] != batch_size:
            if value.shape[0] > batch_size:
                raise ValueError(f"term {name!r} has {value.shape[0]} rows for a batch of {batch_size}")
            scale = batch_size / value.shape[0]
            contribution = torch.nn.functional.pad(scale * contribution, (0, batch_size - value.shape[0]))
        loss = contribution if loss is None else loss + contribution
    if loss is None:
        raise ValueError("total_loss needs at least one term")
    return loss


# --------------------------------------------------------------------------------------
# Running objectives
# --------------------------------------------------------------------------------------
def evaluate_objectives(objectives: dict[str, Objective], velocity_fn: VelocityFn) -> dict[str, Tensor]:
    """Run several objectives in lockstep: per round, one ``velocity_fn`` call for all rows that
    need gradients and one under ``torch.no_grad`` for stop-gradient targets (if any).

    Every pending query ``(x (M, b, H, D), t (M, b))`` is flattened to ``M * b`` rows; the
    rows of all queries are concatenated and ``velocity_fn(x, t, row)`` is called with ``row``
    giving each row's batch sample.
    """
    results: dict[str, Tensor] = {}
    pending: dict[str, Query] = {}
    for name, objective in objectives.items():
        _advance(name, objective, None, pending, results)
    while pending:
        names = list(pending)
        parts: dict[bool, list] = {True: [], False: []}  # needs grad -> [(name, copy, x, t)]
        for name in names:
            x, t, *flags = pending[name]
            grads = tuple(flags[0]) if flags else (True,) * t.shape[0]
            if len(grads) != t.shape[0]:
                raise ValueError(f"objective {name!r}: {len(grads)} gradient flags for {t.shape[0]} query copies")
            # consecutive copies with the same flag stay one block (one reshape, no per-copy split)
            start = 0
            for end in range(1, len(grads) + 1):
                if end == len(grads) or grads[end] != grads[start]:
                    parts[grads[start]].append((name, start, x[start:end], t[start:end]))
                    start = end
        answers: dict[str, dict[int, Tensor]] = {name: {} for name in names}
        for needs_grad, blocks in parts.items():
            if not blocks:
                continue
            xs = [x.reshape(-1, *x.shape[2:]) for _, _, x, _ in blocks]
            ts = [t.reshape(-1) for _, _, _, t in blocks]
            rows = [torch.arange(t.shape[1], device=t.device).repeat(t.shape[0]) for _, _, _, t in blocks]
            with torch.set_grad_enabled(needs_grad and torch.is_grad_enabled()):
                v = velocity_fn(torch.cat(xs), torch.cat(ts), torch.cat(rows))
            for (name, start, x, _), v_part in zip(blocks, v.split([len(x) for x in xs]), strict=True):
                answers[name][start] = v_part.view_as(x)
        for name in names:
            pieces = [answers[name][start] for start in sorted(answers[name])]
            value = pieces[0] if len(pieces) == 1 else torch.cat(pieces)
            _advance(name, objectives[name], value, pending, results)
    return results


def evaluate_objective(objective: Objective, velocity_fn: VelocityFn) -> Tensor:
    """Run a single objective to completion."""
    return evaluate_objectives({"loss": objective}, velocity_fn)["loss"]


def _advance(name: str, objective: Objective, value: Any, pending: dict, results: dict) -> None:
    try:
        pending[name] = objective.send(value)
    except StopIteration as stop:
        pending.pop(name, None)
        results[name] = stop.value
