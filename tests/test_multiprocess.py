"""Multi-process training through LeRobot's Accelerate path (issue 9, item 5), on CPU with gloo.

`lerobot-train` under `torchrun --nproc_per_node=2` trains trajfm with effective batch 2 x 4;
tests/ddp_probe.py runs lerobot-train's own `train()` for the three objectives in one pair of
processes and records what each rank did.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import random_batch, tiny_config

import lerobot_trajfm  # noqa: F401
from lerobot_trajfm.policy.modeling_trajfm import TrajFMPolicy

BIN = Path(sys.executable).parent
OBJECTIVES = ("trajfm", "consistency_fm", "ddpm")


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_every_trainable_parameter_gets_a_gradient(objective):
    """DDP needs no find_unused_parameters: one backward reaches every parameter that requires grad."""
    config = tiny_config(objective=objective, aux_batch_fraction=0.5)
    policy = TrajFMPolicy(config)
    loss, _ = policy.forward(random_batch(config, batch=4))
    loss.backward()
    trainable = {name: p for name, p in policy.named_parameters() if p.requires_grad}
    assert trainable and all(name.startswith("model.") for name in trainable)  # the EMA copy is frozen
    unused = [name for name, p in trainable.items() if p.grad is None]
    assert not unused, unused
    assert {id(p) for p in policy.get_optim_params()} == {id(p) for p in trainable.values()}


def test_fsdp_is_rejected_with_the_ema_copy(monkeypatch):
    monkeypatch.setenv("ACCELERATE_USE_FSDP", "true")
    with pytest.raises(ValueError, match="FSDP.*use_ema"):
        TrajFMPolicy(tiny_config())
    TrajFMPolicy(tiny_config(use_ema=False))  # without the EMA copy nothing is in the way


@pytest.fixture(scope="module")
def ddp_runs(toy_dataset_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [str(BIN / "torchrun"), "--nproc_per_node=2", "--standalone", str(Path(__file__).parent / "ddp_probe.py"),
         str(out), str(toy_dataset_root)],
        capture_output=True, text=True, env=env, timeout=900, cwd=out,
    )  # fmt: skip
    assert result.returncode == 0, (result.stdout + result.stderr)[-6000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    return out, ranks, result.stdout + result.stderr


def test_two_processes_train_with_effective_batch_2_x_4(ddp_runs):
    _, ranks, log = ddp_runs
    assert [r["num_processes"] for r in ranks] == [2, 2]
    assert "Effective batch size: 4 x 2 = 8" in log
    for objective in OBJECTIVES:
        for r in ranks:
            run = r["runs"][objective]
            assert run["wrapped"] == "DistributedDataParallel", objective
            assert run["batch_sizes"] == [4, 4], objective


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_ema_updates_once_per_step_and_only_the_main_process_saves(ddp_runs, objective):
    out, ranks, _ = ddp_runs
    runs = [r["runs"][objective] for r in ranks]
    for run in runs:
        assert run["ema_counts"] == [1, 2] and run["train_steps"] == [1, 2]
    assert [run["saves"] for run in runs] == [1, 0]
    # the processes hold the same weights and the same EMA after every step (checked after the last)
    assert runs[0]["model_digest"] == runs[1]["model_digest"]
    assert runs[0]["ema_digest"] == runs[1]["ema_digest"]
    assert sorted(p.name for p in (out / objective / "checkpoints").iterdir()) == ["000002", "last"]


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_ddp_checkpoint_loads_in_one_process_with_the_training_actions(ddp_runs, objective):
    from ddp_probe import fixed_observation

    out, _, _ = ddp_runs
    policy = TrajFMPolicy.from_pretrained(out / objective / "checkpoints" / "last" / "pretrained_model").eval()
    assert int(policy.ema.n_averaged) == 2 and int(policy.train_step) == 2
    obs, noise = fixed_observation(policy.config)
    expected = torch.load(out / f"{objective}_actions.pt")
    # Same weights and noise; torchrun runs its ranks with OMP_NUM_THREADS=1 while this process may
    # use more threads, which changes the summation order of the matmuls/convolutions (~1e-7 here).
    torch.testing.assert_close(policy.predict_action_chunk(obs, noise=noise), expected, rtol=1e-5, atol=1e-5)
