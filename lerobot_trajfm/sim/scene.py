"""The Franka Kitchen scene of gymnasium-robotics with the arm turned into an FR3 (plain MuJoCo).

The MJCF is the one gymnasium-robotics 1.4.x ships
(``gymnasium_robotics/envs/assets/kitchen_franka/kitchen_assets/kitchen_env_model.xml``),
loaded from the installed package and edited at load time through :class:`mujoco.MjSpec`;
no XML is copied into this repository. Only the MJCF is used: the package's own
``FrankaKitchen-v1`` wrapper fails at reset with mujoco 3.16, the model itself compiles and
steps fine.

Edits (all here, all stated in docs/robots.md):

- **FR3 joint limits.** The kitchen arm is a Panda. Its joint position ranges are replaced by
  the FR3's (Franka's datasheet), converted to the kitchen model's joint zeros: its joint 6
  and 7 frames are turned by 1.57 and pi/4 rad against Franka's convention (measured: with
  these offsets the model's ``end_effector`` site matches the published Franka kinematics
  with the Franka Hand TCP within 0.3 mm, see the tests). The position actuators' control
  ranges are set to the same limits; FR3 velocity limits bound the IK (:mod:`.ik`).
- **Joint position control like Franka's.** The kitchen's heavily damped actuators (time
  constant ~0.1 s, which lags a 20 Hz command by ~2 steps) become stiff PD position servos
  with gravity compensation on the arm, close to what the FR3's own 1 kHz joint controller
  does; torque limits are the kitchen's (87 / 12 N m, the FR3's too).
- **Cameras.** An eye-in-hand RGB-D camera on the hand (D405-like) and a static agent-view
  camera (D435-like) overlooking the stove and the microwave, both from
  :data:`KITCHEN_CAMERAS`; the hand camera sits
  exactly at ``tool pose @ mount``, so its pose is derived from the hand pose.
- **Fast rendering** (as for MetaWorld): shadow map size 0, no multi-sampling; the
  renderers turn shadows and reflections off (:func:`make_renderer`).

Everything here is geometry and MuJoCo; nothing imports LeRobot.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

# Headless machines: render offscreen with EGL unless the user chose a backend (must happen
# before mujoco is first imported).
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ..robots.embodiments import AGENT_VIEW, EYE_IN_HAND, CameraMount  # noqa: E402

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
ARM_ACTUATORS = tuple(f"panda0_joint{i}" for i in range(1, 8))
FINGER_ACTUATORS = ("r_gripper_finger_joint", "l_gripper_finger_joint")
BASE_BODY = "panda0_link0"
HAND_BODY = "panda0_link7"
TCP_SITE = "end_effector"
ROBOT_BODIES = ("panda0_link0", "panda0_link1", "panda0_link2", "panda0_link3", "panda0_link4",
                "panda0_link5", "panda0_link6", "panda0_link7", "panda0_leftfinger", "panda0_rightfinger")  # fmt: skip

# Franka FR3 datasheet ("Robot and interface specifications", FR3): joint position limits (rad)
# and joint velocity limits (rad/s), Franka's joint convention. The Panda's differ on every joint
# (e.g. Panda joint 4 [-3.0718, -0.0698], joint 6 [-0.0175, 3.7525]; velocities 2.175 / 2.61).
FR3_JOINT_LOWER = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_JOINT_UPPER = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
FR3_VELOCITY_LIMITS = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
# Kitchen model joint = Franka joint - offset (its link6 / link7 frames are turned by euler
# z 1.57 and 0.7854 against Franka's; found by fitting the model's TCP to the Franka kinematics).
KITCHEN_JOINT_OFFSET = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.57, 0.7854])
FINGER_OPEN = 0.04  # each finger's travel (m): 8 cm between the fingers fully open
# Franka Hand grasp: the kitchen's finger servos (kp 500, no damping) squeeze a 6.4 cm handle
# with ~16 N per finger, and the point contacts of the pads creep, so the 0.9 kg kettle slides
# out of the hand in transport. Stiffer, damped finger servos whose force is capped at 35 N per
# finger (70 N in all: the Franka Hand's continuous grasping force), elliptic friction cones
# and impratio 10 (MuJoCo's advice against slip in grasps) hold it.
FINGER_KP, FINGER_KV, FINGER_FORCE = 1500.0, 15.0, 35.0
CONTACT_IMPRATIO = 10.0

# Joint position servo (per joint: kp N m/rad, kv N m s/rad): stiff enough to follow a 20 Hz
# command with ~1 control step of lag under gravity compensation; forces stay within the
# kitchen's (FR3's) torque limits 87 / 12 N m.
SERVO_KP = np.array([4500.0, 4500.0, 3500.0, 3500.0, 1500.0, 1000.0, 600.0])
SERVO_KV = np.array([300.0, 300.0, 200.0, 200.0, 60.0, 40.0, 20.0])
JOINT_DAMPING = 1.0
# Reflected rotor inertia (kg m^2) of the FR3's joints, the values of MuJoCo Menagerie's
# system-identified ``franka_fr3/fr3.xml`` (0.195 on joints 1-4, 0.074 on 5-7). The kitchen's
# Panda has none; without it the stiff servos chatter (bang-bang at the torque limit) in the
# nearly massless null-space mode of joints 1 and 3 when joint 2 is near 0 (the hand above
# the kettle, close to the base).
FR3_ARMATURE = np.array([0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074])
# The arm's mount (world frame, m): the kitchen's Panda stands at (0, 0, 1.8); the FR3 is moved
# towards the counter so that the microwave door's arc and the top-left burner are inside its
# reach with the hand pointing down (at the kitchen's mount both are at the edge of the reach).
ROBOT_MOUNT = (-0.22, 0.0, 1.8)


# The two RGB-D cameras (mounts as in :class:`CameraMount`: a static camera in the base frame,
# the hand camera in the TCP frame; OpenCV axes). Depth vertical field of view 58 deg for both
# (the D405's and D435's depth streams are 87 x 58 deg at 16:9), square pixels, so a 128 x 96
# image spans 73 deg horizontally. Depth is reported within the sensor's range only: D405
# 7 cm .. 1 m (short-range wrist camera), D435 0.2 .. 4 m.
KITCHEN_CAMERAS = (
    # overlooking the stove, the kettle, both burners and the microwave from the robot's right
    CameraMount(AGENT_VIEW, "Intel RealSense D435-like (agent view, static)", False, 58.0,
                eye=(0.25, -0.65, 0.55), target=(0.42, 0.22, -0.2), up=(0, 0, 1), min_depth=0.2, max_depth=4.0),
    # on the Franka Hand, 9 cm behind the TCP and 6.5 cm off its axis, looking at the fingertips
    CameraMount(EYE_IN_HAND, "Intel RealSense D405-like (eye-in-hand, on the Franka Hand)", True, 58.0,
                eye=(0.065, 0.0, -0.09), target=(0.0, 0.0, 0.08), up=(1, 0, 0), min_depth=0.07, max_depth=1.0),
)  # fmt: skip


def kitchen_xml_path() -> Path:
    """The Franka Kitchen MJCF inside the installed gymnasium-robotics package."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the FR3 kitchen simulation needs gymnasium-robotics 1.4.x: pip install 'gymnasium-robotics>=1.4,<1.5'")
    path = Path(list(spec.submodule_search_locations)[0]) / "envs/assets/kitchen_franka/kitchen_assets/kitchen_env_model.xml"
    if not path.is_file():
        raise FileNotFoundError(f"gymnasium-robotics has no Franka Kitchen model at {path} (1.4.x ships it)")
    return path


def fr3_to_kitchen(q_fr3: np.ndarray) -> np.ndarray:
    return np.asarray(q_fr3, dtype=np.float64) - KITCHEN_JOINT_OFFSET


def kitchen_to_fr3(q_kitchen: np.ndarray) -> np.ndarray:
    return np.asarray(q_kitchen, dtype=np.float64) + KITCHEN_JOINT_OFFSET


def opencv_to_mujoco_camera(pose_cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pos, quat wxyz) of a MuJoCo camera (looks along -z, y up) with OpenCV pose ``pose_cv``."""
    rot = np.asarray(pose_cv, dtype=np.float64)[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    return np.asarray(pose_cv[:3, 3], dtype=np.float64), quat


@dataclass(frozen=True)
class SceneOptions:
    image_height: int = 96
    image_width: int = 128
    fast_render: bool = True


def _mount_cameras(spec: mujoco.MjSpec, cameras: tuple[CameraMount, ...], tcp_in_hand: np.ndarray) -> None:
    for cam in cameras:
        if cam.moving:  # on the hand: hand body -> TCP site -> camera mount
            body, pose = spec.body(HAND_BODY), tcp_in_hand @ cam.mount
        else:  # static, in the robot base frame
            body, pose = spec.body(BASE_BODY), cam.mount
        pos, quat = opencv_to_mujoco_camera(pose)
        body.add_camera(name=cam.name, pos=pos, quat=quat, fovy=cam.fovy_deg)


def _site_in_body(spec: mujoco.MjSpec, site_name: str) -> np.ndarray:
    site = spec.site(site_name)
    pose = np.eye(4)
    quat = np.asarray(site.quat, dtype=np.float64)
    if site.alt.type != mujoco.mjtOrientation.mjORIENTATION_QUAT:  # euler in the MJCF
        quat = np.zeros(4)
        euler = np.asarray(site.alt.euler, dtype=np.float64)
        mujoco.mju_euler2Quat(quat, euler, "xyz")
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat / np.linalg.norm(quat))
    pose[:3, :3] = mat.reshape(3, 3)
    pose[:3, 3] = site.pos
    return pose


def build_spec(cameras: tuple[CameraMount, ...] = KITCHEN_CAMERAS, *, fast_render: bool = True) -> mujoco.MjSpec:
    """The kitchen MjSpec with the FR3 edits (limits, servos, gravity compensation, cameras)."""
    spec = mujoco.MjSpec.from_file(str(kitchen_xml_path()))
    lower, upper = fr3_to_kitchen(FR3_JOINT_LOWER), fr3_to_kitchen(FR3_JOINT_UPPER)
    for i, name in enumerate(ARM_JOINTS):
        joint = spec.joint(name)
        joint.range = [lower[i], upper[i]]
        joint.damping = [JOINT_DAMPING, 0.0, 0.0]
        joint.armature = FR3_ARMATURE[i]
        act = spec.actuator(ARM_ACTUATORS[i])
        act.ctrlrange = [lower[i], upper[i]]
        gain = np.zeros(10)
        gain[0] = SERVO_KP[i]
        bias = np.zeros(10)
        bias[1], bias[2] = -SERVO_KP[i], -SERVO_KV[i]
        act.gainprm, act.biasprm = gain, bias
    for name in FINGER_ACTUATORS:
        act = spec.actuator(name)
        gain = np.zeros(10)
        gain[0] = FINGER_KP
        bias = np.zeros(10)
        bias[1], bias[2] = -FINGER_KP, -FINGER_KV
        act.gainprm, act.biasprm = gain, bias
        act.forcerange = [-FINGER_FORCE, FINGER_FORCE]
    # The Franka Hand's fingers are coupled mechanically (one motor, symmetric travel); the
    # kitchen model drives them independently, so a load across the fingers (the kettle's
    # weight in a pitched grasp) pushes both to one side until one finger sits at its stop.
    couple = spec.add_equality()
    couple.type = mujoco.mjtEq.mjEQ_JOINT
    couple.objtype = mujoco.mjtObj.mjOBJ_JOINT
    couple.name1, couple.name2 = FINGER_JOINTS
    couple.data = np.array([0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 6)  # q1 = q2
    couple.solref = [0.005, 1.0]
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = CONTACT_IMPRATIO
    for name in ROBOT_BODIES:
        spec.body(name).gravcomp = 1.0
    spec.body(BASE_BODY).parent.pos = ROBOT_MOUNT
    # The site's orientation is given as euler angles in the MJCF; read it before compiling.
    tcp_in_hand = _site_in_body(spec, TCP_SITE)
    # The kitchen draws the TCP site (a 1 cm grey sphere between the fingers, group 0) - a marker
    # that no real camera sees; hide it like the kitchen's other sites (group 3).
    spec.site(TCP_SITE).group = 3
    # The kitchen's near clipping plane is 0.01 x its extent = 6.7 cm: the fingers, 6-7 cm in
    # front of the hand camera at the image's edges, were clipped away and the depth showed the
    # scene behind them. 0.001 x extent = 7 mm; closer than the sensor's range reads 0 anyway.
    spec.visual.map.znear = 0.001
    _mount_cameras(spec, cameras, tcp_in_hand)
    if fast_render:
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # stable with the stiff servos
    return spec


def build_model(cameras: tuple[CameraMount, ...] = KITCHEN_CAMERAS, *, fast_render: bool = True) -> mujoco.MjModel:
    spec = build_spec(cameras, fast_render=fast_render)
    return spec.compile()


def build_ik_model() -> mujoco.MjModel:
    """The arm alone (the kitchen's objects removed) for differential IK with mink."""
    spec = build_spec(cameras=(), fast_render=True)
    for name in ("desk", "kettle"):
        spec.delete(spec.body(name))
    return spec.compile()


def make_renderer(model: mujoco.MjModel, height: int, width: int, *, fast_render: bool = True) -> mujoco.Renderer:
    renderer = mujoco.Renderer(model, height, width)
    if fast_render:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


__all__ = [
    "AGENT_VIEW", "ARM_ACTUATORS", "ARM_JOINTS", "BASE_BODY", "EYE_IN_HAND", "FINGER_ACTUATORS", "FINGER_JOINTS",
    "FINGER_OPEN", "KITCHEN_CAMERAS", "FR3_JOINT_LOWER", "FR3_JOINT_UPPER", "FR3_VELOCITY_LIMITS", "HAND_BODY", "KITCHEN_JOINT_OFFSET",
    "TCP_SITE", "build_ik_model", "build_model", "build_spec", "fr3_to_kitchen", "kitchen_to_fr3",
    "kitchen_xml_path", "make_renderer", "opencv_to_mujoco_camera",
]  # fmt: skip
