"""The RGB-D -> point-cloud processor step: where camera poses come from, shapes, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from test_geometry import look_at, render_plane

from lerobot_trajfm.geometry import pointcloud as pc
from lerobot_trajfm.processors.rgbd_to_point_cloud import RGBDToPointCloudStep, camera_config_from_features

H, W = 24, 32
K = pc.intrinsics_from_fovy(60.0, H, W)
SPEC = {"num_points": 64, "use_rgb": True, "sampling": "uniform"}


def frames_of_a_plane(pose):
    depth_m = render_plane(K, pose, H, W, point=[0, 0, 0], normal=[0, 0, 1])
    rgb = np.full((3, H, W), 0.5, dtype=np.float32)  # LeRobot layout: (3, H, W) in [0, 1]
    return torch.from_numpy(rgb)[None], torch.from_numpy((depth_m * 1000).astype(np.float32))[None, None]


def test_static_camera_uses_its_calibration_and_ignores_a_stray_pose():
    pose = look_at([0.3, -0.2, 0.8], [0, 0, 0])
    rgb, depth = frames_of_a_plane(pose)
    step = RGBDToPointCloudStep(cameras={"front": {"calibration": {"intrinsics": K.tolist(), "extrinsics": pose.tolist()}, "spec": SPEC}})
    wrong = torch.from_numpy(np.eye(4, dtype=np.float32))[None]
    out = step.observation(
        {"observation.images.front": rgb, "observation.images.front_depth": depth, "observation.camera_pose.front": wrong}
    )
    cloud = out["observation.point_cloud.front"]
    assert cloud.shape == (1, 64, 6) and cloud.dtype == torch.float32
    assert float(cloud[0, :, 2].abs().max()) < 1e-5  # on the table plane z = 0: the calibration was used


def test_moving_camera_pose_from_the_observation_or_from_the_state():
    link = look_at([0.1, 0.2, 0.5], [0.1, 0.25, 0.0])  # tool pose in the base frame
    hand_eye = np.eye(4)
    hand_eye[:3, 3] = [0.0, 0.03, 0.05]  # camera a few cm off the tool
    pose = link @ hand_eye
    rgb, depth = frames_of_a_plane(pose)
    quat = Rotation.from_matrix(link[:3, :3]).as_quat()  # x, y, z, w
    state = np.concatenate([[9.0, 9.0], link[:3, 3], quat, [7.0]]).astype(np.float32)  # link pose at 2..8
    calibration = {"intrinsics": K.tolist(), "extrinsics": None, "hand_eye": hand_eye.tolist(), "link_pose_index": list(range(2, 9))}
    step = RGBDToPointCloudStep(cameras={"wrist": {"calibration": calibration, "spec": SPEC, "moving": True}})
    base = {"observation.images.wrist": rgb, "observation.images.wrist_depth": depth}
    observed = step.observation({**base, "observation.camera_pose.wrist": torch.from_numpy(pose.astype(np.float32))[None]})
    derived = step.observation({**base, "observation.state": torch.from_numpy(state)[None]})
    a, b = observed["observation.point_cloud.wrist"], derived["observation.point_cloud.wrist"]
    assert torch.allclose(a, b, atol=1e-5)
    assert float(b[0, :, 2].abs().max()) < 1e-5
    with pytest.raises(KeyError, match="camera 'wrist' moves but the observation has neither its pose"):
        step.observation(base)


def test_existing_clouds_pass_through_and_leading_axes_are_kept():
    pose = look_at([0.3, -0.2, 0.8], [0, 0, 0])
    rgb, depth = frames_of_a_plane(pose)
    step = RGBDToPointCloudStep(cameras={"front": {"calibration": {"intrinsics": K.tolist(), "extrinsics": pose.tolist()}, "spec": SPEC}})
    given = torch.zeros(1, 64, 6)
    assert step.observation({"observation.point_cloud.front": given})["observation.point_cloud.front"] is given
    stacked = step.observation(
        {"observation.images.front": rgb[None].expand(2, 3, 3, H, W), "observation.images.front_depth": depth[None].expand(2, 3, 1, H, W)}
    )
    assert stacked["observation.point_cloud.front"].shape == (2, 3, 64, 6)
    # channels-last uint8 colour and (H, W, 1) depth, as a robot sends them
    raw = step.observation(
        {
            "observation.images.front": (rgb[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8),
            "observation.images.front_depth": depth[0, 0].numpy()[..., None],
        }
    )
    assert raw["observation.point_cloud.front"].shape == (64, 6)
    assert torch.allclose(raw["observation.point_cloud.front"][:, :3], stacked["observation.point_cloud.front"][0, 0, :, :3])


def test_errors_name_the_camera():
    pose = look_at([0.3, -0.2, 0.8], [0, 0, 0])
    step = RGBDToPointCloudStep(cameras={"front": {"calibration": {"intrinsics": K.tolist(), "extrinsics": pose.tolist()}, "spec": SPEC}})
    with pytest.raises(KeyError, match="camera 'front': observation has no depth 'observation.images.front_depth'"):
        step.observation({"observation.images.front": torch.zeros(1, 3, H, W)})
    with pytest.raises(ValueError, match="static camera needs extrinsics"):
        RGBDToPointCloudStep(cameras={"front": {"calibration": {"intrinsics": K.tolist(), "extrinsics": None}}})
    features = {"observation.images.cam_depth": {"info": {"is_depth_map": True, "calibration": {"intrinsics": K.tolist(), "extrinsics": None}}}}
    with pytest.raises(ValueError, match="camera 'cam'.*neither static extrinsics"):
        camera_config_from_features(features, "cam", pc.PointCloudSpec(use_rgb=False))


def _two_slot_step(on_empty="hold"):
    pose = look_at([0.3, -0.2, 0.8], [0, 0, 0])
    spec = {**SPEC, "crop_min": [-1, -1, -0.05], "crop_max": [1, 1, 0.05]}  # a box around the table plane
    step = RGBDToPointCloudStep(
        cameras={"front": {"calibration": {"intrinsics": K.tolist(), "extrinsics": pose.tolist()}, "spec": spec}}, on_empty=on_empty
    )
    rgb, depth = frames_of_a_plane(pose)
    return step, rgb, depth


def _observation(rgb, depth, empty_slots=(), scale=1.0):
    """Two batch slots (two envs); the slots in ``empty_slots`` see nothing in the crop box."""
    depth = (depth * scale).expand(2, 1, H, W).clone()
    for slot in empty_slots:
        depth[slot] = 5000.0  # 5 m: valid depth, far below the table, outside the box
    return {"observation.images.front": rgb.expand(2, 3, H, W), "observation.images.front_depth": depth}


def test_an_empty_crop_mid_episode_holds_the_slots_last_cloud(caplog):
    step, rgb, depth = _two_slot_step()
    first = step.observation(_observation(rgb, depth))["observation.point_cloud.front"]
    # the camera sees the plane a little differently (a different cloud), but slot 1 sees nothing
    with caplog.at_level("WARNING"):
        second = step.observation(_observation(rgb, depth, empty_slots=(1,), scale=1.001))["observation.point_cloud.front"]
    assert torch.equal(second[1], first[1])  # held
    assert not torch.equal(second[0], first[0])  # slot 0 built afresh
    assert step.held_frames == {"front": 1}
    assert "front: the crop box" in caplog.text and "holding its last cloud" in caplog.text
    second[1].zero_()  # the held copy is not aliased with what the step keeps
    third = step.observation(_observation(rgb, depth, empty_slots=(1,)))["observation.point_cloud.front"]
    assert torch.equal(third[1], first[1]) and step.held_frames == {"front": 2}


def test_after_reset_or_with_on_empty_error_an_empty_frame_is_an_error():
    step, rgb, depth = _two_slot_step()
    step.observation(_observation(rgb, depth))
    step.reset()  # a new episode: nothing to hold
    with pytest.raises(pc.EmptyPointCloudError, match="front: the crop box .* no earlier cloud of camera 'front' to hold"):
        step.observation(_observation(rgb, depth, empty_slots=(0,)))
    strict, rgb, depth = _two_slot_step(on_empty="error")
    strict.observation(_observation(rgb, depth))
    with pytest.raises(pc.EmptyPointCloudError, match="front: the crop box"):
        strict.observation(_observation(rgb, depth, empty_slots=(0,)))
    with pytest.raises(ValueError, match="on_empty must be one of"):
        RGBDToPointCloudStep(cameras={}, on_empty="zeros")
    assert RGBDToPointCloudStep(cameras={}, on_empty="error").get_config()["on_empty"] == "error"
