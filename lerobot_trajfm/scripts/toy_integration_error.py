"""The paper's train/inference-gap toy: integration error of a learned velocity field vs steps.

    lerobot-trajfm-toy-integration-error --output_dir=docs/results/toy_integration_error

A small MLP velocity field v(x, t, c) on 2-D data (8 Gaussians on a circle, x0 ~ N(0, I)) is
trained with the paper's objectives from :mod:`lerobot_trajfm.core.objectives` (plain torch,
the same functions the policy trains with, weights and hyper-parameters from
:class:`~lerobot_trajfm.TrajFMConfig`'s paper defaults):

- ``consistency_fm``: L_CFM alone (FlowPolicy's objective);
- ``trajfm``: eq. (12), L_CFM + L_rect + L_multistep + L_vel + L_action.

Two settings (``--conditional``):

- ``true`` (default), policy-like: the condition c (one-hot) names the Gaussian, so the target
  given c is unimodal, as an action given an observation nearly is for a robot policy;
- ``false``: no condition, the target is the 8-mode mixture. Then L_action (an x0 -> x1
  rollout of a random pair must land on that x1) and L_multistep regress onto pairs a
  deterministic field cannot reproduce (their optimum pulls towards the mixture's mean), which
  the policy setting does not have. The setting is kept because it shows that.

Then each field is integrated from the same held-out x0 with Euler and RK4 at several step
counts. The *integration error* at N steps is the mean distance of the end point to the same
field's fine-step solution (RK4, ``--reference_steps``): how far the solver's composition of
predictions drifts from the field's own flow (the gap of the paper's Fig. 2b). The distance to
the data distribution is reported too (mean distance to the nearest mode centre). Written: a
JSON with every number and a PNG of error vs NFE (log-log), one curve per objective x solver,
mean and range over ``--seeds``.

This is a toy: the fields, data and training budget are small, nothing here is a robot policy,
and the result says only what it measures.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import torch
from torch import Tensor, nn

from ..core import objectives as obj
from ..core.solvers import NFE_PER_STEP, integrate

logger = logging.getLogger(__name__)
OBJECTIVES = ("consistency_fm", "trajfm")


@dataclass
class ToyConfig:
    output_dir: Path = Path("outputs/toy_integration_error")
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])  # training seeds
    train_steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    hidden: int = 128
    modes: int = 8  # Gaussians on a circle of radius 2
    mode_std: float = 0.1
    steps: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32])  # solver steps evaluated
    reference_steps: int = 512  # RK4 steps of the reference solution
    eval_samples: int = 2000
    eval_seed: int = 12345  # held-out x0, distinct from the training draws
    threads: int = 1  # torch threads: a 128-wide MLP gains nothing from more, and shares a core badly
    conditional: bool = True  # the field sees which Gaussian (policy-like); False: the 8-mode mixture


class ToyVelocity(nn.Module):
    """v(x, t, c): an MLP on [x, sin/cos features of t, condition c (may be 0-d)]."""

    def __init__(self, dim: int = 2, hidden: int = 128, time_features: int = 8, cond_dim: int = 0):
        super().__init__()
        self.register_buffer("freqs", math.pi * torch.arange(1, time_features + 1, dtype=torch.float32))
        self.net = nn.Sequential(
            nn.Linear(dim + 2 * time_features + cond_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, dim),
        )  # fmt: skip

    def forward(self, x: Tensor, t: Tensor, c: Tensor) -> Tensor:
        """x (N, H, D) or (N, D), t (N,), c (N, cond_dim) -> same shape as x."""
        flat = x.reshape(x.shape[0], -1)
        angle = t[:, None] * self.freqs[None]
        out = self.net(torch.cat([flat, torch.sin(angle), torch.cos(angle), c], dim=-1))
        return out.reshape(x.shape)


def mode_centres(modes: int) -> Tensor:
    angle = 2 * math.pi * torch.arange(modes) / modes
    return 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)


def sample_data(n: int, cfg: ToyConfig, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """(x1 (n, 2), condition (n, modes or 0), mode index (n,))."""
    centres = mode_centres(cfg.modes)
    pick = torch.randint(0, cfg.modes, (n,), generator=generator)
    x1 = centres[pick] + cfg.mode_std * torch.randn(n, 2, generator=generator)
    cond = nn.functional.one_hot(pick, cfg.modes).float() if cfg.conditional else torch.zeros(n, 0)
    return x1, cond, pick


def toy_objectives(x0: Tensor, x1: Tensor, objective: str, c, generator: torch.Generator) -> tuple[dict, dict]:
    """The objective's terms (eq. 12 or L_CFM alone) with the hyper-parameters and weights of
    ``c`` (a TrajFMConfig: the paper's defaults)."""
    b = x0.shape[0]
    terms = {
        "loss_cfm": obj.consistency_fm_loss(
            x0, x1, obj.sample_cfm_times(b, c.cfm_eps, generator=generator), num_segments=c.cfm_segments,
            delta=c.cfm_delta, alpha=c.cfm_alpha, stop_gradient_target=c.cfm_stop_gradient,
            velocity_mask=c.cfm_velocity_mask,
        )
    }  # fmt: skip
    if objective == "trajfm":
        t0, t1 = obj.sample_segment_times(c.multistep_segments, b, generator=generator)
        terms["loss_rect"] = obj.rectified_flow_loss(x0, x1, obj.sample_uniform_times(b, generator=generator))
        terms["loss_multistep"] = obj.multistep_consistency_loss(x0, x1, t0, t1, num_steps=c.multistep_steps)
        terms["loss_vel"] = obj.velocity_smoothness_loss(x0, x1, obj.sample_smoothness_times(c.vel_points, b, generator=generator))
        terms["loss_action"] = obj.action_endpoint_loss(x0, x1, num_steps=c.action_rollout_steps)
    return terms, c.loss_weights


def train_field(cfg: ToyConfig, objective: str, seed: int) -> tuple[ToyVelocity, float]:
    from ..policy.configuration_trajfm import TrajFMConfig

    paper = TrajFMConfig()
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    field_ = ToyVelocity(hidden=cfg.hidden, cond_dim=cfg.modes if cfg.conditional else 0)
    optimizer = torch.optim.Adam(field_.parameters(), lr=cfg.lr)
    start = time.perf_counter()
    for _ in range(cfg.train_steps):
        x1, cond, _ = sample_data(cfg.batch_size, cfg, generator)
        x1 = x1[:, None]  # (B, H=1, D=2): the objectives' layout
        x0 = torch.randn(x1.shape, generator=generator)
        terms, weights = toy_objectives(x0, x1, objective, paper, generator)
        values = obj.evaluate_objectives(terms, lambda x, t, row: field_(x, t, cond[row]))
        loss = obj.total_loss(values, weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return field_.eval(), time.perf_counter() - start


@torch.inference_mode()
def integration_errors(field_: ToyVelocity, cfg: ToyConfig) -> dict:
    g = torch.Generator().manual_seed(cfg.eval_seed)
    _, cond, pick = sample_data(cfg.eval_samples, cfg, g)
    x0 = torch.randn(cfg.eval_samples, 2, generator=g)
    fn = lambda x, t: field_(x, t, cond)  # noqa: E731
    reference = integrate(fn, x0, method="rk4", num_steps=cfg.reference_steps)
    centres = mode_centres(cfg.modes)

    def to_data(end: Tensor) -> float:  # conditional: to the named mode's centre; else to the nearest
        if cfg.conditional:
            return float((end - centres[pick]).norm(dim=1).mean())
        return float(torch.cdist(end, centres).min(dim=1).values.mean())

    out = {"reference_to_data": to_data(reference)}
    for method in ("euler", "rk4"):
        rows = []
        for n in cfg.steps:
            end = integrate(fn, x0, method=method, num_steps=n)
            rows.append({
                "steps": n, "nfe": n * NFE_PER_STEP[method],
                "integration_error": float((end - reference).norm(dim=1).mean()),
                "distance_to_data": to_data(end),
            })  # fmt: skip
        out[method] = rows
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    styles = {("trajfm", "rk4"): ("C0", "-"), ("trajfm", "euler"): ("C0", "--"),
              ("consistency_fm", "rk4"): ("C1", "-"), ("consistency_fm", "euler"): ("C1", "--")}  # fmt: skip
    for (objective, method), (colour, line) in styles.items():
        runs = result["runs"][objective]
        nfe = [r["nfe"] for r in runs[0]["errors"][method]]
        errs = torch.tensor([[r["integration_error"] for r in run["errors"][method]] for run in runs])
        ax.plot(nfe, errs.mean(0), line, color=colour, marker="o", ms=3, label=f"{objective}, {method}")
        ax.fill_between(nfe, errs.min(0).values, errs.max(0).values, color=colour, alpha=0.15)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("network evaluations (NFE)")
    ax.set_ylabel(f"integration error vs RK4-{result['config']['reference_steps']} of the same field")
    setting = "conditional (policy-like)" if result["config"]["conditional"] else "unconditional mixture"
    ax.set_title(f"toy: 8 Gaussians, {setting}, {len(result['config']['seeds'])} training seeds (band: min-max)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(cfg: ToyConfig) -> dict:
    from .benchmark import machine

    torch.set_num_threads(cfg.threads)
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    result = {"config": {**asdict(cfg), "output_dir": str(cfg.output_dir)}, "machine": machine(), "runs": {}}
    for objective in OBJECTIVES:
        result["runs"][objective] = []
        for seed in cfg.seeds:
            field_, seconds = train_field(cfg, objective, seed)
            errors = integration_errors(field_, cfg)
            result["runs"][objective].append({"seed": seed, "train_s": round(seconds, 1), "errors": errors})
            logger.info(
                "%s seed %d (%.0f s): euler-1 %.3f, rk4-1 %.3f, euler-%d %.4f", objective, seed, seconds,
                errors["euler"][0]["integration_error"], errors["rk4"][0]["integration_error"], cfg.steps[-1],
                errors["euler"][-1]["integration_error"],
            )  # fmt: skip
    (cfg.output_dir / "toy_integration_error.json").write_text(json.dumps(result, indent=2) + "\n")
    plot(result, cfg.output_dir / "toy_integration_error.png")
    logger.info("wrote %s", cfg.output_dir)
    return result


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()
    run(draccus.parse(ToyConfig))


if __name__ == "__main__":
    main()
