"""The franka_fr3 and spot robots, their replay backend and the synthetic dataset generator.

Fast tests run in-process on tiny generated datasets (2 episodes x 20 frames, 48x64 RGB-D).
The end-to-end tests at the bottom run LeRobot's real console scripts (lerobot-train,
lerobot-rollout, lerobot-replay) as subprocesses.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import lerobot_trajfm  # noqa: F401  (registers the robots and the policy)
from lerobot_trajfm.geometry.pointcloud import backproject, transform_points
from lerobot_trajfm.robots import ActionError, ActionLimitError, FrankaFR3, Spot
from lerobot_trajfm.robots.dataset_format import dataset_features
from lerobot_trajfm.robots.embodiments import EMBODIMENTS, FRANKA_FR3, SPOT
from lerobot_trajfm.robots.make_dataset import MakeRobotDatasetConfig, make_dataset
from lerobot_trajfm.robots.synthetic import COLOURS, generate_episode, pose_scene
from lerobot_trajfm.sim.tabletop import TabletopScene
from lerobot_trajfm.geometry.poses import apply_delta, pose_from_xyz_quat

BIN = Path(sys.executable).parent
H, W, FRAMES = 48, 64, 24
ROBOTS = ("franka_fr3", "spot")


def tree_digest(root: Path) -> str:
    """sha256 over every file's relative path and bytes (detects any write into a dataset)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in Path(root).rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def generate(root: Path, robot: str, **overrides) -> Path:
    kwargs = {"robot": robot, "root": root, "num_episodes": 2, "frames_per_episode": FRAMES, "seed": 3,
              "image_height": H, "image_width": W, "video": False}  # fmt: skip
    kwargs.update(overrides)
    return make_dataset(MakeRobotDatasetConfig(**kwargs))


@pytest.fixture(scope="session")
def datasets(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("robot_data")
    return {robot: generate(base / robot, robot) for robot in ROBOTS}


def make_robot(robot: str, root: Path, tmp_path: Path, **overrides):
    from lerobot.robots import RobotConfig, make_robot_from_config

    config_class = RobotConfig.get_choice_class(robot)
    config = config_class(dataset_root=root, calibration_dir=tmp_path / "calibration", **overrides)
    return make_robot_from_config(config)


def recorded_action(robot, frame: int) -> dict[str, float]:
    return dict(zip(robot.embodiment.action_names, robot.backend.recorded_actions[frame].tolist(), strict=True))


# ----------------------------------------------------------------------------------------------
# Registration, features
# ----------------------------------------------------------------------------------------------
def test_robot_types_are_registered_and_found_by_lerobots_factory(datasets, tmp_path):
    from lerobot.robots import RobotConfig

    assert {"franka_fr3", "spot"} <= set(RobotConfig.get_known_choices())
    fr3 = make_robot("franka_fr3", datasets["franka_fr3"], tmp_path)
    spot = make_robot("spot", datasets["spot"], tmp_path)
    assert isinstance(fr3, FrankaFR3) and isinstance(spot, Spot)
    for robot in (fr3, spot):
        features = robot.observation_features
        state = [k for k, v in features.items() if v is float]
        assert len(state) == 21 and all(k.endswith((".pos", ".vel")) for k in state)  # what lerobot-rollout routes
        assert features["agentview"] == (H, W, 3) and features["agentview_depth"] == (H, W, 1)
        assert features["eye_in_hand"] == (H, W, 3) and features["eye_in_hand_depth"] == (H, W, 1)
        assert list(robot.action_features) == [
            "ee_dx.vel", "ee_dy.vel", "ee_dz.vel", "ee_drx.vel", "ee_dry.vel", "ee_drz.vel", "gripper.pos",
        ]  # fmt: skip
        assert robot.embodiment.fps == 20
    assert state[:7] == [f"arm_{j}.pos" for j in ("sh0", "sh1", "el0", "el1", "wr0", "wr1", "f1x")]
    assert [k for k in fr3.observation_features if k.startswith("ee_")] == list(FRANKA_FR3.pose_state_names)


def test_robot_features_become_the_dataset_features_trajfm_trains_on(datasets, tmp_path):
    """LeRobot's own conversion of the robot's features gives the generator's names and shapes."""
    from lerobot.datasets import aggregate_pipeline_dataset_features, create_initial_features
    from lerobot.processor import make_default_processors
    from lerobot.utils.feature_utils import combine_feature_dicts

    robot = make_robot("spot", datasets["spot"], tmp_path)
    teleop, _, observation = make_default_processors()
    recorded = combine_feature_dicts(
        aggregate_pipeline_dataset_features(teleop, create_initial_features(action=robot.action_features)),
        aggregate_pipeline_dataset_features(observation, create_initial_features(observation=robot.observation_features)),
    )
    generated = dataset_features(SPOT, H, W, video=True, eye_in_hand_frame="end_effector")
    for key in ("observation.state", "action"):
        assert recorded[key]["names"] == generated[key]["names"] and tuple(recorded[key]["shape"]) == generated[key]["shape"]
    for key in ("observation.images.agentview", "observation.images.eye_in_hand_depth"):
        assert tuple(recorded[key]["shape"]) == generated[key]["shape"]
    assert recorded["observation.images.eye_in_hand_depth"]["info"]["is_depth_map"] is True


# ----------------------------------------------------------------------------------------------
# Synthetic datasets
# ----------------------------------------------------------------------------------------------
def test_generator_is_deterministic_and_never_overwrites(tmp_path):
    a = generate(tmp_path / "a", "franka_fr3", num_episodes=1)
    b = generate(tmp_path / "b", "franka_fr3", num_episodes=1)
    c = generate(tmp_path / "c", "franka_fr3", num_episodes=1, seed=4)
    skip = {Path("meta/trajfm_synthetic.json")}  # records its own --root

    def content(root):
        """Every file's bytes; parquet files by their table (the HF writer stamps a random fingerprint)."""
        import pyarrow.parquet as pq

        out = {}
        for path in sorted(p for p in root.rglob("*") if p.is_file() and p.relative_to(root) not in skip):
            if path.suffix == ".parquet":
                out[path.relative_to(root)] = pq.read_table(path).replace_schema_metadata(None).to_pydict()
            else:
                out[path.relative_to(root)] = path.read_bytes()
        return out

    assert content(a) == content(b)
    assert content(a) != content(c)
    before = tree_digest(a)
    with pytest.raises(FileExistsError, match="--overwrite=true"):
        generate(a, "franka_fr3", num_episodes=1, seed=9)
    assert tree_digest(a) == before
    generate(a, "franka_fr3", num_episodes=1, seed=4, overwrite=True)
    assert content(a) == content(c)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no partial directories left


def test_generator_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="--robot must be one of"):
        MakeRobotDatasetConfig(robot="ur5", root=tmp_path / "x")
    with pytest.raises(ValueError, match="--frames_per_episode"):
        MakeRobotDatasetConfig(robot="spot", root=tmp_path / "x", frames_per_episode=12)
    with pytest.raises(ValueError, match="--eye_in_hand_frame"):
        MakeRobotDatasetConfig(robot="spot", root=tmp_path / "x", eye_in_hand_frame="camera")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("robot", ROBOTS)
def test_synthetic_episode_is_kinematically_consistent(robot):
    emb = EMBODIMENTS[robot]
    ep = generate_episode(emb, np.random.default_rng(0), 24, H, W)
    fk = TabletopScene(emb, [], render=False)  # a fresh MuJoCo model of the arm: independent FK
    for t in range(24):
        tool = fk.tool_pose_of(ep.q[t])
        assert np.allclose(tool, ep.tool_poses[t], atol=1e-9)
        assert np.all(ep.q[t] >= emb.chain.lower - 1e-6) and np.all(ep.q[t] <= emb.chain.upper + 1e-6)
        assert np.allclose(pose_from_xyz_quat(ep.states[t, 14:21]), tool, atol=1e-5)  # EE pose in the state
        assert np.allclose(ep.camera_poses["eye_in_hand"][t], tool @ emb.camera("eye_in_hand").mount)
        if t:  # joint velocities are finite differences of the positions
            assert np.allclose(ep.states[t, 7 : 7 + emb.chain.dof], (ep.q[t] - ep.q[t - 1]) * 20, atol=1e-3)
        if t < 23:  # the delta action takes the tool from frame t to frame t + 1
            assert np.allclose(apply_delta(ep.tool_poses[t], ep.actions[t, :6]), ep.tool_poses[t + 1], atol=1e-5)
    assert set(np.unique(ep.actions[:, 6])) == {0.0, 1.0}  # the gripper closes during the episode
    assert ep.max_ik_error < 2e-3
    lifted = ep.object_poses[-1, 0, 2, 3] - ep.object_poses[0, 0, 2, 3]
    assert lifted > 0.05  # the grasped object is lifted with the hand


@pytest.mark.parametrize("robot,frame", [("franka_fr3", "end_effector"), ("spot", "base")])
def test_stored_depth_and_calibration_back_project_onto_the_scene(robot, frame, tmp_path):
    """Depth from the dataset, back-projected with the calibration in meta/info.json, lands on
    the surfaces of the scene that was rendered: MuJoCo's analytic ray casts (``mj_ray``, not
    the rasteriser) from the calibrated camera through sampled pixels give the same depth, and
    table pixels lie on the table plane (both cameras, every third frame)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_trajfm.robots.dataset_format import camera_pose

    emb = EMBODIMENTS[robot]
    root = generate(tmp_path / "d", robot, num_episodes=1, eye_in_hand_frame=frame)
    episode = generate_episode(emb, np.random.default_rng(np.random.SeedSequence([3, 0])), FRAMES, H, W)
    ds = LeRobotDataset("local/d", root=root, depth_output_unit="m")
    features = ds.meta.features
    calib = features["observation.images.eye_in_hand_depth"]["info"]["calibration"]
    assert calib["frame"] == frame and (calib["pose_feature"] is not None) == (frame == "base")
    scene = TabletopScene(emb, [{**o, "rgb": COLOURS[o["colour"]], "pose": episode.object_poses[0, i]}
                                for i, o in enumerate(episode.objects)], height=H, width=W, render=False)  # fmt: skip
    rng = np.random.default_rng(0)
    errors, worst_table = [], 0.0
    for t in range(0, FRAMES, 3):
        pose_scene(scene, episode.q[t], episode.opening[t], episode.object_poses[t])
        item = ds[t]
        for cam in emb.cameras:
            info = features[f"observation.images.{cam.name}_depth"]["info"]["calibration"]
            depth = item[f"observation.images.{cam.name}_depth"][0].numpy()
            assert np.array_equal(depth, episode.depth[cam.name][t])  # exact float32 metres
            poses = {k: v.numpy() for k, v in item.items() if k.startswith("observation.camera_pose.")}
            pose = camera_pose(info, item["observation.state"].numpy(), emb.state_names, poses)
            assert np.allclose(pose, episode.camera_poses[cam.name][t], atol=1e-5)
            assert np.allclose(scene.camera_pose(cam.name), pose, atol=1e-5)  # the rendered camera is the calibrated one
            mask = depth > 0
            assert mask.mean() > 0.8
            K = np.asarray(info["intrinsics"])
            v, u = np.nonzero(mask)
            pick = rng.choice(len(u), size=min(200, len(u)), replace=False)
            cast, hit = scene.ray_depth(cam.name, K, np.stack([u[pick], v[pick]], axis=1).astype(np.float64))
            error = np.abs(cast - depth[v[pick], u[pick]])
            errors.append(error)
            sub = np.zeros_like(mask)
            sub[v[pick], u[pick]] = True
            points = transform_points(backproject(depth, K, sub), pose)  # row-major order, as np.nonzero
            order = np.argsort(v[pick] * W + u[pick])
            table = (hit[order] == "table") & (error[order] < 1e-3)  # off silhouettes
            assert table.any() and (hit != "table").any()  # the table and something on it are in view
            worst_table = max(worst_table, float(np.abs(points[table, 2] - emb.table_height).max()))
    # Rendered depth agrees with analytic ray casts to a fraction of a mm (cylinders and capsules
    # are tessellated for rendering: 28 slices put a 3 cm radius off by up to 0.2 mm), except on
    # a few silhouette pixels, where the tessellated outline and the true one cover different pixels.
    errors = np.concatenate(errors)
    assert np.quantile(errors, 0.97) < 1e-3 and np.median(errors) < 2e-4, (np.quantile(errors, [0.5, 0.97, 1.0]), len(errors))
    assert worst_table < 5e-4, worst_table


# ----------------------------------------------------------------------------------------------
# The replay backend
# ----------------------------------------------------------------------------------------------
def test_replay_streams_the_episode_and_reports_deviation(datasets, tmp_path, caplog):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = datasets["franka_fr3"]
    before = tree_digest(root)
    report = tmp_path / "report.json"
    robot = make_robot("franka_fr3", root, tmp_path, episode=1, report_path=report, log_every=5)
    source = LeRobotDataset("local/src", root=root, episodes=[1], depth_output_unit="m")
    robot.connect()
    offset = np.array([0.002, 0, 0, 0, 0, 0, 0])
    with caplog.at_level(logging.INFO):
        for t in range(FRAMES):
            obs = robot.get_observation()
            assert robot.get_observation()["joint_1.pos"] == obs["joint_1.pos"]  # no action: same frame
            frame = source[t]
            assert np.allclose([obs[n] for n in FRANKA_FR3.state_names], frame["observation.state"].numpy())
            assert obs["agentview"].dtype == np.uint8 and obs["agentview"].shape == (H, W, 3)
            assert np.array_equal(obs["agentview"], np.round(frame["observation.images.agentview"].permute(1, 2, 0).numpy() * 255))
            depth = obs["eye_in_hand_depth"]
            assert depth.dtype == np.uint16 and depth.shape == (H, W, 1)  # millimetres, like LeRobot's RealSense
            metres = frame["observation.images.eye_in_hand_depth"][0].numpy()
            assert np.abs(depth[..., 0] / 1000.0 - np.where(metres > 0.0101, metres, 0)).max() <= 0.0005 + 1e-6
            action = recorded_action(robot, t)
            action["ee_dx.vel"] += 0.002 if t < FRAMES // 2 else 0.0
            sent = robot.send_action(action)
            assert sent == pytest.approx(action)
        assert robot.backend.finished
        # after the end: the last frame is held, actions are ignored, nothing raises
        held = robot.get_observation()
        robot.send_action(recorded_action(robot, FRAMES - 1))
        assert held["joint_1.pos"] == obs["joint_1.pos"]
    robot.disconnect()
    summary = robot.backend.summary()
    assert summary["steps"] == FRAMES and summary["finished"] and summary["ignored_after_end"] == 1
    assert summary["translation_max_m"] == pytest.approx(0.002, abs=1e-6)
    assert summary["translation_mean_m"] == pytest.approx(0.001, abs=1e-6)
    assert summary["per_axis_rmse"]["ee_dy.vel"] < 1e-6
    assert len(robot.backend.sent_actions) == FRAMES
    assert np.allclose(np.stack(robot.backend.sent_actions) - robot.backend.recorded_actions,
                       np.where(np.arange(FRAMES)[:, None] < FRAMES // 2, offset, 0), atol=1e-6)  # fmt: skip
    log = caplog.text
    assert "END OF RECORDING" in log and f"action deviation over {FRAMES}/{FRAMES} steps" in log
    assert re.search(r"step 6/24: action deviation \|dp\| 0\.0020 m", log)
    saved = json.loads(report.read_text())
    assert saved["summary"]["steps"] == FRAMES and len(saved["steps"]) == FRAMES
    assert saved["steps"][0]["deviation"][0] == pytest.approx(0.002, abs=1e-6)
    assert tree_digest(root) == before  # the source dataset was only read


def test_replay_pacing_follows_the_dataset_fps(datasets, tmp_path):
    import time

    robot = make_robot("spot", datasets["spot"], tmp_path, pace=True, log_every=0)
    robot.connect()
    start = time.perf_counter()
    for t in range(6):
        robot.get_observation()
        robot.send_action(recorded_action(robot, t))
    robot.get_observation()
    assert time.perf_counter() - start >= 6 / 20 - 0.01
    robot.disconnect()


def test_camera_calibrations_and_poses_are_exposed(datasets, tmp_path):
    robot = make_robot("spot", datasets["spot"], tmp_path, log_every=0)
    robot.connect()
    with pytest.raises(RuntimeError, match="no observation yet"):
        robot.camera_poses()
    obs = robot.get_observation()
    poses = robot.camera_poses()
    calib = robot.camera_calibrations
    assert np.allclose(poses["agentview"], calib["agentview"]["extrinsics"])
    tool = pose_from_xyz_quat([obs[n] for n in SPOT.pose_state_names])
    assert np.allclose(poses["eye_in_hand"], tool @ np.asarray(calib["eye_in_hand"]["hand_eye"]), atol=1e-5)
    robot.send_action(recorded_action(robot, 0))
    robot.get_observation()
    assert not np.allclose(robot.camera_poses()["eye_in_hand"], poses["eye_in_hand"])  # the hand camera moves
    robot.disconnect()


def test_action_limits_clip_and_log_or_refuse(datasets, tmp_path, caplog):
    robot = make_robot("franka_fr3", datasets["franka_fr3"], tmp_path, log_every=0,
                       action_high=[0.01, 0.05, 0.05, 0.25, 0.25, 0.25, 1.0])  # fmt: skip
    robot.connect()
    robot.get_observation()
    action = recorded_action(robot, 0) | {"ee_dx.vel": 0.03, "gripper.pos": -0.5}
    with caplog.at_level(logging.WARNING):
        sent = robot.send_action(action)
    assert sent["ee_dx.vel"] == 0.01 and sent["gripper.pos"] == 0.0
    assert "ee_dx.vel=0.0300 not in [-0.05, 0.01]" in caplog.text and "gripper.pos=-0.5000" in caplog.text
    assert robot.backend.clipped[0] == ["ee_dx.vel", "gripper.pos"]
    assert robot.backend.requested_actions[0][0] == 0.03 and robot.backend.sent_actions[0][0] == 0.01
    robot.disconnect()

    strict = make_robot("franka_fr3", datasets["franka_fr3"], tmp_path, limit_mode="refuse", log_every=0)
    strict.connect()
    with pytest.raises(ActionLimitError, match=r"ee_drz\.vel=0\.9000 not in \[-0\.25, 0\.25\]"):
        strict.send_action(recorded_action(strict, 0) | {"ee_drz.vel": 0.9})
    assert strict.backend.sent_actions == [] and strict.backend.cursor == 0  # nothing was executed
    strict.disconnect()


def test_bad_actions_are_refused_with_a_clear_error(datasets, tmp_path):
    robot = make_robot("spot", datasets["spot"], tmp_path, log_every=0)
    robot.connect()
    good = recorded_action(robot, 0)
    with pytest.raises(ActionError, match=r"missing \['gripper.pos'\], unexpected \[\]"):
        robot.send_action({k: v for k, v in good.items() if k != "gripper.pos"})
    with pytest.raises(ActionError, match=r"unexpected \['base_yaw.vel'\]"):
        robot.send_action(good | {"base_yaw.vel": 0.0})
    with pytest.raises(ActionError, match="needs 7 values .* got 6"):
        robot.send_action(np.zeros(6))
    with pytest.raises(ActionError, match=r"non-finite action \(ee_dy.vel=nan\)"):
        robot.send_action(good | {"ee_dy.vel": float("nan")})
    with pytest.raises(ActionError, match=r"non-finite action \(ee_dz.vel=inf\)"):
        robot.send_action(torch.tensor([0, 0, float("inf"), 0, 0, 0, 1.0]))
    with pytest.raises(ActionError, match="'ee_dx.vel' is not a number"):
        robot.send_action(good | {"ee_dx.vel": "fast"})
    assert robot.backend.sent_actions == []
    # a 7-vector (numpy or torch) is accepted, and LeRobot's position targets are not actions
    robot.send_action(torch.tensor(list(good.values())))
    robot.send_action({"arm_sh0.pos": 0.1, "arm_f1x.pos": 0.0})
    assert len(robot.backend.sent_actions) == 1 and robot.backend.position_targets_ignored == 1
    robot.disconnect()


def tiny_dataset(root: Path, emb, mutate=None, fps: int = 20, size: tuple[int, int] = (16, 16)) -> Path:
    """A 3-frame dataset in (a possibly mutated version of) ``emb``'s format."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = dataset_features(emb, *size, video=False, eye_in_hand_frame="end_effector")
    if mutate:
        mutate(features)
    ds = LeRobotDataset.create(repo_id="local/tiny", fps=fps, features=features, root=root, robot_type=emb.name, use_videos=False)
    for _ in range(3):
        frame = {"task": "x"}
        for key, ft in features.items():
            if ft["dtype"] == "image":
                dtype = np.float32 if ft["shape"][2] == 1 else np.uint8
                frame[key] = np.ones(ft["shape"], dtype=dtype)
            else:
                frame[key] = np.eye(4, dtype=np.float32) if ft["shape"] == (4, 4) else np.zeros(ft["shape"], np.float32)
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    return root


def _drop_camera(features):
    for key in [k for k in features if "eye_in_hand" in k]:
        del features[key]


def _state_20(features):
    features["observation.state"] = {**features["observation.state"], "shape": (20,),
                                     "names": features["observation.state"]["names"][:20]}  # fmt: skip


def _no_calibration(features):
    del features["observation.images.agentview_depth"]["info"]["calibration"]


@pytest.mark.parametrize(
    "mutate,fps,message",
    [
        (_drop_camera, 20, r"missing camera 'eye_in_hand': no colour feature 'observation.images.eye_in_hand'"),
        (_state_20, 20, r"'observation.state' has shape \(20,\), the robot's 21-d proprioception needs \(21,\)"),
        (_no_calibration, 20, r"camera 'agentview': 'observation.images.agentview_depth' has no calibration"),
        (None, 30, r"fps is 30, spot runs at 20 Hz"),
    ],
    ids=["missing-camera", "state-20d", "no-calibration", "fps-30"],
)
def test_datasets_that_do_not_match_the_robot_are_refused(tmp_path, mutate, fps, message):
    root = tiny_dataset(tmp_path / "bad", SPOT, mutate, fps)
    before = tree_digest(root)
    with pytest.raises(ValueError, match=message) as error:
        make_robot("spot", root, tmp_path)
    assert "is not a spot dataset" in str(error.value)
    assert tree_digest(root) == before


def test_replay_setting_errors(datasets, tmp_path):
    root = datasets["franka_fr3"]
    with pytest.raises(ValueError, match=r"--robot.episode=2 is out of range: .* has 2 episodes \(0..1\)"):
        make_robot("franka_fr3", root, tmp_path, episode=2)
    with pytest.raises(ValueError, match="is not a spot dataset"):
        make_robot("spot", root, tmp_path)  # an FR3 dataset: other state names
    with pytest.raises(ValueError, match="no meta/info.json"):
        make_robot("spot", tmp_path / "nowhere", tmp_path)
    with pytest.raises(ValueError, match="inside the source dataset"):
        make_robot("franka_fr3", root, tmp_path, report_path=root / "report.json")
    with pytest.raises(ValueError, match="--robot.backend='hardware' is not available"):
        make_robot("franka_fr3", root, tmp_path, backend="hardware")
    with pytest.raises(ValueError, match="--robot.limit_mode"):
        make_robot("franka_fr3", root, tmp_path, limit_mode="ignore")
    with pytest.raises(ValueError, match="action_high needs 7 values"):
        make_robot("franka_fr3", root, tmp_path, action_high=[1.0])
    from lerobot.robots import RobotConfig

    with pytest.raises(ValueError, match="--robot.dataset_root is required"):
        from lerobot.robots import make_robot_from_config

        make_robot_from_config(RobotConfig.get_choice_class("spot")(calibration_dir=tmp_path / "c"))


# ----------------------------------------------------------------------------------------------
# Depth and calibration reach the trajfm pre-processor in the right units
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("robot", ROBOTS)
def test_robot_observation_gives_the_training_clouds_through_the_deployment_path(robot, datasets, tmp_path):
    """robot.get_observation() -> LeRobot's build_dataset_frame + prepare_observation_for_inference
    (what lerobot-rollout does) -> the trajfm cloud step with the recipe of the training clouds:
    the clouds match the ones lerobot-trajfm-build-point-clouds built offline from the same frame."""
    from lerobot.datasets import aggregate_pipeline_dataset_features, create_initial_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.processor import make_default_processors
    from lerobot.utils.feature_utils import build_dataset_frame

    from lerobot_trajfm.datasets.build_point_clouds import BuildPointCloudsConfig, build_point_clouds
    from lerobot_trajfm.processors.rgbd_to_point_cloud import RECIPE_INFO, RGBDToPointCloudStep

    # uniform sampling (seeded) picks the same pixels on both paths, so clouds compare point by point
    config = BuildPointCloudsConfig(root=datasets[robot], output_root=tmp_path / "pc", num_points=96, sampling="uniform")
    clouds_root = build_point_clouds(config)
    clouds = LeRobotDataset("local/pc", root=clouds_root, episodes=[0])
    recipes = {
        key.removeprefix("observation.point_cloud."): ft["info"][RECIPE_INFO]
        for key, ft in clouds.meta.features.items()
        if key.startswith("observation.point_cloud.")
    }
    assert {r["depth_unit"] for r in recipes.values()} == {"mm"}
    step = RGBDToPointCloudStep(cameras=recipes)
    bot = make_robot(robot, datasets[robot], tmp_path, log_every=0)
    _, _, observation_processor = make_default_processors()
    features = aggregate_pipeline_dataset_features(observation_processor, create_initial_features(observation=bot.observation_features))
    bot.connect()
    for t in (0, FRAMES // 2, FRAMES - 1):
        while bot.backend.cursor < t:
            bot.send_action(recorded_action(bot, bot.backend.cursor))
        frame = build_dataset_frame(features, bot.get_observation(), prefix="observation")
        batch = prepare_observation_for_inference(dict(frame), torch.device("cpu"))
        assert batch["observation.images.agentview_depth"].shape == (1, 1, H, W)
        out = step.observation(batch)
        for cam in ("agentview", "eye_in_hand"):
            live = out[f"observation.point_cloud.{cam}"][0].numpy()
            offline = clouds[t][f"observation.point_cloud.{cam}"].numpy()
            assert live.shape == offline.shape == (96, 6)
            # metres on both paths, equal up to the robot's 1 mm depth quantisation; same colours
            assert np.abs(live[:, :3] - offline[:, :3]).max() < 2e-3
            assert np.abs(live[:, 3:] - offline[:, 3:]).max() < 1e-6
    bot.disconnect()


# ----------------------------------------------------------------------------------------------
# End to end through LeRobot's console scripts
# ----------------------------------------------------------------------------------------------
def run_cli(name: str, *args: str, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1", "HF_LEROBOT_HOME": str(cwd / "lerobot_home")}  # fmt: skip
    return subprocess.run(
        [str(BIN / name), *args], check=False, capture_output=True, text=True, cwd=cwd, env=env, timeout=timeout
    )


def check(result: subprocess.CompletedProcess) -> str:
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-5000:]
    return log


@pytest.mark.parametrize("robot", ROBOTS)
def test_end_to_end_generate_train_rollout_against_replay(robot, tmp_path):
    source, clouds, run, recorded = tmp_path / "src", tmp_path / "pc", tmp_path / "train", tmp_path / "rollout"
    check(run_cli("lerobot-trajfm-make-robot-dataset", f"--robot={robot}", f"--root={source}", "--num_episodes=2",
                  f"--frames_per_episode={FRAMES}", f"--image_height={H}", f"--image_width={W}", "--seed=1",
                  f"--video={'true' if robot == 'franka_fr3' else 'false'}", cwd=tmp_path))  # fmt: skip
    source_digest = tree_digest(source)
    clouds_args = ["--num_points=96", "--sampling=uniform"]  # same pixels on both builds below: compare pointwise
    check(run_cli("lerobot-trajfm-build-point-clouds", f"--root={source}", f"--output_root={clouds}", *clouds_args, cwd=tmp_path))
    check(run_cli("lerobot-train", "--policy.type=trajfm", "--policy.down_dims=[32,64]", "--policy.push_to_hub=false",
                  "--policy.device=cpu", "--policy.num_inference_steps=4", f"--dataset.repo_id=local/{robot}_pc",
                  f"--dataset.root={clouds}", f"--output_dir={run}", "--steps=2", "--batch_size=4", "--save_freq=2",
                  "--num_workers=0", "--seed=0", cwd=tmp_path))  # fmt: skip
    checkpoint = run / "checkpoints" / "last" / "pretrained_model"
    report = tmp_path / "deviation.json"
    log = check(run_cli(
        "lerobot-rollout", "--strategy.type=episodic", f"--policy.path={checkpoint}", f"--robot.type={robot}",
        "--robot.backend=replay", f"--robot.dataset_root={source}", "--robot.episode=1", f"--robot.report_path={report}",
        f"--robot.calibration_dir={tmp_path / 'calibration'}", f"--dataset.repo_id=local/rollout_{robot}",
        f"--dataset.root={recorded}", "--dataset.single_task=pick up the object", "--dataset.num_episodes=1",
        "--dataset.episode_time_s=300", "--dataset.fps=20", "--dataset.push_to_hub=false", "--dataset.video=false",
        "--fps=20", "--device=cpu", "--play_sounds=false", "--return_to_initial_position=false", cwd=tmp_path,
    ))  # fmt: skip

    # a full episode, ended by the end of the recording (not by the 300 s timer), deviation printed
    assert f"{robot} replay: END OF RECORDING - episode 1" in log
    match = re.search(rf"{robot} replay: episode 1 action deviation over {FRAMES}/{FRAMES} steps: mean l2 ([0-9.]+)", log)
    assert match, log[-3000:]
    print(f"\n{robot}: {match.group(0)}")
    assert re.search(rf"{robot} replay step {FRAMES}/{FRAMES}: action deviation", log)
    assert "Rollout finished" in log and "Traceback" not in log.split("Falling back to 'pyav'")[-1]
    saved = json.loads(report.read_text())
    assert saved["summary"]["steps"] == FRAMES and saved["summary"]["finished"]
    assert saved["summary"]["ignored_after_end"] == 0  # the loop stopped right at the end of the recording
    assert saved["summary"]["mean_l2"] == pytest.approx(float(match.group(1)), abs=1e-4)
    assert all(np.isfinite(s["sent"]).all() for s in saved["steps"])

    # the recording went into the NEW dataset; the source is byte-for-byte unchanged
    assert tree_digest(source) == source_digest
    info = json.loads((recorded / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["total_frames"] == FRAMES and info["robot_type"] == robot
    assert info["features"]["observation.images.eye_in_hand_depth"]["info"]["depth_unit"] == "mm"

    # the recorded dataset trains trajfm once the calibration is attached: its clouds are the training clouds
    check(run_cli("lerobot-trajfm-attach-calibration", f"--root={recorded}", f"--from_dataset={source}", cwd=tmp_path))
    check(run_cli("lerobot-trajfm-build-point-clouds", f"--root={recorded}", f"--output_root={tmp_path / 'rec_pc'}",
                  *clouds_args, cwd=tmp_path))  # fmt: skip
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    replayed = LeRobotDataset("local/rec_pc", root=tmp_path / "rec_pc")
    trained = LeRobotDataset("local/pc", root=clouds, episodes=[1])
    assert len(replayed) == len(trained) == FRAMES
    for t in (0, FRAMES - 1):
        for cam in ("agentview", "eye_in_hand"):
            key = f"observation.point_cloud.{cam}"
            assert np.abs(replayed[t][key].numpy() - trained[t][key].numpy()).max() < 2e-3
    assert tree_digest(source) == source_digest


def test_lerobot_replay_of_the_recorded_actions_has_zero_deviation(datasets, tmp_path):
    root = datasets["spot"]
    before = tree_digest(root)
    log = check(run_cli(
        "lerobot-replay", "--robot.type=spot", f"--robot.dataset_root={root}", "--robot.episode=0",
        f"--robot.calibration_dir={tmp_path / 'calibration'}", "--robot.log_every=0",
        "--dataset.repo_id=local/spot", f"--dataset.root={root}", "--dataset.episode=0", "--play_sounds=false",
        cwd=tmp_path,
    ))  # fmt: skip
    assert "spot replay: END OF RECORDING - episode 0" in log
    assert re.search(rf"action deviation over {FRAMES}/{FRAMES} steps: mean l2 0\.0000, max l2 0\.0000", log), log[-3000:]
    assert tree_digest(root) == before


def test_attach_calibration_refuses_to_overwrite_and_derives_per_frame_poses_from_the_state(tmp_path):
    from lerobot_trajfm.robots.calibration import AttachCalibrationConfig, attach_calibration

    source = generate(tmp_path / "src", "spot", num_episodes=1, eye_in_hand_frame="base")
    target = tiny_dataset(tmp_path / "target", SPOT, _strip_calibrations, size=(H, W))
    source_digest = tree_digest(source)
    attached = attach_calibration(AttachCalibrationConfig(root=target, from_dataset=source))
    wrist = attached["eye_in_hand"]
    assert wrist["frame"] == "base" and wrist["pose_feature"] is None and wrist["extrinsics"] is None
    assert wrist["hand_eye"] is not None and len(wrist["link_pose_index"]) == 7
    info = json.loads((target / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.agentview_depth"]["info"]["calibration"]["frame"] == "base"
    with pytest.raises(FileExistsError, match="--overwrite=true"):
        attach_calibration(AttachCalibrationConfig(root=target, from_dataset=source))
    small = tiny_dataset(tmp_path / "small", SPOT, _strip_calibrations)
    with pytest.raises(ValueError, match="intrinsics are only valid for their image size"):
        attach_calibration(AttachCalibrationConfig(root=small, from_dataset=source))
    assert tree_digest(source) == source_digest


def _strip_calibrations(features):
    for ft in features.values():
        (ft.get("info") or {}).pop("calibration", None)
    features.pop("observation.camera_pose.eye_in_hand", None)
