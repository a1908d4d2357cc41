"""Reliability of training with trajfm (issue 9): per-sample losses through LeRobot's sample
weighting, resume, reproducible lerobot-train / lerobot-eval runs.

Trainings are tiny (a few steps of a (32, 64) UNet on the toy dataset of conftest.py).
"""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import random_batch, tiny_config

import lerobot_trajfm  # noqa: F401  (registers the trajfm policy in this process)
from lerobot_trajfm.core import objectives as obj
from lerobot_trajfm.policy.modeling_trajfm import TrajFMPolicy

BIN = Path(sys.executable).parent
OBJECTIVES = ("trajfm", "consistency_fm", "ddpm")


# ----------------------------------------------------------------------------------------------
# 1. Per-sample losses
# ----------------------------------------------------------------------------------------------
def test_masked_mse_per_sample_values():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(3, 5, 8, 2, generator=g), torch.randn(3, 5, 8, 2, generator=g)  # (copies, B, H, D)
    # no mask / the same number of valid steps in every sample: the mean of the per-sample values is the scalar
    per = obj.masked_mse(pred, target, reduction="none")
    assert per.shape == (5,)
    torch.testing.assert_close(per.mean(), obj.masked_mse(pred, target), rtol=1e-6, atol=1e-7)
    valid = torch.ones(5, 8, dtype=torch.bool)
    valid[:, 6:] = False
    torch.testing.assert_close(
        obj.masked_mse(pred, target, valid, reduction="none").mean(), obj.masked_mse(pred, target, valid), rtol=1e-6, atol=1e-7
    )
    # unequal masks: each sample is its own mean over its valid steps; no valid step gives 0
    valid[1, 2:] = False
    valid[3] = False
    per = obj.masked_mse(pred, target, valid, reduction="none")
    err = (pred - target).pow(2).mean(-1)  # (copies, B, H)
    for b in range(5):
        expected = err[:, b][:, valid[b]].mean() if valid[b].any() else torch.tensor(0.0)
        torch.testing.assert_close(per[b], expected, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="reduction"):
        obj.masked_mse(pred, target, reduction="sum")


@pytest.mark.parametrize(
    "objective, aux_batch_fraction", [("trajfm", 1.0), ("trajfm", 0.5), ("consistency_fm", 1.0), ("ddpm", 1.0)]
)
def test_per_sample_loss_mean_is_the_scalar_loss_and_gives_its_gradient(objective, aux_batch_fraction):
    config = tiny_config(objective=objective, aux_batch_fraction=aux_batch_fraction)
    policy = TrajFMPolicy(config)
    batch = random_batch(config, batch=4)
    batch["action_is_pad"][:, 13:] = True  # the same padding in every sample
    loss, terms = policy.forward(batch)
    per_sample, terms_none = policy.forward(batch, reduction="none")
    assert loss.ndim == 0 and per_sample.shape == (4,)
    torch.testing.assert_close(per_sample.mean(), loss, rtol=1e-5, atol=1e-6)
    assert terms_none.keys() == terms.keys() and all(isinstance(v, float) for v in terms_none.values())
    for name in terms:
        assert terms_none[name] == pytest.approx(terms[name], rel=1e-5, abs=1e-6), name
    # the same gradient: same draws (train_step unchanged), same loss
    loss.backward()
    grads = [None if p.grad is None else p.grad.clone() for p in policy.parameters()]
    policy.zero_grad()
    policy.forward(batch, reduction="none")[0].mean().backward()
    for g_mean, p in zip(grads, policy.parameters(), strict=True):
        if g_mean is not None:
            torch.testing.assert_close(p.grad, g_mean, rtol=1e-4, atol=1e-6)


def test_rows_outside_the_aux_subset_carry_no_rollout_terms():
    config = tiny_config(aux_batch_fraction=0.5)
    policy = TrajFMPolicy(config)
    batch = policy._prepare_inputs(random_batch(config, batch=4), training=True)
    total, terms = policy.model.compute_loss(batch, reduction="none", generator=torch.Generator().manual_seed(0))
    assert terms["loss_cfm"].shape == terms["loss_rect"].shape == (4,)
    rollout = ("loss_multistep", "loss_vel", "loss_action")
    assert all(terms[name].shape == (2,) for name in rollout)  # ceil(0.5 * 4) rows
    w = config.loss_weights
    flow = terms["loss_cfm"] + w["loss_rect"] * terms["loss_rect"]
    torch.testing.assert_close(total[2:], flow[2:])
    # rows in the subset carry the rollout terms scaled by B / b = 2
    torch.testing.assert_close(total[:2], flow[:2] + 2 * sum(w[n] * terms[n] for n in rollout))


def test_unknown_reduction_is_rejected():
    config = tiny_config()
    with pytest.raises(ValueError, match="reduction"):
        TrajFMPolicy(config).forward(random_batch(config), reduction="sum")


def test_sample_weighting_through_lerobots_update_policy():
    """LeRobot's own call site: update_policy(..., sample_weighter=...) calls forward(batch, reduction="none")."""
    from accelerate import Accelerator
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
    from lerobot.utils.sample_weighting import SampleWeighter, UniformWeighter

    class FirstSampleOnly(SampleWeighter):
        def compute_batch_weights(self, batch):
            weights = torch.zeros(batch["action"].shape[0])
            weights[0] = 1.0
            return weights, {"mean_weight": float(weights.mean())}

        def get_stats(self):
            return {}

    config = tiny_config()
    accelerator = Accelerator(cpu=True)
    policy = TrajFMPolicy(config)
    batch = random_batch(config, batch=4)
    reference = copy.deepcopy(policy)
    with torch.no_grad():
        per_sample, _ = reference.forward(batch, reduction="none")
        scalar, _ = reference.forward(batch)

    def step(weighter):
        trained = copy.deepcopy(policy)
        optimizer = torch.optim.SGD(trained.get_optim_params(), lr=0.01)
        meters = {name: AverageMeter(name, ":.3f") for name in ("loss", "grad_norm", "lr", "update_s")}
        tracker = MetricsTracker(4, 100, 2, meters, initial_step=0)
        tracker, output = update_policy(
            tracker, trained, batch, optimizer, 10.0, accelerator=accelerator, sample_weighter=weighter
        )
        return tracker, output, trained

    tracker, output, trained = step(UniformWeighter(device=torch.device("cpu")))
    assert tracker.loss.val == pytest.approx(float(scalar), rel=1e-5)  # uniform weights: the plain loss
    assert {"loss_cfm", "loss_rect", "loss_multistep", "loss_vel", "loss_action"} <= set(output)
    assert int(trained.train_step) == 1 and int(trained.ema.n_averaged) == 1  # update() ran once
    tracker, output, _ = step(FirstSampleOnly())
    assert tracker.loss.val == pytest.approx(float(per_sample[0]), rel=1e-4)
    assert output["sample_weight_mean_weight"] == 0.25
