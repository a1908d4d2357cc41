"""Differential IK for the FR3 with mink: an end-effector pose target -> joint position targets.

One QP per control step (mink's ``solve_ik`` with the ``daqp`` solver): a frame task on the
TCP (``end_effector`` site) plus a weak posture task that keeps the redundant joint near the
start configuration, subject to the FR3 joint position limits (mink ``ConfigurationLimit``
on the model, whose ranges are the FR3's, see :mod:`.scene`) and the FR3 joint velocity
limits (``VelocityLimit``) over the control period. The IK runs on an arm-only copy of the
scene, so the kitchen's free objects are no IK variables.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from .scene import ARM_JOINTS, BASE_BODY, FINGER_JOINTS, FR3_VELOCITY_LIMITS, TCP_SITE, build_ik_model


class DifferentialIK:
    def __init__(self, dt: float, *, posture_cost: float = 1e-2, posture_gain: float = 0.1, solver: str = "daqp") -> None:
        self.dt = float(dt)
        self.model = build_ik_model()
        self.configuration = mink.Configuration(self.model)
        self.solver = solver
        self.tcp_task = mink.FrameTask(TCP_SITE, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
        self.posture_task = mink.PostureTask(self.model, cost=posture_cost, gain=posture_gain)
        self.limits = [
            mink.ConfigurationLimit(self.model, gain=0.95),
            mink.VelocityLimit(self.model, {name: v for name, v in zip(ARM_JOINTS, FR3_VELOCITY_LIMITS, strict=True)}),
        ]
        self._arm_qpos = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._finger_qpos = np.array([self.model.joint(j).qposadr[0] for j in FINGER_JOINTS])
        data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, data)
        base = self.model.body(BASE_BODY).id
        self.base_to_world = np.eye(4)
        self.base_to_world[:3, :3] = data.xmat[base].reshape(3, 3)
        self.base_to_world[:3, 3] = data.xpos[base]

    def reset(self, q_arm: np.ndarray) -> None:
        """Start from the arm's joint positions (kitchen model convention)."""
        q = self.configuration.q.copy()
        q[self._arm_qpos] = q_arm
        q[self._finger_qpos] = 0.0
        self.configuration.update(q)
        self.posture_task.set_target(q)

    @property
    def q_arm(self) -> np.ndarray:
        return self.configuration.q[self._arm_qpos].copy()

    def tcp_pose(self) -> np.ndarray:
        """TCP pose of the IK configuration in the robot base frame."""
        world = self.configuration.get_transform_frame_to_world(TCP_SITE, "site").as_matrix()
        return np.linalg.inv(self.base_to_world) @ world

    def solve(self, target_in_base: np.ndarray, iterations: int = 80) -> np.ndarray:
        """Arm joints that reach ``target_in_base`` from the present IK configuration (a what-if:
        the configuration is restored afterwards)."""
        saved = self.configuration.q.copy()
        try:
            for _ in range(iterations):
                q = self.step(target_in_base)
        finally:
            self.configuration.update(saved)
        return q

    def solve_from(self, q_arm: np.ndarray, target_in_base: np.ndarray, iterations: int = 150) -> np.ndarray:
        """Arm joints that reach ``target_in_base`` from the arm joints ``q_arm`` (a what-if:
        the configuration is restored afterwards)."""
        saved = self.configuration.q.copy()
        q = saved.copy()
        q[self._arm_qpos] = q_arm
        self.configuration.update(q)
        try:
            return self.solve(target_in_base, iterations)
        finally:
            self.configuration.update(saved)

    def tcp_pose_of(self, q_arm: np.ndarray) -> np.ndarray:
        saved = self.configuration.q.copy()
        q = saved.copy()
        q[self._arm_qpos] = q_arm
        self.configuration.update(q)
        pose = self.tcp_pose()
        self.configuration.update(saved)
        return pose

    def step(self, target_in_base: np.ndarray) -> np.ndarray:
        """Move the IK configuration one control period towards the TCP target (base frame);
        return the arm's joint position targets."""
        target = mink.SE3.from_matrix(self.base_to_world @ target_in_base)
        self.tcp_task.set_target(target)
        velocity = mink.solve_ik(
            self.configuration, [self.tcp_task, self.posture_task], self.dt, self.solver,
            damping=1e-6, limits=self.limits,
        )  # fmt: skip
        velocity[self.model.joint(FINGER_JOINTS[0]).dofadr[0]] = 0.0
        velocity[self.model.joint(FINGER_JOINTS[1]).dofadr[0]] = 0.0
        self.configuration.integrate_inplace(velocity, self.dt)
        return self.q_arm
