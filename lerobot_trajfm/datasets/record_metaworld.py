"""Record MetaWorld's scripted experts as an RGB-D LeRobotDataset (v3).

    lerobot-trajfm-record-metaworld --task=drawer-open-v3 --num_episodes=10 \
        --root=data/drawer_rgbd --seed=0

For every camera the dataset holds ``observation.images.<cam>`` (RGB video) and
``observation.images.<cam>_depth`` (metric depth: exact float32 TIFF frames by default, or
LeRobot's 12-bit HEVC with ``--depth_format=video``), with the camera calibration in the
depth feature's ``info`` in ``meta/info.json`` and, for cameras that move with the robot
(``gripperPOV``), a per-frame ``observation.camera_pose.<cam>``. Plus ``observation.state``
(hand xyz + gripper), ``action`` (the expert's, in [-1, 1]) and the task text.

Episode ``i`` of a task is reset with seed ``seed + i``; only successful episodes are kept
and the dropped seeds are reported. A run is deterministic for a seed. The dataset is
written to a hidden directory and moved into place only when complete; an existing dataset
is never replaced unless ``--overwrite=true``. ``meta/trajfm_recording.json`` lists the
seeds of the kept and dropped episodes, so evaluation seeds can be chosen to differ.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import numpy as np
from tqdm import tqdm

from .io import atomic_dataset_dir

logger = logging.getLogger(__name__)

DEPTH_FORMATS = ("image", "video")


@dataclass
class RecordMetaworldConfig:
    task: str = "drawer-open-v3"  # a v3 task, a LeRobot task group or a comma list
    num_episodes: int = 10  # successful episodes to keep, per task
    root: Path | None = None  # where the dataset goes (required; must not exist)
    repo_id: str | None = None  # default: local/metaworld_<task>
    seed: int = 0  # episode i is reset with seed + i
    cameras: list[str] = field(default_factory=lambda: ["corner2", "gripperPOV"])
    image_size: int = 128
    depth_format: str = "image"  # "image": exact float32 TIFF, "video": LeRobot's 12-bit HEVC
    max_attempts: int | None = None  # per task; default 2 * num_episodes + 5
    max_episode_steps: int = 500
    overwrite: bool = False

    def __post_init__(self):
        if self.depth_format not in DEPTH_FORMATS:
            raise ValueError(f"--depth_format must be one of {DEPTH_FORMATS}, got {self.depth_format!r}")
        if self.num_episodes < 1:
            raise ValueError(f"--num_episodes must be >= 1, got {self.num_episodes}")


def dataset_features(env, cfg: RecordMetaworldConfig) -> dict:
    h = w = cfg.image_size
    features: dict = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["hand_x", "hand_y", "hand_z", "gripper"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]},
    }
    for cam in env.cameras:
        moving = env.camera_moves(cam)
        calibration = {
            "intrinsics": env.intrinsics(cam).tolist(),
            "extrinsics": None if moving else env.camera_pose(cam).tolist(),
            "pose_feature": f"observation.camera_pose.{cam}" if moving else None,
            "frame": "world",
            "convention": "opencv",
        }
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
        features[f"observation.images.{cam}_depth"] = {
            "dtype": cfg.depth_format,
            "shape": (h, w, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True, "calibration": calibration},
        }
        if moving:
            features[f"observation.camera_pose.{cam}"] = {"dtype": "float32", "shape": (4, 4), "names": None}
    return features


def frame_from_observation(obs: dict, env, action: np.ndarray, task_text: str) -> dict:
    frame = {
        "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
        "action": np.asarray(action, dtype=np.float32),
        "task": task_text,
    }
    for cam in env.cameras:
        frame[f"observation.images.{cam}"] = obs["pixels"][cam]
        # float32 metres (LeRobot infers the unit from the dtype); the env reports millimetres
        frame[f"observation.images.{cam}_depth"] = (obs[f"images.{cam}_depth"][0] / 1000.0).astype(np.float32)[..., None]
        if env.camera_moves(cam):
            frame[f"observation.camera_pose.{cam}"] = obs[f"camera_pose.{cam}"].astype(np.float32)
    return frame


def run_expert_episode(env, seed: int, max_steps: int) -> tuple[list[dict], bool]:
    """One scripted episode from reset(seed); frames up to and including the first success."""
    obs, _ = env.reset(seed=seed)
    frames = []
    for _ in range(max_steps):
        action = np.clip(env.expert_policy.get_action(env.last_raw_obs), -1.0, 1.0).astype(np.float32)
        frames.append(frame_from_observation(obs, env, action, env.task_description))
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("is_success"):
            return frames, True
        if truncated:
            break
    return frames, False


def record(cfg: RecordMetaworldConfig) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ..envs.metaworld_rgbd import MetaworldRGBDEnv, metaworld_tasks

    if cfg.root is None:
        raise ValueError("--root is required (where to write the dataset)")
    tasks = metaworld_tasks(cfg.task)
    root = Path(cfg.root)
    max_attempts = cfg.max_attempts or 2 * cfg.num_episodes + 5
    dataset = None
    summary: dict = {"config": {**asdict(cfg), "root": str(root)}, "tasks": {}}
    with atomic_dataset_dir(root, overwrite=cfg.overwrite) as partial:
        for task in tasks:
            env = MetaworldRGBDEnv(
                task, cameras=tuple(cfg.cameras), image_size=cfg.image_size, max_episode_steps=cfg.max_episode_steps
            )
            env.reset(seed=cfg.seed)
            if dataset is None:
                dataset = LeRobotDataset.create(
                    repo_id=cfg.repo_id or f"local/metaworld_{cfg.task.replace(',', '_')}",
                    fps=env.metadata["render_fps"],
                    features=dataset_features(env, cfg),
                    root=partial,
                    robot_type="sawyer",
                    use_videos=True,
                )
            kept, dropped = [], []
            bar = tqdm(total=cfg.num_episodes, desc=f"Recording {task}", unit="episode")
            for attempt in range(max_attempts):
                if len(kept) == cfg.num_episodes:
                    break
                seed = cfg.seed + attempt
                frames, success = run_expert_episode(env, seed, cfg.max_episode_steps)
                if not success:
                    dropped.append(seed)
                    bar.set_postfix(dropped=len(dropped))
                    continue
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
                kept.append({"seed": seed, "length": len(frames)})
                bar.update(1)
            bar.close()
            env.close()
            summary["tasks"][task] = {"kept": kept, "dropped_seeds": dropped}
            logger.info("%s: kept %d episodes, dropped %d unsuccessful (seeds %s)", task, len(kept), len(dropped), dropped)
            if len(kept) < cfg.num_episodes:
                raise RuntimeError(
                    f"{task}: only {len(kept)} of {cfg.num_episodes} expert episodes succeeded in {max_attempts} "
                    "attempts; raise --max_attempts"
                )
        dataset.finalize()
        (partial / "meta" / "trajfm_recording.json").write_text(json.dumps(summary, indent=2))
    total = sum(len(t["kept"]) for t in summary["tasks"].values())
    logger.info("Wrote %d episodes to %s", total, root)
    return root


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    record(draccus.parse(RecordMetaworldConfig))


if __name__ == "__main__":
    main()
