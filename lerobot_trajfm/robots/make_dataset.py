"""Generate a synthetic RGB-D LeRobotDataset in the ``franka_fr3`` or ``spot`` robot format.

    lerobot-trajfm-make-robot-dataset --robot=franka_fr3 --root=data/fr3_synthetic \
        --num_episodes=10 --frames_per_episode=60 --seed=0

Each episode is a pick-up on a MuJoCo tabletop (the arm, a table, boxes and cylinders, see
:mod:`lerobot_trajfm.robots.synthetic` and :mod:`lerobot_trajfm.sim.tabletop`) seen by the robot's agent-view and eye-in-hand
RGB-D cameras, with the 21-d proprioception and 7-d delta actions of the arm's motion, at
20 fps. Depth is stored as exact float32 metres (TIFF), colour as video (``--video=true``,
LeRobot's default) or PNG, and each depth feature carries its camera calibration, so
``lerobot-trajfm-build-point-clouds`` turns the dataset into a trainable point-cloud dataset
and the robots' ``replay`` backend can stream any episode back.

Episode ``i`` draws its scene from ``numpy.random.SeedSequence([seed, i])``: the same
command gives the same dataset. The dataset is written to a hidden directory next to
``--root`` and moved into place only when complete; an existing ``--root`` is never
replaced unless ``--overwrite=true``. ``meta/trajfm_synthetic.json`` records the command's
settings and every episode's scene.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
import numpy as np
from tqdm import tqdm

from ..datasets.io import atomic_dataset_dir
from .dataset_format import DEPTH, EYE_IN_HAND_FRAMES, IMAGE, POSE, dataset_features
from .embodiments import EMBODIMENTS, embodiment
from .synthetic import MIN_FRAMES, generate_episode

logger = logging.getLogger(__name__)


@dataclass
class MakeRobotDatasetConfig:
    robot: str = "franka_fr3"  # franka_fr3 | spot
    root: Path | None = None  # where the dataset goes (required; must not exist unless --overwrite)
    repo_id: str | None = None  # default: local/synthetic_<robot>
    num_episodes: int = 2
    frames_per_episode: int = 60  # 3 s at 20 fps
    seed: int = 0
    image_height: int = 96
    image_width: int = 128
    # Frame of the eye-in-hand cloud: "base" (both clouds in the robot base frame; the camera
    # pose is stored per frame and, at deployment, derived from the state and the hand-eye
    # calibration) or "end_effector" (the eye-in-hand cloud in the tool frame).
    eye_in_hand_frame: str = "base"
    video: bool = True  # colour as video (LeRobot's default) or PNG images
    overwrite: bool = False

    def __post_init__(self):
        if self.robot not in EMBODIMENTS:
            raise ValueError(f"--robot must be one of {sorted(EMBODIMENTS)}, got {self.robot!r}")
        if self.num_episodes < 1:
            raise ValueError(f"--num_episodes must be >= 1, got {self.num_episodes}")
        if self.frames_per_episode < MIN_FRAMES:
            raise ValueError(f"--frames_per_episode must be >= {MIN_FRAMES}, got {self.frames_per_episode}")
        for name in ("image_height", "image_width"):
            if not 16 <= getattr(self, name) <= 1280:
                raise ValueError(f"--{name} must be in [16, 1280], got {getattr(self, name)}")
        if self.eye_in_hand_frame not in EYE_IN_HAND_FRAMES:
            raise ValueError(f"--eye_in_hand_frame must be one of {EYE_IN_HAND_FRAMES}, got {self.eye_in_hand_frame!r}")


def check_action_limits(emb, actions: np.ndarray, episode: int) -> None:
    low, high = np.asarray(emb.action_low), np.asarray(emb.action_high)
    bad = np.argwhere((actions < low - 1e-6) | (actions > high + 1e-6))
    if len(bad):
        frame, axis = bad[0]
        raise RuntimeError(
            f"episode {episode}: action {emb.action_names[axis]}={actions[frame, axis]:.4f} at frame {frame} is outside "
            f"{emb.name}'s limits [{low[axis]}, {high[axis]}]; use more --frames_per_episode (slower motion)"
        )


def make_dataset(cfg: MakeRobotDatasetConfig) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if cfg.root is None:
        raise ValueError("--root is required (where to write the dataset)")
    emb = embodiment(cfg.robot)
    root = Path(cfg.root)
    h, w = cfg.image_height, cfg.image_width
    summary: dict = {"config": {**asdict(cfg), "root": str(root)}, "robot": emb.description, "episodes": []}
    with atomic_dataset_dir(root, overwrite=cfg.overwrite) as partial:
        features = dataset_features(emb, h, w, video=cfg.video, eye_in_hand_frame=cfg.eye_in_hand_frame)
        dataset = LeRobotDataset.create(
            repo_id=cfg.repo_id or f"local/synthetic_{cfg.robot}",
            fps=emb.fps,
            features=features,
            root=partial,
            robot_type=emb.name,
            use_videos=cfg.video,
        )
        for index in tqdm(range(cfg.num_episodes), desc=f"Generating {emb.name} episodes", unit="episode"):
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, index]))
            episode = generate_episode(emb, rng, cfg.frames_per_episode, h, w)
            check_action_limits(emb, episode.actions, index)
            for t in range(cfg.frames_per_episode):
                frame = {
                    "observation.state": episode.states[t],
                    "action": episode.actions[t],
                    "task": episode.task,
                }
                for cam in emb.cameras:
                    frame[IMAGE.format(camera=cam.name)] = episode.rgb[cam.name][t]
                    frame[DEPTH.format(camera=cam.name)] = episode.depth[cam.name][t][..., None]
                    if POSE.format(camera=cam.name) in features:
                        frame[POSE.format(camera=cam.name)] = episode.camera_poses[cam.name][t].astype(np.float32)
                dataset.add_frame(frame)
            dataset.save_episode()
            summary["episodes"].append({"index": index, **episode.describe()})
        dataset.finalize()
        (partial / "meta" / "trajfm_synthetic.json").write_text(json.dumps(summary, indent=2))
    logger.info(
        "Wrote %d synthetic %s episodes x %d frames (%dx%d RGB-D, eye-in-hand frame %s) to %s",
        cfg.num_episodes, emb.name, cfg.frames_per_episode, h, w, cfg.eye_in_hand_frame, root,
    )  # fmt: skip
    return root


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    make_dataset(draccus.parse(MakeRobotDatasetConfig))


if __name__ == "__main__":
    main()
