"""MetaWorld RGB-D env, expert recorder, cloud builder and lerobot-eval, end to end.

Small on purpose (64x64 images, short episodes): the point is behaviour, not accuracy.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

import lerobot_trajfm  # noqa: E402,F401  (registers policy, env and processor steps)
from lerobot_trajfm.datasets.build_point_clouds import BuildPointCloudsConfig, build_point_clouds  # noqa: E402
from lerobot_trajfm.datasets.io import load_local_dataset  # noqa: E402
from lerobot_trajfm.datasets.record_metaworld import RecordMetaworldConfig, record  # noqa: E402
from lerobot_trajfm.envs.metaworld_rgbd import WORKSPACE_CROP_MAX, WORKSPACE_CROP_MIN, MetaworldRGBDEnv  # noqa: E402
from lerobot_trajfm.geometry.pointcloud import CameraCalibration, PointCloudError, PointCloudSpec, rgbd_to_point_cloud  # noqa: E402

BIN = Path(sys.executable).parent
IMAGE = 64
CROP = dict(crop_min=list(WORKSPACE_CROP_MIN), crop_max=list(WORKSPACE_CROP_MAX))


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in Path(root).rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("mw") / "demos"
    record(RecordMetaworldConfig(task="drawer-open-v3", num_episodes=2, root=root, seed=0, image_size=IMAGE))
    return root


@pytest.fixture(scope="module")
def clouds(demos, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mw_pc") / "clouds"
    build_point_clouds(BuildPointCloudsConfig(root=demos, output_root=out, num_points=128, num_workers=1, **CROP))
    return out


# ----------------------------------------------------------------------------------------------
# Environment
# ----------------------------------------------------------------------------------------------
def test_env_observation_layout_and_world_frame():
    env = MetaworldRGBDEnv("drawer-open-v3", image_size=IMAGE)
    try:
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
        for cam in ("corner2", "gripperPOV"):
            assert obs["pixels"][cam].shape == (IMAGE, IMAGE, 3) and obs["pixels"][cam].dtype == np.uint8
            depth_mm = obs[f"images.{cam}_depth"]
            assert depth_mm.shape == (1, IMAGE, IMAGE) and depth_mm.dtype == np.float32
            # the table is the bulk of both views and lies at z = 0 in the world frame
            cloud = rgbd_to_point_cloud(
                depth_mm[0] / 1000.0,
                CameraCalibration(obs[f"camera_intrinsics.{cam}"]),
                PointCloudSpec(num_points=512, use_rgb=False, depth_max=3.0),
                pose=obs[f"camera_pose.{cam}"],
                name=cam,
            )
            assert abs(float(np.median(cloud[:, 2]))) < 0.01, cam
        assert env.camera_moves("gripperPOV") and not env.camera_moves("corner2")
    finally:
        env.close()


def test_full_episodes_flag_runs_past_the_first_success():
    """DP3's protocol: no stop at success, success stays set, reward summed over the whole episode."""
    from metaworld.policies import ENV_POLICY_MAP

    results = {}
    for full in (False, True):
        env = MetaworldRGBDEnv("drawer-open-v3", image_size=16, cameras=("corner2",), max_episode_steps=140, full_episodes=full)
        expert = ENV_POLICY_MAP["drawer-open-v3"]()
        try:
            env.reset(seed=0)
            steps, total, first_success, ended = 0, 0.0, None, False
            while steps < 140 and not ended:
                _, reward, terminated, truncated, info = env.step(expert.get_action(env.last_raw_obs))
                steps, total = steps + 1, total + float(reward)
                if info["is_success"] and first_success is None:
                    first_success = steps
                ended = terminated or truncated
                if full and first_success is not None:
                    assert info["is_success"]  # sticky once any step succeeded
            results[full] = (steps, total, first_success)
        finally:
            env.close()
    (steps_l, reward_l, first_l), (steps_f, reward_f, first_f) = results[False], results[True]
    assert first_l is not None and steps_l == first_l  # LeRobot's: ends at the first success
    assert first_f == first_l and steps_f == 140 and reward_f > reward_l


def test_env_seeds_give_the_same_initial_state():
    env = MetaworldRGBDEnv("drawer-open-v3", image_size=IMAGE)
    try:
        a, _ = env.reset(seed=5)
        raw_a = env.last_raw_obs.copy()
        env.reset(seed=6)
        raw_other = env.last_raw_obs.copy()
        b, _ = env.reset(seed=5)
        assert np.array_equal(raw_a, env.last_raw_obs)
        assert np.array_equal(a["images.corner2_depth"], b["images.corner2_depth"])
        assert not np.allclose(raw_a[4:7], raw_other[4:7])  # the drawer moved
    finally:
        env.close()


def test_unknown_task_is_rejected_when_the_config_is_parsed():
    from lerobot_trajfm.envs import MetaworldRGBDEnvConfig

    with pytest.raises(ValueError, match="drawer-open-v9"):
        MetaworldRGBDEnvConfig(task="drawer-open-v9")
    assert MetaworldRGBDEnvConfig(task="easy").task == "easy"  # LeRobot's task groups work


# ----------------------------------------------------------------------------------------------
# Recorder
# ----------------------------------------------------------------------------------------------
def test_recorded_dataset_holds_rgbd_calibration_and_successful_demos(demos):
    ds = load_local_dataset(demos)
    assert ds.num_episodes == 2
    info = ds.meta.features
    corner = info["observation.images.corner2_depth"]["info"]["calibration"]
    wrist = info["observation.images.gripperPOV_depth"]["info"]["calibration"]
    assert np.asarray(corner["extrinsics"]).shape == (4, 4) and corner["pose_feature"] is None
    assert wrist["extrinsics"] is None and wrist["pose_feature"] == "observation.camera_pose.gripperPOV"
    frame = ds[10]
    assert frame["observation.images.corner2_depth"].shape == (1, IMAGE, IMAGE)
    assert frame["observation.camera_pose.gripperPOV"].shape == (4, 4)
    summary = json.loads((demos / "meta" / "trajfm_recording.json").read_text())
    kept = summary["tasks"]["drawer-open-v3"]["kept"]
    assert [k["seed"] for k in kept] == [0, 1]


def test_recorder_is_deterministic_and_refuses_to_overwrite(demos, tmp_path):
    again = tmp_path / "again"
    record(RecordMetaworldConfig(task="drawer-open-v3", num_episodes=1, root=again, seed=0, image_size=IMAGE))
    a, b = load_local_dataset(demos), load_local_dataset(again)
    n = b.num_frames
    for key in ("observation.state", "action", "observation.images.corner2_depth", "observation.camera_pose.gripperPOV"):
        assert torch.equal(torch.stack([a[i][key] for i in range(0, n, 7)]), torch.stack([b[i][key] for i in range(0, n, 7)])), key
    digest = tree_digest(again)
    with pytest.raises(FileExistsError, match="already exists"):
        record(RecordMetaworldConfig(task="drawer-open-v3", num_episodes=1, root=again, seed=0, image_size=IMAGE))
    assert tree_digest(again) == digest


def test_failed_recording_leaves_nothing_that_looks_complete(tmp_path):
    root = tmp_path / "fails"
    with pytest.raises(RuntimeError, match="only 0 of 1 expert episodes succeeded"):
        record(
            RecordMetaworldConfig(
                task="drawer-open-v3", num_episodes=1, root=root, image_size=IMAGE, max_episode_steps=3, max_attempts=2
            )
        )
    assert not root.exists() and list(tmp_path.iterdir()) == []


def test_recorder_rejects_unknown_task(tmp_path):
    with pytest.raises(ValueError, match="Unknown MetaWorld task"):
        record(RecordMetaworldConfig(task="open-the-fridge", root=tmp_path / "x"))


# ----------------------------------------------------------------------------------------------
# Point clouds: builder, processor, identical on both paths
# ----------------------------------------------------------------------------------------------
def test_builder_writes_clouds_with_their_recipe_and_leaves_the_source_alone(demos, clouds, tmp_path):
    ds = load_local_dataset(clouds)
    features = ds.meta.features
    for cam in ("corner2", "gripperPOV"):
        ft = features[f"observation.point_cloud.{cam}"]
        assert tuple(ft["shape"]) == (128, 6)
        assert ft["info"]["point_cloud"]["spec"]["crop_min"] == list(WORKSPACE_CROP_MIN)
    assert not any(ft["dtype"] in ("image", "video") for ft in features.values())  # no decoding at training
    assert ds.num_frames == load_local_dataset(demos).num_frames
    cloud = ds[20]["observation.point_cloud.corner2"].numpy()
    assert np.all(cloud[:, :3] >= np.array(WORKSPACE_CROP_MIN) - 1e-6) and np.all(cloud[:, 3:] <= 1.0)
    # a dataset that already holds clouds is left alone; an existing output is not replaced
    digest = tree_digest(clouds)
    assert build_point_clouds(BuildPointCloudsConfig(root=clouds)) == clouds
    with pytest.raises(FileExistsError):
        build_point_clouds(BuildPointCloudsConfig(root=demos, output_root=clouds))
    assert tree_digest(clouds) == digest
    with pytest.raises(ValueError, match="source dataset"):
        build_point_clouds(BuildPointCloudsConfig(root=demos, output_root=demos, overwrite=True))


def test_builder_worker_processes_give_the_same_dataset(demos, clouds, tmp_path, caplog):
    """Two worker processes, each building whole episodes, give the one-process build's dataset:
    every file the same, parquet tables by content (the HF writer stamps a random id into each)."""
    import pyarrow.parquet as pq

    out = tmp_path / "clouds_two_workers"
    with caplog.at_level("INFO", logger="lerobot_trajfm"):
        build_point_clouds(BuildPointCloudsConfig(root=demos, output_root=out, num_points=128, num_workers=2, **CROP))
    assert "in 2 worker processes" in caplog.text

    def content(root: Path) -> dict:
        files = {}
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            rel = path.relative_to(root)
            files[rel] = pq.read_table(path).replace_schema_metadata(None) if path.suffix == ".parquet" else path.read_bytes()
        return files

    a, b = content(clouds), content(out)
    assert a.keys() == b.keys() and len(a) >= 4
    for rel in a:
        assert a[rel].equals(b[rel]) if rel.suffix == ".parquet" else a[rel] == b[rel], rel
    assert load_local_dataset(out).num_episodes == 2


def test_column_cache_gives_lerobots_items_on_rgbd_and_cloud_datasets(demos, clouds, monkeypatch):
    """RGB video, exact-depth image columns and per-frame poses: videos and images stay on
    LeRobot's path, the numeric columns come from the cache; every item is unchanged."""
    from test_column_cache import _items, assert_identical

    from lerobot_trajfm.datasets import column_cache

    monkeypatch.setenv(column_cache.ENV_MODE, "all")
    for root in (demos, clouds):
        fast = _items(root)
        column_cache.uninstall()
        try:
            reference = _items(root)
        finally:
            column_cache.install()
        assert_identical(reference, fast)


def test_builder_errors_name_the_camera(demos, tmp_path):
    with pytest.raises(PointCloudError, match="corner2: the crop box"):
        build_point_clouds(
            BuildPointCloudsConfig(root=demos, output_root=tmp_path / "o", cameras=["corner2"], crop_min=[5, 5, 5], crop_max=[6, 6, 6])
        )
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="camera 'topview'.*no depth feature"):
        build_point_clouds(BuildPointCloudsConfig(root=demos, output_root=tmp_path / "o", cameras=["topview"]))


def test_missing_calibration_is_a_clear_error(demos):
    from lerobot_trajfm.processors.rgbd_to_point_cloud import camera_config_from_features

    features = json.loads((demos / "meta" / "info.json").read_text())["features"]
    del features["observation.images.corner2_depth"]["info"]["calibration"]
    with pytest.raises(ValueError, match="camera 'corner2'.*no calibration"):
        camera_config_from_features(features, "corner2", PointCloudSpec())


def test_policy_preprocessor_builds_the_training_clouds_from_live_env_frames(demos, clouds):
    """Deployment path (env RGB-D -> saved pre-processor) == training path (dataset clouds)."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_trajfm import TrajFMConfig

    ds = load_local_dataset(clouds)
    cfg = TrajFMConfig(device="cpu", down_dims=(32, 64))
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert set(cfg.point_cloud_recipes) == {"corner2", "gripperPOV"}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    rgbd_step = next(s for s in pre.steps if type(s).__name__ == "RGBDToPointCloudStep")

    env = MetaworldRGBDEnv("drawer-open-v3", image_size=IMAGE)
    try:
        obs, _ = env.reset(seed=0)  # the first demo's initial state
        batch = preprocess_observation(_batch_of_one(obs))
    finally:
        env.close()
    live = rgbd_step.observation(batch)
    for cam in ("corner2", "gripperPOV"):
        built = live[f"observation.point_cloud.{cam}"][0].numpy()
        stored = ds[0][f"observation.point_cloud.{cam}"].numpy()
        # same points (depth is stored exactly); colours differ by the RGB video compression only
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(stored[:, :3]).query(built[:, :3])
        assert np.median(dist) < 1e-4 and dist.max() < 5e-3, cam
        assert np.abs(np.sort(built[:, 3:], 0) - np.sort(stored[:, 3:], 0)).mean() < 0.05, cam
    # and the full pipeline gives the policy what it was trained on
    out = pre(batch)
    torch.manual_seed(0)
    action = policy.select_action(out)
    assert action.shape == (1, 4)


def _batch_of_one(obs: dict) -> dict:
    out = {}
    for key, value in obs.items():
        if isinstance(value, dict):
            out[key] = {k: v[None] for k, v in value.items()}
        else:
            out[key] = np.asarray(value)[None]
    return out


# ----------------------------------------------------------------------------------------------
# lerobot-train on the clouds, lerobot-eval on metaworld_rgbd
# ----------------------------------------------------------------------------------------------
def test_train_then_lerobot_eval_on_metaworld_rgbd(clouds, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
    train = subprocess.run(
        [
            str(BIN / "lerobot-train"), "--policy.type=trajfm", "--policy.down_dims=[32,64]",
            "--policy.push_to_hub=false", "--policy.device=cpu", "--dataset.repo_id=local/clouds",
            f"--dataset.root={clouds}", f"--output_dir={tmp_path / 'train'}", "--steps=2", "--batch_size=4",
            "--save_freq=2", "--num_workers=0", "--seed=1",
        ],
        capture_output=True, text=True, env=env, timeout=900,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-4000:]
    ckpt = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "eval"
    evaluation = subprocess.run(
        [
            str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.num_inference_steps=2",
            "--env.type=metaworld_rgbd", "--env.task=drawer-open-v3", f"--env.image_size={IMAGE}",
            "--env.episode_length=25", "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=1000",
            f"--output_dir={out}", "--policy.device=cpu",
        ],
        capture_output=True, text=True, env=env, timeout=900,
    )  # fmt: skip
    assert evaluation.returncode == 0, evaluation.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert {"pc_success", "avg_sum_reward"} <= set(overall) and overall["n_episodes"] == 2
    assert list(out.rglob("*.mp4")), "no evaluation video written"


def test_video_from_observation_films_the_observation_and_changes_nothing_else():
    """``video_from_observation``: render() hands lerobot-eval the observation's first-camera frame
    (no extra render) instead of a ``visualization_size`` one, and the episode is the same with
    either: rendering a video frame leaves the simulation as it was."""
    from metaworld.policies import ENV_POLICY_MAP

    envs = {flag: MetaworldRGBDEnv("drawer-open-v3", image_size=IMAGE, visualization_size=48, video_from_observation=flag)
            for flag in (False, True)}  # fmt: skip
    expert = ENV_POLICY_MAP["drawer-open-v3"]()
    try:
        obs = {flag: env.reset(seed=3)[0] for flag, env in envs.items()}
        start = envs[False].last_raw_obs[:3].copy()  # the hand's position
        for step in range(12):
            for flag, env in envs.items():
                frame = env.render()
                if flag:
                    assert frame is obs[flag]["pixels"]["corner2"]  # the observation's own array
                else:
                    assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
            for key in ("agent_pos", "images.corner2_depth", "images.gripperPOV_depth"):
                assert np.array_equal(obs[False][key], obs[True][key]), (step, key)
            for cam in ("corner2", "gripperPOV"):
                assert np.array_equal(obs[False]["pixels"][cam], obs[True]["pixels"][cam]), (step, cam)
            action = expert.get_action(envs[False].last_raw_obs)
            obs = {flag: env.step(action)[0] for flag, env in envs.items()}
        assert envs[True]._vis_renderer is None  # no video renderer was ever made
        assert np.linalg.norm(envs[False].last_raw_obs[:3] - start) > 1e-3  # the hand moved: frames differ
    finally:
        for env in envs.values():
            env.close()
