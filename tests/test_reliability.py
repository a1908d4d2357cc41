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


def test_a_repeated_trajfm_step_gives_the_same_gradient_bit_for_bit_on_two_threads():
    # 32 samples: 11 x 32 query rows of a 384-dim condition, above the size from which torch's CPU
    # backward of advanced indexing adds with parallel atomics; with it, each repeat of this step
    # gave other gradients and a seeded trajfm training drifted from its own rerun within 360 steps
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        config = tiny_config()
        policy = TrajFMPolicy(config)
        batch = policy._prepare_inputs(random_batch(config, batch=32), training=True)

        def gradient():
            policy.zero_grad()
            loss, _ = policy.model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
            loss.backward()
            return [p.grad.clone() for p in policy.parameters() if p.grad is not None]

        first = gradient()
        for _ in range(10):
            assert all(torch.equal(a, b) for a, b in zip(gradient(), first, strict=True))
    finally:
        torch.set_num_threads(threads)


# ----------------------------------------------------------------------------------------------
# 2-3. Resume and reproducible lerobot-train runs
# ----------------------------------------------------------------------------------------------
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
STEP_LOG = re.compile(r"step:(\d+) .*? loss:([0-9.]+) .*?loss_cfm:([0-9.]+)")


def run_cli(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [str(BIN / name), *args], capture_output=True, text=True, cwd=cwd, env=ENV, timeout=900
    )
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    return result


def train_args(root: Path, out: Path, steps: int = 8) -> list[str]:
    # lr 1e-2 without warm-up, so 8 steps move the weights far enough for a comparison to mean something
    return [
        "--policy.type=trajfm", "--policy.down_dims=[32,64]", "--policy.device=cpu",
        "--policy.optimizer_lr=1e-2", "--policy.scheduler_warmup_steps=0",
        "--dataset.repo_id=local/toy_pointcloud", f"--dataset.root={root}", f"--output_dir={out}",
        f"--steps={steps}", "--batch_size=4", "--log_freq=1", "--save_freq=4", "--num_workers=0", "--seed=5",
    ]  # fmt: skip


def logged_losses(result: subprocess.CompletedProcess) -> dict[int, tuple[str, str]]:
    return {int(m[1]): (m[2], m[3]) for m in STEP_LOG.finditer(result.stdout + result.stderr)}


def load_weights(ckpt: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(ckpt / "pretrained_model" / "model.safetensors")


def assert_same_weights(a: dict, b: dict, atol: float = 0.0) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if atol == 0.0:
            assert torch.equal(a[key], b[key]), key
        else:
            torch.testing.assert_close(a[key], b[key], rtol=0.0, atol=atol, msg=key)


@pytest.fixture(scope="module")
def straight_runs(toy_dataset_root, tmp_path_factory):
    """The same 8-step lerobot-train command, twice."""
    base = tmp_path_factory.mktemp("straight")
    runs = [run_cli("lerobot-train", *train_args(toy_dataset_root, base / f"run{i}"), cwd=base) for i in (0, 1)]
    return base, runs


def test_same_lerobot_train_command_gives_the_same_losses_and_checkpoints(straight_runs):
    base, (first, second) = straight_runs
    losses = logged_losses(first)
    assert sorted(losses) == list(range(1, 9))
    assert logged_losses(second) == losses
    for step in ("000004", "000008"):
        assert_same_weights(load_weights(base / "run0/checkpoints" / step), load_weights(base / "run1/checkpoints" / step))
    for name in ("optimizer_state.safetensors", "rng_state.safetensors"):
        a = (base / "run0/checkpoints/000008/training_state" / name).read_bytes()
        assert a == (base / "run1/checkpoints/000008/training_state" / name).read_bytes(), name


def test_resume_continues_an_interrupted_run_exactly(straight_runs, tmp_path):
    """4 steps + resume 4 == 8 straight: weights, EMA and its warm-up counter, optimizer, LR, noise."""
    base, (straight, _) = straight_runs
    # an interrupted run: its output dir holds the step-4 checkpoint only
    interrupted = tmp_path / "interrupted"
    shutil.copytree(base / "run0/checkpoints/000004", interrupted / "checkpoints/000004", symlinks=True)
    config = interrupted / "checkpoints/000004/pretrained_model/train_config.json"
    resumed = run_cli(
        "lerobot-train", f"--config_path={config}", "--resume=true", f"--output_dir={interrupted}", cwd=tmp_path
    )
    log = resumed.stdout + resumed.stderr
    assert "Resuming data order at epoch 0, sample 16" in log
    losses = logged_losses(resumed)
    assert sorted(losses) == [5, 6, 7, 8]
    assert losses == {k: v for k, v in logged_losses(straight).items() if k > 4}
    # Bit-identical on this CPU: same weights, same optimizer and RNG restore, same batches and the
    # same training noise (the policy's generator is a function of its saved seed and step count).
    done = load_weights(interrupted / "checkpoints/000008")
    expected = load_weights(base / "run0/checkpoints/000008")
    assert_same_weights(done, expected)
    assert int(done["ema.n_averaged"]) == 8 and int(done["train_step"]) == 8
    assert not torch.equal(done["ema.module.velocity_net.unet.final_conv.1.weight"], load_weights(base / "run0/checkpoints/000004")["ema.module.velocity_net.unet.final_conv.1.weight"])
    state = interrupted / "checkpoints/000008/training_state"
    assert json.loads((state / "training_step.json").read_text())["step"] == 8
    assert (state / "optimizer_state.safetensors").read_bytes() == (
        base / "run0/checkpoints/000008/training_state/optimizer_state.safetensors"
    ).read_bytes()
    assert json.loads((state / "scheduler_state.json").read_text()) == json.loads(
        (base / "run0/checkpoints/000008/training_state/scheduler_state.json").read_text()
    )


@pytest.fixture(scope="module")
def metaworld_checkpoint(tmp_path_factory) -> Path:
    """An (untrained) trajfm checkpoint for metaworld_rgbd: config with the cloud recipes,
    weights, both processor pipelines, built from a 1-episode recorded dataset."""
    pytest.importorskip("metaworld")
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_trajfm import TrajFMConfig
    from lerobot_trajfm.datasets.build_point_clouds import BuildPointCloudsConfig, build_point_clouds
    from lerobot_trajfm.datasets.io import load_local_dataset
    from lerobot_trajfm.datasets.record_metaworld import RecordMetaworldConfig, record
    from lerobot_trajfm.envs.metaworld_rgbd import WORKSPACE_CROP_MAX, WORKSPACE_CROP_MIN

    base = tmp_path_factory.mktemp("mw")
    record(RecordMetaworldConfig(task="drawer-open-v3", num_episodes=1, root=base / "demos", seed=0, image_size=64))
    build_point_clouds(
        BuildPointCloudsConfig(
            root=base / "demos", output_root=base / "clouds", num_points=64,
            crop_min=list(WORKSPACE_CROP_MIN), crop_max=list(WORKSPACE_CROP_MAX),
        )
    )  # fmt: skip
    ds = load_local_dataset(base / "clouds")
    torch.manual_seed(0)
    cfg = TrajFMConfig(device="cpu", down_dims=(32, 64), num_inference_steps=2)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    ckpt = base / "ckpt"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    return ckpt


def test_same_lerobot_eval_command_gives_the_same_episodes(metaworld_checkpoint, tmp_path):
    def evaluate(out: Path) -> list[dict]:
        run_cli(
            "lerobot-eval", f"--policy.path={metaworld_checkpoint}", "--policy.device=cpu",
            "--env.type=metaworld_rgbd", "--env.task=drawer-open-v3", "--env.image_size=64",
            "--env.episode_length=12", "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=1000",
            f"--output_dir={out}", cwd=tmp_path,
        )  # fmt: skip
        info = json.loads((out / "eval_info.json").read_text())
        (task,) = info["per_task"]
        return {key: task["metrics"][key] for key in ("sum_rewards", "max_rewards", "successes")}

    # lerobot-eval seeds torch's global RNG (--seed), from which select_action draws each chunk's
    # x0; the env episodes are seeded from the same --seed: per-episode results are exact.
    first, second = evaluate(tmp_path / "a"), evaluate(tmp_path / "b")
    assert len(first["sum_rewards"]) == 2 and first["sum_rewards"][0] != first["sum_rewards"][1]
    assert first == second
