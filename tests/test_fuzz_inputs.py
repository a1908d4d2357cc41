"""Bad input, fuzzed (issue 9, item 6).

A few hundred seeded, randomly malformed inputs go through the saved-style pre-processor
(RGB-D -> clouds -> checks -> normaliser) and the policy, and malformed training batches through
``forward``. Each must either work (extra keys, float64, a depth frame with a few valid pixels,
NaN depth pixels: documented as handled) or raise this project's error: a ValueError / KeyError /
TypeError raised from lerobot_trajfm's own code whose message names the feature, camera or
field; never an exception from inside torch, numpy or LeRobot. Failing commands leave the
dataset on disk untouched.
"""

from __future__ import annotations

import copy
import hashlib
import os
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import random_batch, tiny_config

import lerobot_trajfm  # noqa: F401
from lerobot_trajfm.policy.modeling_trajfm import TrajFMPolicy
from lerobot_trajfm.policy.processor_trajfm import make_trajfm_pre_post_processors
from lerobot_trajfm.processors.rgbd_to_point_cloud import RGBDToPointCloudStep

PROJECT = str(Path(lerobot_trajfm.__file__).parent)
H = W = 12
N_POINTS = 32
CASES = 150  # per fuzz test


def recipe(moving: bool, use_rgb: bool) -> dict:
    intrinsics = [[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1]]
    extrinsics = None if moving else np.eye(4).tolist()
    spec = {"num_points": N_POINTS, "use_rgb": use_rgb, "crop_min": [-2, -2, 0.1], "crop_max": [2, 2, 3], "depth_max": 5.0}
    return {"calibration": {"intrinsics": intrinsics, "extrinsics": extrinsics}, "spec": spec, "moving": moving}


def make_setup():
    config = tiny_config(point_cloud_recipes={"front": recipe(False, False), "wrist": recipe(True, True)})
    config.n_action_steps = 1
    stats = {
        "observation.state": {"min": -np.ones(4), "max": np.ones(4)},
        "observation.point_cloud.front": {"min": -np.ones(3), "max": np.ones(3)},
        "observation.point_cloud.wrist": {"min": -np.ones(6), "max": np.ones(6)},
        "action": {"min": -np.ones(3), "max": np.ones(3)},
    }
    pre, _ = make_trajfm_pre_post_processors(config, dataset_stats=stats)
    policy = TrajFMPolicy(config).eval()
    return config, pre, policy


def good_observation(rng: np.random.Generator) -> dict:
    obs = {"observation.state": torch.from_numpy(rng.uniform(-1, 1, (1, 4)).astype(np.float32))}
    for cam in ("front", "wrist"):
        obs[f"observation.images.{cam}"] = torch.from_numpy(rng.uniform(0, 1, (1, 3, H, W)).astype(np.float32))
        obs[f"observation.images.{cam}_depth"] = torch.from_numpy(rng.uniform(800, 1500, (1, 1, H, W)).astype(np.float32))
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    obs["observation.camera_pose.wrist"] = torch.from_numpy(pose[None])
    return obs


BAD_VALUES = {
    "none": lambda v, rng: None,
    "string": lambda v, rng: "not an array",
    "list_of_str": lambda v, rng: [["a"]],
    "int": lambda v, rng: torch.ones_like(torch.as_tensor(v), dtype=torch.int64),
    "bool": lambda v, rng: torch.ones_like(torch.as_tensor(v), dtype=torch.bool),
    "float64": lambda v, rng: torch.as_tensor(v).double(),
    "float16": lambda v, rng: torch.as_tensor(v).half(),
    "numpy": lambda v, rng: torch.as_tensor(v).numpy(),
    "nan": lambda v, rng: torch.full_like(torch.as_tensor(v).float(), float("nan")),
    "inf": lambda v, rng: torch.as_tensor(v).float().index_fill(-1, torch.tensor([0]), float("inf")),
    "zeros": lambda v, rng: torch.zeros_like(torch.as_tensor(v).float()),
    "scaled": lambda v, rng: torch.as_tensor(v).float() * 3.0,
    "add_axis": lambda v, rng: torch.as_tensor(v).unsqueeze(0),
    "drop_axis": lambda v, rng: torch.as_tensor(v)[0],
    "flatten": lambda v, rng: torch.as_tensor(v).reshape(-1),
    "grow_last": lambda v, rng: torch.cat([torch.as_tensor(v)] * 2, dim=-1),
    "shrink_last": lambda v, rng: torch.as_tensor(v)[..., : max(1, torch.as_tensor(v).shape[-1] // 2)],
    "empty": lambda v, rng: torch.as_tensor(v)[:0],
    "scalar": lambda v, rng: torch.tensor(1.0),
    "batch_3": lambda v, rng: torch.cat([torch.as_tensor(v)] * 3),
}


def mutate_observation(obs: dict, rng: np.random.Generator) -> tuple[dict, str]:
    obs = dict(obs)
    kind = rng.choice(["drop", "extra", "value", "value", "value", "few_pixels", "nan_pixels", "value2"])
    keys = sorted(obs)
    if kind == "drop":
        key = keys[rng.integers(len(keys))]
        del obs[key]
        return obs, f"drop {key}"
    if kind == "extra":
        obs[f"observation.extra_{rng.integers(100)}"] = torch.randn(1, int(rng.integers(1, 5)))
        return obs, "extra key"
    if kind == "few_pixels":  # a handful of valid pixels: the cloud repeats them (logged)
        depth = obs["observation.images.front_depth"].clone()
        depth.view(-1)[int(rng.integers(1, H * W)) :] = 0.0
        obs["observation.images.front_depth"] = depth
        return obs, "few valid pixels"
    if kind == "nan_pixels":  # NaN / inf pixels are invalid depth, dropped
        depth = obs["observation.images.wrist_depth"].clone()
        depth.view(-1)[rng.integers(0, H * W, 10)] = float(rng.choice([np.nan, np.inf, -np.inf]))
        obs["observation.images.wrist_depth"] = depth
        return obs, "nan depth pixels"
    names = []
    for _ in range(2 if kind == "value2" else 1):
        key = keys[rng.integers(len(keys))]
        bad = sorted(BAD_VALUES)[rng.integers(len(BAD_VALUES))]
        try:
            obs[key] = BAD_VALUES[bad](obs[key], rng)
        except (IndexError, RuntimeError, TypeError, ValueError):  # the mutation does not apply (e.g. a scalar)
            obs[key] = None
        names.append(f"{bad} {key}")
    return obs, ", ".join(names)


def assert_project_error(error: BaseException, case: str, names: list[str]) -> None:
    assert isinstance(error, (ValueError, KeyError, TypeError)), f"{case}: {type(error).__name__}: {error}"
    origin = traceback.extract_tb(error.__traceback__)[-1].filename
    assert origin.startswith(PROJECT), f"{case}: raised from {origin}: {type(error).__name__}: {error}"
    message = str(error)
    assert any(name in message for name in names), f"{case}: the error does not name the input: {message}"


def names_in(case: str) -> list[str]:
    """The feature keys / cameras an error about this case may name."""
    words = [w.strip(",") for w in case.split() if w.startswith("observation.") or w in ("action", "action_is_pad")]
    cameras = [w.split(".")[-1].removesuffix("_depth") for w in words]
    return words + [f"'{c}'" for c in cameras] + [f"{c}:" for c in cameras] + [f"{c} camera" for c in cameras] + ["observation.point_cloud", "trajfm"]


def test_fuzzed_observations_through_the_preprocessor_and_policy():
    config, pre, policy = make_setup()
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    outcomes = {"worked": 0, "rejected": 0}
    clean = good_observation(rng)
    policy.reset()
    action = policy.select_action(pre(dict(clean)))
    assert action.shape == (1, 3) and torch.isfinite(action).all()
    for i in range(CASES):
        obs, desc = mutate_observation(good_observation(rng), rng)
        case = f"case {i} ({desc})"
        before = {k: (v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v)) for k, v in obs.items()}
        policy.reset()
        try:
            action = policy.select_action(pre(obs))
        except Exception as error:  # noqa: BLE001
            assert_project_error(error, case, names_in(desc))
            outcomes["rejected"] += 1
        else:
            assert action.shape == (1, 3) and torch.isfinite(action).all(), case
            outcomes["worked"] += 1
        for k, v in before.items():  # the caller's observation is never modified
            if isinstance(v, torch.Tensor):
                assert torch.equal(obs[k], v) or (torch.isnan(v).any() and torch.equal(obs[k].isnan(), v.isnan())), case
    assert outcomes["worked"] > 10 and outcomes["rejected"] > 50, outcomes


def mutate_batch(batch: dict, rng: np.random.Generator) -> tuple[dict, str]:
    batch = dict(batch)
    keys = sorted(batch)
    key = keys[rng.integers(len(keys))]
    kind = rng.choice(["drop", "extra", "value"])
    if kind == "drop":
        del batch[key]
        return batch, f"drop {key}"
    if kind == "extra":
        batch["observation.extra"] = torch.randn(3, 2)
        return batch, "extra key"
    bad = sorted(BAD_VALUES)[rng.integers(len(BAD_VALUES))]
    try:
        batch[key] = BAD_VALUES[bad](batch[key], rng)
    except (IndexError, RuntimeError, TypeError, ValueError):
        batch[key] = None
    return batch, f"{bad} {key}"


def test_fuzzed_training_batches_through_forward():
    config = tiny_config()
    policy = TrajFMPolicy(config)
    rng = np.random.default_rng(1)
    outcomes = {"worked": 0, "rejected": 0}
    for i in range(CASES):
        batch, desc = mutate_batch(random_batch(config, batch=3, seed=i), rng)
        case = f"case {i} ({desc})"
        try:
            loss, _ = policy.forward(batch)
        except Exception as error:  # noqa: BLE001
            assert_project_error(error, case, names_in(desc))
            outcomes["rejected"] += 1
        else:
            assert torch.isfinite(loss), case
            outcomes["worked"] += 1
    assert outcomes["worked"] > 10 and outcomes["rejected"] > 50, outcomes


@pytest.mark.parametrize(
    "camera_recipe, match",
    [
        ({}, "camera 'front'.*calibration"),
        ({"calibration": None, "spec": {}}, "camera 'front'.*calibration"),
        ({"calibration": {"extrinsics": np.eye(4).tolist()}}, "camera 'front'.*intrinsics"),
        ({"calibration": {"intrinsics": [[1, 0], [0, 1]], "extrinsics": np.eye(4).tolist()}}, "camera 'front'.*intrinsics"),
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": np.eye(3).tolist()}}, "camera 'front'.*4x4"),
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": (2 * np.eye(4)).tolist()}}, "camera 'front'.*rigid"),
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": [["a"] * 4] * 4}}, "camera 'front'.*4x4"),
        ({"calibration": {"intrinsics": (0 * np.eye(3)).tolist(), "extrinsics": np.eye(4).tolist()}}, "camera 'front'.*focal"),
        ({"calibration": {"intrinsics": np.eye(3).tolist()}}, "camera 'front'.*extrinsics"),  # static, no pose
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": np.eye(4).tolist()}, "spec": {"num_points": 0}}, "camera 'front'.*num_points"),
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": np.eye(4).tolist()}, "spec": {"crop_min": [0, 0, 0]}}, "camera 'front'.*crop"),
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": np.eye(4).tolist()}, "depth_unit": "cm"}, "camera 'front'.*depth_unit"),
        ({"calibration": {"intrinsics": np.eye(3).tolist(), "extrinsics": np.eye(4).tolist()}, "colour": 1}, "camera 'front'.*colour"),
    ],
)
def test_bad_calibration_or_recipe_is_an_error_naming_the_camera(camera_recipe, match):
    with pytest.raises(ValueError, match=match) as info:
        RGBDToPointCloudStep(cameras={"front": camera_recipe})
    assert_project_error(info.value, str(camera_recipe), ["'front'"])


def test_a_bad_per_frame_pose_is_an_error_naming_the_camera():
    _, pre, _ = make_setup()
    rng = np.random.default_rng(3)
    for pose in (np.eye(3), 2 * np.eye(4), np.full((4, 4), np.nan), np.stack([np.eye(4)] * 2)):
        obs = good_observation(rng)
        obs["observation.camera_pose.wrist"] = torch.as_tensor(pose, dtype=torch.float32)[None] if pose.ndim == 2 else torch.as_tensor(pose)
        with pytest.raises(ValueError) as info:
            pre(obs)
        assert_project_error(info.value, str(pose.shape), ["wrist"])


def test_empty_frames_hold_the_last_cloud_and_an_episode_cannot_start_empty():
    _, pre, _ = make_setup()
    zero_depth = good_observation(np.random.default_rng(4))
    zero_depth["observation.images.front_depth"] = torch.zeros(1, 1, H, W)
    out_of_crop = good_observation(np.random.default_rng(4))
    out_of_crop["observation.images.front_depth"] = torch.full((1, 1, H, W), 4000.0)  # valid depth, outside the crop
    # first frame of an episode: nothing to hold, an error naming the camera
    with pytest.raises(ValueError, match="front: no valid depth pixels") as info:
        pre(zero_depth)
    assert_project_error(info.value, "zero depth", ["front"])
    with pytest.raises(ValueError, match="front: the crop box .* leaves no points"):
        pre(out_of_crop)
    # mid-episode: the pre-processor holds the camera's last cloud (a logged, handled case)
    good = pre(good_observation(np.random.default_rng(5)))
    for empty in (zero_depth, out_of_crop):
        held = pre(empty)
        for key in (k for k in good if k.startswith("observation.point_cloud.front")):
            assert torch.equal(held[key], good[key]), key
    pre.reset()  # LeRobot's rollout resets the pipeline at each episode start
    with pytest.raises(ValueError, match="no earlier cloud"):
        pre(out_of_crop)


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in Path(root).rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_dataset_without_a_recipe_and_failing_commands_leave_it_untouched(toy_dataset_root, tmp_path):
    """The toy dataset's clouds carry no recipe in info.json: training works without an RGB-D
    step (clouds pass through), a policy on RGB-D frames alone is refused by name, a recipe
    that is not a dict is refused by camera, and a failing lerobot-train changes nothing on disk."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_trajfm import TrajFMConfig

    digest = tree_digest(toy_dataset_root)
    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root)
    cfg = TrajFMConfig(device="cpu", down_dims=(32, 64))
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert cfg.point_cloud_recipes == {}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    assert not any(isinstance(step, RGBDToPointCloudStep) for step in pre.steps)
    frame = ds[3]
    obs = {k: v for k, v in frame.items() if k == "observation.state"}
    obs["observation.images.front_depth"] = torch.ones(1, H, W)
    with pytest.raises(KeyError, match="observation.point_cloud.front"):
        policy.select_action(pre(obs))

    features = copy.deepcopy(ds.meta.features)
    features["observation.point_cloud.front"]["info"] = {"point_cloud": "not a recipe"}
    with pytest.raises(ValueError, match="observation.point_cloud.front"):
        cfg.set_dataset_feature_metadata(features)

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=trajfm", "--policy.down_dims=[32,64]",
         "--policy.device=cpu", "--policy.share_point_encoders=true", "--dataset.repo_id=local/toy_pointcloud",
         f"--dataset.root={toy_dataset_root}", f"--output_dir={tmp_path / 'out'}", "--steps=2", "--num_workers=0"],
        capture_output=True, text=True, env=env, timeout=900, cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode != 0 and "share_point_encoders" in result.stderr
    assert tree_digest(toy_dataset_root) == digest
    assert not (tmp_path / "out" / "checkpoints").exists()
