"""The LeRobot processor step that turns RGB-D observations into point clouds.

For each configured camera ``<cam>`` it reads

- ``observation.images.<cam>``: colour, (..., 3, H, W) float in [0, 1] (LeRobot's layout) or
  (..., H, W, 3) uint8;
- ``observation.images.<cam>_depth``: depth, (..., 1, H, W) or (..., H, W), in ``depth_unit``
  (LeRobot loads and robots send millimetres by default);
- the camera pose: the static extrinsics of its calibration; or, for a camera that moves
  (calibration without extrinsics), ``observation.camera_pose.<cam>`` (..., 4, 4) when the
  observation has it, else the pose derived from the proprioception, ``observation.state``
  (the link pose x, y, z, qx, qy, qz, qw at the calibration's ``link_pose_index``) times
  the calibration's ``hand_eye`` transform (robots cannot stream a 4x4 pose through
  LeRobot 0.6's recording and rollout loops, but they do stream the state);
- ``observation.camera_intrinsics.<cam>`` (..., 3, 3) if present, else the calibrated
  intrinsics;

and writes ``observation.point_cloud.<cam>`` (..., N, 3 | 6) float32.

A well-formed frame with no point to give (no valid depth pixel, or none inside the crop box:
a wrist camera against a surface or looking out of the workspace) is a sensor situation, not
a bug. With ``on_empty="hold"`` (the default) the step then reuses the last cloud it built for
that camera (and batch slot), logging it, so a closed-loop rollout does not crash mid-episode;
:meth:`RGBDToPointCloudStep.reset` forgets held clouds, and a frame with nothing to hold
(the first of an episode) is still an error, since no cloud can be made up honestly.
``on_empty="error"`` raises on every empty frame. The dataset builder resets the step at
every episode start, so training data and deployment handle empty frames alike. An observation that
already holds the cloud is left as it is, so the same saved pipeline serves training on a
dataset with pre-built clouds and deployment on raw RGB-D frames. The conversion itself is
:func:`lerobot_trajfm.geometry.pointcloud.rgbd_to_point_cloud`; the offline dataset builder
calls this same step, so identical frames give identical clouds on both paths.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from ..geometry.pointcloud import (
    CameraCalibration,
    EmptyPointCloudError,
    PointCloudError,
    PointCloudSpec,
    pose_from_xyz_quat,
    rgbd_to_point_cloud,
)

POINT_CLOUD_KEY = "observation.point_cloud.{camera}"
RGB_KEY = "observation.images.{camera}"
DEPTH_KEY = "observation.images.{camera}_depth"
POSE_KEY = "observation.camera_pose.{camera}"
INTRINSICS_KEY = "observation.camera_intrinsics.{camera}"
STATE_KEY = "observation.state"
DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}
ON_EMPTY = ("hold", "error")

logger = logging.getLogger(__name__)


@dataclass
class CameraCloudConfig:
    """Everything needed to build one camera's cloud; stored as JSON with the pipeline."""

    calibration: dict
    spec: dict = field(default_factory=dict)
    depth_unit: str = "mm"
    moving: bool = False  # no static extrinsics: a per-frame pose (observed or from the state)

    def __post_init__(self):
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit must be one of {sorted(DEPTH_UNITS)}, got {self.depth_unit!r}")
        self._calibration = CameraCalibration.from_dict(self.calibration)
        self._spec = PointCloudSpec(**self.spec)
        if not self.moving and self._calibration.extrinsics is None:
            raise ValueError("a static camera needs extrinsics in its calibration (or set moving=True)")
        self._hand_eye = self.calibration.get("hand_eye")
        self._link_pose_index = self.calibration.get("link_pose_index")
        if self._hand_eye is not None:
            self._hand_eye = np.asarray(self._hand_eye, dtype=np.float64)

    def to_dict(self) -> dict:
        return {"calibration": self.calibration, "spec": self.spec, "depth_unit": self.depth_unit, "moving": self.moving}


@ProcessorStepRegistry.register(name="trajfm_rgbd_to_point_cloud")
@dataclass
class RGBDToPointCloudStep(ObservationProcessorStep):
    """RGB-D + calibration -> ``observation.point_cloud.<camera>`` for every configured camera.

    Args:
        cameras: camera name -> :class:`CameraCloudConfig` fields (calibration, spec,
            depth_unit, moving).
        on_empty: what a frame with no point (no valid depth, empty crop) gives: "hold" the
            camera's last cloud since :meth:`reset` (an error if there is none), or "error".
    """

    cameras: dict[str, dict] = field(default_factory=dict)
    on_empty: str = "hold"

    def __post_init__(self):
        if self.on_empty not in ON_EMPTY:
            raise ValueError(f"on_empty must be one of {ON_EMPTY}, got {self.on_empty!r}")
        self._held: dict[str, np.ndarray] = {}  # camera -> (frames, N, C), its last clouds
        self.held_frames: dict[str, int] = {}  # camera -> empty frames answered by a held cloud
        self._configs = {}
        for name, cfg in self.cameras.items():
            try:
                if not isinstance(cfg, dict) or not isinstance(cfg.get("calibration"), dict):
                    raise ValueError("the recipe needs a 'calibration' dict (intrinsics, extrinsics)")
                self._configs[name] = CameraCloudConfig(**cfg)
            except (TypeError, ValueError, KeyError) as error:
                raise ValueError(f"camera '{name}': invalid point-cloud recipe: {error}") from None

    def get_config(self) -> dict[str, Any]:
        return {"cameras": self.cameras, "on_empty": self.on_empty}

    def reset(self) -> None:
        """Forget held clouds (a new episode starts); LeRobot calls it through the pipeline."""
        self._held.clear()

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        observation = dict(observation)
        for camera, cfg in self._configs.items():
            out_key = POINT_CLOUD_KEY.format(camera=camera)
            if out_key in observation:
                continue
            observation[out_key] = self.build(observation, camera, cfg)
        return observation

    def build(self, observation: dict[str, Any], camera: str, cfg: CameraCloudConfig) -> torch.Tensor:
        rgb_key, depth_key = RGB_KEY.format(camera=camera), DEPTH_KEY.format(camera=camera)
        if depth_key not in observation:
            raise KeyError(
                f"camera '{camera}': observation has no depth '{depth_key}' to build '{POINT_CLOUD_KEY.format(camera=camera)}' "
                f"(observation keys: {sorted(observation)})"
            )
        raw = _depth_without_channel(_numeric(observation[depth_key], depth_key, camera))
        if raw.ndim < 2 or raw.size == 0:
            raise PointCloudError(f"camera '{camera}': depth '{depth_key}' must be (..., [1,] H, W), got shape {raw.shape}")
        lead, size = raw.shape[:-2], raw.shape[-2:]
        depth = raw.reshape(-1, *size).astype(np.float64) * DEPTH_UNITS[cfg.depth_unit]
        frames = depth.shape[0]
        rgb = None
        if cfg._spec.use_rgb:
            if rgb_key not in observation:
                raise KeyError(f"camera '{camera}': use_rgb is set but the observation has no colour '{rgb_key}'")
            try:
                rgb = _channels_last(_numeric(observation[rgb_key], rgb_key, camera))
            except PointCloudError as error:
                raise PointCloudError(f"camera '{camera}': '{rgb_key}': {error}") from None
            if rgb.ndim < 3 or rgb.shape[-3:-1] != size or rgb.size != frames * size[0] * size[1] * 3:
                raise PointCloudError(
                    f"camera '{camera}': colour '{rgb_key}' {rgb.shape} does not match depth '{depth_key}' {raw.shape}"
                )
            rgb = rgb.reshape(frames, *size, 3)
        poses = self._poses(observation, camera, cfg, frames)
        intrinsics = self._per_frame(observation, INTRINSICS_KEY.format(camera=camera), (3, 3), frames, camera=camera)
        clouds = []
        held = self._held.get(camera)
        if held is not None and len(held) != frames:
            held = None  # a different batch layout: slots do not correspond
        for i in range(frames):
            calibration = cfg._calibration
            if intrinsics is not None:
                calibration = CameraCalibration(intrinsics[i], calibration.extrinsics)
            try:
                cloud = rgbd_to_point_cloud(
                    depth[i],
                    calibration,
                    cfg._spec,
                    rgb=None if rgb is None else rgb[i],
                    pose=None if poses is None else poses[i],
                    name=camera,
                )
            except EmptyPointCloudError as error:
                if self.on_empty == "error":
                    raise
                if held is None:
                    raise EmptyPointCloudError(
                        f"{error}; and no earlier cloud of camera '{camera}' to hold (on_empty='hold' "
                        "reuses the last cloud within an episode, and this is its first frame)"
                    ) from None
                cloud = held[i]
                count = self.held_frames.get(camera, 0) + 1
                self.held_frames[camera] = count
                if count & (count - 1) == 0:  # 1st, 2nd, 4th, 8th... so a long dropout stays readable
                    logger.warning("%s; holding its last cloud (%d empty frame(s) held so far)", error, count)
            clouds.append(cloud)
        stacked = np.stack(clouds)
        if self.on_empty == "hold":
            self._held[camera] = stacked
        cloud = torch.from_numpy(stacked.copy() if self.on_empty == "hold" else stacked)
        return cloud.reshape(*lead, *cloud.shape[1:])

    def _poses(self, observation: dict, camera: str, cfg: CameraCloudConfig, frames: int) -> np.ndarray | None:
        """Per-frame camera-to-world poses of a moving camera; None for a static one."""
        if not cfg.moving:
            return None
        key = POSE_KEY.format(camera=camera)
        if key in observation:
            return self._per_frame(observation, key, (4, 4), frames, camera=camera)
        if cfg._hand_eye is not None and cfg._link_pose_index is not None and STATE_KEY in observation:
            state = _to_numpy(observation[STATE_KEY]).astype(np.float64)
            state = state.reshape(-1, state.shape[-1])
            if len(state) != frames:
                raise PointCloudError(f"camera '{camera}': {len(state)} states for {frames} depth frames")
            return pose_from_xyz_quat(state[:, cfg._link_pose_index]) @ cfg._hand_eye
        raise KeyError(
            f"camera '{camera}' moves but the observation has neither its pose '{key}' nor the state "
            f"'{STATE_KEY}' with a hand-eye calibration to derive it"
        )

    @staticmethod
    def _per_frame(observation, key, shape, frames, *, camera) -> np.ndarray | None:
        if key not in observation:
            return None
        value = _numeric(observation[key], key, camera).astype(np.float64)
        if value.shape[-2:] != shape or value.size != frames * shape[0] * shape[1]:
            raise PointCloudError(
                f"camera '{camera}': '{key}' must be one {shape} per depth frame ({frames}), got shape {value.shape}"
            )
        return value.reshape(frames, *shape)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        for camera, cfg in self._configs.items():
            observation[POINT_CLOUD_KEY.format(camera=camera)] = PolicyFeature(
                type=FeatureType.STATE, shape=(cfg._spec.num_points, cfg._spec.channels)
            )
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def _numeric(value, key: str, camera: str) -> np.ndarray:
    """``value`` as a real-valued numpy array, or a PointCloudError naming the camera and key."""
    array = _to_numpy(value)
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_) or np.iscomplexobj(array):
        raise PointCloudError(f"camera '{camera}': '{key}' must be a numeric array, got {type(value).__name__} of {array.dtype}")
    return array


def _to_numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _depth_without_channel(depth: np.ndarray) -> np.ndarray:
    """(..., 1, H, W) or (..., H, W, 1) -> (..., H, W); (..., H, W) is returned as is."""
    if depth.ndim >= 3 and depth.shape[-3] == 1:
        return depth[..., 0, :, :]
    if depth.ndim >= 3 and depth.shape[-1] == 1:
        return depth[..., 0]
    return depth


def _channels_last(rgb: np.ndarray) -> np.ndarray:
    """(..., 3, H, W) -> (..., H, W, 3); channels-last input is returned as is."""
    if rgb.ndim >= 3 and rgb.shape[-1] == 3:
        return rgb
    if rgb.ndim >= 3 and rgb.shape[-3] == 3:
        return np.moveaxis(rgb, -3, -1)
    raise PointCloudError(f"colour frame must have 3 channels first or last, got shape {rgb.shape}")


# ----------------------------------------------------------------------------------------------
# Calibration and recipes in dataset metadata (meta/info.json)
# ----------------------------------------------------------------------------------------------
# The depth feature ``observation.images.<cam>_depth`` carries the camera's calibration in its
# ``info["calibration"]``: {"intrinsics": 3x3, "extrinsics": 4x4 camera-to-world (OpenCV axes) or
# null, "pose_feature": "observation.camera_pose.<cam>" or null, "frame": "world" | "base"}.
# A point-cloud feature ``observation.point_cloud.<cam>`` built from it carries its recipe in
# ``info["point_cloud"]``: the CameraCloudConfig fields, so that the policy's saved
# pre-processor rebuilds clouds at deployment exactly as they were built for training.
CALIBRATION_INFO = "calibration"
RECIPE_INFO = "point_cloud"


def depth_cameras(features: dict) -> list[str]:
    """Cameras with a depth feature ``observation.images.<cam>_depth`` (``is_depth_map``)."""
    prefix, suffix = "observation.images.", "_depth"
    return [
        key[len(prefix) : -len(suffix)]
        for key, ft in features.items()
        if key.startswith(prefix) and key.endswith(suffix) and (ft.get("info") or {}).get("is_depth_map")
    ]


def camera_config_from_features(features: dict, camera: str, spec: PointCloudSpec, depth_unit: str = "mm") -> CameraCloudConfig:
    """The CameraCloudConfig of ``camera`` from a dataset's features, with clear errors."""
    depth_key = DEPTH_KEY.format(camera=camera)
    if depth_key not in features:
        raise ValueError(
            f"camera '{camera}': the dataset has no depth feature '{depth_key}' (depth cameras: {depth_cameras(features)})"
        )
    if spec.use_rgb and RGB_KEY.format(camera=camera) not in features:
        raise ValueError(f"camera '{camera}': use_rgb needs the colour feature '{RGB_KEY.format(camera=camera)}'")
    calibration = (features[depth_key].get("info") or {}).get(CALIBRATION_INFO)
    if not calibration or calibration.get("intrinsics") is None:
        raise ValueError(
            f"camera '{camera}': '{depth_key}' has no calibration (intrinsics) in its info in meta/info.json"
        )
    pose_feature = calibration.get("pose_feature")
    if pose_feature is not None and pose_feature not in features:
        raise ValueError(f"camera '{camera}': its pose feature '{pose_feature}' is not in the dataset")
    from_state = calibration.get("hand_eye") is not None and calibration.get("link_pose_index") is not None
    moving = calibration.get("extrinsics") is None
    if moving and pose_feature is None and not from_state:
        raise ValueError(
            f"camera '{camera}': '{depth_key}' has neither static extrinsics, nor a per-frame pose feature, "
            "nor a hand-eye calibration (hand_eye + link_pose_index) to derive its pose from the state"
        )
    return CameraCloudConfig(calibration=dict(calibration), spec=spec.to_dict(), depth_unit=depth_unit, moving=moving)


def point_cloud_feature(camera: str, cfg: CameraCloudConfig) -> dict:
    """LeRobot dataset feature spec of a built cloud, carrying its recipe."""
    recipe = cfg.to_dict()
    names = ["point", "xyzrgb" if cfg._spec.use_rgb else "xyz"]
    return {
        "dtype": "float32",
        "shape": (cfg._spec.num_points, cfg._spec.channels),
        "names": names,
        "info": {RECIPE_INFO: recipe},
    }
