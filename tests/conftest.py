"""Shared fixtures: tiny LeRobot datasets with point-cloud features, generated locally."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

N_POINTS = 64
STATE_DIM = 4
ACTION_DIM = 3


def toy_features() -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"s{i}" for i in range(STATE_DIM)]},
        "observation.point_cloud.front": {"dtype": "float32", "shape": (N_POINTS, 3), "names": ["point", "xyz"]},
        "observation.point_cloud.wrist": {"dtype": "float32", "shape": (N_POINTS, 6), "names": ["point", "xyzrgb"]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["dx", "dy", "dz"]},
    }


def make_toy_dataset(root: Path, *, episodes: int = 2, frames: int = 24, seed: int = 0):
    """A reaching toy: a gripper at `state[:3]` moves towards a target visible in both clouds.

    The action (a clipped step towards the target) depends on the clouds, so a policy that
    ignores them cannot fit it. The last state entry is constant (a zero-range dimension).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id="local/toy_pointcloud", fps=10, features=toy_features(), root=root, use_videos=False)
    for _ in range(episodes):
        target = rng.uniform(-0.5, 0.5, size=3).astype(np.float32)
        pos = rng.uniform(-0.5, 0.5, size=3).astype(np.float32)
        for _ in range(frames):
            action = np.clip(target - pos, -0.1, 0.1).astype(np.float32)
            table = (rng.uniform(-1, 1, size=(N_POINTS, 3)) * [1, 1, 0]).astype(np.float32)
            table[: N_POINTS // 4] = target + rng.normal(0, 0.01, size=(N_POINTS // 4, 3))
            wrist = np.concatenate([table - pos, rng.uniform(0, 1, size=(N_POINTS, 3))], axis=1).astype(np.float32)
            ds.add_frame(
                {
                    "observation.state": np.concatenate([pos, [1.0]]).astype(np.float32),
                    "observation.point_cloud.front": table.astype(np.float32),
                    "observation.point_cloud.wrist": wrist,
                    "action": action,
                    "task": "reach the target",
                }
            )
            pos = (pos + action).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return ds


@pytest.fixture(scope="session")
def toy_dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "toy"
    make_toy_dataset(root)
    return root


def policy_features(n_points: int = 32, state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM, channels=(3, 6)):
    """(input_features, output_features) as LeRobot's make_policy builds them."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state_dim,))}
    for name, c in zip(("front", "wrist"), channels, strict=False):
        inputs[f"observation.point_cloud.{name}"] = PolicyFeature(FeatureType.STATE, (n_points, c))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}
    return inputs, outputs


def tiny_config(**overrides):
    """A small trajfm config (CPU-sized UNet) over `policy_features()`."""
    from lerobot_trajfm import TrajFMConfig

    inputs, outputs = policy_features()
    kwargs = dict(input_features=inputs, output_features=outputs, device="cpu", down_dims=(32, 64), n_groups=8)
    kwargs.update(overrides)
    return TrajFMConfig(**kwargs)


def random_batch(config, batch: int = 3, seed: int = 0) -> dict:
    import torch

    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, ft in config.input_features.items():
        out[key] = torch.randn(batch, config.n_obs_steps, *ft.shape, generator=g)
    out["action"] = torch.randn(batch, config.horizon, config.output_features["action"].shape[0], generator=g)
    out["action_is_pad"] = torch.zeros(batch, config.horizon, dtype=torch.bool)
    return out
