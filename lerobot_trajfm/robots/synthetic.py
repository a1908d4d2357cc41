"""Synthetic, geometrically consistent pick-up episodes for the FR3 and Spot embodiments.

A scene is a MuJoCo tabletop (:mod:`lerobot_trajfm.sim.tabletop`: the embodiment's arm, a
checkered table, 2-4 boxes and cylinders in the robot's workspace). The tool follows
minimum-jerk segments start -> above the target object -> grasp height, closes the gripper,
and lifts the object (which then moves with the hand). Every frame is solved through mink's
inverse kinematics on the MuJoCo arm, and everything recorded is derived from the joint
positions q_t:

- tool pose T_t = FK(q_t) (MuJoCo) -> the end-effector pose in the proprioception, the
  eye-in-hand camera pose T_t @ mount, and the delta action a_t = (p_{t+1} - p_t,
  log(R_{t+1} R_t^T), gripper command);
- joint velocities (q_t - q_{t-1}) * fps;
- both cameras are rendered by MuJoCo at their calibrated poses, so depth back-projected
  with the calibration lands on the scene's surfaces.

All randomness comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.poses import delta_action, invert, make_pose, matrix_from_rotvec, rotvec_from_matrix
from ..geometry.poses import rotation_z as rot_z
from .embodiments import Embodiment

COLOURS = {
    "red": (0.85, 0.15, 0.12),
    "green": (0.15, 0.70, 0.22),
    "blue": (0.15, 0.30, 0.85),
    "yellow": (0.92, 0.80, 0.15),
    "orange": (0.95, 0.50, 0.10),
    "purple": (0.55, 0.22, 0.70),
}
HOLD_FRAMES = 4  # frames spent closing the gripper at the grasp
MIN_FRAMES = 20  # the shortest episode; motions too fast for the action limits are refused
GRIPPER_RATE = 0.34  # opening change per frame (fully open -> closed in 3 frames)


@dataclass
class Episode:
    task: str
    q: np.ndarray  # (T, dof) arm joints
    tool_poses: np.ndarray  # (T, 4, 4) base frame
    opening: np.ndarray  # (T,) 1 = open, 0 = closed
    command: np.ndarray  # (T,) gripper command, 0 = open, 1 = closed
    states: np.ndarray  # (T, 21)
    actions: np.ndarray  # (T, 7)
    rgb: dict[str, np.ndarray]  # camera -> (T, H, W, 3) uint8
    depth: dict[str, np.ndarray]  # camera -> (T, H, W) float32 metres, 0 = no return
    camera_poses: dict[str, np.ndarray]  # camera -> (T, 4, 4) camera-to-base, OpenCV axes
    intrinsics: dict[str, np.ndarray]
    objects: list[dict]  # kind, size, colour of each object; the first is the target
    object_poses: np.ndarray  # (T, objects, 4, 4) base frame
    max_ik_error: float  # metres: how far the arm stayed from the planned tool path

    def describe(self) -> dict:
        """JSON-friendly summary (stored in the dataset's meta/trajfm_synthetic.json)."""
        return {
            "task": self.task,
            "frames": len(self.states),
            "objects": [{**o, "initial_pose": self.object_poses[0, i].round(6).tolist()} for i, o in enumerate(self.objects)],
            "max_ik_error_m": self.max_ik_error,
        }


def _sample_objects(emb: Embodiment, rng: np.random.Generator) -> list[dict]:
    x0, x1, y0, y1 = emb.workspace
    count = int(rng.integers(2, 5))
    colours = rng.choice(list(COLOURS), size=count, replace=False)
    objects: list[dict] = []
    attempts = 0
    while len(objects) < count:
        attempts += 1
        if attempts > 500:
            raise RuntimeError("could not place the scene's objects without overlap")
        kind = "box" if rng.random() < 0.5 else "cylinder"
        if kind == "box":
            size = (float(rng.uniform(0.018, 0.03)), float(rng.uniform(0.018, 0.03)), float(rng.uniform(0.025, 0.05)))
            radius = float(np.hypot(size[0], size[1]))
            half_height = size[2]
        else:
            size = (float(rng.uniform(0.018, 0.03)), float(rng.uniform(0.025, 0.055)))
            radius, half_height = size
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        if any(np.linalg.norm(xy - o["xy"]) < radius + o["radius"] + 0.03 for o in objects):
            continue
        yaw = float(rng.uniform(-np.pi / 2, np.pi / 2))
        pose = make_pose(rot_z(yaw), (xy[0], xy[1], emb.table_height + half_height))
        objects.append(
            {"kind": kind, "size": size, "radius": radius, "half_height": half_height, "xy": xy,
             "yaw": yaw, "pose": pose, "colour": str(colours[len(objects)])}
        )  # fmt: skip
    return objects


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _segment(pose_a: np.ndarray, pose_b: np.ndarray, frames: int) -> list[np.ndarray]:
    """``frames`` poses after ``pose_a`` up to and including ``pose_b`` (minimum jerk)."""
    dr = rotvec_from_matrix(pose_b[:3, :3] @ pose_a[:3, :3].T)
    out = []
    for k in range(1, frames + 1):
        s = _min_jerk(np.array(k / frames))
        rotation = matrix_from_rotvec(s * dr) @ pose_a[:3, :3]
        out.append(make_pose(rotation, pose_a[:3, 3] + s * (pose_b[:3, 3] - pose_a[:3, 3])))
    return out


def _grasp_width(obj: dict, tool_pose: np.ndarray) -> float:
    """Extent of the object along the fingers' closing direction (tool y)."""
    if obj["kind"] == "cylinder":
        return 2 * obj["size"][0]
    y = tool_pose[:3, 1]
    axes = obj["pose"][:3, :3]
    return float(2 * sum(abs(y @ axes[:, i]) * obj["size"][i] for i in range(3)))


def plan_waypoints(emb: Embodiment, rng: np.random.Generator, target: dict, neutral_tool: np.ndarray) -> list[np.ndarray]:
    """Start (tilted by up to ~0.2 rad), pre-grasp, grasp and lift tool poses (base frame); the
    tool points down from the pre-grasp on (as at ``neutral_tool``, the tool pose of the
    chain's neutral joints)."""
    down = neutral_tool[:3, :3]
    ox, oy = target["xy"]
    top = emb.table_height + 2 * target["half_height"]
    if target["kind"] == "box":
        # fingers (tool y) across a face of the box: the closest yaw modulo 90 degrees
        base_angle = float(np.arctan2(down[1, 1], down[0, 1]))
        grasp_yaw = float((target["yaw"] - base_angle + np.pi / 4) % (np.pi / 2) - np.pi / 4)
    else:
        grasp_yaw = float(rng.uniform(-0.3, 0.3))
    start_yaw = float(rng.uniform(-0.35, 0.35))
    tilt = matrix_from_rotvec((rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), 0.0))  # starts slightly tilted
    start = make_pose(tilt @ rot_z(start_yaw) @ down, (ox + rng.uniform(-0.06, 0.06), oy + rng.uniform(-0.06, 0.06),
                                                 emb.table_height + rng.uniform(0.16, 0.20)))  # fmt: skip
    grasp_rotation = rot_z(grasp_yaw) @ down
    pre = make_pose(grasp_rotation, (ox, oy, top + 0.06))
    grasp_z = max(top - 0.025, emb.table_height + 0.012)
    grasp = make_pose(grasp_rotation, (ox, oy, grasp_z))
    lift = make_pose(grasp_rotation, (ox, oy, emb.table_height + 0.16))
    return [start, pre, grasp, lift]


def generate_episode(
    emb: Embodiment, rng: np.random.Generator, num_frames: int, height: int, width: int
) -> Episode:
    if num_frames < MIN_FRAMES:
        raise ValueError(f"an episode needs at least {MIN_FRAMES} frames, got {num_frames}")
    from ..sim.tabletop import TabletopScene

    objects = _sample_objects(emb, rng)
    scene = TabletopScene(emb, [{**o, "rgb": COLOURS[o["colour"]]} for o in objects], height=height, width=width)
    try:
        return _generate(emb, rng, num_frames, height, width, objects, scene)
    finally:
        scene.close()


def _generate(emb, rng, num_frames, height, width, objects, scene) -> Episode:
    target = objects[0]
    start, pre, grasp, lift = plan_waypoints(emb, rng, target, scene.tool_pose_of(emb.chain.neutral))

    # Frames per moving segment: enough for the minimum-jerk peak speed (1.875 x the mean) to
    # stay within 90% of the action limits, the rest shared in proportion.
    moving = num_frames - 1 - HOLD_FRAMES
    max_step = 0.9 * min(emb.action_high[:3]), 0.9 * min(emb.action_high[3:6])
    need = []
    for a, b in ((start, pre), (pre, grasp), (grasp, lift)):
        dist = np.linalg.norm(b[:3, 3] - a[:3, 3])
        turn = np.linalg.norm(rotvec_from_matrix(b[:3, :3] @ a[:3, :3].T))
        need.append(max(2, int(np.ceil(1.875 * max(dist / max_step[0], turn / max_step[1])))))
    need = np.array(need)
    if need.sum() > moving:
        raise ValueError(
            f"{num_frames} frames are too few for this {emb.name} episode within its action limits; "
            f"use at least {need.sum() + 1 + HOLD_FRAMES} frames per episode"
        )
    frames = need + np.floor((moving - need.sum()) * need / need.sum()).astype(int)
    frames[np.argmax(need)] += moving - frames.sum()
    plan = [start] + _segment(start, pre, int(frames[0])) + _segment(pre, grasp, int(frames[1]))
    close_at = len(plan)  # first frame with the gripper command "closed"
    plan += [grasp] * HOLD_FRAMES
    lift_at = len(plan)
    plan += _segment(grasp, lift, int(frames[2]))
    assert len(plan) == num_frames, (len(plan), num_frames)
    command = np.zeros(num_frames, dtype=np.float32)
    command[close_at - 1 :] = 1.0  # command issued on the frame before the gripper starts closing

    # Inverse kinematics frame by frame (mink); the recorded motion is FK of the solution.
    chain = emb.chain
    q = np.zeros((num_frames, chain.dof))
    q_prev, _, _ = scene.inverse(plan[0], chain.neutral, iterations=200)
    tool_poses = np.zeros((num_frames, 4, 4))
    max_error = 0.0
    for t, target_pose in enumerate(plan):
        q_t, err_p, _ = scene.inverse(target_pose, q_prev, iterations=60)
        q[t], q_prev = q_t, q_t
        tool_poses[t] = scene.tool_pose_of(q_t)
        max_error = max(max_error, err_p)

    # Gripper: opens fully, closes at a bounded rate until the jaws meet the object.
    width_open = _grasp_width(target, tool_poses[close_at]) / emb.finger_gap
    opening = np.ones(num_frames)
    for t in range(1, num_frames):
        goal = 1.0 - command[t - 1]
        floor = min(width_open, 1.0) if command[t - 1] > 0 else 0.0
        opening[t] = max(floor, opening[t - 1] + np.clip(goal - opening[t - 1], -GRIPPER_RATE, GRIPPER_RATE))

    dq = np.zeros_like(q)
    dq[1:] = (q[1:] - q[:-1]) * emb.fps
    d_opening = np.zeros(num_frames)
    d_opening[1:] = (opening[1:] - opening[:-1]) * emb.fps
    states = np.stack([emb.state_vector(q[t], dq[t], opening[t], d_opening[t], tool_poses[t]) for t in range(num_frames)])
    actions = np.zeros((num_frames, 7), dtype=np.float32)
    for t in range(num_frames - 1):
        actions[t, :6] = delta_action(tool_poses[t], tool_poses[t + 1])
    actions[:, 6] = command

    attach_at = lift_at - 1  # last frame at the grasp; the object moves with the hand from here on
    object_poses = np.repeat(np.stack([o["pose"] for o in objects])[None], num_frames, axis=0)
    for t in range(attach_at, num_frames):
        object_poses[t, 0] = tool_poses[t] @ invert(tool_poses[attach_at]) @ objects[0]["pose"]
    described = [{"kind": o["kind"], "size": list(o["size"]), "colour": o["colour"]} for o in objects]

    intrinsics = {cam.name: cam.intrinsics(height, width) for cam in emb.cameras}
    rgb = {cam.name: np.zeros((num_frames, height, width, 3), dtype=np.uint8) for cam in emb.cameras}
    depth = {cam.name: np.zeros((num_frames, height, width), dtype=np.float32) for cam in emb.cameras}
    camera_poses = {cam.name: np.zeros((num_frames, 4, 4)) for cam in emb.cameras}
    for t in range(num_frames):
        pose_scene(scene, q[t], opening[t], object_poses[t])
        for cam in emb.cameras:
            camera_poses[cam.name][t] = tool_poses[t] @ cam.mount if cam.moving else cam.mount
            rgb[cam.name][t], depth[cam.name][t] = scene.render_rgbd(cam.name)
    return Episode(
        task=f"pick up the {target['colour']} {target['kind']}",
        q=q, tool_poses=tool_poses, opening=opening, command=command, states=states, actions=actions,
        rgb=rgb, depth=depth, camera_poses=camera_poses, intrinsics=intrinsics, objects=described,
        object_poses=object_poses, max_ik_error=float(max_error),
    )  # fmt: skip


def pose_scene(scene, q: np.ndarray, opening: float, object_poses: np.ndarray) -> None:
    """Put one frame of an episode into its tabletop: arm joints, gripper opening, objects."""
    scene.set_arm(q)
    scene.set_opening(opening)
    for i, pose in enumerate(object_poses):
        scene.set_object_pose(i, pose)
