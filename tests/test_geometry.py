"""Point-cloud geometry against scenes with known answers (analytically ray-cast depth maps)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from lerobot_trajfm.geometry import pointcloud as pc


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes: x right, y down, z forward) looking from eye to target."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def camera_rays(K, pose, h, w):
    """World-frame ray origin and directions scaled so that the ray parameter is z-depth."""
    v, u = np.indices((h, w))
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float64)
    d_cam = pix @ np.linalg.inv(K).T  # z component is 1
    return pose[:3, 3], d_cam @ pose[:3, :3].T


def render_plane(K, pose, h, w, point, normal):
    origin, dirs = camera_rays(K, pose, h, w)
    normal = np.asarray(normal, dtype=np.float64)
    denom = dirs @ normal
    with np.errstate(divide="ignore"):
        t = ((np.asarray(point) - origin) @ normal) / denom
    t[(t <= 0) | ~np.isfinite(t)] = 0.0
    return t.reshape(h, w)


def render_box(K, pose, h, w, low, high):
    """z-depth of an axis-aligned box (slab method); 0 where a ray misses it."""
    origin, dirs = camera_rays(K, pose, h, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(low) - origin) / dirs
        t2 = (np.asarray(high) - origin) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, 0.0).reshape(h, w)


def distance_to_box_surface(points, low, high):
    low, high = np.asarray(low), np.asarray(high)
    centre, half = (low + high) / 2, (high - low) / 2
    q = np.abs(points - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0)
    return np.abs(outside + inside)


SPEC_ALL = dict(depth_max=100.0, use_rgb=False)


def full_cloud(depth, calibration, pose=None, **spec):
    """Every valid pixel, no down-sampling (num_points = number of valid pixels)."""
    s = pc.PointCloudSpec(num_points=1, **{**SPEC_ALL, **spec})
    mask = pc.valid_depth_mask(depth, s.depth_min, s.depth_max)
    s.num_points = int(mask.sum())
    return pc.rgbd_to_point_cloud(depth, calibration, s, pose=pose).astype(np.float64)


def test_intrinsics_from_fovy():
    K = pc.intrinsics_from_fovy(90.0, 100, 200)
    assert K[0, 0] == pytest.approx(50.0) and K[1, 1] == pytest.approx(50.0)
    assert (K[0, 2], K[1, 2]) == (99.5, 49.5)


def test_fronto_parallel_plane_at_known_depth():
    h, w = 48, 64
    K = pc.intrinsics_from_fovy(60.0, h, w)
    pose = look_at([0.2, -0.1, 1.5], [0.2, -0.1, 0.0], up=(0, 1, 0))  # looking straight down
    depth = render_plane(K, pose, h, w, point=[0, 0, 0.25], normal=[0, 0, 1])
    assert np.allclose(depth, 1.25)
    cloud = full_cloud(depth, pc.CameraCalibration(K, pose))
    assert cloud.shape == (h * w, 3)
    assert np.allclose(cloud[:, 2], 0.25, atol=1e-6)
    # footprint: half-width = depth * (W - 1) / 2 / f around the camera's x, y
    half_x = 1.25 * ((w - 1) / 2) / K[0, 0]
    assert cloud[:, 0].min() == pytest.approx(0.2 - half_x) and cloud[:, 0].max() == pytest.approx(0.2 + half_x)


def test_tilted_plane_seen_from_an_arbitrary_pose():
    h, w = 60, 80
    K = pc.intrinsics_from_fovy(45.0, h, w)
    pose = look_at([1.0, -0.8, 0.9], [0.0, 0.1, 0.0])
    normal = np.array([0.2, -0.3, 1.0])
    normal /= np.linalg.norm(normal)
    point = np.array([0.05, 0.0, 0.1])
    depth = render_plane(K, pose, h, w, point, normal)
    cloud = full_cloud(depth, pc.CameraCalibration(K, pose))
    assert len(cloud) > 0.9 * h * w
    assert np.abs((cloud - point) @ normal).max() < 1e-6  # float32 output


@pytest.fixture
def two_view_box():
    low, high = np.array([-0.1, -0.05, 0.0]), np.array([0.1, 0.15, 0.12])
    h, w = 480, 640
    K = pc.intrinsics_from_fovy(50.0, h, w)
    views = {
        "agent": look_at([0.45, -0.35, 0.4], [0.0, 0.05, 0.05]),
        "wrist": look_at([-0.2, 0.3, 0.35], [0.0, 0.05, 0.06]),
    }
    depths = {name: render_box(K, pose, h, w, low, high) for name, pose in views.items()}
    return low, high, K, views, depths


def test_box_seen_by_two_cameras_coincides_in_the_world_frame(two_view_box):
    low, high, K, views, depths = two_view_box
    clouds = {name: full_cloud(depths[name], pc.CameraCalibration(K, views[name])) for name in views}
    for name, cloud in clouds.items():
        assert len(cloud) > 20000, name
        # every point of both clouds lies on the same box surface: < 1 mm (really ~1e-7, float32)
        assert distance_to_box_surface(cloud, low, high).max() < 1e-3, name
    # both see the top face, and their top-face points cover the same face
    tops = {n: c[np.abs(c[:, 2] - high[2]) < 1e-6] for n, c in clouds.items()}
    for name, top in tops.items():
        assert len(top) > 5000, name
        assert np.allclose(top[:, :2].min(0), low[:2], atol=5e-3) and np.allclose(top[:, :2].max(0), high[:2], atol=5e-3)
    # nearest neighbours across the two views: well under a millimetre on average at this density
    from scipy.spatial import cKDTree

    nn, _ = cKDTree(tops["wrist"]).query(tops["agent"])
    assert np.median(nn) < 1e-3


def test_a_wrong_extrinsic_is_caught(two_view_box):
    low, high, K, views, depths = two_view_box
    wrong = views["wrist"].copy()
    wrong[:3, :3] = wrong[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL axes passed as OpenCV
    cloud = full_cloud(depths["wrist"], pc.CameraCalibration(K, wrong))
    assert distance_to_box_surface(cloud, low, high).max() > 0.05


def test_opengl_pose_conversion_and_180_degree_image_rotation(two_view_box):
    low, high, K, views, depths = two_view_box
    pose_cv = views["agent"]
    pose_gl = pose_cv @ pc.OPENGL_TO_OPENCV  # the same camera with OpenGL axes
    assert np.allclose(pc.opengl_to_opencv_pose(pose_gl), pose_cv)
    # an image rotated by 180 degrees (as MetaWorld's corner2 is shown) with the matching pose
    flipped = np.flip(depths["agent"], (0, 1))
    a = full_cloud(depths["agent"], pc.CameraCalibration(K, pose_cv))
    b = full_cloud(flipped, pc.CameraCalibration(K, pc.rotate_image_180(pose_cv)))
    assert np.allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=1e-6)


def test_invalid_depth_is_dropped():
    K = pc.intrinsics_from_fovy(60.0, 4, 4)
    depth = np.full((4, 4), 1.0)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3], depth[1, 0] = 0.0, np.nan, 0.01, 50.0, np.inf
    mask = pc.valid_depth_mask(depth, depth_min=0.01, depth_max=10.0)
    assert mask.sum() == 11 and not mask[0].any() and not mask[1, 0]
    cloud = full_cloud(depth, pc.CameraCalibration(K, np.eye(4)), depth_max=10.0)
    assert len(cloud) == 11 and np.allclose(cloud[:, 2], 1.0)


def test_crop_and_empty_crop_error():
    h, w = 32, 32
    K = pc.intrinsics_from_fovy(60.0, h, w)
    pose = look_at([0, 0, 1.0], [0, 0, 0], up=(0, 1, 0))
    depth = render_plane(K, pose, h, w, [0, 0, 0], [0, 0, 1])
    spec = pc.PointCloudSpec(num_points=64, crop_min=(-0.1, -0.1, -0.01), crop_max=(0.1, 0.1, 0.01), use_rgb=False)
    cloud = pc.rgbd_to_point_cloud(depth, pc.CameraCalibration(K, pose), spec, name="top")
    assert cloud.shape == (64, 3) and np.abs(cloud[:, :2]).max() <= 0.1
    empty = pc.PointCloudSpec(num_points=64, crop_min=(5, 5, 5), crop_max=(6, 6, 6), use_rgb=False)
    with pytest.raises(pc.PointCloudError, match="top: the crop box"):
        pc.rgbd_to_point_cloud(depth, pc.CameraCalibration(K, pose), empty, name="top")
    with pytest.raises(pc.PointCloudError, match="no valid depth"):
        pc.rgbd_to_point_cloud(np.zeros((h, w)), pc.CameraCalibration(K, pose), spec, name="top")


def test_rgb_channels_follow_their_pixels():
    h, w = 8, 8
    K = pc.intrinsics_from_fovy(60.0, h, w)
    depth = np.ones((h, w))
    rgb = np.zeros((h, w, 3), dtype=np.uint8)
    rgb[:, : w // 2, 0] = 255  # left half red
    spec = pc.PointCloudSpec(num_points=h * w, use_rgb=True)
    cloud = pc.rgbd_to_point_cloud(depth, pc.CameraCalibration(K, np.eye(4)), spec, rgb=rgb)
    assert cloud.shape == (64, 6)
    left = cloud[:, 0] < 0  # camera x to the left of the principal point
    assert np.all(cloud[left, 3] == 1.0) and np.all(cloud[~left, 3] == 0.0)


def test_farthest_point_sampling_is_deterministic_and_spread():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, size=(5000, 3))
    a = pc.downsample(points, 256, "fps")
    b = pc.downsample(points, 256, "fps")
    assert np.array_equal(a, b) and len(np.unique(a, axis=0)) == 256
    # FPS covers the cube better than the same number of uniform samples
    def coverage(sample):
        return np.sqrt(((points[:, None] - sample[None]) ** 2).sum(-1)).min(1).max()

    u = pc.downsample(points, 256, "uniform", seed=1)
    assert np.array_equal(u, pc.downsample(points, 256, "uniform", seed=1))
    assert coverage(a) < coverage(u)


def test_too_few_points_repeat_deterministically_and_log_once(caplog):
    points = np.arange(30, dtype=np.float64).reshape(10, 3)
    with caplog.at_level(logging.WARNING):
        out = pc.downsample(points, 25, "fps", name="sparse_cam")
        again = pc.downsample(points, 25, "fps", name="sparse_cam")
    assert out.shape == (25, 3) and np.array_equal(out, again)
    assert not np.any(np.all(out == 0, axis=1)[1:])  # no zero padding (row 0 is a real point)
    assert {tuple(p) for p in out} == {tuple(p) for p in points}
    assert sum("sparse_cam: only 10 valid points" in r.message for r in caplog.records) == 1


def test_spec_validation():
    with pytest.raises(ValueError, match="sampling"):
        pc.PointCloudSpec(sampling="random")
    with pytest.raises(ValueError, match="together"):
        pc.PointCloudSpec(crop_min=(0, 0, 0))
    with pytest.raises(ValueError, match="empty crop"):
        pc.PointCloudSpec(crop_min=(0, 0, 0), crop_max=(1, 0, 1))
    with pytest.raises(ValueError, match="rigid"):
        pc.check_pose(np.ones((4, 4)))
