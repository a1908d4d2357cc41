"""Record the FR3 kitchen scripted expert as an RGB-D LeRobotDataset in the ``franka_fr3`` format.

    lerobot-trajfm-record-fr3-kitchen --task=microwave-kettle --num_episodes=10 \
        --root=data/fr3_kitchen_rgbd --seed=0

The sibling of ``lerobot-trajfm-record-metaworld`` (same flags, same layout): per camera
(``agentview``, ``eye_in_hand``) ``observation.images.<cam>`` (RGB video) and
``observation.images.<cam>_depth`` (exact float32 metres, TIFF) with the calibration in the
depth feature's ``info``; the eye-in-hand camera's per-frame pose
``observation.camera_pose.eye_in_hand`` (= TCP pose @ hand-eye, also derivable from the
state); ``observation.state`` (21-d) and ``action`` (7-d), i.e. the robot's own format
(:mod:`lerobot_trajfm.robots.dataset_format`), so the replay backend streams it and
``lerobot-trajfm-build-point-clouds`` builds clouds from it.

Episode attempt ``i`` is reset with seed ``seed + i``; only successful episodes (S1 then S2)
are kept, dropped seeds are reported in ``meta/trajfm_recording.json``. Deterministic for a
seed; written atomically (``atomic_dataset_dir``), never over an existing dataset unless
``--overwrite=true``.

Simulating and rendering an episode is most of the cost (about 70% on a 2-core CPU machine),
so ``--num_workers`` processes (default: the visible cores, at most 4) each run episodes in
their own MuJoCo scene while this process writes them, in seed order, to the dataset. Every
episode depends on its seed alone, so the dataset is the same, byte for byte, for any number
of workers (``tests/test_fr3_sim.py``); ``--num_workers=1`` simulates in this process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
import numpy as np
from tqdm import tqdm

from ..datasets.io import atomic_dataset_dir
from ..robots.dataset_format import DEPTH, IMAGE, POSE, dataset_features
from ..robots.embodiments import FRANKA_FR3
from ..workers import default_workers, ordered_results
from .fr3_kitchen import MAX_STEPS, TASK, TASKS, FR3KitchenSim, check_task
from .scene import KITCHEN_CAMERAS

logger = logging.getLogger(__name__)

# The franka_fr3 format with the kitchen's camera mounts (the calibration written to the dataset).
FR3_KITCHEN = dataclasses.replace(FRANKA_FR3, cameras=KITCHEN_CAMERAS)


@dataclass
class RecordFR3KitchenConfig:
    task: str = TASK
    num_episodes: int = 10  # successful episodes to keep
    root: Path | None = None  # where the dataset goes (required; must not exist)
    repo_id: str | None = None  # default: local/fr3_kitchen_<task>
    seed: int = 0  # attempt i is reset with seed + i
    image_height: int = 96
    image_width: int = 128
    max_attempts: int | None = None  # default 2 * num_episodes + 5
    max_episode_steps: int = MAX_STEPS
    overwrite: bool = False
    # processes that simulate and render episodes (None: the visible cores, at most 4; 1: in
    # this process). The dataset does not depend on it.
    num_workers: int | None = None

    def __post_init__(self):
        check_task(self.task)
        if self.num_episodes < 1:
            raise ValueError(f"--num_episodes must be >= 1, got {self.num_episodes}")
        if self.num_workers is not None and self.num_workers < 1:
            raise ValueError(f"--num_workers must be >= 1 (or unset: the visible cores), got {self.num_workers}")


def frame_from_sim(sim: FR3KitchenSim, action: np.ndarray, features: dict) -> dict:
    frame = {"observation.state": sim.state(), "action": np.asarray(action, dtype=np.float32), "task": sim.description}
    for cam in FR3_KITCHEN.cameras:
        rgb, depth = sim.render_rgbd(cam.name)
        frame[IMAGE.format(camera=cam.name)] = rgb
        frame[DEPTH.format(camera=cam.name)] = depth[..., None]
        if POSE.format(camera=cam.name) in features:
            frame[POSE.format(camera=cam.name)] = sim.camera_pose(cam.name).astype(np.float32)
    return frame


def run_recorded_episode(sim: FR3KitchenSim, seed: int, features: dict) -> tuple[list[dict], dict]:
    from .expert import MicrowaveKettleExpert

    sim.reset(seed)
    expert = MicrowaveKettleExpert()
    frames = []
    while not sim.done:
        action = np.clip(expert.act(sim), FRANKA_FR3.action_low, FRANKA_FR3.action_high).astype(np.float32)
        frames.append(frame_from_sim(sim, action, features))
        sim.step(action)
    return frames, {"seed": seed, "length": len(frames), "success": sim.success, "s1": sim.s1, "s1_step": sim.s1_step}


# One simulation per worker process, made on its first episode (an error there reaches the
# caller through the task's result; a Pool initializer that raises would be respawned forever).
_WORKER_SIM: FR3KitchenSim | None = None


def _record_in_worker(task: str, height: int, width: int, max_steps: int, seed: int, features: dict):
    global _WORKER_SIM
    if _WORKER_SIM is None:
        _WORKER_SIM = FR3KitchenSim(task, image_height=height, image_width=width, max_steps=max_steps)
    return run_recorded_episode(_WORKER_SIM, seed, features)


@contextlib.contextmanager
def recorded_episodes(
    cfg: RecordFR3KitchenConfig, features: dict, max_attempts: int
) -> Iterator[Iterator[tuple[list[dict], dict]]]:
    """The episodes of seeds ``cfg.seed, cfg.seed + 1, ...`` in seed order, as (frames, result),
    simulated in this process or by ``--num_workers`` processes (at most two episodes per worker
    ahead of the reader). Leaving the context stops the workers."""
    seeds = range(cfg.seed, cfg.seed + max_attempts)
    workers = min(cfg.num_workers or default_workers(), max_attempts)
    if workers == 1:
        sim = FR3KitchenSim(
            cfg.task, image_height=cfg.image_height, image_width=cfg.image_width, max_steps=cfg.max_episode_steps
        )
        try:
            yield (run_recorded_episode(sim, seed, features) for seed in seeds)
        finally:
            sim.close()
        return
    logger.info("Simulating episodes in %d worker processes", workers)
    args = (cfg.task, cfg.image_height, cfg.image_width, cfg.max_episode_steps)
    with ordered_results(_record_in_worker, ((*args, seed, features) for seed in seeds), workers) as episodes:
        yield episodes


def record(cfg: RecordFR3KitchenConfig) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if cfg.root is None:
        raise ValueError("--root is required (where to write the dataset)")
    root = Path(cfg.root)
    max_attempts = cfg.max_attempts or 2 * cfg.num_episodes + 5
    features = dataset_features(FR3_KITCHEN, cfg.image_height, cfg.image_width, video=True, eye_in_hand_frame="base")
    # the summary's config leaves out num_workers: the dataset does not depend on it
    config = {k: v for k, v in asdict(cfg).items() if k != "num_workers"}
    summary: dict = {"config": {**config, "root": str(root)}, "task": TASKS[cfg.task], "kept": [], "dropped_seeds": []}
    with atomic_dataset_dir(root, overwrite=cfg.overwrite) as partial, recorded_episodes(cfg, features, max_attempts) as episodes:
        dataset = LeRobotDataset.create(
            repo_id=cfg.repo_id or f"local/fr3_kitchen_{cfg.task}",
            fps=FR3_KITCHEN.fps,
            features=features,
            root=partial,
            robot_type=FR3_KITCHEN.name,
            use_videos=True,
        )
        bar = tqdm(total=cfg.num_episodes, desc=f"Recording {cfg.task}", unit="episode")
        for frames, result in episodes:
            if not result["success"]:
                summary["dropped_seeds"].append(result["seed"])
                bar.set_postfix(dropped=len(summary["dropped_seeds"]))
                continue
            for frame in frames:
                dataset.add_frame(frame)
            dataset.save_episode()
            summary["kept"].append(result)
            bar.update(1)
            if len(summary["kept"]) == cfg.num_episodes:
                break
        bar.close()
        if len(summary["kept"]) < cfg.num_episodes:
            raise RuntimeError(
                f"{cfg.task}: only {len(summary['kept'])} of {cfg.num_episodes} expert episodes succeeded in "
                f"{max_attempts} attempts; raise --max_attempts"
            )
        dataset.finalize()
        (partial / "meta" / "trajfm_recording.json").write_text(json.dumps(summary, indent=2))
    logger.info("Wrote %d episodes to %s (dropped seeds %s)", len(summary["kept"]), root, summary["dropped_seeds"])
    return root


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()
    record(draccus.parse(RecordFR3KitchenConfig))


if __name__ == "__main__":
    main()
