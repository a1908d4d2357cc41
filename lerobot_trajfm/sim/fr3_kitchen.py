"""The Franka FR3 in the Franka Kitchen, closed loop in MuJoCo, with a two-phase task.

:class:`FR3KitchenSim` is the simulation behind both ``--robot.type=franka_fr3
--robot.backend=sim`` (``lerobot-rollout``) and ``--env.type=fr3_kitchen_rgbd``
(``lerobot-eval``). It speaks the ``franka_fr3`` interface in SI units:

- state (21-d): joint positions (rad, Franka's joint convention), joint velocities (rad/s)
  and the TCP pose (x, y, z, qx, qy, qz, qw) in the robot base frame (``panda0_link0``);
- action (7-d, per 1/20 s control step): TCP translation (m) and rotation vector (rad) in
  the base frame, gripper 0 (open) .. 1 (closed). The deltas move a commanded TCP pose,
  ``p_cmd += dp``, ``R_cmd = exp([dr]) R_cmd`` (kept within 5 cm / 0.3 rad of the measured
  pose, so a blocked arm does not wind up); differential IK with mink (:mod:`.ik`) turns it
  into joint position targets within the FR3's joint position and velocity limits, which
  the joint servos track over 25 physics steps of 2 ms (interpolated);
- cameras: ``agentview`` (static, D435-like) and ``eye_in_hand`` (on the hand, D405-like),
  RGB uint8 and depth float32 metres with 0 outside the sensor's range.

The task (``microwave-kettle``): S1, open the microwave door at least to Franka Kitchen's goal
angle (-0.75 rad); S2, grasp the kettle and place it on the top-left burner (Franka
Kitchen's goal position, see :func:`phase_success`). The initial state is randomised per seed
(:func:`sample_task`). Nothing here imports LeRobot.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.pointcloud import intrinsics_from_fovy, opengl_to_opencv_pose
from ..geometry.poses import apply_delta, invert, make_pose, xyz_quat_from_pose
from ..robots.embodiments import CameraMount
from .ik import DifferentialIK
from .scene import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    BASE_BODY,
    FINGER_ACTUATORS,
    FINGER_JOINTS,
    FINGER_OPEN,
    KITCHEN_CAMERAS,
    ROBOT_BODIES,
    SERVO_KP,
    SERVO_KV,
    TCP_SITE,
    build_model,
    fr3_to_kitchen,
    kitchen_to_fr3,
    make_renderer,
)

TASK = "microwave-kettle"
TASKS = {TASK: "open the microwave door, then put the kettle on the top left burner"}
CONTROL_DT = 0.05  # 20 Hz
MAX_STEPS = 400  # 20 s per episode
# Franka Kitchen's own goals and threshold (gymnasium_robotics/envs/franka_kitchen/kitchen_env.py)
MICROWAVE_GOAL = -0.75  # OBS_ELEMENT_GOALS["microwave"] (rad)
KETTLE_GOAL = np.array([-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06])  # OBS_ELEMENT_GOALS["kettle"]: xyz, quat wxyz
BONUS_THRESH = 0.3
TOP_LEFT_BURNER = "Burner 4"
# Placement on top of the kitchen's 7-d threshold (which alone accepts a kettle held 20 cm
# above the burner): resting on the burner (centre within 10 cm, height within 3 cm of the
# goal), upright (tilt < 15 deg) and let go (no part of the robot touches it), for
# PLACE_HOLD_STEPS control steps in a row.
PLACE_XY_TOL = 0.10
PLACE_Z_TOL = 0.03
PLACE_TILT_DEG = 15.0
PLACE_HOLD_STEPS = 20  # ... for 1 s in a row (a kettle dragged by the retreating hand fails)
COMMAND_WINDUP = (0.05, 0.3)  # max distance (m, rad) of the commanded TCP pose from the measured one

# Neutral start (Franka convention): the hand above the stove, pointing down.
HOME_Q = np.array([0.45, -0.35, 0.05, -2.25, 0.05, 1.95, 0.85])


@dataclass(frozen=True)
class TaskParams:
    """The randomised initial configuration of one episode."""

    seed: int
    q_start: tuple[float, ...]  # FR3 joint positions (Franka convention)
    kettle_xy: tuple[float, float]  # world frame (m)
    kettle_yaw: float  # rad, about world z
    microwave_shift: float  # microwave body shift along the counter (world x, m)
    microwave_angle: float  # initial door angle (rad, 0 = closed, negative = open)

    def to_dict(self) -> dict:
        return asdict(self)


# Ranges of the randomisation (documented in docs/robots.md).
KETTLE_X = (-0.32, -0.20)
KETTLE_Y = (0.36, 0.44)
KETTLE_YAW = (-0.5, 0.5)
MICROWAVE_SHIFT = (-0.05, 0.02)
MICROWAVE_ANGLE = (-0.15, 0.0)
START_JOINT_NOISE = 0.1


def sample_task(seed: int) -> TaskParams:
    """Episode ``seed``'s initial configuration (numpy's SeedSequence: independent of anything else)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 8]))
    q = HOME_Q + rng.uniform(-START_JOINT_NOISE, START_JOINT_NOISE, 7)
    return TaskParams(
        seed=int(seed),
        q_start=tuple(float(v) for v in q),
        kettle_xy=(float(rng.uniform(*KETTLE_X)), float(rng.uniform(*KETTLE_Y))),
        kettle_yaw=float(rng.uniform(*KETTLE_YAW)),
        microwave_shift=float(rng.uniform(*MICROWAVE_SHIFT)),
        microwave_angle=float(rng.uniform(*MICROWAVE_ANGLE)),
    )


def check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"unknown FR3 kitchen task {task!r}; available: {sorted(TASKS)}")
    return task


class FR3KitchenSim:
    """One FR3 kitchen simulation (not thread-safe; one per env / robot)."""

    def __init__(
        self,
        task: str = TASK,
        cameras: tuple[CameraMount, ...] = KITCHEN_CAMERAS,
        image_height: int = 96,
        image_width: int = 128,
        *,
        fast_render: bool = True,
        render: bool = True,
        max_steps: int = MAX_STEPS,
    ) -> None:
        self.task = check_task(task)
        self.description = TASKS[task]
        self.mounts = {c.name: c for c in cameras}
        self.image_height, self.image_width = int(image_height), int(image_width)
        self.fast_render = fast_render
        self.max_steps = int(max_steps)
        self.model = build_model(tuple(cameras), fast_render=fast_render)
        self.data = mujoco.MjData(self.model)
        self.substeps = int(round(CONTROL_DT / self.model.opt.timestep))
        m = self.model
        self._arm_qpos = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._arm_dof = np.array([m.joint(j).dofadr[0] for j in ARM_JOINTS])
        self._finger_qpos = np.array([m.joint(j).qposadr[0] for j in FINGER_JOINTS])
        self._arm_act = np.array([m.actuator(a).id for a in ARM_ACTUATORS])
        self._finger_act = np.array([m.actuator(a).id for a in FINGER_ACTUATORS])
        self._tcp = m.site(TCP_SITE).id
        self._base = m.body(BASE_BODY).id
        self._kettle_joint = m.joint("kettle")
        self._kettle_body = m.body("kettle").id
        self._microwave_joint = m.joint("microwave")
        self._microwave_body = m.body("microwave").id
        self._microwave_pos0 = m.body_pos[self._microwave_body].copy()
        robot_bodies = {m.body(b).id for b in ROBOT_BODIES}
        self._robot_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_bodies}
        self._kettle_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] in (self._kettle_body, self._kettle_body + 1)}
        self._burner = m.body(TOP_LEFT_BURNER).id
        self._camera_ids = {name: m.camera(name).id for name in self.mounts}
        self._intrinsics = {
            name: intrinsics_from_fovy(c.fovy_deg, self.image_height, self.image_width) for name, c in self.mounts.items()
        }
        self.ik = DifferentialIK(CONTROL_DT)
        self._renderer = make_renderer(m, self.image_height, self.image_width, fast_render=fast_render) if render else None
        self.params: TaskParams | None = None
        self.steps = 0
        self.s1_step: int | None = None
        self.s2_step: int | None = None
        self._placed_for = 0
        self._q_target = np.zeros(7)
        self._cmd = np.eye(4)
        self._gripper = 0.0

    # ----- episode -----
    def reset(self, seed: int) -> None:
        params = sample_task(seed)
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, 0)
        m.body_pos[self._microwave_body] = self._microwave_pos0 + np.array([params.microwave_shift, 0.0, 0.0])
        d.qpos[self._microwave_joint.qposadr[0]] = params.microwave_angle
        k = self._kettle_joint.qposadr[0]
        d.qpos[k : k + 2] = params.kettle_xy
        quat = Rotation.from_rotvec([0.0, 0.0, params.kettle_yaw]).as_quat()  # xyzw
        d.qpos[k + 3 : k + 7] = [quat[3], quat[0], quat[1], quat[2]]
        q_arm = fr3_to_kitchen(params.q_start)
        d.qpos[self._arm_qpos] = q_arm
        d.qpos[self._finger_qpos] = FINGER_OPEN
        d.qvel[:] = 0.0
        d.ctrl[self._arm_act] = q_arm
        d.ctrl[self._finger_act] = FINGER_OPEN
        mujoco.mj_forward(m, d)
        # let the kettle settle on the stove (arm held in place)
        for _ in range(100):
            mujoco.mj_step(m, d)
        d.qpos[self._arm_qpos] = q_arm
        d.qvel[self._arm_dof] = 0.0
        mujoco.mj_forward(m, d)
        self.ik.reset(q_arm)
        self._q_target = q_arm.copy()
        self._cmd = self.tcp_pose()
        self._gripper = 0.0
        self.params = params
        self.steps = 0
        self.s1_step = self.s2_step = None
        self._placed_for = 0
        self._kettle_start = self.kettle_pose()[:3].copy()  # where the kettle settled: progress 0 of S2

    def step(self, action: np.ndarray) -> None:
        """One 20 Hz control step with a 7-d action (already validated and limited)."""
        action = np.asarray(action, dtype=np.float64).reshape(7)
        measured = self.tcp_pose()
        cmd = apply_delta(self._cmd, action[:6])
        self._cmd = _limit_windup(cmd, measured, *COMMAND_WINDUP)
        q_new = self.ik.step(self._cmd)
        q_old = self._q_target
        self._gripper = float(np.clip(action[6], 0.0, 1.0))
        d = self.data
        d.ctrl[self._finger_act] = FINGER_OPEN * (1.0 - self._gripper)
        # PD servo with velocity feed-forward: a position actuator's force is kp (ctrl - q) - kv dq,
        # so ctrl = q_ref + (kv / kp) dq_ref gives kp (q_ref - q) + kv (dq_ref - dq).
        feedforward = SERVO_KV / SERVO_KP * (q_new - q_old) / CONTROL_DT
        for i in range(1, self.substeps + 1):
            d.ctrl[self._arm_act] = q_old + (q_new - q_old) * (i / self.substeps) + feedforward
            mujoco.mj_step(self.model, d)
        self._q_target = q_new
        self.steps += 1
        s = self.phase_success()
        if s["s1"] and self.s1_step is None:
            self.s1_step = self.steps
        # S2 counts once the kettle has stayed placed (and untouched) for PLACE_HOLD_STEPS steps
        # in a row: a kettle dragged along by the retreating hand is not placed.
        self._placed_for = self._placed_for + 1 if s["s2"] else 0
        if self._placed_for >= PLACE_HOLD_STEPS and self.s1_step is not None and self.s2_step is None:
            self.s2_step = self.steps

    @property
    def done(self) -> bool:
        return self.success or self.steps >= self.max_steps

    @property
    def success(self) -> bool:
        """Overall success: S1 then S2 (S2 counts only once S1 was reached)."""
        return self.s2_step is not None

    @property
    def s1(self) -> bool:
        return self.s1_step is not None

    # ----- scene state -----
    def microwave_angle(self) -> float:
        return float(self.data.qpos[self._microwave_joint.qposadr[0]])

    def kettle_pose(self) -> np.ndarray:
        """Kettle position (world) + quaternion (w, x, y, z), as Franka Kitchen observes it."""
        k = self._kettle_joint.qposadr[0]
        return self.data.qpos[k : k + 7].copy()

    def kettle_touched_by_robot(self) -> bool:
        """Whether any part of the robot (fingers, hand, links) touches the kettle."""
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            pair = {int(c.geom1), int(c.geom2)}
            if pair & self._robot_geoms and pair & self._kettle_geoms:
                return True
        return False

    def arm_collisions(self, q_arm: np.ndarray, *, microwave_angle: float | None = None, kettle: bool = False) -> int:
        """How many contacts the arm (links and hand) would have with the kitchen (the kettle
        left out, unless ``kettle``) or with itself at joint positions ``q_arm`` (kitchen
        convention), the rest of the scene as it is now, or with the microwave door at
        ``microwave_angle``: a what-if on a scratch copy of the state, for planning."""
        m = self.model
        if getattr(self, "_scratch", None) is None:
            self._scratch = mujoco.MjData(m)
            robot = {m.body(b).id for b in ROBOT_BODIES}
            self._robot_geom = np.array([m.geom_bodyid[g] in robot for g in range(m.ngeom)])
            kettle = {self._kettle_body, self._kettle_body + 1}
            self._env_geom = np.array([not self._robot_geom[g] and m.geom_bodyid[g] not in kettle for g in range(m.ngeom)])
            self._kettle_geom = np.array([m.geom_bodyid[g] in kettle for g in range(m.ngeom)])
        scratch = self._scratch
        scratch.qpos[:] = self.data.qpos
        scratch.qpos[self._arm_qpos] = q_arm
        if microwave_angle is not None:
            scratch.qpos[self._microwave_joint.qposadr[0]] = microwave_angle
        mujoco.mj_fwdPosition(m, scratch)
        g1, g2 = scratch.contact.geom1[: scratch.ncon], scratch.contact.geom2[: scratch.ncon]
        obstacle = (self._env_geom | self._kettle_geom) if kettle else self._env_geom
        hits = (self._robot_geom[g1] & obstacle[g2]) | (self._robot_geom[g2] & obstacle[g1])
        hits |= self._robot_geom[g1] & self._robot_geom[g2]  # the arm into itself (e.g. the forearm into the base)
        return int(np.count_nonzero(hits))

    def phase_success(self) -> dict:
        """Scene-state tests of both phases (now, not latched)."""
        s1 = self.microwave_angle() <= MICROWAVE_GOAL
        kettle = self.kettle_pose()
        quat_err = min(np.linalg.norm(kettle[3:] - KETTLE_GOAL[3:]), np.linalg.norm(-kettle[3:] - KETTLE_GOAL[3:]))
        kitchen = float(np.sqrt(np.sum((kettle[:3] - KETTLE_GOAL[:3]) ** 2) + quat_err**2)) < BONUS_THRESH
        burner = self.data.xpos[self._burner]
        on_burner = np.linalg.norm(kettle[:2] - burner[:2]) < PLACE_XY_TOL and abs(kettle[2] - KETTLE_GOAL[2]) < PLACE_Z_TOL
        up = Rotation.from_quat([kettle[4], kettle[5], kettle[6], kettle[3]]).apply([0.0, 0.0, 1.0])
        upright = up[2] > np.cos(np.deg2rad(PLACE_TILT_DEG))
        s2 = bool(kitchen and on_burner and upright and not self.kettle_touched_by_robot())
        return {"s1": bool(s1), "s2": s2}

    def progress(self) -> float:
        """Graded task progress in [0, 1], for budgets where no episode succeeds: before S1 the
        door's share of its goal angle, ``0.5 * clip(angle / MICROWAVE_GOAL, 0, 1)`` (< 0.5 until
        S1); from S1 on ``0.5 + 0.45 * clip(1 - d / d0, 0, 1)`` with ``d`` the kettle's distance to
        Franka Kitchen's kettle goal now and ``d0`` at reset (the kettle counts only after S1, as S2
        does); 1.0 at overall success. So ``>= 0.5`` iff S1 was reached, ``1`` iff the task was."""
        if self.success:
            return 1.0
        if not self.s1:
            return 0.5 * float(np.clip(self.microwave_angle() / MICROWAVE_GOAL, 0.0, 1.0))
        d0 = float(np.linalg.norm(self._kettle_start - KETTLE_GOAL[:3]))
        d = float(np.linalg.norm(self.kettle_pose()[:3] - KETTLE_GOAL[:3]))
        return 0.5 + 0.45 * float(np.clip(1.0 - d / max(d0, 1e-6), 0.0, 1.0))

    def info(self) -> dict:
        return {
            "s1_success": self.s1,
            "is_success": self.success,
            "s1_step": self.s1_step,
            "s2_step": self.s2_step,
            "microwave_angle": self.microwave_angle(),
            "kettle_pose": self.kettle_pose().tolist(),
            "progress": self.progress(),
        }

    # ----- robot state -----
    def base_pose(self) -> np.ndarray:
        return make_pose(self.data.xmat[self._base].reshape(3, 3), self.data.xpos[self._base])

    def tcp_pose(self) -> np.ndarray:
        """Measured TCP pose in the robot base frame."""
        d = self.data
        world = make_pose(d.site_xmat[self._tcp].reshape(3, 3), d.site_xpos[self._tcp])
        return invert(self.base_pose()) @ world

    @property
    def commanded_pose(self) -> np.ndarray:
        return self._cmd.copy()

    def joint_positions(self) -> np.ndarray:
        return kitchen_to_fr3(self.data.qpos[self._arm_qpos])

    def state(self) -> np.ndarray:
        """The 21-d ``franka_fr3`` proprioception."""
        d = self.data
        return np.concatenate(
            [self.joint_positions(), d.qvel[self._arm_dof], xyz_quat_from_pose(self.tcp_pose())]
        ).astype(np.float32)

    # ----- cameras -----
    def intrinsics(self, camera: str) -> np.ndarray:
        return self._intrinsics[camera].copy()

    def camera_pose(self, camera: str) -> np.ndarray:
        """Camera-to-base pose, OpenCV axes."""
        i = self._camera_ids[camera]
        d = self.data
        world = opengl_to_opencv_pose(make_pose(d.cam_xmat[i].reshape(3, 3), d.cam_xpos[i]))
        return invert(self.base_pose()) @ world

    def render_rgbd(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 colour and (H, W) float32 depth in metres (0 outside the sensor's range)."""
        if self._renderer is None:
            raise RuntimeError("this simulation was made with render=False")
        if camera not in self.mounts:
            raise KeyError(f"no camera {camera!r}; cameras are {sorted(self.mounts)}")
        r = self._renderer
        r.update_scene(self.data, camera=camera)
        rgb = r.render()
        r.enable_depth_rendering()
        r.update_scene(self.data, camera=camera)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        mount = self.mounts[camera]
        depth = np.where((depth >= mount.min_depth) & (depth <= mount.max_depth), depth, 0.0).astype(np.float32)
        return np.ascontiguousarray(rgb), depth

    def render_segmentation(self, camera: str) -> np.ndarray:
        """(H, W) int32: the geom id each pixel of ``camera`` shows (-1: none), e.g. to tell the
        robot's own hand and fingers from the scene in the eye-in-hand view."""
        if self._renderer is None:
            raise RuntimeError("this simulation was made with render=False")
        r = self._renderer
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int32)

    def render_view(self, camera: str, height: int, width: int) -> np.ndarray:
        """A colour frame at another size (videos)."""
        key = (height, width)
        if getattr(self, "_view_renderer", None) is None or self._view_size != key:
            if getattr(self, "_view_renderer", None) is not None:
                self._view_renderer.close()
            self._view_renderer = make_renderer(self.model, height, width, fast_render=self.fast_render)
            self._view_size = key
        self._view_renderer.update_scene(self.data, camera=camera)
        return np.ascontiguousarray(self._view_renderer.render())

    def close(self) -> None:
        for name in ("_renderer", "_view_renderer"):
            renderer = getattr(self, name, None)
            if renderer is not None:
                renderer.close()
                setattr(self, name, None)


def _limit_windup(cmd: np.ndarray, measured: np.ndarray, max_dist: float, max_angle: float) -> np.ndarray:
    out = cmd.copy()
    offset = cmd[:3, 3] - measured[:3, 3]
    dist = np.linalg.norm(offset)
    if dist > max_dist:
        out[:3, 3] = measured[:3, 3] + offset * (max_dist / dist)
    rel = Rotation.from_matrix(cmd[:3, :3] @ measured[:3, :3].T).as_rotvec()
    angle = np.linalg.norm(rel)
    if angle > max_angle:
        out[:3, :3] = Rotation.from_rotvec(rel * (max_angle / angle)).as_matrix() @ measured[:3, :3]
    return out
