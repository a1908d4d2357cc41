"""Rigid poses (4x4) and the end-effector delta action, on ``scipy.spatial.transform``.

The 6-d delta of the robots' action: ``p_next = p + dp`` and ``R_next = exp([dr]) R`` with
``dp`` and the rotation vector ``dr`` in the base frame. Quaternions are (x, y, z, w) with
w >= 0 (scipy's order, the robots' state layout).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .pointcloud import pose_from_xyz_quat


def make_pose(rotation=None, translation=None) -> np.ndarray:
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = np.asarray(rotation, dtype=np.float64)
    if translation is not None:
        pose[:3, 3] = np.asarray(translation, dtype=np.float64)
    return pose


def invert(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3].T
    out[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return out


def xyz_quat_from_pose(pose: np.ndarray) -> np.ndarray:
    """4x4 -> (x, y, z, qx, qy, qz, qw), w >= 0."""
    quat = Rotation.from_matrix(np.asarray(pose, dtype=np.float64)[:3, :3]).as_quat()
    if quat[3] < 0:
        quat = -quat
    return np.concatenate([np.asarray(pose, dtype=np.float64)[:3, 3], quat])


def look_at(eye, target, up) -> np.ndarray:
    """Camera-to-parent pose (OpenCV axes: x right, y down, z forward) of a camera at ``eye``
    looking at ``target``; ``up`` is the parent-frame direction that appears upwards."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def delta_action(pose_from: np.ndarray, pose_to: np.ndarray) -> np.ndarray:
    """The 6-d delta (dp, rotation vector dr), base frame, that takes ``pose_from`` to ``pose_to``."""
    dp = pose_to[:3, 3] - pose_from[:3, 3]
    dr = Rotation.from_matrix(pose_to[:3, :3] @ pose_from[:3, :3].T).as_rotvec()
    return np.concatenate([dp, dr])


def apply_delta(pose: np.ndarray, delta) -> np.ndarray:
    """Inverse of :func:`delta_action`."""
    delta = np.asarray(delta, dtype=np.float64)
    return make_pose(Rotation.from_rotvec(delta[3:6]).as_matrix() @ pose[:3, :3], pose[:3, 3] + delta[:3])


def rotation_z(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()


def rotation_y(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix()


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` (rad) about the unit ``axis``."""
    return Rotation.from_rotvec(np.asarray(axis, dtype=np.float64) * angle).as_matrix()


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll) (scipy's extrinsic "xyz")."""
    return Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()


def rotvec_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """log(R) as a rotation vector (axis * angle, rad)."""
    return Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_rotvec()


def matrix_from_rotvec(rotvec) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()


__all__ = ["apply_delta", "delta_action", "invert", "look_at", "make_pose", "matrix_from_rotvec", "pose_from_xyz_quat",
           "rotation_about", "rotation_y", "rotation_z", "rotvec_from_matrix", "rpy", "xyz_quat_from_pose"]  # fmt: skip
