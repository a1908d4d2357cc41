"""A MuJoCo tabletop for the synthetic pick-up episodes of the ``franka_fr3`` and ``spot`` formats.

Built at run time with :class:`mujoco.MjSpec` from an :class:`~lerobot_trajfm.robots.embodiments.Embodiment`
(no XML files): the arm as a chain of bodies with hinge joints (the embodiment's URDF-style
joint list and limits), its tool frame as the site ``tool``, two fingers on slide joints and a
palm, a checkered table, the episode's boxes and cylinders on free joints, and the
embodiment's two RGB-D cameras (the static one in the base frame, the eye-in-hand one on the
tool, at the calibrated mounts). The world frame is the robot's base frame.

MuJoCo does the forward kinematics (``mj_kinematics``) and renders colour and depth; mink
solves the inverse kinematics (a frame task on ``tool`` within the joint limits). Nothing is
simulated dynamically: arm, fingers and objects are posed kinematically, which is all a
recorded episode needs. The FR3's closed-loop simulation is :mod:`lerobot_trajfm.sim.fr3_kitchen`.

The palm is in geom group :data:`PALM_GROUP`, which the eye-in-hand camera (mounted on it)
does not render.
"""

from __future__ import annotations

import numpy as np

from .scene import make_renderer, opencv_to_mujoco_camera  # noqa: I001  (first: it selects MUJOCO_GL before mujoco loads)

import mink
import mujoco

from ..geometry.poses import make_pose, rotvec_from_matrix
from ..robots.embodiments import Embodiment

TOOL_SITE = "tool"
PALM_GROUP = 3
LINK_RADIUS = 0.03
LINK_RGBA = (0.82, 0.82, 0.84, 1.0)
GRIPPER_RGBA = (0.36, 0.36, 0.40, 1.0)
PALM_RGBA = (0.22, 0.22, 0.25, 1.0)
TABLE_COLOURS = ((0.78, 0.68, 0.52), (0.70, 0.61, 0.47))
CHECKER = 0.05  # m, side of a table square
FINGER_HALF = (0.01, 0.009, 0.025)  # box half-sizes of a finger (tool frame)


def _quat(rotation: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rotation, dtype=np.float64).reshape(-1))
    return quat


def build_tabletop_spec(emb: Embodiment, objects: list[dict], *, height: int = 96, width: int = 128) -> mujoco.MjSpec:
    """The scene as an MjSpec. ``objects``: dicts with ``kind`` ("box" half-sizes or "cylinder"
    radius, half-height), ``size``, ``rgb`` and a ``pose`` (4x4, base frame)."""
    spec = mujoco.MjSpec()
    spec.modelname = f"tabletop_{emb.name}"
    spec.compiler.degree = False  # joint ranges in radians
    spec.visual.global_.offwidth = max(width, 64)
    spec.visual.global_.offheight = max(height, 64)
    spec.stat.extent = 2.0
    spec.visual.map.znear = 0.005  # x extent: 1 cm, below every camera's minimum range
    spec.visual.map.zfar = 10.0
    world = spec.worldbody
    world.add_light(name="sun", pos=[0.4, 0.0, 2.5], dir=[0.0, 0.0, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.7, 0.7, 0.7])
    spec.add_texture(
        name="checker", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=TABLE_COLOURS[0], rgb2=TABLE_COLOURS[1], width=64, height=64,
    )  # fmt: skip
    table_material = spec.add_material(name="table", texuniform=True, texrepeat=[1.0 / (2 * CHECKER)] * 2)
    table_material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "checker"
    world.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05], pos=[0.0, 0.0, emb.table_height],
        material="table", contype=0, conaffinity=0,
    )  # fmt: skip

    # the arm: one body per joint, placed at the joint's origin in its parent's frame
    parent = world
    joints = emb.chain.joints
    for i, joint in enumerate(joints):
        body = parent.add_body(name=f"link_{joint.name}", pos=joint.origin[:3, 3], quat=_quat(joint.origin[:3, :3]))
        body.add_joint(
            name=joint.name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(joint.axis), range=[joint.lower, joint.upper],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )  # fmt: skip
        # a link reaches to the next joint; the last one is a sphere at the wrist (the palm and the
        # fingers are the hand, and the eye-in-hand camera looks past them)
        end = joints[i + 1].origin[:3, 3] if i + 1 < len(joints) else np.zeros(3)
        if np.linalg.norm(end) > 1e-6:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *end], size=[LINK_RADIUS, 0, 0],
                          rgba=LINK_RGBA, contype=0, conaffinity=0)  # fmt: skip
        else:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[LINK_RADIUS, 0, 0], rgba=LINK_RGBA, contype=0, conaffinity=0)
        parent = body
    tool = parent.add_body(name="tool", pos=emb.chain.tool[:3, 3], quat=_quat(emb.chain.tool[:3, :3]))
    tool.add_site(name=TOOL_SITE, size=[0.005, 0, 0])
    tool.add_geom(name="palm", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, 0.0, -0.08],
                  size=[0.025, emb.finger_gap / 2 + 0.04, 0.03], rgba=PALM_RGBA, group=PALM_GROUP,
                  contype=0, conaffinity=0)  # fmt: skip
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = tool.add_body(name=f"finger_{side}", pos=[0.0, sign * FINGER_HALF[1], -FINGER_HALF[2]])
        finger.add_joint(name=f"finger_{side}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, sign, 0.0],
                         range=[0.0, emb.finger_gap / 2], limited=mujoco.mjtLimited.mjLIMITED_TRUE)  # fmt: skip
        finger.add_geom(name=f"finger_{side}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(FINGER_HALF),
                        rgba=GRIPPER_RGBA, contype=0, conaffinity=0)  # fmt: skip
    for cam in emb.cameras:
        body = tool if cam.moving else world
        pos, quat = opencv_to_mujoco_camera(cam.mount)
        body.add_camera(name=cam.name, pos=pos, quat=quat, fovy=cam.fovy_deg)

    for i, obj in enumerate(objects):
        pose = obj["pose"]
        body = world.add_body(name=f"object_{i}", pos=pose[:3, 3], quat=_quat(pose[:3, :3]))
        body.add_freejoint(name=f"object_{i}")
        size = list(obj["size"]) + [0.0] * (3 - len(obj["size"]))
        kind = mujoco.mjtGeom.mjGEOM_BOX if obj["kind"] == "box" else mujoco.mjtGeom.mjGEOM_CYLINDER
        body.add_geom(name=f"object_{i}", type=kind, size=size, rgba=[*obj["rgb"], 1.0], contype=0, conaffinity=0)
    return spec


class TabletopScene:
    """The tabletop of one episode: pose the arm, fingers and objects, read poses, render RGB-D."""

    def __init__(self, emb: Embodiment, objects: list[dict], *, height: int = 96, width: int = 128, render: bool = True):
        self.emb = emb
        self.model = build_tabletop_spec(emb, objects, height=height, width=width).compile()
        self.data = mujoco.MjData(self.model)
        self.height, self.width = height, width
        self._arm_qpos = np.array([self.model.joint(j.name).qposadr[0] for j in emb.chain.joints])
        self._finger_qpos = np.array([self.model.joint(f"finger_{s}").qposadr[0] for s in ("left", "right")])
        self._object_qpos = [self.model.joint(f"object_{i}").qposadr[0] for i in range(len(objects))]
        self._tool = self.model.site(TOOL_SITE).id
        self._renderer = make_renderer(self.model, height, width) if render else None
        self._options = {}
        for cam in emb.cameras:
            option = mujoco.MjvOption()
            option.geomgroup[PALM_GROUP] = 0 if cam.moving else 1  # no palm from the camera on it
            self._options[cam.name] = option
        # mink IK on the arm (fingers and objects have no task and stay where they are)
        self._configuration = mink.Configuration(self.model)
        self._task = mink.FrameTask(TOOL_SITE, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-6)
        self._posture = mink.PostureTask(self.model, cost=1e-4)
        self._limits = [mink.ConfigurationLimit(self.model, gain=0.95)]
        self.set_arm(emb.chain.neutral)

    # ----- posing -----
    def _forward(self) -> None:
        """Poses of every body, site and camera from ``qpos`` (no dynamics)."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def set_arm(self, q) -> None:
        self.data.qpos[self._arm_qpos] = np.asarray(q, dtype=np.float64)
        self._forward()

    def set_opening(self, opening: float) -> None:
        """Gripper opening in [0, 1] (1 = the embodiment's full finger gap)."""
        self.data.qpos[self._finger_qpos] = float(np.clip(opening, 0.0, 1.0)) * self.emb.finger_gap / 2
        self._forward()

    def set_object_pose(self, index: int, pose: np.ndarray) -> None:
        adr = self._object_qpos[index]
        self.data.qpos[adr : adr + 3] = pose[:3, 3]
        self.data.qpos[adr + 3 : adr + 7] = _quat(pose[:3, :3])
        self._forward()

    # ----- reading -----
    def tool_pose(self) -> np.ndarray:
        """Tool pose (4x4) in the base frame of the posed arm."""
        return make_pose(self.data.site_xmat[self._tool].reshape(3, 3).copy(), self.data.site_xpos[self._tool].copy())

    def tool_pose_of(self, q) -> np.ndarray:
        """Forward kinematics of joint positions ``q`` (the scene's own pose is kept)."""
        saved = self.data.qpos.copy()
        self.set_arm(q)
        pose = self.tool_pose()
        self.data.qpos[:] = saved
        self._forward()
        return pose

    def camera_pose(self, camera: str) -> np.ndarray:
        """Camera-to-base pose, OpenCV axes."""
        cam = self.model.camera(camera).id
        mujoco_pose = make_pose(self.data.cam_xmat[cam].reshape(3, 3).copy(), self.data.cam_xpos[cam].copy())
        return mujoco_pose @ np.diag([1.0, -1.0, -1.0, 1.0])

    def geom_group_mask(self, camera: str) -> np.ndarray:
        """The geom groups ``camera`` renders (for ``mj_ray``'s ``geomgroup``)."""
        return np.asarray(self._options[camera].geomgroup, dtype=np.uint8)

    # ----- inverse kinematics -----
    def inverse(self, target: np.ndarray, q0, *, iterations: int = 60, tol: float = 1e-6) -> tuple[np.ndarray, float, float]:
        """Arm joints reaching ``target`` (4x4, base frame) from ``q0`` within the joint limits:
        (q, position error m, rotation error rad)."""
        q = self.data.qpos.copy()
        q[self._arm_qpos] = np.asarray(q0, dtype=np.float64)
        self._configuration.update(q)
        self._posture.set_target(q)
        self._task.set_target(mink.SE3.from_matrix(target))
        for _ in range(iterations):
            velocity = mink.solve_ik(self._configuration, [self._task, self._posture], 1.0, "daqp", damping=1e-8,
                                     limits=self._limits)  # fmt: skip
            self._configuration.integrate_inplace(velocity, 1.0)
            if np.linalg.norm(velocity) < tol:
                break
        q_arm = self._configuration.q[self._arm_qpos].copy()
        reached = self.tool_pose_of(q_arm)
        position = float(np.linalg.norm(reached[:3, 3] - target[:3, 3]))
        rotation = float(np.linalg.norm(rotvec_from_matrix(target[:3, :3] @ reached[:3, :3].T)))
        return q_arm, position, rotation

    # ----- rendering -----
    def render_rgbd(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 colour and (H, W) float32 depth in metres (0 outside the sensor's range)."""
        if self._renderer is None:
            raise RuntimeError("this scene was made with render=False")
        mount = self.emb.camera(camera)
        r = self._renderer
        r.update_scene(self.data, camera=camera, scene_option=self._options[camera])
        rgb = r.render()
        r.enable_depth_rendering()
        r.update_scene(self.data, camera=camera, scene_option=self._options[camera])
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        valid = (depth >= mount.min_depth) & (depth <= mount.max_depth)
        return np.ascontiguousarray(rgb), np.where(valid, depth, 0.0).astype(np.float32)

    def ray_depth(self, camera: str, intrinsics: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth along the optical axis of the nearest geom that ``camera`` renders, and that
        geom's name, per pixel (u, v), by MuJoCo's analytic ray casts (``mj_ray``): an
        independent check of the depth images (inf and "" where nothing is hit)."""
        pose = self.camera_pose(camera)
        rays = np.linalg.solve(intrinsics, np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1).T).T  # z = 1
        groups = self.geom_group_mask(camera)
        out, names = np.full(len(pixels), np.inf), []
        geom = np.zeros(1, dtype=np.int32)
        for i, ray in enumerate(rays):
            direction = pose[:3, :3] @ ray
            distance = mujoco.mj_ray(self.model, self.data, pose[:3, 3], direction, groups, 1, -1, geom)
            if distance >= 0:
                out[i] = distance  # direction has unit z in the camera frame: distance is the depth
            names.append(self.model.geom(int(geom[0])).name if distance >= 0 else "")
        return out, np.array(names)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


__all__ = ["PALM_GROUP", "TOOL_SITE", "TabletopScene", "build_tabletop_spec"]
