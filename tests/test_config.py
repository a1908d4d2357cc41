"""TrajFMConfig: the paper's values, and clear errors for bad configurations and inputs."""

from __future__ import annotations

import pytest
import torch
from conftest import policy_features, random_batch, tiny_config
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_trajfm import TrajFMConfig, TrajFMPolicy


def test_paper_defaults():
    c = TrajFMConfig(device="cpu")
    assert (c.objective, c.solver, c.num_inference_steps) == ("trajfm", "rk4", 30)
    assert (c.lambda_rect, c.lambda_multistep, c.lambda_vel, c.lambda_action) == (1.0, 0.5, 0.1, 0.1)
    assert (c.cfm_segments, c.cfm_delta, c.cfm_alpha, c.cfm_eps) == (3, 0.7, 0.8, 5e-3)
    assert (c.multistep_steps, c.multistep_segments, c.vel_points, c.action_rollout_steps) == (4, 3, 5, 5)
    assert (c.horizon, c.n_obs_steps) == (16, 2)
    assert tuple(c.down_dims) == (256, 512, 1024) and c.kernel_size == 5 and c.time_embed_dim == 128
    assert c.share_point_encoders is False and c.ema_decay == 0.9999 and c.use_ema
    assert (c.point_feature_dim, c.state_feature_dim) == (64, 64)


def test_baselines_default_to_their_paper_solvers():
    cfm = TrajFMConfig(device="cpu", objective="consistency_fm")
    assert (cfm.solver, cfm.num_inference_steps) == ("euler", 1)
    ddpm = TrajFMConfig(device="cpu", objective="ddpm")
    assert (ddpm.solver, ddpm.num_inference_steps) == ("ddim", 20)
    assert (ddpm.ddpm_num_train_timesteps, ddpm.ddpm_beta_schedule, ddpm.ddpm_prediction_type) == (
        100,
        "squaredcos_cap_v2",
        "sample",
    )
    assert ddpm.ddpm_timestep_spacing == "leading"  # DP3's DDIM (diffusers' default)
    # explicit values win
    assert TrajFMConfig(device="cpu", solver="euler", num_inference_steps=4).solver == "euler"


def test_cpu_preset_is_explicit_and_only_changes_the_unet():
    cpu = TrajFMConfig(device="cpu", preset="cpu")
    assert tuple(cpu.down_dims) == (64, 128, 256) and cpu.num_inference_steps == 30
    assert tuple(TrajFMConfig(device="cpu", preset="cpu", down_dims=(32, 64)).down_dims) == (32, 64)
    with pytest.raises(ValueError, match="policy.preset"):
        TrajFMConfig(device="cpu", preset="laptop")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"objective": "flow"}, "policy.objective"),
        ({"solver": "dopri5"}, "policy.solver"),
        ({"objective": "ddpm", "solver": "rk4"}, "policy.solver"),
        ({"horizon": 10}, "down-sampling factor 4"),
        ({"n_action_steps": 16}, "n_action_steps=16"),
        ({"n_action_steps": 40, "horizon": 32}, "n_action_steps=40"),
        ({"lambda_vel": -0.1}, "lambda_vel"),
        ({"cfm_delta": 0.0}, "cfm_delta"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"vel_points": 1}, "vel_points"),
        ({"ema_decay": 1.0}, "ema_decay"),
        ({"aux_batch_fraction": 0.0}, "aux_batch_fraction"),
        ({"objective": "ddpm", "num_inference_steps": 101}, "at most policy.ddpm_num_train_timesteps=100"),
        ({"objective": "ddpm", "ddpm_timestep_spacing": "uniform"}, "policy.ddpm_timestep_spacing"),
    ],
)
def test_bad_config_is_rejected_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrajFMConfig(device="cpu", **kwargs)


def test_missing_point_cloud_is_rejected_when_the_policy_is_built():
    inputs, outputs = policy_features()
    inputs = {k: v for k, v in inputs.items() if "point_cloud" not in k}
    inputs["observation.images.front"] = PolicyFeature(FeatureType.VISUAL, (3, 64, 64))
    with pytest.raises(ValueError, match=r"observation\.point_cloud\.<camera>"):
        TrajFMPolicy(TrajFMConfig(device="cpu", input_features=inputs, output_features=outputs))


def test_bad_point_cloud_shape_names_the_feature():
    inputs, outputs = policy_features()
    inputs["observation.point_cloud.wrist"] = PolicyFeature(FeatureType.STATE, (32, 4))
    with pytest.raises(ValueError, match=r"observation\.point_cloud\.wrist.*\(N, 3\)"):
        TrajFMPolicy(TrajFMConfig(device="cpu", input_features=inputs, output_features=outputs))


def test_missing_state_is_rejected():
    inputs, outputs = policy_features()
    del inputs["observation.state"]
    with pytest.raises(ValueError, match=r"observation\.state"):
        TrajFMPolicy(TrajFMConfig(device="cpu", input_features=inputs, output_features=outputs))


def test_shared_encoders_need_equal_channels():
    with pytest.raises(ValueError, match="share_point_encoders"):
        TrajFMPolicy(tiny_config(share_point_encoders=True))


@pytest.mark.parametrize("key", ["observation.state", "observation.point_cloud.front", "action"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_batch_names_the_feature(key, bad):
    config = tiny_config()
    policy = TrajFMPolicy(config)
    batch = random_batch(config)
    batch[key] = batch[key].clone()
    batch[key].view(-1)[3] = bad
    with pytest.raises(ValueError, match=f"'{key}' contains NaN or inf"):
        policy.forward(batch)


def test_wrong_batch_shape_names_the_feature():
    config = tiny_config()
    policy = TrajFMPolicy(config)
    batch = random_batch(config)
    batch["observation.point_cloud.front"] = torch.randn(3, 2, 32, 6)
    with pytest.raises(ValueError, match=r"observation\.point_cloud\.front"):
        policy.forward(batch)


def test_optimizer_preset_is_the_papers_adamw_with_the_fused_kernel():
    import torch

    from lerobot_trajfm.policy.configuration_trajfm import FusedAdamWConfig

    preset = TrajFMConfig().get_optimizer_preset()
    assert isinstance(preset, FusedAdamWConfig) and preset.type == "fused_adamw"
    assert (preset.lr, preset.betas, preset.weight_decay, preset.grad_clip_norm) == (1e-4, (0.95, 0.999), 1e-6, 10.0)
    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(7))]
    twins = [torch.nn.Parameter(p.detach().clone()) for p in params]
    fused, reference = preset.build(params), torch.optim.AdamW(twins, lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    assert fused.param_groups[0]["fused"] is True
    for _ in range(3):
        for p, q in zip(params, twins, strict=True):
            p.grad = torch.sin(3 * p.detach())
            q.grad = torch.sin(3 * q.detach())
        fused.step()
        reference.step()
    for p, q in zip(params, twins, strict=True):
        assert torch.allclose(p, q, atol=1e-7), (p - q).abs().max()
    # param groups, as LeRobot's optimizer builders accept them, and a device without a fused kernel
    groups = preset.build([{"params": params}])
    assert groups.param_groups[0]["fused"] is True
    meta = preset.build([torch.nn.Parameter(torch.zeros(2, device="meta"))])
    assert not meta.param_groups[0]["fused"]
