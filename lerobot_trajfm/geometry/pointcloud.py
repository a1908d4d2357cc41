"""RGB-D frames to point clouds: back-projection, validity masks, workspace crop, down-sampling.

Plain numpy; nothing here knows about LeRobot. Conventions:

- Depth is metric (metres) with shape (H, W); invalid pixels are 0, NaN, at or below
  ``depth_min`` or beyond ``depth_max``.
- Intrinsics K are the 3x3 pinhole matrix in pixels, OpenCV convention: u is the column
  index, v the row index (row 0 at the top), pixel centres at integer coordinates.
- Extrinsics T are 4x4 camera-to-world (or camera-to-robot-base) transforms whose camera
  axes follow OpenCV: x right, y down, z forward (along the optical axis).
- A point cloud is (N, 3) xyz or (N, 6) xyz + rgb with rgb in [0, 1], float32.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np

logger = logging.getLogger(__name__)

# OpenGL / MuJoCo camera axes (x right, y up, z backward) -> OpenCV (x right, y down, z forward).
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
SAMPLING_METHODS = ("fps", "uniform")


class PointCloudError(ValueError):
    """A frame that cannot give a point cloud (no valid depth, nothing inside the crop...)."""


class EmptyPointCloudError(PointCloudError):
    """A well-formed frame that has no point to give: no valid depth pixel, or none inside the
    crop box. At run time this is a sensor situation, not a bug (a wrist camera pressed against
    a surface, or looking out of the workspace); callers that stream frames may hold the last
    cloud instead (see ``RGBDToPointCloudStep.on_empty``)."""


@dataclass
class PointCloudSpec:
    """How one camera's RGB-D frame becomes a fixed-size point cloud.

    Args:
        num_points: N, points per cloud after down-sampling.
        crop_min, crop_max: axis-aligned workspace box in the output (world/base) frame, metres;
            None keeps everything.
        depth_min: depth at or below this is invalid (LeRobot stores invalid depth as its
            depth_min, 0.01 m).
        depth_max: depth beyond this is invalid (background, sky).
        sampling: "fps" (farthest point sampling, fpsample's QuickFPS from a fixed start point,
            so deterministic) or "uniform" (a random subset drawn with ``seed``).
        use_rgb: append the pixel colour (N, 6) instead of xyz only (N, 3).
        seed: seed of the "uniform" sampler (every frame uses the same seed).
    """

    num_points: int = 512
    crop_min: tuple[float, float, float] | None = None
    crop_max: tuple[float, float, float] | None = None
    depth_min: float = 0.01
    depth_max: float = 10.0
    sampling: str = "fps"
    use_rgb: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")
        if self.sampling not in SAMPLING_METHODS:
            raise ValueError(f"sampling must be one of {SAMPLING_METHODS}, got {self.sampling!r}")
        if (self.crop_min is None) != (self.crop_max is None):
            raise ValueError("crop_min and crop_max must be given together")
        if self.crop_min is not None:
            self.crop_min = tuple(float(v) for v in self.crop_min)
            self.crop_max = tuple(float(v) for v in self.crop_max)
            if len(self.crop_min) != 3 or len(self.crop_max) != 3:
                raise ValueError("crop_min and crop_max must have 3 values (x, y, z)")
            if any(lo >= hi for lo, hi in zip(self.crop_min, self.crop_max, strict=True)):
                raise ValueError(f"empty crop box: crop_min={self.crop_min}, crop_max={self.crop_max}")
        if not 0 <= self.depth_min < self.depth_max:
            raise ValueError(f"need 0 <= depth_min < depth_max, got {self.depth_min}, {self.depth_max}")

    @property
    def channels(self) -> int:
        return 6 if self.use_rgb else 3

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class CameraCalibration:
    """Pinhole intrinsics and (for static cameras) the camera-to-world extrinsics."""

    intrinsics: np.ndarray
    extrinsics: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        if self.intrinsics.shape != (3, 3):
            raise ValueError(f"intrinsics must be 3x3, got shape {self.intrinsics.shape}")
        if not np.isfinite(self.intrinsics).all() or self.intrinsics[0, 0] <= 0 or self.intrinsics[1, 1] <= 0:
            raise ValueError(f"intrinsics must be finite with focal lengths fx, fy > 0, got {self.intrinsics.tolist()}")
        if self.extrinsics is not None:
            self.extrinsics = check_pose(self.extrinsics, "extrinsics")

    def to_dict(self) -> dict:
        return {
            "intrinsics": self.intrinsics.tolist(),
            "extrinsics": None if self.extrinsics is None else self.extrinsics.tolist(),
            **self.extra,
        }

    @classmethod
    def from_dict(cls, data: dict) -> CameraCalibration:
        extra = {k: v for k, v in data.items() if k not in ("intrinsics", "extrinsics")}
        return cls(np.asarray(data["intrinsics"]), None if data.get("extrinsics") is None else np.asarray(data["extrinsics"]), extra)


def check_pose(pose, name: str = "pose") -> np.ndarray:
    try:
        pose = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a 4x4 numeric transform ({error})") from None
    if pose.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 transform, got shape {pose.shape}")
    if not np.allclose(pose[3], [0, 0, 0, 1]) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-4):
        raise ValueError(f"{name} is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
    return pose


def pose_from_xyz_quat(values: np.ndarray) -> np.ndarray:
    """(..., 7) position + unit quaternion (x, y, z, qx, qy, qz, qw) -> (..., 4, 4) poses."""
    from scipy.spatial.transform import Rotation

    values = np.asarray(values, dtype=np.float64)
    flat = values.reshape(-1, 7)
    pose = np.tile(np.eye(4), (len(flat), 1, 1))
    pose[:, :3, :3] = Rotation.from_quat(flat[:, 3:7]).as_matrix()
    pose[:, :3, 3] = flat[:, :3]
    return pose.reshape(*values.shape[:-1], 4, 4)


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """K of a pinhole camera with vertical field of view ``fovy`` and square pixels (MuJoCo)."""
    f = height / (2.0 * np.tan(np.deg2rad(fovy_deg) / 2.0))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def opengl_to_opencv_pose(camera_to_world_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world with OpenGL camera axes -> the same camera with OpenCV axes."""
    return np.asarray(camera_to_world_gl, dtype=np.float64) @ OPENGL_TO_OPENCV


def rotate_image_180(pose: np.ndarray) -> np.ndarray:
    """The pose that matches an image rotated by 180 degrees (``np.flip(image, (0, 1))``)
    when the principal point is the image centre."""
    return np.asarray(pose, dtype=np.float64) @ np.diag([-1.0, -1.0, 1.0, 1.0])


def valid_depth_mask(depth: np.ndarray, depth_min: float, depth_max: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > depth_min) & (depth <= depth_max)


def backproject(depth: np.ndarray, intrinsics: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (M, 3) of the pixels in ``mask`` (all pixels if None)."""
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    v, u = np.indices((h, w))
    if mask is not None:
        u, v, z = u[mask], v[mask], depth[mask]
    else:
        u, v, z = u.ravel(), v.ravel(), depth.ravel()
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    x = (u - cx) / fx * z
    y = (v - cy) / fy * z
    return np.stack([x, y, z], axis=-1)


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def crop_mask(points: np.ndarray, low, high) -> np.ndarray:
    return np.all((points >= np.asarray(low)) & (points <= np.asarray(high)), axis=-1)


def farthest_point_indices(points: np.ndarray, n: int) -> np.ndarray:
    """n indices by farthest point sampling (fpsample QuickFPS), starting from point 0.

    The KD-tree height is 7 (buckets of 128 points); fpsample needs 2**height <= the number of
    points, so smaller clouds (more than n, fewer than 128 points) use a lower tree."""
    import fpsample

    height = max(1, min(7, len(points).bit_length() - 1))
    return fpsample.bucket_fps_kdline_sampling(
        np.ascontiguousarray(points, dtype=np.float32), n, height, start_idx=0
    ).astype(np.int64)


def uniform_indices(count: int, n: int, seed: int) -> np.ndarray:
    return np.sort(np.random.default_rng(seed).choice(count, size=n, replace=False))


_warned_few_points: set[str] = set()


def downsample(points: np.ndarray, n: int, method: str = "fps", seed: int = 0, name: str = "camera") -> np.ndarray:
    """Exactly n points. With fewer than n, every point is kept and the list is repeated in
    order (a max-pooling encoder sees the same set); this is logged once per camera."""
    count = len(points)
    if count == 0:
        raise EmptyPointCloudError(f"{name}: no points to sample from")
    if count < n:
        if name not in _warned_few_points:
            _warned_few_points.add(name)
            logger.warning(
                "%s: only %d valid points for a %d-point cloud; repeating points (logged once per camera)",
                name, count, n,
            )  # fmt: skip
        return points[np.arange(n) % count]
    if count == n:
        return points
    if method == "fps":
        index = farthest_point_indices(points[:, :3], n)
    elif method == "uniform":
        index = uniform_indices(count, n, seed)
    else:
        raise ValueError(f"Unknown sampling method {method!r}; choose one of {SAMPLING_METHODS}")
    return points[index]


def rgbd_to_point_cloud(
    depth: np.ndarray,
    calibration: CameraCalibration,
    spec: PointCloudSpec,
    *,
    rgb: np.ndarray | None = None,
    pose: np.ndarray | None = None,
    name: str = "camera",
) -> np.ndarray:
    """One camera's frame -> (num_points, 3 | 6) float32 cloud in the world (or base) frame.

    Args:
        depth: (H, W) metric depth in metres.
        calibration: intrinsics, and extrinsics for a static camera.
        spec: validity range, crop, size and sampling.
        rgb: (H, W, 3) colour, uint8 or float in [0, 1]; needed when ``spec.use_rgb``.
        pose: camera-to-world for this frame (moving cameras); overrides the extrinsics.
        name: camera name used in errors and logs.
    """
    depth = np.asarray(depth)
    if depth.ndim == 3 and 1 in (depth.shape[0], depth.shape[-1]):
        depth = depth.reshape(depth.shape[1:] if depth.shape[0] == 1 else depth.shape[:2])
    if depth.ndim != 2:
        raise PointCloudError(f"{name}: depth must be (H, W), got shape {depth.shape}")
    transform = pose if pose is not None else calibration.extrinsics
    if transform is None:
        raise PointCloudError(f"{name}: no extrinsics in the calibration and no per-frame camera pose")
    transform = check_pose(transform, f"{name} camera pose")
    mask = valid_depth_mask(depth, spec.depth_min, spec.depth_max)
    if not mask.any():
        raise EmptyPointCloudError(f"{name}: no valid depth pixels in ({spec.depth_min}, {spec.depth_max}] m")
    points = transform_points(backproject(depth, calibration.intrinsics, mask), transform)
    if spec.use_rgb:
        if rgb is None:
            raise PointCloudError(f"{name}: use_rgb is set but no colour frame was given")
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != depth.shape:
            raise PointCloudError(f"{name}: colour frame {rgb.shape} does not match depth {depth.shape}")
        colour = rgb[mask].astype(np.float64)
        if np.issubdtype(rgb.dtype, np.integer):
            colour /= 255.0
        points = np.concatenate([points, colour], axis=-1)
    if spec.crop_min is not None:
        inside = crop_mask(points[:, :3], spec.crop_min, spec.crop_max)
        if not inside.any():
            raise EmptyPointCloudError(
                f"{name}: the crop box {spec.crop_min} - {spec.crop_max} leaves no points "
                f"({len(points)} valid points, bounds {points[:, :3].min(0).round(3)} - {points[:, :3].max(0).round(3)})"
            )
        points = points[inside]
    return downsample(points, spec.num_points, spec.sampling, spec.seed, name).astype(np.float32)
