"""Small rigid-transform helpers (numpy only): rotations, quaternions, rotation vectors, look-at.

Conventions: 4x4 homogeneous transforms ``T_a_b`` map points from frame b to frame a;
quaternions are (x, y, z, w) with w >= 0; rotation vectors are axis * angle (radians).
Camera poses use OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

from ..geometry.pointcloud import pose_from_xyz_quat  # noqa: F401  (re-exported: one implementation)


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def axis_angle(axis, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` about the unit ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def transform(rotation=None, translation=None) -> np.ndarray:
    out = np.eye(4)
    if rotation is not None:
        out[:3, :3] = rotation
    if translation is not None:
        out[:3, 3] = translation
    return out


def invert(pose: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3].T
    out[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return out


def rotvec_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """log(R) as a rotation vector; exact up to angle pi."""
    rotation = np.asarray(rotation, dtype=np.float64)
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if np.pi - angle < 1e-6:
        # Near pi: axis from the largest diagonal term of (R + I) / 2.
        m = (rotation + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(m)))
        axis = m[:, i] / np.sqrt(m[i, i])
        return axis / np.linalg.norm(axis) * angle
    w = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return w / (2.0 * np.sin(angle)) * angle


def matrix_from_rotvec(rotvec) -> np.ndarray:
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    return axis_angle(rotvec / angle, angle)


def quat_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """(x, y, z, w), w >= 0."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def matrix_from_quat(quat) -> np.ndarray:
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )




def xyz_quat_from_pose(pose: np.ndarray) -> np.ndarray:
    return np.concatenate([pose[:3, 3], quat_from_matrix(pose[:3, :3])])


def look_at(eye, target, up) -> np.ndarray:
    """Camera-to-parent pose (OpenCV axes) of a camera at ``eye`` looking at ``target``;
    ``up`` is the parent-frame direction that appears upwards in the image."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return transform(np.stack([x, y, z], axis=1), eye)


def delta_action(pose_from: np.ndarray, pose_to: np.ndarray) -> np.ndarray:
    """The 6-d end-effector delta (translation, rotation vector) that takes ``pose_from`` to
    ``pose_to``, both expressed in the base frame: p_to = p_from + dp, R_to = exp(dr) R_from."""
    dp = pose_to[:3, 3] - pose_from[:3, 3]
    dr = rotvec_from_matrix(pose_to[:3, :3] @ pose_from[:3, :3].T)
    return np.concatenate([dp, dr])


def apply_delta(pose: np.ndarray, delta) -> np.ndarray:
    """Inverse of :func:`delta_action`."""
    delta = np.asarray(delta, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = matrix_from_rotvec(delta[3:6]) @ pose[:3, :3]
    out[:3, 3] = pose[:3, 3] + delta[:3]
    return out
