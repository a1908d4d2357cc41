"""End to end through LeRobot's own CLIs on a tiny generated point-cloud dataset."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from unittest import mock

import torch

import lerobot_trajfm  # noqa: F401  (registers the trajfm policy in this process)

BIN = Path(sys.executable).parent


def lerobot_train(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    return subprocess.run(
        [str(BIN / "lerobot-train"), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=900
    )


def common_args(root: Path, out: Path, steps: int = 4) -> list[str]:
    return [
        "--policy.type=trajfm",
        "--policy.down_dims=[32,64]",
        "--policy.device=cpu",
        "--dataset.repo_id=local/toy_pointcloud",
        f"--dataset.root={root}",
        f"--output_dir={out}",
        f"--steps={steps}",
        "--batch_size=4",
        "--log_freq=2",
        f"--save_freq={steps}",
        "--num_workers=0",
        "--seed=3",
    ]


def test_lerobot_train_then_load_and_act(toy_dataset_root, tmp_path):
    out = tmp_path / "run"
    result = lerobot_train(*common_args(toy_dataset_root, out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-4000:]
    log = result.stdout + result.stderr
    for term in ("loss_cfm", "loss_rect", "loss_multistep", "loss_vel", "loss_action"):
        assert re.search(rf"{term}:\d", log), f"{term} not logged"

    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    saved = {p.name for p in ckpt.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= saved
    assert json.loads((ckpt / "config.json").read_text())["type"] == "trajfm"

    # Load the checkpoint the way lerobot-eval does, and act on a real dataset frame.
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root)
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    assert int(policy.ema.n_averaged) == 4  # update() ran after every optimizer step
    frame = ds[5]
    observation = {k: v for k, v in frame.items() if k.startswith("observation.")}
    torch.manual_seed(0)
    action = post(policy.select_action(pre(observation)))
    assert action.shape == (1, 3) and torch.isfinite(action).all()
    # unnormalised back into the dataset's action range (the toy actions lie in [-0.1, 0.1])
    assert float(action.abs().max()) < 2.0


def test_lerobot_train_ablation_flags_remove_terms(toy_dataset_root, tmp_path):
    args = common_args(toy_dataset_root, tmp_path / "abl", steps=2)
    result = lerobot_train(*args, "--policy.lambda_multistep=0", "--policy.lambda_vel=0", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-4000:]
    log = result.stdout + result.stderr
    assert "loss_rect:" in log and "loss_multistep:" not in log and "loss_vel:" not in log


def test_push_to_hub_uploads_config_weights_and_both_processors(toy_dataset_root, tmp_path, monkeypatch):
    """lerobot-train's own end-of-training push, with the Hub client patched."""
    uploads: list[dict] = []

    class FakeApi:
        def __init__(self, *args, **kwargs):
            pass

        def create_repo(self, repo_id, **kwargs):
            return mock.Mock(repo_id=repo_id)

        def upload_folder(self, *, repo_id, folder_path, **kwargs):
            files = sorted(p.name for p in Path(folder_path).rglob("*") if p.is_file())
            uploads.append({"repo_id": repo_id, "files": files})
            return mock.Mock(repo_url=mock.Mock(url=f"https://huggingface.co/{repo_id}"))

    from lerobot.scripts import lerobot_train

    monkeypatch.setattr("lerobot.policies.pretrained.HfApi", FakeApi)
    monkeypatch.setattr("lerobot.utils.hub.HfApi", FakeApi)
    monkeypatch.setattr("huggingface_hub.ModelCard.validate", lambda self, *a, **k: None)
    args = common_args(toy_dataset_root, tmp_path / "push", steps=2)
    monkeypatch.setattr(
        sys, "argv", ["lerobot-train", *args, "--policy.push_to_hub=true", "--policy.repo_id=someone/trajfm-toy"]
    )
    lerobot_train.main()

    assert [u["repo_id"] for u in uploads] == ["someone/trajfm-toy"] * 3
    policy_files, pre_files, post_files = (u["files"] for u in uploads)
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= set(policy_files)
    assert "policy_preprocessor.json" in pre_files and any("normalizer_processor" in f for f in pre_files)
    assert "policy_postprocessor.json" in post_files and any("unnormalizer_processor" in f for f in post_files)
