"""Serial-chain forward kinematics and a damped-least-squares IK (numpy + scipy rotations).

Used by the synthetic dataset generator so that joint positions, joint velocities, the
end-effector pose in the proprioception, the eye-in-hand camera pose and the delta actions
of a generated episode all describe one and the same arm motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.poses import rotation_about, rotvec_from_matrix


@dataclass(frozen=True)
class Joint:
    """A revolute joint: a fixed ``origin`` (4x4, from the previous joint frame, URDF style)
    followed by a rotation of q about ``axis`` (unit, in the joint frame)."""

    name: str
    origin: np.ndarray
    axis: tuple[float, float, float]
    lower: float
    upper: float


@dataclass(frozen=True)
class Chain:
    """Base -> joints -> ``tool`` (fixed, from the last joint frame to the tool frame)."""

    joints: tuple[Joint, ...]
    tool: np.ndarray
    neutral: tuple[float, ...]
    base: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints])

    def _frames(self, q: np.ndarray):
        pose = self.base.copy()
        axes, origins = [], []
        for joint, angle in zip(self.joints, q, strict=True):
            pose = pose @ joint.origin
            axis = np.asarray(joint.axis, dtype=np.float64)
            axes.append(pose[:3, :3] @ axis)
            origins.append(pose[:3, 3].copy())
            rot = np.eye(4)
            rot[:3, :3] = rotation_about(axis, angle)
            pose = pose @ rot
        return pose @ self.tool, np.array(axes), np.array(origins)

    def forward(self, q) -> np.ndarray:
        """Tool pose (4x4) in the base frame."""
        return self._frames(np.asarray(q, dtype=np.float64))[0]

    def jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(tool pose, 6 x dof geometric Jacobian [linear; angular] in the base frame)."""
        tool, axes, origins = self._frames(np.asarray(q, dtype=np.float64))
        linear = np.cross(axes, tool[:3, 3] - origins)
        return tool, np.concatenate([linear.T, axes.T], axis=0)

    def inverse(
        self,
        target: np.ndarray,
        q0,
        *,
        iterations: int = 200,
        damping: float = 0.05,
        tol_pos: float = 1e-5,
        tol_rot: float = 1e-4,
        nullspace_gain: float = 0.1,
    ) -> tuple[np.ndarray, float, float]:
        """Joint positions reaching ``target`` (4x4), starting from ``q0``, within joint limits.

        Returns (q, position error m, rotation error rad) of the best iterate. Redundant
        chains are pulled towards ``neutral`` in the Jacobian's null space.
        """
        q = np.clip(np.asarray(q0, dtype=np.float64), self.lower, self.upper)
        neutral = np.asarray(self.neutral, dtype=np.float64)
        best = (q.copy(), np.inf, np.inf)
        for _ in range(iterations):
            pose, jac = self.jacobian(q)
            err = np.concatenate([target[:3, 3] - pose[:3, 3], rotvec_from_matrix(target[:3, :3] @ pose[:3, :3].T)])
            ep, er = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if ep + er < best[1] + best[2]:
                best = (q.copy(), ep, er)
            if ep < tol_pos and er < tol_rot:
                break
            jjt = jac @ jac.T + damping**2 * np.eye(6)
            step = jac.T @ np.linalg.solve(jjt, err)
            if self.dof > 6:
                pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
                step += (np.eye(self.dof) - pinv @ jac) @ (nullspace_gain * (neutral - q))
            scale = max(1.0, float(np.abs(step).max()) / 0.2)  # at most 0.2 rad per iteration
            q = np.clip(q + step / scale, self.lower, self.upper)
        return best
