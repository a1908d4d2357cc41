"""Build point clouds once for a whole RGB-D LeRobot dataset and store them as features.

    lerobot-trajfm-build-point-clouds --root=data/drawer_rgbd --output_root=data/drawer_pc \
        --num_points=512 --crop_min='[-0.5,0.25,0.005]' --crop_max='[0.5,1.05,0.6]'

The source dataset is only read. The output is a new LeRobotDataset with the same episodes,
state, action and other non-image features (camera poses excepted), plus ``observation.point_cloud.<camera>`` for
every RGB-D camera, each carrying its recipe (calibration, crop, size, sampling) in
``meta/info.json`` so that the trained policy's pre-processor rebuilds clouds the same way
from live RGB-D frames. Images are not copied, so training never decodes video. The clouds
are built by the same processor step the policy uses at deployment.

A dataset that already holds point clouds is left alone (nothing to do). The output is
written to a hidden sibling directory and moved into place only when complete.

A frame whose crop is empty holds the camera's previous cloud of the same episode, exactly as
the deployed pre-processor does (``RGBDToPointCloudStep.on_empty``); the count is logged. An
episode whose first frame is empty is an error naming the episode and frame.

Episodes are independent (a cloud depends on its frame, and a held cloud on its episode), so
``--num_workers`` processes (default: the visible cores, at most 4) build whole episodes, each
from its own reader of the source, while this process writes them in episode order: the output
is the same for any number of workers; ``--num_workers=1`` builds in this process.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import draccus
import numpy as np
import torch
from tqdm import tqdm

from ..geometry.pointcloud import PointCloudError, PointCloudSpec
from ..workers import default_workers, ordered_results
from .io import atomic_dataset_dir, load_local_dataset
from ..processors.rgbd_to_point_cloud import (
    DEPTH_KEY,
    POSE_KEY,
    RGB_KEY,
    RGBDToPointCloudStep,
    camera_config_from_features,
    depth_cameras,
    point_cloud_feature,
)

logger = logging.getLogger(__name__)

BOOKKEEPING = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
POSE_PREFIX = POSE_KEY.split("{")[0]


@dataclass
class BuildPointCloudsConfig:
    root: Path | None = None  # the RGB-D source dataset (read only)
    output_root: Path | None = None  # default: <root>_pointclouds
    repo_id: str | None = None  # default: local/<root name>
    output_repo_id: str | None = None  # default: <repo_id>_pointclouds
    cameras: list[str] | None = None  # default: every camera with a depth feature
    num_points: int = 512
    crop_min: list[float] | None = None  # workspace box in the world/base frame, metres
    crop_max: list[float] | None = None
    depth_max: float = 10.0
    sampling: str = "fps"  # "fps" or "uniform"
    use_rgb: bool = True
    seed: int = 0
    overwrite: bool = False  # replace an existing output dataset (never the source)
    # processes that build episodes (None: the visible cores, at most 4; 1: in this process).
    # The output does not depend on it.
    num_workers: int | None = None

    def __post_init__(self):
        if self.num_workers is not None and self.num_workers < 1:
            raise ValueError(f"--num_workers must be >= 1 (or unset: the visible cores), got {self.num_workers}")


def build_step(features: dict, cameras: list[str], spec: PointCloudSpec) -> RGBDToPointCloudStep:
    configs = {camera: camera_config_from_features(features, camera, spec) for camera in cameras}
    return RGBDToPointCloudStep(cameras={name: cfg.to_dict() for name, cfg in configs.items()})


def frame_observation(frame: dict, cameras: list[str], features: dict) -> dict:
    """The RGB-D inputs of one dataset frame, as the processor step reads them."""
    observation = {"observation.state": frame["observation.state"]} if "observation.state" in frame else {}
    for camera in cameras:
        for key in (RGB_KEY.format(camera=camera), DEPTH_KEY.format(camera=camera), POSE_KEY.format(camera=camera)):
            if key in frame:
                observation[key] = frame[key]
    return observation


def episode_rows(
    source, step: RGBDToPointCloudStep, cameras: list[str], copied: dict, start: int, stop: int, root
) -> list[dict]:
    """The output rows of the source frames ``start:stop`` (one episode): its copied features and
    its clouds, built by ``step`` from a fresh episode state (held clouds are per episode)."""
    step.reset()
    features = source.meta.features
    rows = []
    for index in range(start, stop):
        frame = source[index]
        try:
            clouds = step.observation(frame_observation(frame, cameras, features))
        except PointCloudError as error:
            raise PointCloudError(
                f"{root}: episode {int(frame['episode_index'])}, frame {int(frame['frame_index'])}: {error}"
            ) from None
        row = {key: _numpy(frame[key], copied[key]) for key in copied}
        row.update({k: v.numpy() for k, v in clouds.items() if k.startswith("observation.point_cloud.")})
        row["task"] = frame["task"]
        rows.append(row)
    return rows


# A worker's reader of the source and its own processor step, made on its first episode (an
# error there reaches the caller through the task's result).
_WORKER: dict = {}


def _rows_in_worker(root: str, repo_id: str, step_config: dict, cameras: list[str], copied: dict, start: int, stop: int):
    if not _WORKER:
        torch.set_num_threads(1)  # one process per core
        _WORKER["source"] = load_local_dataset(Path(root), repo_id)
        _WORKER["step"] = RGBDToPointCloudStep(**step_config)
    step = _WORKER["step"]
    held = dict(step.held_frames)
    rows = episode_rows(_WORKER["source"], step, cameras, copied, start, stop, root)
    return rows, {camera: count - held.get(camera, 0) for camera, count in step.held_frames.items()}


def _episode_ranges(source) -> list[tuple[int, int]]:
    episodes = source.meta.episodes
    return [(int(a), int(b)) for a, b in zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True)]


@contextlib.contextmanager
def built_episodes(
    cfg: BuildPointCloudsConfig, source, step: RGBDToPointCloudStep, cameras: list[str], copied: dict
) -> Iterator[Iterator[list[dict]]]:
    """Every episode's rows, in episode order, built by ``cfg.num_workers`` processes at most two
    episodes per worker ahead of the reader; ``step.held_frames`` counts the held frames of all of
    them. Leaving the context stops the workers."""
    ranges = _episode_ranges(source)
    workers = min(cfg.num_workers or default_workers(), len(ranges))
    if workers <= 1:
        yield (episode_rows(source, step, cameras, copied, a, b, cfg.root) for a, b in ranges)
        return
    logger.info("Building episodes in %d worker processes", workers)
    args = (str(cfg.root), source.repo_id, step.get_config(), cameras, copied)
    with ordered_results(_rows_in_worker, ((*args, *span) for span in ranges), workers) as results:

        def rows_counting_held() -> Iterator[list[dict]]:
            for rows, held in results:
                for camera, count in held.items():
                    step.held_frames[camera] = step.held_frames.get(camera, 0) + count
                yield rows

        yield rows_counting_held()


def build_point_clouds(cfg: BuildPointCloudsConfig) -> Path:
    if cfg.root is None:
        raise ValueError("--root (the RGB-D dataset) is required")
    source = load_local_dataset(cfg.root, cfg.repo_id)  # LeRobot loads depth in millimetres
    features = source.meta.features
    existing = [k for k in features if k.startswith("observation.point_cloud.")]
    if existing:
        logger.info("%s already holds point clouds %s; nothing to build", cfg.root, existing)
        return Path(cfg.root)

    cameras = cfg.cameras or depth_cameras(features)
    if not cameras:
        raise ValueError(f"{cfg.root} has no depth features (observation.images.<camera>_depth)")
    spec = PointCloudSpec(
        num_points=cfg.num_points,
        crop_min=tuple(cfg.crop_min) if cfg.crop_min is not None else None,
        crop_max=tuple(cfg.crop_max) if cfg.crop_max is not None else None,
        depth_max=cfg.depth_max,
        sampling=cfg.sampling,
        use_rgb=cfg.use_rgb,
        seed=cfg.seed,
    )
    step = build_step(features, cameras, spec)

    output_root = Path(cfg.output_root or f"{Path(cfg.root)}_pointclouds")
    # Everything but images, depth and camera poses (those are consumed by the clouds; every
    # copied column costs data-loading time at training).
    copied = {
        key: dict(ft)
        for key, ft in features.items()
        if key not in BOOKKEEPING and ft["dtype"] not in ("image", "video") and not key.startswith(POSE_PREFIX)
    }
    new_features = {**copied, **{f"observation.point_cloud.{c}": point_cloud_feature(c, step._configs[c]) for c in cameras}}

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with atomic_dataset_dir(output_root, overwrite=cfg.overwrite, protect=(Path(cfg.root),)) as partial:
        out = LeRobotDataset.create(
            repo_id=cfg.output_repo_id or f"{source.repo_id}_pointclouds",
            fps=source.fps,
            features=new_features,
            root=partial,
            robot_type=source.meta.robot_type,
            use_videos=False,
        )
        bar = tqdm(total=len(source), desc="Building point clouds", unit="frame")
        with built_episodes(cfg, source, step, cameras, copied) as episodes:
            for rows in episodes:
                for row in rows:
                    out.add_frame(row)
                out.save_episode()
                bar.update(len(rows))
        bar.close()
        out.finalize()
    for camera, count in step.held_frames.items():
        logger.warning(
            "%s: %d of %d frames had no point in the crop box (or no valid depth) and hold the camera's previous cloud",
            camera, count, len(source),
        )  # fmt: skip
    logger.info(
        "Wrote %d episodes / %d frames with clouds %s to %s",
        source.num_episodes, len(source), [f"observation.point_cloud.{c}" for c in cameras], output_root,
    )  # fmt: skip
    return output_root


def _numpy(value, feature: dict) -> np.ndarray:
    array = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    dtype = np.dtype(feature["dtype"]) if feature["dtype"] not in ("string",) else None
    array = array.astype(dtype) if dtype is not None else array
    return array.reshape(tuple(feature["shape"]))


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    build_point_clouds(draccus.parse(BuildPointCloudsConfig))


if __name__ == "__main__":
    main()
