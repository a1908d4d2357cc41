"""The LeRobotDataset format of the ``franka_fr3`` and ``spot`` robots, and its checks.

A dataset in a robot's format holds, at 20 fps:

- ``observation.state``: float32 (21,), names = the robot's proprioception names;
- ``action``: float32 (7,), names = the 7 end-effector delta action names;
- for each camera ``<cam>`` in (``agentview``, ``eye_in_hand``):
  ``observation.images.<cam>`` (H, W, 3) image or video, and
  ``observation.images.<cam>_depth`` (H, W, 1) with ``info["is_depth_map"] = True`` and
  ``info["calibration"]`` = {"intrinsics": 3x3, "extrinsics": 4x4 | null,
  "pose_feature": key | null, "frame": "base" | "end_effector", ...} (OpenCV camera axes;
  the format of :mod:`lerobot_trajfm.processors.rgbd_to_point_cloud`);
- ``observation.camera_pose.<cam>`` float32 (4, 4) per frame, for a moving camera whose
  calibration is per frame (``"base"`` below) only.

The eye-in-hand camera's calibration comes in one of two frames:

- ``"end_effector"``: ``extrinsics`` is the hand-eye calibration (camera-to-tool); clouds
  built from it are expressed in the tool frame, which needs no per-frame pose and so runs
  through ``lerobot-rollout`` unchanged;
- ``"base"``: ``extrinsics`` is null and ``pose_feature`` names the per-frame camera pose
  ``observation.camera_pose.eye_in_hand``; clouds are in the robot base frame.

Either way the calibration also carries ``"hand_eye"`` (camera-to-tool, 4x4),
``"link_pose_state"`` (the names of the tool pose entries x, y, z, qx, qy, qz, qw in
``observation.state``) and ``"link_pose_index"`` (their indices), so the camera pose of any
frame is ``pose(state[link_pose_index]) @ hand_eye``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.pointcloud import CameraCalibration
from .embodiments import Embodiment

EYE_IN_HAND_FRAMES = ("end_effector", "base")
STATE = "observation.state"
ACTION = "action"
IMAGE = "observation.images.{camera}"
DEPTH = "observation.images.{camera}_depth"
POSE = "observation.camera_pose.{camera}"


class DatasetFormatError(ValueError):
    """A dataset that is not in the robot's format (the message lists every problem)."""


def camera_calibration(emb: Embodiment, camera: str, height: int, width: int, eye_in_hand_frame: str) -> dict:
    """The calibration dict of one camera, as stored in its depth feature's info."""
    if eye_in_hand_frame not in EYE_IN_HAND_FRAMES:
        raise ValueError(f"eye_in_hand_frame must be one of {EYE_IN_HAND_FRAMES}, got {eye_in_hand_frame!r}")
    cam = emb.camera(camera)
    calibration = {
        "intrinsics": cam.intrinsics(height, width).round(10).tolist(),
        "extrinsics": cam.mount.round(10).tolist(),
        "pose_feature": None,
        "frame": "base",
        "convention": "opencv",
        "sensor": cam.sensor,
        "depth_range_m": [cam.min_depth, cam.max_depth],
    }
    if cam.moving:
        calibration["hand_eye"] = cam.mount.round(10).tolist()
        calibration["link_pose_state"] = list(emb.pose_state_names)
        # where those 7 entries (x, y, z, qx, qy, qz, qw) sit in observation.state
        calibration["link_pose_index"] = [emb.state_names.index(n) for n in emb.pose_state_names]
        if eye_in_hand_frame == "base":
            calibration.update(extrinsics=None, pose_feature=POSE.format(camera=camera), frame="base")
        else:
            calibration["frame"] = "end_effector"
    return calibration


def dataset_features(emb: Embodiment, height: int, width: int, *, video: bool, eye_in_hand_frame: str) -> dict:
    """LeRobot features of a dataset in ``emb``'s format (depth as exact float32 metres)."""
    features: dict = {
        STATE: {"dtype": "float32", "shape": (21,), "names": list(emb.state_names)},
        ACTION: {"dtype": "float32", "shape": (7,), "names": list(emb.action_names)},
    }
    for cam in emb.cameras:
        features[IMAGE.format(camera=cam.name)] = {
            "dtype": "video" if video else "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
        features[DEPTH.format(camera=cam.name)] = {
            "dtype": "image",  # float32 metres -> exact TIFF; LeRobot infers the unit "m"
            "shape": (height, width, 1),
            "names": ["height", "width", "channels"],
            "info": {
                "is_depth_map": True,
                "calibration": camera_calibration(emb, cam.name, height, width, eye_in_hand_frame),
            },
        }
        if cam.moving and eye_in_hand_frame == "base":
            # The exact per-frame pose of the generated scene; at deployment (where LeRobot's loop
            # carries no 4x4 feature) the cloud step derives it from the state instead.
            features[POSE.format(camera=cam.name)] = {"dtype": "float32", "shape": (4, 4), "names": None}
    return features


def check_features(emb: Embodiment, features: dict, fps: float, *, source: str | Path) -> dict[str, tuple[int, int]]:
    """Check a dataset's features against ``emb``'s format; return camera -> (H, W).

    Raises :class:`DatasetFormatError` listing every problem found.
    """
    problems: list[str] = []
    if round(float(fps)) != emb.fps:
        problems.append(f"fps is {fps}, {emb.name} runs at {emb.fps} Hz")
    for key, size, names, what in (
        (STATE, 21, emb.state_names, "21-d proprioception"),
        (ACTION, 7, emb.action_names, "7-d end-effector delta action"),
    ):
        ft = features.get(key)
        if ft is None:
            problems.append(f"no '{key}' feature (the robot's {what})")
            continue
        shape = tuple(ft.get("shape", ()))
        if shape != (size,):
            problems.append(f"'{key}' has shape {shape}, the robot's {what} needs ({size},)")
            continue
        got = list(ft.get("names") or [])
        if got and got != list(names):
            missing = [n for n in names if n not in got]
            extra = [n for n in got if n not in names]
            detail = f"missing {missing}, unexpected {extra}" if (missing or extra) else "same names in another order"
            problems.append(f"'{key}' names do not match {emb.name}'s ({detail})")
    shapes: dict[str, tuple[int, int]] = {}
    for cam in emb.cameras:
        image_key, depth_key = IMAGE.format(camera=cam.name), DEPTH.format(camera=cam.name)
        image, depth = features.get(image_key), features.get(depth_key)
        if image is None:
            problems.append(f"missing camera '{cam.name}': no colour feature '{image_key}'")
        elif image.get("dtype") not in ("image", "video") or len(image.get("shape", ())) != 3 or image["shape"][2] != 3:
            problems.append(f"'{image_key}' must be an (H, W, 3) image or video, got {image.get('dtype')} {image.get('shape')}")
        if depth is None:
            problems.append(f"missing camera '{cam.name}': no depth feature '{depth_key}'")
            continue
        info = depth.get("info") or {}
        if depth.get("dtype") not in ("image", "video") or len(depth.get("shape", ())) != 3 or depth["shape"][2] != 1:
            problems.append(f"'{depth_key}' must be an (H, W, 1) depth image or video, got {depth.get('dtype')} {depth.get('shape')}")
            continue
        if not info.get("is_depth_map"):
            problems.append(f"'{depth_key}' is not flagged as a depth map (info.is_depth_map)")
        h, w = int(depth["shape"][0]), int(depth["shape"][1])
        if image is not None and tuple(image.get("shape", ()))[:2] != (h, w):
            problems.append(f"camera '{cam.name}': colour {tuple(image['shape'][:2])} and depth {(h, w)} sizes differ")
        shapes[cam.name] = (h, w)
        calibration = info.get("calibration")
        if not calibration:
            problems.append(f"camera '{cam.name}': '{depth_key}' has no calibration in its info (meta/info.json)")
            continue
        try:
            CameraCalibration.from_dict(calibration)
        except (ValueError, KeyError, TypeError) as error:
            problems.append(f"camera '{cam.name}': bad calibration in '{depth_key}': {error}")
            continue
        pose_key = calibration.get("pose_feature")
        if pose_key is not None:
            pose = features.get(pose_key)
            if pose is None or tuple(pose.get("shape", ())) != (4, 4):
                problems.append(f"camera '{cam.name}': its calibration names the pose feature '{pose_key}', "
                                f"which is {'missing' if pose is None else 'not (4, 4)'}")  # fmt: skip
        elif calibration.get("extrinsics") is None:
            problems.append(f"camera '{cam.name}': calibration has neither extrinsics nor a pose feature")
        stray_pose = POSE.format(camera=cam.name)
        if pose_key is None and stray_pose in features:
            problems.append(f"camera '{cam.name}': its calibration is not per frame, yet the dataset has '{stray_pose}'; "
                            "the cloud builder would use that pose while deployment cannot (drop one of them)")  # fmt: skip
        if cam.moving and pose_key is None and calibration.get("frame") not in ("end_effector",):
            problems.append(f"camera '{cam.name}' moves with the hand: its calibration must be per frame "
                            "(pose_feature) or relative to the end effector (frame 'end_effector')")  # fmt: skip
    if problems:
        raise DatasetFormatError(
            f"{source} is not a {emb.name} dataset:\n  - " + "\n  - ".join(problems)
        )
    return shapes


def camera_pose(calibration: dict, state: np.ndarray, state_names: tuple[str, ...], frame: dict | None = None) -> np.ndarray:
    """Camera-to-base pose (OpenCV axes) of one frame from a camera's calibration."""
    from ..geometry.poses import pose_from_xyz_quat

    pose_key = calibration.get("pose_feature")
    if pose_key is not None and frame is not None and pose_key in frame:
        return np.asarray(frame[pose_key], dtype=np.float64).reshape(4, 4)
    hand_eye = calibration.get("hand_eye")
    if calibration.get("frame") == "end_effector" or (pose_key is not None and hand_eye is not None):
        names = calibration.get("link_pose_state")
        index = [state_names.index(n) for n in names]
        return pose_from_xyz_quat(np.asarray(state, dtype=np.float64)[index]) @ np.asarray(hand_eye or calibration["extrinsics"])
    return np.asarray(calibration["extrinsics"], dtype=np.float64)
