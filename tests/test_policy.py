"""TrajFMPolicy behaviour: losses logged, ablations, chunking, EMA, save/load, processors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import random_batch, tiny_config
from lerobot.configs.policies import PreTrainedConfig

from lerobot_trajfm import TrajFMPolicy, make_trajfm_pre_post_processors
from lerobot_trajfm.policy.processor_trajfm import trajfm_normalization_stats

ALL_TERMS = {"loss_cfm", "loss_rect", "loss_multistep", "loss_vel", "loss_action"}


def count_unet_samples(policy) -> list[int]:
    calls: list[int] = []
    for model in (policy.model, policy.inference_model):
        model.velocity_net.register_forward_hook(lambda m, args, out: calls.append(args[0].shape[0]))
    return calls


def test_forward_reports_every_term_and_backpropagates():
    config = tiny_config()
    policy = TrajFMPolicy(config)
    calls = count_unet_samples(policy)
    loss, info = policy.forward(random_batch(config, batch=3))
    assert set(info) == ALL_TERMS and all(np.isfinite(v) for v in info.values())
    weights = config.loss_weights
    assert float(loss.detach()) == pytest.approx(sum(weights[k] * v for k, v in info.items()), rel=1e-5)
    # 5 rounds of batched UNet calls: 12B (11B with autograd + L_CFM's B stop-gradient targets
    # without), 4B, 4B, 4B, B samples (B = 3)
    assert calls == [33, 3, 12, 12, 12, 3]
    loss.backward()
    for name in ("encoder", "velocity_net"):
        grads = [p.grad for p in getattr(policy.model, name).parameters()]
        assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0, name


@pytest.mark.parametrize(
    "zeroed, removed, samples",
    [
        ("lambda_multistep", "loss_multistep", [24, 3, 3, 3, 3, 3]),
        ("lambda_vel", "loss_vel", [18, 3, 12, 12, 12, 3]),
        ("lambda_action", "loss_action", [30, 3, 9, 9, 9]),
        ("lambda_rect", "loss_rect", [30, 3, 12, 12, 12, 3]),
    ],
)
def test_zero_lambda_removes_the_term(zeroed, removed, samples):
    config = tiny_config(**{zeroed: 0.0})
    policy = TrajFMPolicy(config)
    calls = count_unet_samples(policy)
    _, info = policy.forward(random_batch(config))
    assert set(info) == ALL_TERMS - {removed}
    assert calls == samples


def test_aux_batch_fraction_runs_rollout_terms_on_part_of_the_batch():
    config = tiny_config(aux_batch_fraction=0.5)
    policy = TrajFMPolicy(config)
    calls = count_unet_samples(policy)
    _, info = policy.forward(random_batch(config, batch=4))
    assert set(info) == ALL_TERMS
    # CFM 2x4 (its 4 targets in a call without autograd) + rect 4 on the whole batch;
    # multistep 3x2 + vel 5x2 + action 2 on half of it
    assert calls == [4 + 4 + 6 + 10 + 2, 4, 8, 8, 8, 2]


@pytest.mark.parametrize("objective, term", [("consistency_fm", "loss_cfm"), ("ddpm", "loss_ddpm")])
def test_baselines_train_with_their_own_objective(objective, term):
    config = tiny_config(objective=objective)
    policy = TrajFMPolicy(config)
    loss, info = policy.forward(random_batch(config))
    assert set(info) == {term}
    loss.backward()


def test_padded_actions_are_excluded_from_every_term():
    config = tiny_config()
    policy = TrajFMPolicy(config)
    batch = random_batch(config)
    batch["action"][:, 12:] = 1e4  # what a padded target would contribute if it were not masked
    batch["action_is_pad"][:, 12:] = True
    _, masked = policy.forward(batch)
    batch["action_is_pad"][:] = False
    _, unmasked = policy.forward(batch)
    for name in ALL_TERMS - {"loss_vel"}:  # L_vel has no target; it compares velocities only
        assert unmasked[name] > 1e5 * max(masked[name], 1e-3), name


def test_action_chunking_and_reset():
    config = tiny_config(n_action_steps=4)
    policy = TrajFMPolicy(config).eval()
    calls = count_unet_samples(policy)
    obs = {k: v[:, -1] for k, v in random_batch(config, batch=2).items() if k.startswith("observation")}
    actions = [policy.select_action(obs) for _ in range(8)]
    assert all(a.shape == (2, 3) for a in actions)
    per_chunk = config.num_inference_steps * 4  # RK4: 4 calls per step
    assert len(calls) == 2 * per_chunk
    policy.reset()
    assert all(len(q) == 0 for q in policy._queues.values())


def test_seeded_inference_is_reproducible():
    config = tiny_config(num_inference_steps=3)
    policy = TrajFMPolicy(config).eval()
    obs = {k: v[:, -1] for k, v in random_batch(config).items() if k.startswith("observation")}
    torch.manual_seed(7)
    a = policy.predict_action_chunk(obs)
    torch.manual_seed(7)
    b = policy.predict_action_chunk(obs)
    torch.manual_seed(8)
    c = policy.predict_action_chunk(obs)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert a.shape == (3, config.n_action_steps, 3)


def test_inference_uses_the_ema_weights():
    config = tiny_config(num_inference_steps=2)
    policy = TrajFMPolicy(config)
    opt = torch.optim.SGD(policy.get_optim_params(), lr=0.1)
    for seed in range(3):
        loss, _ = policy.forward(random_batch(config, seed=seed))
        loss.backward()
        opt.step()
        opt.zero_grad()
        policy.update()
    assert int(policy.ema.n_averaged) == 3
    raw = policy.model.velocity_net.unet.final_conv[1].weight
    ema = policy.ema.module.velocity_net.unet.final_conv[1].weight
    assert not torch.allclose(raw, ema)
    policy.eval()
    obs = random_batch(config)
    noise = torch.randn(3, config.horizon, 3)
    expected = policy.ema.module.generate_actions(obs, noise=noise)
    assert torch.allclose(policy.predict_action_chunk(obs, noise=noise), expected)
    assert not torch.allclose(policy.model.generate_actions(obs, noise=noise), expected)


@pytest.mark.parametrize("objective", ["trajfm", "consistency_fm", "ddpm"])
def test_save_load_gives_identical_actions(tmp_path, objective):
    config = tiny_config(objective=objective, num_inference_steps=3)
    policy = TrajFMPolicy(config)
    opt = torch.optim.SGD(policy.get_optim_params(), lr=0.05)
    loss, _ = policy.forward(random_batch(config))
    loss.backward()
    opt.step()
    policy.update()
    policy.update()
    policy.eval()
    policy.save_pretrained(tmp_path)
    loaded = TrajFMPolicy.from_pretrained(tmp_path)
    assert loaded.config.objective == objective and int(loaded.ema.n_averaged) == 2
    obs = {k: v[:, -1] for k, v in random_batch(config, seed=4).items() if k.startswith("observation")}
    torch.manual_seed(3)
    a = policy.select_action(obs)
    torch.manual_seed(3)
    b = loaded.select_action(obs)
    assert torch.equal(a, b)


def test_solver_can_be_overridden_when_loading(tmp_path):
    config = tiny_config()
    TrajFMPolicy(config).save_pretrained(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--solver=euler", "--num_inference_steps=3"])
    loaded = TrajFMPolicy.from_pretrained(tmp_path, config=cfg)
    calls = count_unet_samples(loaded)
    loaded.predict_action_chunk(random_batch(config))
    assert (loaded.config.solver, len(calls)) == ("euler", 3)


def test_loading_a_mismatched_checkpoint_fails_loudly(tmp_path):
    TrajFMPolicy(tiny_config()).save_pretrained(tmp_path)
    with pytest.raises(RuntimeError, match="does not match"):
        TrajFMPolicy.from_pretrained(tmp_path, config=tiny_config(down_dims=(16, 32)))
    # use_ema=false evaluates the raw weights of an EMA checkpoint
    raw = TrajFMPolicy.from_pretrained(tmp_path, config=tiny_config(use_ema=False))
    assert raw.ema is None


def test_processor_stats_are_per_channel_and_guard_constant_dimensions():
    config = tiny_config()
    n = config.input_features["observation.point_cloud.front"].shape[0]
    stats = {
        "observation.point_cloud.front": {
            "min": np.tile(np.array([-1.0, -2.0, 0.0]), (n, 1)) - np.arange(n)[:, None] * 0.01,
            "max": np.tile(np.array([1.0, 2.0, 3.0]), (n, 1)),
        },
        "observation.state": {"min": np.array([0.0, 1.0, 2.0, 5.0]), "max": np.array([1.0, 2.0, 3.0, 5.0])},
        "action": {"min": np.array([-1.0, -1.0, -1.0]), "max": np.array([1.0, 1.0, -1.0])},
    }
    out = trajfm_normalization_stats(stats, config)
    cloud = out["observation.point_cloud.front"]
    assert cloud["min"].shape == (3,) and np.allclose(cloud["min"], [-1.0 - (n - 1) * 0.01, -2.0 - (n - 1) * 0.01, -(n - 1) * 0.01])
    assert np.allclose(out["observation.state"]["min"], [0, 1, 2, 4]) and np.allclose(out["observation.state"]["max"], [1, 2, 3, 6])
    assert np.allclose(out["action"]["min"], [-1, -1, -2]) and np.allclose(out["action"]["max"], [1, 1, 0])


def test_single_unbatched_observation_through_the_pipelines():
    config = tiny_config(num_inference_steps=2)
    stats = {
        "observation.state": {"min": np.full(4, -1.0), "max": np.full(4, 1.0)},
        "observation.point_cloud.front": {"min": np.full(3, -1.0), "max": np.full(3, 1.0)},
        "observation.point_cloud.wrist": {"min": np.full(6, -1.0), "max": np.full(6, 1.0)},
        "action": {"min": np.array([10.0, 20.0, 30.0]), "max": np.array([11.0, 21.0, 31.0])},
    }
    pre, post = make_trajfm_pre_post_processors(config, dataset_stats=stats)
    policy = TrajFMPolicy(config).eval()
    observation = {
        "observation.state": torch.zeros(4),
        "observation.point_cloud.front": np.zeros((32, 3), dtype=np.float32),  # numpy, as from an env
        "observation.point_cloud.wrist": torch.zeros(32, 6),
    }
    batch = pre(observation)
    assert batch["observation.point_cloud.front"].shape == (1, 32, 3)
    action = post(policy.select_action(batch))
    assert action.shape == (1, 3)
    # unnormalised into the action's range (the net is untrained, so only roughly)
    assert float(action[0, 0]) == pytest.approx(10.5, abs=5) and float(action[0, 2]) == pytest.approx(30.5, abs=5)


def test_factory_resolves_trajfm_in_a_bare_interpreter(tmp_path):
    """LeRobot's own plugin discovery, with nothing imported by hand."""
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors\n"
        "cls = get_policy_class('trajfm')\n"
        "cfg = make_policy_config('trajfm', device='cpu')\n"
        "import lerobot.policies.factory as f\n"
        "fn = f._make_processors_from_policy_config\n"
        "print(cls.__name__, type(cfg).__name__, cfg.objective)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "TrajFMPolicy TrajFMConfig trajfm" in out.stdout


def test_ddim_timestep_spacing_can_be_chosen_when_loading(tmp_path):
    """A ddpm checkpoint samples with DP3's leading spacing unless told otherwise at load time:
    DDIM-4 of 100 timesteps visits 75, 50, 25, 0 (leading) or 99, 74, 49, 24 (trailing)."""
    config = tiny_config(objective="ddpm", num_inference_steps=4)
    TrajFMPolicy(config).save_pretrained(tmp_path)
    for spacing, expected in (("leading", [75, 50, 25, 0]), ("trailing", [99, 74, 49, 24])):
        cfg = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=[f"--ddpm_timestep_spacing={spacing}"])
        loaded = TrajFMPolicy.from_pretrained(tmp_path, config=cfg)
        seen = []
        loaded.inference_model.velocity_net.register_forward_hook(lambda m, args, out: seen.append(int(args[1][0])))
        loaded.predict_action_chunk(random_batch(config))
        assert seen == expected, spacing
