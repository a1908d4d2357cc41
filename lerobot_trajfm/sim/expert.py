"""Scripted expert of the ``microwave-kettle`` task: end-effector waypoints, minimum-jerk motion.

Phase S1 (microwave): approach the door handle (the hand horizontal, fingers across the
vertical handle), grasp it, pull it along the door's arc about the hinge to 1.0 rad (past the
kitchen's 0.75 rad goal), let go, back off. Phase S2 (kettle): above the kettle's handle
(hand pointing down, fingers across the handle), descend, grasp, lift, carry it to above the
top-left burner while turning it to the kitchen's goal yaw, lower it onto the burner, let go,
lift the hand.

Each phase is planned when it starts, from the scene state then (door hinge and handle,
kettle pose): privileged information, as for MetaWorld's scripted policies. Between
waypoints the commanded TCP pose follows minimum-jerk profiles (zero velocity and
acceleration at every waypoint, so the actions change smoothly); the action of a step is the
delta between consecutive commanded poses, always well inside the robot's per-step limits.
Deterministic: the same scene gives the same actions.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..geometry.poses import delta_action, invert, make_pose, rotation_z
from ..robots.embodiments import FRANKA_FR3
from .fr3_kitchen import KETTLE_GOAL, FR3KitchenSim

LINEAR_SPEED = 0.014  # mean m / step of a free-space segment (0.28 m/s)
APPROACH_SPEED = 0.007  # mean m / step near contact
CARRY_SPEED = 0.010  # mean m / step with the kettle
ANGULAR_SPEED = 0.06  # mean rad / step
DOOR_TARGET = -0.85  # rad: past the kitchen's goal (-0.75)
KETTLE_HANDLE_HEIGHT = 0.259  # handle centre above the kettle's origin (kettle_site)
DOOR_PITCH = np.deg2rad(30.0)  # hand pitch below horizontal when grasping the door handle
KETTLE_PITCH = np.deg2rad(62.0)  # hand pitch from pointing down when grasping the kettle
RELEASE_SHIFT = 0.006  # m: how far the hand moves the lower finger off the handle after letting go
KETTLE_AZIMUTHS = np.deg2rad([0.0, 35.0, -35.0])  # candidate directions of that pitch (0: towards the robot)
KETTLE_LIFT = 0.06  # m above the stove while carrying
HANDLE_IN_DOOR = np.array([0.475, -0.108, 0.0])  # microhandle_site in the door's frame


def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def segment(start: np.ndarray, end: np.ndarray, *, speed: float = LINEAR_SPEED, min_steps: int = 4) -> list[np.ndarray]:
    """Commanded poses from ``start`` (excluded) to ``end`` (included), minimum jerk."""
    dist = np.linalg.norm(end[:3, 3] - start[:3, 3])
    angle = np.linalg.norm(Rotation.from_matrix(end[:3, :3] @ start[:3, :3].T).as_rotvec())
    steps = max(min_steps, int(np.ceil(max(dist / speed, angle / ANGULAR_SPEED))))
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start[:3, :3], end[:3, :3]])))
    s = min_jerk(np.arange(1, steps + 1) / steps)
    return [make_pose(slerp(si).as_matrix(), start[:3, 3] + si * (end[:3, 3] - start[:3, 3])) for si in s]


class MicrowaveKettleExpert:
    """``act(sim)`` returns the next 7-d action; ``phase`` says where it is."""

    def __init__(self) -> None:
        self.queue: deque = deque()
        self.phase = "start"
        self._last = None

    def reset(self) -> None:
        self.queue.clear()
        self.phase = "start"
        self._last = None

    # ----- planning -----
    def _add(self, poses: list[np.ndarray], gripper: float) -> None:
        self.queue.extend((p, gripper) for p in poses)
        self._last = poses[-1] if poses else self._last

    def _hold(self, steps: int, gripper: float) -> None:
        self.queue.extend((self._last, gripper) for _ in range(steps))

    def _go(self, pose: np.ndarray, gripper: float, speed: float = LINEAR_SPEED) -> None:
        self._add(segment(self._last, pose, speed=speed), gripper)

    def _plan_microwave(self, sim: FR3KitchenSim) -> None:
        base_inv = invert(sim.base_pose())
        m, d = sim.model, sim.data
        door = m.body("microdoorroot").id
        door_pose = base_inv @ make_pose(d.xmat[door].reshape(3, 3), d.xpos[door])
        hinge = door_pose[:3, 3]
        handle = door_pose[:3, :3] @ HANDLE_IN_DOOR + hinge
        outward = -door_pose[:3, 1]  # the door's front (its local -y), horizontal
        along = door_pose[:3, 0]  # along the door, horizontal
        # approach: into the door, pitched down by DOOR_PITCH (the handle is below the arm's
        # base: a horizontal hand there needs the shoulder at its limit)
        z = np.cos(DOOR_PITCH) * -outward + np.sin(DOOR_PITCH) * np.array([0.0, 0.0, -1.0])
        y = along  # fingers close along the door plane, across the vertical handle
        rotations = [np.stack([np.cross(sign * y, z), sign * y, z], axis=1) for sign in (1.0, -1.0)]
        pre = handle - 0.13 * z
        grasp = make_pose(self._most_reachable(sim, rotations, lambda r: [make_pose(r, pre), make_pose(r, handle)]), handle)
        self._go(make_pose(grasp[:3, :3], pre), 0.0)
        self._go(grasp, 0.0, APPROACH_SPEED)
        self._hold(8, 1.0)
        angle0 = sim.microwave_angle()
        steps = int(np.ceil(abs(DOOR_TARGET - angle0) * np.linalg.norm(handle[:2] - hinge[:2]) / APPROACH_SPEED / 1.3))
        for s in min_jerk(np.arange(1, steps + 1) / steps):
            turn = rotation_z(s * (DOOR_TARGET - angle0))
            self._add([make_pose(turn @ grasp[:3, :3], hinge + turn @ (handle - hinge))], 1.0)
        self._hold(6, 0.0)
        pulled = self._last
        backed = make_pose(pulled[:3, :3], pulled[:3, 3] - 0.15 * pulled[:3, 2])  # back along the approach
        self._go(backed, 0.0, APPROACH_SPEED)
        # up and clear of the open door, the hand turning to point down, before the kettle
        down = np.stack([np.cross([0.0, 1.0, 0.0], [0.0, 0.0, -1.0]), [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], axis=1)
        self._go(make_pose(down, backed[:3, 3] + np.array([0.0, 0.0, 0.22])), 0.0)

    def _plan_kettle(self, sim: FR3KitchenSim) -> None:
        base = sim.base_pose()
        base_inv = invert(base)
        kettle = sim.kettle_pose()
        k_rot = base_inv[:3, :3] @ Rotation.from_quat([kettle[4], kettle[5], kettle[6], kettle[3]]).as_matrix()
        handle = (base_inv @ np.append(kettle[:3], 1.0))[:3] + k_rot @ [0.0, 0.0, KETTLE_HANDLE_HEIGHT]
        goal_handle = (base_inv @ np.append(KETTLE_GOAL[:3], 1.0))[:3] + [0.0, 0.0, KETTLE_HANDLE_HEIGHT + 0.005]
        # The handle is a horizontal bar along the kettle's x; the fingers close across it. The
        # hand is pitched by KETTLE_PITCH from pointing down, towards the robot (and, as a
        # candidate, turned by KETTLE_AZIMUTHS about the vertical, along the bar): over the back
        # burner, a hand pointing straight down puts the wrist into the knob panel and the range
        # hood above the burner.
        bar = k_rot[:, 0] * np.array([1.0, 1.0, 0.0])
        bar /= np.linalg.norm(bar)
        away = np.cross([0.0, 0.0, 1.0], bar)  # horizontal, across the bar
        if away @ (handle * np.array([1.0, 1.0, 0.0])) < 0:  # pointing away from the robot
            away = -away
        lift = np.array([0.0, 0.0, KETTLE_LIFT])
        # In transport the hand turns about the vertical by the kettle's yaw error, so that the
        # kettle arrives with the goal's orientation (the kitchen's 7-d test counts the
        # quaternion: a kettle kept at a randomised yaw of 0.5 rad fails it). Of the candidate
        # grasps (pitch azimuths, each with the two symmetric finger orders), take the one that
        # is reachable with most joint margin, at the grasp and above and on the burner, without
        # running the arm into the kitchen.
        goal_rot = base_inv[:3, :3] @ Rotation.from_quat([*KETTLE_GOAL[4:], KETTLE_GOAL[3]]).as_matrix()
        turn = np.arctan2(goal_rot[1, 0], goal_rot[0, 0]) - np.arctan2(k_rot[1, 0], k_rot[0, 0])
        turn = rotation_z((turn + np.pi) % (2 * np.pi) - np.pi)
        rotations = []
        for azimuth in KETTLE_AZIMUTHS:
            tilt = np.cos(azimuth) * away + np.sin(azimuth) * bar
            z = np.cos(KETTLE_PITCH) * np.array([0.0, 0.0, -1.0]) + np.sin(KETTLE_PITCH) * tilt
            y = np.cross(z, bar)
            y /= np.linalg.norm(y)
            rotations += [np.stack([np.cross(sign * y, z), sign * y, z], axis=1) for sign in (1.0, -1.0)]

        def path(rotation: np.ndarray) -> list[np.ndarray]:
            return [make_pose(rotation, handle - 0.12 * rotation[:, 2]), make_pose(rotation, handle),
                    make_pose(turn @ rotation, goal_handle + lift), make_pose(turn @ rotation, goal_handle)]  # fmt: skip

        grasp_rot = self._most_reachable(sim, rotations, path)
        pre = handle - 0.12 * grasp_rot[:, 2]
        place_rot = turn @ grasp_rot
        grasp = make_pose(grasp_rot, handle)
        self._go(make_pose(grasp_rot, pre), 0.0)
        self._go(grasp, 0.0, APPROACH_SPEED)
        self._hold(8, 1.0)
        self._go(make_pose(grasp_rot, handle + lift), 1.0, APPROACH_SPEED)
        self._go(make_pose(place_rot, goal_handle + lift), 1.0, CARRY_SPEED)
        self._go(make_pose(place_rot, goal_handle), 1.0, APPROACH_SPEED)
        self._hold(8, 0.0)
        # Let go cleanly: in the pitched hand the handle rests on the lower finger, which would
        # drag the kettle along when the hand backs off; first drop that finger away from it.
        y_down = place_rot[:, 1] * (-1.0 if place_rot[2, 1] > 0 else 1.0)
        clear = goal_handle + RELEASE_SHIFT * y_down
        self._go(make_pose(place_rot, clear), 0.0, APPROACH_SPEED)
        self._go(make_pose(place_rot, clear - 0.10 * place_rot[:, 2]), 0.0, APPROACH_SPEED)

    @staticmethod
    def _most_reachable(sim: FR3KitchenSim, rotations: list[np.ndarray], path) -> np.ndarray:
        """The hand orientation whose IK solutions (from the arm's present joints, through the
        poses ``path(rotation)`` in turn) keep the largest margin to the FR3's joint limits (the
        symmetric grasps differ by a half turn of the wrist, which decides whether joint 7 runs
        into its limit), reach the poses and do not run the arm into the kitchen."""
        lower, upper = sim.ik.model.jnt_range[:7, 0], sim.ik.model.jnt_range[:7, 1]
        best, best_score = rotations[0], -np.inf
        for rotation in rotations:
            score = np.inf
            poses = path(rotation)
            for q, pose in zip(sim.ik.solve_path(poses, iterations=60), poses, strict=True):
                error = np.linalg.norm(sim.ik.tcp_pose_of(q)[:3, 3] - pose[:3, 3])
                margin = float(np.min(np.minimum(q - lower, upper - q)))
                score = min(score, margin - 10.0 * error - 1.0 * sim.arm_collisions(q))
            if score > best_score:
                best, best_score = rotation, score
        return best

    # ----- acting -----
    def act(self, sim: FR3KitchenSim) -> np.ndarray:
        if self._last is None:
            self._last = sim.commanded_pose
        if not self.queue:
            if self.phase == "start":
                self.phase = "microwave"
                self._plan_microwave(sim)
            elif self.phase == "microwave":
                self.phase = "kettle"
                self._plan_kettle(sim)
            else:
                self.phase = "done"
                self._hold(1, 0.0)
        pose, gripper = self.queue.popleft()
        action = np.concatenate([delta_action(sim.commanded_pose, pose), [gripper]])
        # within the robot's per-axis limits (a blocked arm's command lags behind the plan)
        return np.clip(action, FRANKA_FR3.action_low, FRANKA_FR3.action_high).astype(np.float32)


def run_expert(sim: FR3KitchenSim, seed: int, *, on_step=None) -> dict:
    """Reset ``sim`` to ``seed`` and run the expert until success or the step limit."""
    sim.reset(seed)
    expert = MicrowaveKettleExpert()
    actions = []
    while not sim.done:
        action = expert.act(sim)
        if on_step is not None:
            on_step(sim, action)
        actions.append(action)
        sim.step(action)
    return {"seed": seed, "success": sim.success, "s1": sim.s1, "steps": sim.steps, "s1_step": sim.s1_step,
            "actions": np.stack(actions), **{k: v for k, v in sim.info().items() if k not in ("is_success",)}}  # fmt: skip
