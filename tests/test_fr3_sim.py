"""The FR3 in MuJoCo's Franka Kitchen: IK, task, expert, cameras, recorder, lerobot-eval, lerobot-rollout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import lerobot_trajfm  # noqa: F401  (registers robots, envs, policy)
from lerobot_trajfm.geometry.pointcloud import backproject, transform_points
from lerobot_trajfm.robots import ActionError, ActionLimitError
from lerobot_trajfm.sim.expert import Plan, check_plan, run_expert, segment
from lerobot_trajfm.sim.fr3_kitchen import FR3KitchenSim, sample_task

BIN = Path(sys.executable).parent
EXPERT_SEEDS = (0, 2, 8)  # fixed seeds (docs/fr3_expert_50_seeds.json has its rate over 50 seeds)
# Seeds where a straight-line plan makes the arm lag behind its command (48: a wrist flip on the
# way to the door handle; 21: the elbow fully stretched on the way to the kettle), so the
# expert's catch-up actions jumped by 2-4 cm/step before plans were checked with the IK.
LAGGING_SEEDS = (21, 48)
MAX_TRANSLATION_CHANGE = 0.005  # m/step per step
MAX_ROTATION_CHANGE = 0.03  # rad/step per step


@pytest.fixture(scope="module")
def sim():
    s = FR3KitchenSim()
    yield s
    s.close()


def test_ik_tracks_ee_delta_commands(sim):
    sim.reset(5)
    errors = []
    for k in range(80):
        phase = k * 2 * np.pi / 40
        action = np.array([0.01 * np.cos(phase), 0.01 * np.sin(phase), 0.004 * np.sin(2 * phase), 0, 0,
                           0.02 * np.cos(phase), 0.0])  # fmt: skip
        sim.step(action)
        errors.append(np.linalg.norm(sim.commanded_pose[:3, 3] - sim.tcp_pose()[:3, 3]))
    print(f"\nIK tracking error over a 4 s circle at ~0.2 m/s: mean {np.mean(errors) * 1e3:.2f} mm, max {np.max(errors) * 1e3:.2f} mm")
    assert max(errors) < 3e-3
    state = sim.state()
    assert state.shape == (21,) and np.isfinite(state).all()


def test_task_randomisation_is_seeded_and_wide():
    a, b, c = sample_task(1), sample_task(1), sample_task(2)
    assert a == b and a != c
    kettles = np.array([sample_task(s).kettle_xy for s in range(50)])
    assert np.ptp(kettles[:, 0]) > 0.08 and np.ptp(kettles[:, 1]) > 0.05
    assert np.ptp([sample_task(s).kettle_yaw for s in range(50)]) > 0.6


@pytest.mark.parametrize("seed", EXPERT_SEEDS + LAGGING_SEEDS)
def test_expert_solves_both_phases_smoothly(sim, seed):
    result = run_expert(sim, seed)
    assert result["s1"] and result["success"], {k: v for k, v in result.items() if k != "actions"}
    assert result["s1_step"] < result["s2_step"]
    actions = result["actions"]
    assert np.abs(actions[:, :3]).max() <= 0.05 and np.abs(actions[:, 3:6]).max() <= 0.25
    # smooth: minimum-jerk segments, no jumps between waypoints (the action changes by at most a
    # few mm / hundredths of a rad from one step to the next; only the gripper command switches)
    change = np.abs(np.diff(actions, axis=0))
    assert change[:, :3].max() < MAX_TRANSLATION_CHANGE and change[:, 3:6].max() < MAX_ROTATION_CHANGE, change.max(0)


def test_graded_progress_known_states(sim):
    """progress(): the door's share of the goal angle before S1 (< 0.5), 0.5 at S1 with the kettle
    where it settled, 0.95 with it at the kettle goal, 1 at overall success; the env's reward."""
    from lerobot_trajfm.sim.fr3_kitchen import KETTLE_GOAL, MICROWAVE_GOAL

    m, d = sim.model, sim.data
    door = sim._microwave_joint.qposadr[0]
    kettle = sim._kettle_joint.qposadr[0]
    sim.reset(4)
    assert sim.progress() == pytest.approx(0.5 * sim.params.microwave_angle / MICROWAVE_GOAL, abs=1e-3)
    assert sim.progress() < 0.1  # the door starts at most 0.15 rad open
    d.qpos[door] = MICROWAVE_GOAL / 2
    mujoco.mj_forward(m, d)
    assert sim.progress() == pytest.approx(0.25)
    d.qpos[kettle : kettle + 3] = KETTLE_GOAL[:3]  # the kettle counts only after S1
    mujoco.mj_forward(m, d)
    assert sim.progress() == pytest.approx(0.25)
    sim.reset(4)
    d.qpos[door] = MICROWAVE_GOAL - 0.1
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    sim.step(np.zeros(7))  # S1 latches on a step
    assert sim.s1 and not sim.success
    assert sim.progress() == pytest.approx(0.5, abs=0.01)  # the kettle has barely moved
    d.qpos[kettle : kettle + 3] = KETTLE_GOAL[:3]
    mujoco.mj_forward(m, d)
    assert sim.progress() == pytest.approx(0.95)
    sim.s2_step = sim.steps  # as if it had stayed placed for the hold time
    assert sim.success and sim.progress() == 1.0


def test_check_plan_measures_what_the_ik_can_follow_and_changes_nothing(sim):
    sim.reset(3)
    start = sim.commanded_pose
    q_before = sim.ik.configuration.q.copy()
    near = start.copy()
    near[:3, 3] += [0.05, 0.0, -0.03]  # 6 cm, well inside the workspace
    far = start.copy()
    far[:3, 3] += [1.5, 0.0, 0.0]  # 1.5 m further: out of the arm's reach
    reachable, unreachable = Plan(start), Plan(start)
    reachable.add(segment(start, near), 0.0)
    unreachable.add(segment(start, far), 0.0)
    ok, bad = check_plan(sim, reachable), check_plan(sim, unreachable)
    assert ok.position_error < 2e-3 and ok.collisions == 0, ok
    assert bad.position_error > 0.3, bad  # the arm stretches out to ~0.85 m from its shoulder
    assert ok.cost < bad.cost
    np.testing.assert_array_equal(sim.ik.configuration.q, q_before)  # a what-if: the IK is restored


def test_arm_collisions_counts_the_kettle_only_when_asked(sim):
    sim.reset(3)
    base_inv = np.linalg.inv(sim.base_pose())
    kettle = (base_inv @ np.append(sim.kettle_pose()[:3], 1.0))[:3] + [0.0, 0.0, 0.12]  # inside the kettle's body
    target = sim.commanded_pose
    target[:3, 3] = kettle
    q = sim.ik.solve(target, iterations=200)
    assert np.linalg.norm(sim.ik.tcp_pose_of(q)[:3, 3] - kettle) < 0.01
    assert sim.arm_collisions(q) == 0
    assert sim.arm_collisions(q, kettle=True) > 0
    assert sim.arm_collisions(sim.ik.q_arm) == 0  # the start pose touches nothing


@pytest.mark.parametrize("camera", ["agentview", "eye_in_hand"])
def test_every_cloud_point_lies_on_a_mujoco_surface(sim, camera):
    """Depth back-projected with the calibration hits what mj_ray from the camera centre hits:
    the same geom (by the renderer's segmentation) within 2 mm + 1 % of the range (the depth
    buffer's quantisation). Misses are allowed only on segmentation edges (a pixel between two
    surfaces) and there at most 3 % of the points. Glass (the microwave door's window) is not
    drawn into the depth buffer, so the rays pass through it.

    The hand camera used to disagree on ~16 % of its points: the kitchen's near clipping plane
    (6.7 cm) cut the fingers away at the image's edges, so the depth showed the scene behind
    them, and the kitchen drew the TCP site (a 1 cm sphere between the fingers) into the
    images; scene.py fixes both."""
    sim.reset(0)
    for _ in range(30):
        sim.step(np.array([0.005, 0.005, -0.004, 0, 0, 0, 0.0]))
    base = sim.base_pose()
    geomgroup = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # the rendered (visual) groups
    geomid = np.zeros(1, dtype=np.int32)
    m = sim.model
    # transparent geoms (the microwave door's glass, alpha 0.25) are not drawn into the depth buffer
    alpha = np.where(m.geom_matid >= 0, m.mat_rgba[np.maximum(m.geom_matid, 0), 3], m.geom_rgba[:, 3])
    glass = set(np.flatnonzero(alpha < 1.0).tolist())
    _, depth = sim.render_rgbd(camera)
    seg = sim.render_segmentation(camera)
    pose = base @ sim.camera_pose(camera)
    mask = depth > 0
    points = transform_points(backproject(depth, sim.intrinsics(camera), mask), pose)
    rows, cols = np.nonzero(mask)
    assert len(points) == len(rows) > 0.3 * depth.size
    pad = np.pad(seg, 1, mode="edge")
    edge = np.zeros(seg.shape, dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            edge |= pad[1 + dr : 1 + dr + seg.shape[0], 1 + dc : 1 + dc + seg.shape[1]] != seg
    origin = pose[:3, 3]
    checked = misses = 0
    for i in range(0, len(points), max(1, len(points) // 600)):
        r, c = rows[i], cols[i]
        direction = points[i] - origin
        dist = np.linalg.norm(direction)
        unit = direction / dist
        hit = mujoco.mj_ray(m, sim.data, origin, unit, geomgroup, 1, -1, geomid)
        travelled = 0.0
        while hit >= 0 and geomid[0] in glass:  # the depth renderer sees through glass, as a RealSense does
            travelled += hit + 1e-5
            hit = mujoco.mj_ray(m, sim.data, origin + travelled * unit, unit, geomgroup, 1, -1, geomid)
        hit = hit + travelled if hit >= 0 else hit
        ok = abs(hit - dist) < 2e-3 + 0.01 * dist and geomid[0] == seg[r, c]
        if not ok:
            assert edge[r, c], (camera, (r, c), dist, hit, int(geomid[0]), int(seg[r, c]))
            misses += 1
        checked += 1
    print(f"\n{camera}: {checked} points checked, {misses} misses on depth edges")
    assert checked > 200 and misses <= 0.03 * checked, (camera, misses, checked)


def test_same_seed_same_episode():
    a, b = FR3KitchenSim(), FR3KitchenSim()
    try:
        for s in (a, b):
            s.reset(7)
            for _ in range(5):
                s.step(np.array([0.01, 0, 0, 0, 0, 0.01, 0.5]))
        assert np.array_equal(a.state(), b.state())
        for cam in ("agentview", "eye_in_hand"):
            ra, rb = a.render_rgbd(cam), b.render_rgbd(cam)
            assert np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1])
    finally:
        a.close()
        b.close()


def test_bad_input_gets_clear_errors(tmp_path):
    from lerobot.robots import RobotConfig, make_robot_from_config

    from lerobot_trajfm.envs.configs import FR3KitchenRGBDEnvConfig

    with pytest.raises(ValueError, match="unknown FR3 kitchen task 'pick-place'"):
        FR3KitchenRGBDEnvConfig(task="pick-place")
    with pytest.raises(ValueError, match="unknown FR3 kitchen task"):
        make_robot_from_config(RobotConfig.get_choice_class("franka_fr3")(backend="sim", sim_task="x",
                                                                          calibration_dir=tmp_path / "c"))  # fmt: skip
    with pytest.raises(ValueError, match="simulates the Franka FR3 only"):
        make_robot_from_config(RobotConfig.get_choice_class("spot")(backend="sim", calibration_dir=tmp_path / "c"))
    env = FR3KitchenRGBDEnvConfig(cameras=["agentview", "wrist"]).create_envs(1)["microwave-kettle"][0]
    with pytest.raises(ValueError, match=r"no camera\(s\) \['wrist'\]"):
        env.reset(seed=0)
    env.close()
    robot = make_robot_from_config(RobotConfig.get_choice_class("franka_fr3")(backend="sim", limit_mode="refuse",
                                                                              calibration_dir=tmp_path / "c"))  # fmt: skip
    robot.connect()
    obs = robot.get_observation()
    assert obs["agentview"].shape == (96, 128, 3) and obs["eye_in_hand_depth"].dtype == np.uint16
    good = dict.fromkeys(robot.action_features, 0.0)
    with pytest.raises(ActionError, match=r"refusing a non-finite action \(ee_dy.vel=nan\)"):
        robot.send_action(good | {"ee_dy.vel": float("nan")})
    with pytest.raises(ActionLimitError, match="ee_dx.vel=0.2000 not in"):
        robot.send_action(good | {"ee_dx.vel": 0.2})
    assert robot.backend.sim.steps == 0  # nothing was sent
    robot.send_action(good)
    assert robot.backend.sim.steps == 1
    robot.disconnect()


# ----------------------------------------------------------------------------------------------
# Real CLIs: record -> clouds -> lerobot-train (2 steps) -> lerobot-eval and lerobot-rollout
# ----------------------------------------------------------------------------------------------
def run_cli(name: str, *args: str, cwd: Path, timeout: int = 600) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1",
           "HF_LEROBOT_HOME": str(cwd / "lerobot_home")}  # fmt: skip
    result = subprocess.run([str(BIN / name), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=timeout)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-5000:]
    return log


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fr3_cli")
    run_cli("lerobot-trajfm-record-fr3-kitchen", "--num_episodes=1", f"--root={tmp / 'rgbd'}", "--seed=0",
            "--num_workers=1", cwd=tmp)  # fmt: skip
    meta = json.loads((tmp / "rgbd" / "meta" / "trajfm_recording.json").read_text())
    assert [e["seed"] for e in meta["kept"]] == [0]
    run_cli("lerobot-trajfm-build-point-clouds", f"--root={tmp / 'rgbd'}", f"--output_root={tmp / 'pc'}", "--num_points=64",
            "--crop_min=[-0.1,-0.35,-0.17]", "--crop_max=[0.95,0.95,0.5]", cwd=tmp)  # fmt: skip
    run_cli("lerobot-train", "--policy.type=trajfm", "--policy.down_dims=[32,64]", "--policy.push_to_hub=false",
            "--policy.device=cpu", "--policy.num_inference_steps=2", "--dataset.repo_id=local/pc",
            f"--dataset.root={tmp / 'pc'}", f"--output_dir={tmp / 'train'}", "--steps=2", "--batch_size=4",
            "--save_freq=2", "--num_workers=0", "--seed=0", cwd=tmp)  # fmt: skip
    return tmp, tmp / "train" / "checkpoints" / "last" / "pretrained_model"


def test_same_seed_gives_byte_identical_recorded_demos(checkpoint):
    """Recording seed 0 again, this time with two worker processes simulating episodes (the first
    recording simulated in its own process), gives the same dataset, file for file and byte for
    byte: videos, metadata, stats, episode index. Two exceptions, neither of them data: the recording summary
    names its --root, and the frame parquet's footer carries Hugging Face datasets' random
    ``fingerprint``; that file must have identical columns and schema, and identical footer
    metadata once the fingerprint is blanked."""
    import re

    import pyarrow.parquet as pq

    tmp, _ = checkpoint
    log = run_cli("lerobot-trajfm-record-fr3-kitchen", "--num_episodes=1", f"--root={tmp / 'rgbd_again'}", "--seed=0",
                  "--num_workers=2", cwd=tmp)  # fmt: skip
    assert "in 2 worker processes" in log
    a, b = tmp / "rgbd", tmp / "rgbd_again"
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 5
    for rel in files_a:
        da, db = (a / rel).read_bytes(), (b / rel).read_bytes()
        if rel.name == "trajfm_recording.json":
            da, db = da.replace(str(a).encode(), b"ROOT"), db.replace(str(b).encode(), b"ROOT")
        if da != db and rel.parts[0] == "data" and rel.suffix == ".parquet":
            ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
            assert ta.schema.remove_metadata() == tb.schema.remove_metadata() and ta.equals(tb), rel
            blank = [re.sub(rb'"fingerprint": "[0-9a-f]+"', b"", t.schema.metadata[b"huggingface"]) for t in (ta, tb)]
            assert blank[0] == blank[1], rel
            continue
        assert da == db, f"{rel} differs between two recordings of seed 0"


def test_worker_processes_give_the_episodes_in_seed_order():
    """The recorder's worker pool returns each seed's episode, in seed order, identical frame for
    frame to simulating them one after another in one scene (short, failing episodes: what is
    checked is the order and the frames, not the expert)."""
    from lerobot_trajfm.robots.dataset_format import dataset_features
    from lerobot_trajfm.sim.record_fr3_kitchen import FR3_KITCHEN, RecordFR3KitchenConfig, recorded_episodes

    features = dataset_features(FR3_KITCHEN, 96, 128, video=True, eye_in_hand_frame="base")
    runs = {}
    for workers in (1, 2):
        cfg = RecordFR3KitchenConfig(root=Path("unused"), seed=7, max_episode_steps=3, num_workers=workers)
        with recorded_episodes(cfg, features, max_attempts=5) as episodes:
            runs[workers] = list(episodes)
    assert [r["seed"] for _, r in runs[2]] == [r["seed"] for _, r in runs[1]] == [7, 8, 9, 10, 11]
    for (frames_a, result_a), (frames_b, result_b) in zip(runs[1], runs[2], strict=True):
        assert result_a == result_b and len(frames_a) == len(frames_b) == 3
        for fa, fb in zip(frames_a, frames_b):
            assert fa.keys() == fb.keys()
            for key in fa:
                assert np.array_equal(np.asarray(fa[key]), np.asarray(fb[key])), (result_a["seed"], key)
    # different seeds are different episodes (the comparison above can fail)
    assert not np.array_equal(runs[2][0][0][0]["observation.state"], runs[2][1][0][0]["observation.state"])


def test_vector_env_info_when_only_some_episodes_passed_s1():
    """lerobot-eval steps a SyncVectorEnv: the first env past S1 (s1_step an int) next to one that
    is not must not crash gymnasium's info batching (it did, on the first policy that reached S1
    in the first env of a batch)."""
    from lerobot_trajfm.envs.fr3_kitchen_rgbd import create_fr3_kitchen_envs

    vec = create_fr3_kitchen_envs("microwave-kettle", 2, {"image_height": 24, "image_width": 32})["microwave-kettle"][0]
    try:
        vec.reset(seed=[0, 1])
        vec.envs[0].unwrapped.sim.s1_step = 3  # as if env 0 had opened the door at step 3
        _, reward, _, _, info = vec.step(np.zeros((2, 7), np.float32))
    finally:
        vec.close()
    assert info["s1_step"].tolist() == [3, -1] and info["s2_step"].tolist() == [-1, -1]
    # the reward is the graded progress: >= 0.5 from S1 on, the door's share of its goal before
    assert reward[0] >= 0.5 > reward[1] >= 0.0 and info["progress"].tolist() == pytest.approx(reward.tolist())
    assert info["kettle_pose"].shape == (2, 7)


def test_deployment_observation_is_the_training_frame(checkpoint):
    """fr3_kitchen_rgbd at the demo's seed, through LeRobot's env mapping and the checkpoint's saved
    pre-processor, gives exactly the demo's first training frame: the same 21-d state and the
    same clouds (depth is stored exactly; the point sampling is seeded per frame). A policy that
    fails in closed loop therefore fails on what it was trained on, not on a different input."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_pre_post_processors
    from scipy.spatial import cKDTree

    from lerobot_trajfm import TrajFMConfig
    from lerobot_trajfm.datasets.io import load_local_dataset
    from lerobot_trajfm.envs.fr3_kitchen_rgbd import FR3KitchenRGBDEnv

    tmp, ckpt = checkpoint
    frame = load_local_dataset(tmp / "pc")[0]  # demo seed 0, frame 0
    pre, _ = make_pre_post_processors(TrajFMConfig.from_pretrained(ckpt), pretrained_path=str(ckpt))
    rgbd_step = next(s for s in pre.steps if type(s).__name__ == "RGBDToPointCloudStep")
    env = FR3KitchenRGBDEnv("microwave-kettle")
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    batch = {k: ({c: v[None] for c, v in o.items()} if isinstance(o, dict) else np.asarray(o)[None]) for k, o in obs.items()}
    live = rgbd_step.observation(preprocess_observation(batch))
    assert np.array_equal(live["observation.state"][0].numpy(), frame["observation.state"].numpy())
    for cam in ("agentview", "eye_in_hand"):
        built, stored = live[f"observation.point_cloud.{cam}"][0].numpy(), frame[f"observation.point_cloud.{cam}"].numpy()
        assert built.shape == stored.shape == (64, 6), cam
        dist, _ = cKDTree(stored[:, :3]).query(built[:, :3])
        assert dist.max() < 1e-5, cam
        assert np.abs(np.sort(built[:, 3:], 0) - np.sort(stored[:, 3:], 0)).mean() < 0.05, cam  # RGB: video codec


def test_lerobot_eval_on_fr3_kitchen_rgbd(checkpoint):
    tmp, ckpt = checkpoint
    run_cli("lerobot-eval", f"--policy.path={ckpt}", "--policy.num_inference_steps=2", "--env.type=fr3_kitchen_rgbd",
            "--env.episode_length=24", "--eval.n_episodes=1", "--eval.batch_size=1", "--seed=100000",
            "--policy.device=cpu", f"--output_dir={tmp / 'eval'}", cwd=tmp)  # fmt: skip
    log = run_cli("lerobot-trajfm-fr3-kitchen-phases", f"--eval_info={tmp / 'eval' / 'eval_info.json'}", cwd=tmp)
    assert "S1" in log and "overall" in log
    info = json.loads((tmp / "eval" / "eval_info.json").read_text())
    phases = info["fr3_kitchen_phases"]
    assert phases["n_episodes"] == 1 and set(phases) >= {"s1_pc", "s2_given_s1_pc", "overall_pc", "per_episode"}
    max_reward = info["per_task"][0]["metrics"]["max_rewards"][0]
    assert phases["mean_progress"] == phases["per_episode"][0]["progress"] == pytest.approx(max_reward)
    assert list((tmp / "eval" / "videos").rglob("*.mp4"))


def test_async_envs_give_the_same_episodes_as_one_process(checkpoint):
    """lerobot-eval with the environments in worker processes (``--eval.use_async_envs=true``, the
    harness's ``--eval_async_envs``) evaluates the same episodes as one process: the same seeds, the
    same policy noise, so the same per-episode rewards to the last bit."""
    tmp, ckpt = checkpoint
    metrics = {}
    for use_async in ("false", "true"):
        out = tmp / f"eval_async_{use_async}"
        run_cli("lerobot-eval", f"--policy.path={ckpt}", "--policy.num_inference_steps=2", "--env.type=fr3_kitchen_rgbd",
                "--env.episode_length=16", "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=100000",
                f"--eval.use_async_envs={use_async}", "--policy.device=cpu", f"--output_dir={out}", cwd=tmp)  # fmt: skip
        m = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
        metrics[use_async] = {k: m[k] for k in ("sum_rewards", "max_rewards", "successes")}
    assert len(metrics["false"]["sum_rewards"]) == 2
    # two different initial states (a comparison of two equal episodes could not tell envs apart)
    assert metrics["false"]["sum_rewards"][0] != metrics["false"]["sum_rewards"][1]
    assert metrics["true"] == metrics["false"]


def test_videos_from_the_observation_give_the_same_episodes(checkpoint):
    """``--env.video_from_observation=true`` (the harness's default) films the observation's
    agentview frame (96 x 128) instead of rendering 256 x 256 frames, and lerobot-eval evaluates the
    same episodes either way, to the last bit."""
    import av

    tmp, ckpt = checkpoint
    metrics, sizes = {}, {}
    for flag in ("false", "true"):
        out = tmp / f"eval_video_{flag}"
        run_cli("lerobot-eval", f"--policy.path={ckpt}", "--policy.num_inference_steps=2", "--env.type=fr3_kitchen_rgbd",
                "--env.episode_length=16", "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=100000",
                f"--env.video_from_observation={flag}", "--eval.use_async_envs=false", "--policy.device=cpu",
                f"--output_dir={out}", cwd=tmp)  # fmt: skip
        m = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
        metrics[flag] = {k: m[k] for k in ("sum_rewards", "max_rewards", "successes")}
        videos = sorted((out / "videos").rglob("*.mp4"))
        assert len(videos) == 2, videos
        with av.open(str(videos[0])) as container:
            stream = container.streams.video[0]
            sizes[flag] = (stream.codec_context.height, stream.codec_context.width, stream.frames)
    assert metrics["false"]["sum_rewards"][0] != metrics["false"]["sum_rewards"][1]  # episodes that differ
    assert metrics["true"] == metrics["false"]
    assert sizes["false"][:2] == (256, 256) and sizes["true"][:2] == (96, 128)
    assert sizes["true"][2] == sizes["false"][2] > 1  # a frame per step either way


def test_lerobot_rollout_with_the_sim_backend(checkpoint):
    tmp, ckpt = checkpoint
    report = tmp / "sim_report.json"
    log = run_cli(
        "lerobot-rollout", "--strategy.type=episodic", f"--policy.path={ckpt}", "--robot.type=franka_fr3",
        "--robot.backend=sim", "--robot.sim_seed=100000", "--robot.sim_episode_steps=24", f"--robot.report_path={report}",
        f"--robot.calibration_dir={tmp / 'calibration'}", "--dataset.repo_id=local/rollout_sim",
        f"--dataset.root={tmp / 'rollout'}", "--dataset.single_task=microwave-kettle", "--dataset.num_episodes=1",
        "--dataset.episode_time_s=300", "--dataset.fps=20", "--dataset.push_to_hub=false", "--dataset.video=false",
        "--fps=20", "--device=cpu", "--play_sounds=false", "--return_to_initial_position=false", cwd=tmp,
    )  # fmt: skip
    assert "franka_fr3 sim: episode (seed 100000) over after 24 steps: S1 (microwave open)" in log, log[-3000:]
    saved = json.loads(report.read_text())
    assert saved["episodes"][0]["steps"] == 24 and "s1_success" in saved["episodes"][0]
    info = json.loads((tmp / "rollout" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["robot_type"] == "franka_fr3"
