"""The two embodiments of the paper (section VI-A) as data: names, cameras, state/action layout.

Both robots share one interface (paper, section VI-A): an agent-view and an eye-in-hand
RGB-D camera, 21-d proprioception, a 7-d end-effector delta action, 20 Hz.

Feature names follow LeRobot's conventions and its deployment loop: ``lerobot-rollout``
only routes scalar robot features whose names end in ``.pos`` or ``.vel`` to the policy
(``observation.state``) and to the robot (``action``), so every proprioceptive entry and
every action entry carries one of these suffixes.

Action (both robots, 7-d, base frame, per control step of 1/20 s):
    ee_dx.vel, ee_dy.vel, ee_dz.vel     translation of the tool centre point (m / step)
    ee_drx.vel, ee_dry.vel, ee_drz.vel  rotation vector (rad / step): R_next = exp([dr]) R
    gripper.pos                         gripper command, 0 = open, 1 = closed

Proprioception, Franka FR3 (21-d): joint_1..7.pos (rad), joint_1..7.vel (rad/s),
ee_x/y/z.pos (m) and ee_qx/qy/qz/qw.pos (unit quaternion) of the TCP in the base frame.

Proprioception, Spot (21-d, arm + gripper, body frame): arm_sh0, arm_sh1, arm_el0, arm_el1,
arm_wr0, arm_wr1, arm_f1x (gripper jaw, 0 = closed, -1.57 = open) .pos (rad), the same
seven .vel (rad/s), and hand_x/y/z.pos, hand_qx/qy/qz/qw.pos of the hand (tool) frame in
Spot's body frame, which plays the role of the robot base while Spot stands.

The kinematic chains are data (URDF-style joint origins, axes and limits) for the synthetic
tabletop (:mod:`lerobot_trajfm.sim.tabletop`), which builds them as MuJoCo bodies; MuJoCo
computes their kinematics and mink their IK. The FR3 chain is the published Franka arm
kinematics (identical to the Panda's) with the Franka Hand TCP; the Spot arm chain is an
approximation of Spot's arm (link lengths rounded from public drawings) - good enough for
consistent synthetic data, not for controlling a real Spot (no Spot model ships in any
package reachable here). The FR3's closed-loop simulation uses the Franka model that
gymnasium-robotics ships instead (:mod:`lerobot_trajfm.sim.fr3_kitchen`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.poses import look_at, make_pose, rpy, rotation_y, rotation_z, xyz_quat_from_pose

ACTION_NAMES = (
    "ee_dx.vel", "ee_dy.vel", "ee_dz.vel", "ee_drx.vel", "ee_dry.vel", "ee_drz.vel", "gripper.pos",
)  # fmt: skip
AGENT_VIEW = "agentview"
EYE_IN_HAND = "eye_in_hand"
FPS = 20


@dataclass(frozen=True)
class Joint:
    """A revolute joint: a fixed ``origin`` (4x4, from the previous joint frame, URDF style)
    followed by a rotation of q about ``axis`` (unit, in the joint frame), within
    [``lower``, ``upper``] rad."""

    name: str
    origin: np.ndarray
    axis: tuple[float, float, float]
    lower: float
    upper: float


@dataclass(frozen=True)
class Chain:
    """An arm as data: base -> ``joints`` -> ``tool`` (fixed, from the last joint frame to the
    tool frame); ``neutral`` is a joint configuration with the tool pointing down."""

    joints: tuple[Joint, ...]
    tool: np.ndarray
    neutral: tuple[float, ...]

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints])


@dataclass(frozen=True)
class CameraMount:
    """An RGB-D camera. A static camera's ``eye``/``target``/``up`` are in the base frame; a
    moving (eye-in-hand) camera's are in the tool frame (its pose is tool pose @ mount)."""

    name: str
    sensor: str
    moving: bool
    fovy_deg: float
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    min_depth: float = 0.07  # RealSense-like minimum range (m); closer hits read as invalid (0)
    max_depth: float = 6.0

    @property
    def mount(self) -> np.ndarray:
        """Camera-to-parent pose (OpenCV axes): base frame if static, tool frame if moving."""
        return look_at(self.eye, self.target, self.up)

    def intrinsics(self, height: int, width: int) -> np.ndarray:
        f = height / (2.0 * np.tan(np.deg2rad(self.fovy_deg) / 2.0))
        return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Embodiment:
    name: str
    description: str
    chain: Chain
    arm_joint_names: tuple[str, ...]
    gripper_joint: str | None  # a gripper joint in the proprioception (Spot), or None (FR3)
    gripper_joint_open: float  # its value when fully open (closed = 0)
    pose_prefix: str  # "ee" (FR3 TCP) or "hand" (Spot hand)
    cameras: tuple[CameraMount, ...]
    table_height: float  # height of the table top in the base frame (synthetic scenes)
    workspace: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max of object placement
    finger_gap: float  # finger separation when fully open (m), for rendering
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    fps: int = FPS

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.arm_joint_names + ((self.gripper_joint,) if self.gripper_joint else ())

    @property
    def pose_state_names(self) -> tuple[str, ...]:
        return tuple(f"{self.pose_prefix}_{k}.pos" for k in ("x", "y", "z", "qx", "qy", "qz", "qw"))

    @property
    def state_names(self) -> tuple[str, ...]:
        return (
            tuple(f"{j}.pos" for j in self.joint_names)
            + tuple(f"{j}.vel" for j in self.joint_names)
            + self.pose_state_names
        )

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraMount:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"{self.name} has no camera {name!r} (cameras: {list(self.camera_names)})")

    def state_vector(self, q_arm, dq_arm, opening: float, opening_rate: float, tool_pose: np.ndarray) -> np.ndarray:
        """The 21-d proprioception from arm joints, gripper opening in [0, 1] and the tool pose."""
        q, dq = list(q_arm), list(dq_arm)
        if self.gripper_joint:
            q.append(opening * self.gripper_joint_open)
            dq.append(opening_rate * self.gripper_joint_open)
        state = np.concatenate([q, dq, xyz_quat_from_pose(tool_pose)]).astype(np.float32)
        assert state.shape == (21,), state.shape
        return state


def _joint(name, xyz, rpy_angles, axis, lower, upper) -> Joint:
    return Joint(name, make_pose(rpy(*rpy_angles), xyz), axis, lower, upper)


_PI = np.pi
_LIMITS_LOW = (-0.05, -0.05, -0.05, -0.25, -0.25, -0.25, 0.0)
_LIMITS_HIGH = (0.05, 0.05, 0.05, 0.25, 0.25, 0.25, 1.0)

FRANKA_FR3 = Embodiment(
    name="franka_fr3",
    description="Franka FR3 7-DOF arm with Franka Hand; RealSense agent view + RealSense eye-in-hand",
    chain=Chain(
        joints=(
            _joint("joint_1", (0, 0, 0.333), (0, 0, 0), (0, 0, 1), -2.7437, 2.7437),
            _joint("joint_2", (0, 0, 0), (-_PI / 2, 0, 0), (0, 0, 1), -1.7837, 1.7837),
            _joint("joint_3", (0, -0.316, 0), (_PI / 2, 0, 0), (0, 0, 1), -2.9007, 2.9007),
            _joint("joint_4", (0.0825, 0, 0), (_PI / 2, 0, 0), (0, 0, 1), -3.0421, -0.1518),
            _joint("joint_5", (-0.0825, 0.384, 0), (-_PI / 2, 0, 0), (0, 0, 1), -2.8065, 2.8065),
            _joint("joint_6", (0, 0, 0), (_PI / 2, 0, 0), (0, 0, 1), 0.5445, 4.5169),
            _joint("joint_7", (0.088, 0, 0), (_PI / 2, 0, 0), (0, 0, 1), -3.0159, 3.0159),
        ),
        # flange (0.107 m along joint 7) -> Franka Hand (-45 deg about z) -> TCP (0.1034 m)
        tool=make_pose(rotation_z(-_PI / 4), (0, 0, 0.107)) @ make_pose(None, (0, 0, 0.1034)),
        neutral=(0.0, -_PI / 4, 0.0, -3 * _PI / 4, 0.0, _PI / 2, _PI / 4),
    ),
    arm_joint_names=tuple(f"joint_{i}" for i in range(1, 8)),
    gripper_joint=None,
    gripper_joint_open=0.0,
    pose_prefix="ee",
    cameras=(
        CameraMount(AGENT_VIEW, "Intel RealSense D435 (agent view, static)", False, 50.0,
                    eye=(0.95, 0.32, 0.42), target=(0.48, 0.0, 0.04), up=(0, 0, 1)),
        # On the hand, 9 cm behind the TCP and 6.5 cm off its axis, looking at the fingertips.
        CameraMount(EYE_IN_HAND, "Intel RealSense D405 (eye-in-hand, on the Franka Hand)", True, 65.0,
                    eye=(0.065, 0.0, -0.09), target=(0.0, 0.0, 0.08), up=(1, 0, 0)),
    ),
    table_height=0.0,
    workspace=(0.38, 0.62, -0.22, 0.22),
    finger_gap=0.08,
    action_low=_LIMITS_LOW,
    action_high=_LIMITS_HIGH,
)

SPOT = Embodiment(
    name="spot",
    description="Boston Dynamics Spot with its 6-DOF arm and gripper; RealSense agent view on the body + hand camera",
    chain=Chain(
        joints=(
            _joint("arm_sh0", (0.292, 0, 0.188), (0, 0, 0), (0, 0, 1), -2.618, 3.141),
            _joint("arm_sh1", (0, 0, 0), (0, 0, 0), (0, 1, 0), -3.141, 0.523),
            _joint("arm_el0", (0.3385, 0, 0), (0, 0, 0), (0, 1, 0), 0.0, 3.141),
            _joint("arm_el1", (0.4033, 0, 0.075), (0, 0, 0), (1, 0, 0), -2.792, 2.792),
            _joint("arm_wr0", (0, 0, 0), (0, 0, 0), (0, 1, 0), -1.833, 1.833),
            _joint("arm_wr1", (0.11745, 0, 0), (0, 0, 0), (1, 0, 0), -2.879, 2.879),
        ),
        # hand frame at the jaw centre; the tool z axis is the hand's approach (x) axis
        tool=make_pose(rotation_y(_PI / 2), (0.19557, 0, 0)),
        neutral=(0.0, -0.9, 1.8, 0.0, 0.67, 0.0),
    ),
    arm_joint_names=("arm_sh0", "arm_sh1", "arm_el0", "arm_el1", "arm_wr0", "arm_wr1"),
    gripper_joint="arm_f1x",
    gripper_joint_open=-1.57,
    pose_prefix="hand",
    cameras=(
        CameraMount(AGENT_VIEW, "Intel RealSense D435 (agent view, on Spot's body)", False, 55.0,
                    eye=(0.48, 0.12, 0.12), target=(0.85, 0.0, -0.30), up=(0, 0, 1)),
        # Spot's gripper camera sits in the palm, just above the jaw, looking along it.
        CameraMount(EYE_IN_HAND, "Spot hand camera (RGB + depth, in the gripper)", True, 60.0,
                    eye=(0.04, 0.0, -0.12), target=(0.0, 0.0, 0.10), up=(1, 0, 0)),
    ),
    table_height=-0.30,
    workspace=(0.70, 0.92, -0.22, 0.22),
    finger_gap=0.09,
    action_low=_LIMITS_LOW,
    action_high=_LIMITS_HIGH,
)

EMBODIMENTS = {e.name: e for e in (FRANKA_FR3, SPOT)}


def embodiment(name: str) -> Embodiment:
    if name not in EMBODIMENTS:
        raise ValueError(f"unknown robot {name!r}; choose one of {sorted(EMBODIMENTS)}")
    return EMBODIMENTS[name]


__all__ = ["ACTION_NAMES", "AGENT_VIEW", "EMBODIMENTS", "EYE_IN_HAND", "FPS", "FRANKA_FR3", "SPOT",
           "CameraMount", "Embodiment", "embodiment"]  # fmt: skip
