"""lerobot-trajfm-nfe-study: integration error of trained fields vs NFE, offline."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from lerobot_trajfm.core.solvers import integrate
from lerobot_trajfm.scripts.nfe_study import (
    NFEStudyConfig,
    chunk_errors,
    ddim_chunk_errors,
    default_label,
    run,
    steps_for,
)


def test_steps_for_spends_exactly_the_budget():
    assert steps_for("euler", 8) == 8 and steps_for("rk4", 8) == 2
    assert steps_for("rk4", 6) is None  # not a multiple of RK4's four evaluations


def test_chunk_errors_are_zero_for_a_constant_field_and_follow_the_solver_order():
    """A constant field is integrated exactly by any solver; for v = x (x(1) = e x0) Euler's error
    at N steps is |e - (1 + 1/N)^N| |x0|, RK4's the same with e^h's 4th-order Taylor polynomial
    (the reference, RK4 at 64 steps, is exact to ~1e-9)."""
    noise = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(0))
    target = noise + 1.0
    const = chunk_errors(lambda x, t: torch.ones_like(x), noise, target, [4, 8], reference_steps=16)
    for key in [("euler", 4), ("euler", 8), ("rk4", 4), ("rk4", 8)]:
        assert float(const[key]["integration_error"].max()) < 1e-6
        assert float(const[key]["error_to_demo"].max()) < 1e-6
    lin = chunk_errors(lambda x, t: x, noise, target, [8], reference_steps=64)
    rms0 = noise.pow(2).flatten(1).mean(1).sqrt()
    expected = abs(math.e - (1 + 1 / 8) ** 8) * rms0
    torch.testing.assert_close(lin[("euler", 8)]["integration_error"], expected, rtol=1e-4, atol=1e-6)
    h = 0.5  # RK4 at 8 NFE: 2 steps, each multiplying x by the 4th-order Taylor polynomial of e^h
    rk4 = abs(math.e - (1 + h + h**2 / 2 + h**3 / 6 + h**4 / 24) ** 2) * rms0
    torch.testing.assert_close(lin[("rk4", 8)]["integration_error"], rk4, rtol=2e-2, atol=1e-6)
    exact = integrate(lambda x, t: x, noise, method="rk4", num_steps=64)
    torch.testing.assert_close(exact, math.e * noise, rtol=1e-6, atol=1e-6)


def test_ddim_chunk_errors_are_zero_for_the_exact_denoiser_of_a_point_mass():
    """Data at one point c: the exact clean-sample prediction is c at every noise level, and
    DDIM returns c at any step count (its last step lands on alpha = 1), so the integration error
    is 0 and the error to a target is |c - target|. A denoiser that ignores its input otherwise
    (here: the noisy input itself) is not exact: DDIM then depends on the step count."""
    from lerobot_trajfm.core.diffusion import make_schedulers

    _, scheduler = make_schedulers(num_train_timesteps=100)
    noise = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(0))
    c = torch.full((4, 2), 0.3)
    target = torch.full((5, 4, 2), -0.2)
    out = ddim_chunk_errors(lambda x, k: c.expand_as(x), noise, target, [1, 2, 4, 20, 100, 200], scheduler)
    assert sorted(n for key, n in (k for k in out if isinstance(k, tuple))) == [1, 2, 4, 20, 100]  # 200 > 100: skipped
    for n in (1, 2, 4, 20, 100):
        assert float(out[("ddim", n)]["integration_error"].max()) < 1e-6
        torch.testing.assert_close(out[("ddim", n)]["error_to_demo"], torch.full((5,), 0.5))
    assert [out[("ddim", n)]["first_timestep"] for n in (1, 2, 4, 20, 100)] == [0, 50, 75, 95, 99]
    torch.testing.assert_close(out["reference_to_demo"], torch.full((5,), 0.5))
    _, trailing = make_schedulers(num_train_timesteps=100, timestep_spacing="trailing")
    out = ddim_chunk_errors(lambda x, k: c.expand_as(x), noise, target, [1, 2, 40], trailing)
    assert [out[("ddim", n)]["first_timestep"] for n in (1, 2, 40)] == [99, 99, 99]  # every budget starts at T - 1
    identity = ddim_chunk_errors(lambda x, k: x.clamp(-1, 1), noise, target, [1, 100], scheduler)
    assert float(identity[("ddim", 100)]["integration_error"].max()) < 1e-6  # the reference itself
    assert float(identity[("ddim", 1)]["integration_error"].min()) > 0


@pytest.fixture(scope="module")
def three_checkpoints(toy_dataset_root, tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_trajfm import TrajFMConfig

    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root)
    paths = []
    for objective in ("trajfm", "consistency_fm", "ddpm"):
        torch.manual_seed(0)
        cfg = TrajFMConfig(device="cpu", down_dims=(32, 64), objective=objective)
        policy = make_policy(cfg, ds_meta=ds.meta)
        pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
        path = tmp_path_factory.mktemp("ckpt") / objective / "checkpoints" / "last" / "pretrained_model"
        for part in (policy, pre, post):
            part.save_pretrained(path)
        paths.append(path)
    return paths


def test_nfe_study_runs_on_three_checkpoints_and_writes_json_and_png(three_checkpoints, toy_dataset_root, tmp_path):
    cfg = NFEStudyConfig(
        policy_paths=three_checkpoints, dataset_repo_id="local/toy_pointcloud", dataset_root=toy_dataset_root,
        output_dir=tmp_path / "nfe", nfe=[4, 8], reference_steps=8, num_samples=6, batch_size=4, threads=1,
    )  # fmt: skip
    result = run(cfg)
    saved = json.loads((tmp_path / "nfe" / "nfe_study.json").read_text())
    assert (tmp_path / "nfe" / "nfe_study.png").stat().st_size > 1000
    assert [p["objective"] for p in saved["policies"]] == ["trajfm", "consistency_fm", "ddpm"]
    assert len(saved["sample_indices"]) == 6 and saved == json.loads(json.dumps(result))
    ddpm = saved["policies"][2]  # no velocity field: its DDIM sampler at each budget, and at its configured 20 steps
    assert ddpm["sampler_to_demo"]["n"] == 6 and ddpm["sampler_to_demo"]["mean"] > 0
    assert list(ddpm["curves"]) == ["ddim"] and [r["nfe"] for r in ddpm["curves"]["ddim"]] == [4, 8]
    assert [r["first_timestep"] for r in ddpm["curves"]["ddim"]] == [75, 84]  # leading spacing of 100 timesteps
    assert ddpm["reference"] == "DDIM at all 100 training timesteps" and ddpm["reference_to_demo"]["n"] == 6
    for policy in saved["policies"][:2]:
        assert [r["nfe"] for r in policy["curves"]["euler"]] == [4, 8]
        assert [r["nfe"] for r in policy["curves"]["rk4"]] == [4, 8]
        for rows in policy["curves"].values():
            for r in rows:
                assert r["integration_error"]["n"] == 6 and math.isfinite(r["integration_error"]["mean"])
        # more evaluations, closer to the fine-step solution (both solvers converge)
        for rows in policy["curves"].values():
            assert rows[1]["integration_error"]["mean"] < rows[0]["integration_error"]["mean"]
    assert [p["label"] for p in saved["policies"]] == ["trajfm (trajfm)", "consistency_fm (consistency_fm)", "ddpm (ddpm)"]
    assert saved["policies"][1]["cfm_delta"] == 0.7 and "cfm_delta" not in ddpm
    # the same command twice: the same windows and noise, the same numbers; --labels names the curves
    again = run(replace(cfg, labels=["a", "b", "c"]))
    assert again["policies"][0]["curves"] == result["policies"][0]["curves"]
    assert [p["label"] for p in again["policies"]] == ["a", "b", "c"]


def test_default_label_names_lcfm_hyperparameters_other_than_the_papers():
    path = Path("outputs/train/microwave-kettle/03322bb988_seed2/checkpoints/last/pretrained_model")
    flowpolicy = {"objective": "consistency_fm", "cfm_delta": 0.01, "cfm_alpha": 1e-5}
    assert default_label(flowpolicy, path) == "consistency_fm, delta 0.01, alpha 1e-05 (03322bb988_seed2)"
    paper = {"objective": "consistency_fm", "cfm_delta": 0.7, "cfm_alpha": 0.8}
    assert default_label(paper, path) == "consistency_fm (03322bb988_seed2)"
    assert default_label({"objective": "ddpm"}, Path("ckpt")) == "ddpm (ckpt)"


def test_nfe_study_rejects_bad_input_early(tmp_path, toy_dataset_root):
    with pytest.raises(ValueError, match="--policy_paths"):
        NFEStudyConfig(dataset_repo_id="x")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        NFEStudyConfig(policy_paths=[tmp_path], dataset_repo_id="x")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="--labels: 2 labels for 1"):
        NFEStudyConfig(policy_paths=[tmp_path], dataset_repo_id="x", labels=["a", "b"])
    with pytest.raises(ValueError, match="--labels must be distinct"):
        NFEStudyConfig(policy_paths=[tmp_path, tmp_path], dataset_repo_id="x", labels=["a", "a"])
