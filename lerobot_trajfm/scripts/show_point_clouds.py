"""Draw what the policy sees: a frame's point clouds in the world frame, as a PNG.

    # a frame of a dataset (with built clouds, or RGB-D + calibration: clouds are built)
    lerobot-trajfm-show-point-clouds --root=data/drawer_pc --frame=40 --output=cloud.png
    # a freshly reset MetaWorld RGB-D env
    lerobot-trajfm-show-point-clouds --env_task=drawer-open-v3 --seed=0 --output=cloud.png

Each camera's cloud is drawn in its own colours (xyz+rgb clouds in their rgb), together in
one 3D view and from the top, next to the colour images when the source has them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import draccus
import numpy as np

CAMERA_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red"]


@dataclass
class ShowPointCloudsConfig:
    root: Path | None = None  # a LeRobot dataset
    frame: int = 0  # frame index in the dataset
    env_task: str | None = None  # or: a MetaWorld task to reset and look at
    seed: int = 0
    num_points: int = 512  # clouds built from RGB-D (env or RGB-D dataset)
    crop: bool = True  # MetaWorld workspace crop (env / RGB-D dataset)
    output: Path = Path("point_clouds.png")


def plot_point_clouds(clouds: dict[str, np.ndarray], images: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = len(images) + 2
    fig = plt.figure(figsize=(4.2 * columns, 4.4))
    for i, (name, image) in enumerate(images.items()):
        ax = fig.add_subplot(1, columns, i + 1)
        ax.imshow(image)
        ax.set_title(name)
        ax.axis("off")
    ax3d = fig.add_subplot(1, columns, len(images) + 1, projection="3d")
    ax_top = fig.add_subplot(1, columns, len(images) + 2)
    for i, (name, cloud) in enumerate(clouds.items()):
        colour = np.clip(cloud[:, 3:6], 0, 1) if cloud.shape[1] >= 6 else CAMERA_COLOURS[i % len(CAMERA_COLOURS)]
        ax3d.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], c=colour, s=2, label=name, depthshade=False)
        ax_top.scatter(cloud[:, 0], cloud[:, 1], s=2, c=CAMERA_COLOURS[i % len(CAMERA_COLOURS)], label=f"{name} ({len(cloud)})")
    ax3d.set_xlabel("x (m)")
    ax3d.set_ylabel("y (m)")
    ax3d.set_zlabel("z (m)")
    ax3d.set_title("world frame")
    ax_top.set_aspect("equal")
    ax_top.set_xlabel("x (m)")
    ax_top.set_ylabel("y (m)")
    ax_top.set_title("top view, by camera")
    ax_top.legend(loc="upper right", fontsize=8, markerscale=4)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _images_from(observation: dict) -> dict[str, np.ndarray]:
    images = {}
    for key, value in observation.items():
        if key.startswith("observation.images.") and not key.endswith("_depth"):
            array = value.numpy() if hasattr(value, "numpy") else np.asarray(value)
            images[key.removeprefix("observation.images.")] = np.moveaxis(array, 0, -1) if array.shape[0] == 3 else array
    return images


def from_dataset(cfg: ShowPointCloudsConfig):
    from ..datasets.build_point_clouds import build_step, frame_observation, load_local_dataset
    from ..envs.metaworld_rgbd import WORKSPACE_CROP_MAX, WORKSPACE_CROP_MIN
    from ..geometry.pointcloud import PointCloudSpec
    from ..processors.rgbd_to_point_cloud import depth_cameras

    ds = load_local_dataset(cfg.root)
    if not 0 <= cfg.frame < len(ds):
        raise IndexError(f"--frame={cfg.frame} is out of range: {cfg.root} has {len(ds)} frames")
    frame = ds[cfg.frame]
    clouds = {k.removeprefix("observation.point_cloud."): frame[k].numpy() for k in frame if k.startswith("observation.point_cloud.")}
    if not clouds:
        cameras = depth_cameras(ds.meta.features)
        crop = dict(crop_min=WORKSPACE_CROP_MIN, crop_max=WORKSPACE_CROP_MAX) if cfg.crop else {}
        step = build_step(ds.meta.features, cameras, PointCloudSpec(num_points=cfg.num_points, **crop))
        built = step.observation(frame_observation(frame, cameras, ds.meta.features))
        clouds = {c: built[f"observation.point_cloud.{c}"].numpy() for c in cameras}
    return clouds, _images_from(frame), f"{cfg.root} frame {cfg.frame}"


def from_env(cfg: ShowPointCloudsConfig):
    from ..envs.metaworld_rgbd import WORKSPACE_CROP_MAX, WORKSPACE_CROP_MIN, MetaworldRGBDEnv
    from ..geometry.pointcloud import CameraCalibration, PointCloudSpec, rgbd_to_point_cloud

    env = MetaworldRGBDEnv(cfg.env_task)
    try:
        obs, _ = env.reset(seed=cfg.seed)
        crop = dict(crop_min=WORKSPACE_CROP_MIN, crop_max=WORKSPACE_CROP_MAX) if cfg.crop else {}
        spec = PointCloudSpec(num_points=cfg.num_points, **crop)
        clouds = {
            cam: rgbd_to_point_cloud(
                obs[f"images.{cam}_depth"][0] / 1000.0,
                CameraCalibration(obs[f"camera_intrinsics.{cam}"]),
                spec,
                rgb=obs["pixels"][cam],
                pose=obs[f"camera_pose.{cam}"],
                name=cam,
            )
            for cam in env.cameras
        }
        return clouds, dict(obs["pixels"]), f"{cfg.env_task} seed {cfg.seed}"
    finally:
        env.close()


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    cfg = draccus.parse(ShowPointCloudsConfig)
    if (cfg.root is None) == (cfg.env_task is None):
        raise SystemExit("give exactly one of --root (a dataset) or --env_task (a MetaWorld task)")
    clouds, images, title = from_dataset(cfg) if cfg.root is not None else from_env(cfg)
    path = plot_point_clouds(clouds, images, cfg.output, title)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
