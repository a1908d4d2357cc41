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

A plan is only smooth on the robot if the robot's IK can follow it: where it cannot (a
joint at its limit, a wrist flip), the arm lags behind the command and the expert's
catch-up actions jump. So each phase is planned as a few candidates (finger order, hand
pitch, how far the hand turns with the door, straight lines in Cartesian or in joint space
to the pre-grasp pose, a via point nearer the base) and every candidate is run through the
robot's own differential IK before a step is taken (:func:`check_plan`); the expert
executes the one the IK follows most closely without running the arm into the kitchen,
the kettle or itself (:func:`best_plan`). Deterministic: the same scene gives the same
actions.
"""

from __future__ import annotations

import itertools
from collections import deque
from contextlib import closing
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..geometry.poses import delta_action, invert, make_pose, rotation_z
from ..robots.embodiments import FRANKA_FR3
from .fr3_kitchen import HOME_Q, KETTLE_GOAL, FR3KitchenSim
from .scene import fr3_to_kitchen

LINEAR_SPEED = 0.014  # mean m / step of a free-space segment (0.28 m/s)
APPROACH_SPEED = 0.007  # mean m / step near contact
CARRY_SPEED = 0.010  # mean m / step with the kettle
ANGULAR_SPEED = 0.06  # mean rad / step
JOINT_SPEED = 0.035  # mean rad / step of the fastest joint in a joint-space move (0.7 rad/s)
DOOR_TARGET = -0.85  # rad: past the kitchen's goal (-0.75)
KETTLE_HANDLE_HEIGHT = 0.259  # handle centre above the kettle's origin (kettle_site)
DOOR_PITCHES = np.deg2rad([30.0, 20.0])  # candidate hand pitches below horizontal at the door handle
DOOR_FOLLOW = (1.0, 0.5)  # candidate fractions of the door's turn the hand follows while pulling
DOOR_CLEAR_HEIGHT = 0.22  # m: the hand's climb after leaving the door, before the kettle
KETTLE_PITCH = np.deg2rad(62.0)  # hand pitch from pointing down when grasping the kettle
RELEASE_SHIFT = 0.006  # m: how far the hand moves the lower finger off the handle after letting go
KETTLE_AZIMUTHS = np.deg2rad([0.0, 35.0, -35.0])  # candidate directions of that pitch (0: towards the robot)
KETTLE_LIFT = 0.06  # m above the stove while carrying
VIA_NEAR = 0.8  # the "via_near" point's horizontal distance from the base, relative to the straight line's midpoint
HANDLE_IN_DOOR = np.array([0.475, -0.108, 0.0])  # microhandle_site in the door's frame
IK_HOME = fr3_to_kitchen(HOME_Q)  # joint-space moves go to the IK solution found from here (not from the seed's start)
POINTING_DOWN = np.stack([np.cross([0.0, 1.0, 0.0], [0.0, 0.0, -1.0]), [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], axis=1)


def rotation_angle(r: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix, from its trace."""
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def segment(start: np.ndarray, end: np.ndarray, *, speed: float = LINEAR_SPEED, min_steps: int = 4) -> list[np.ndarray]:
    """Commanded poses from ``start`` (excluded) to ``end`` (included), minimum jerk."""
    dist = np.linalg.norm(end[:3, 3] - start[:3, 3])
    angle = np.linalg.norm(Rotation.from_matrix(end[:3, :3] @ start[:3, :3].T).as_rotvec())
    steps = max(min_steps, int(np.ceil(max(dist / speed, angle / ANGULAR_SPEED))))
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start[:3, :3], end[:3, :3]])))
    s = min_jerk(np.arange(1, steps + 1) / steps)
    rotations = slerp(s).as_matrix()  # all at once: one scipy call per segment, not per step
    return [make_pose(r, start[:3, 3] + si * (end[:3, 3] - start[:3, 3])) for r, si in zip(rotations, s, strict=True)]


@dataclass(frozen=True)
class PlanStep:
    pose: np.ndarray  # commanded TCP pose (base frame)
    gripper: float
    collide: bool = True  # check the arm against the kitchen here (off where contact is intended)
    microwave_angle: float | None = None  # the door's angle at this step, where the plan moves it
    avoid_kettle: bool = False  # count the kettle as an obstacle here too (moves towards it)


class Plan:
    """The commanded TCP poses and gripper commands of one phase, from the pose it starts at."""

    def __init__(self, start: np.ndarray) -> None:
        self.start = start
        self.steps: list[PlanStep] = []

    @property
    def last(self) -> np.ndarray:
        return self.steps[-1].pose if self.steps else self.start

    def add(self, poses: list[np.ndarray], gripper: float, **kw) -> None:
        self.steps.extend(PlanStep(p, gripper, **kw) for p in poses)

    def hold(self, steps: int, gripper: float, **kw) -> None:
        self.add([self.last] * steps, gripper, **kw)

    def go(self, pose: np.ndarray, gripper: float, speed: float = LINEAR_SPEED, **kw) -> None:
        self.add(segment(self.last, pose, speed=speed), gripper, **kw)

    def go_joints(self, sim: FR3KitchenSim, pose: np.ndarray, gripper: float, *, solve_from: np.ndarray | None = None, **kw) -> None:
        """To ``pose`` along a straight line in joint space (:func:`joint_segment`) from where
        the IK will be when the plan so far has run, to the IK solution found from
        ``solve_from`` (default: from there)."""
        q_from = plan_end_joints(sim, self)
        q_to = sim.ik.solve_from(q_from if solve_from is None else solve_from, pose)
        self.add(joint_segment(sim, q_from, q_to), gripper, **kw)


@dataclass(frozen=True)
class PlanCheck:
    """How well the robot's own differential IK (:mod:`.ik`) follows a plan, step by step."""

    position_error: float  # largest distance of the IK's TCP from the commanded TCP (m)
    rotation_error: float  # largest angle between them (rad)
    collisions: int  # checked steps at which the arm would touch the kitchen
    joint_margin: float  # smallest distance of a joint from its limit (rad)

    @property
    def cost(self) -> float:
        """Lower is better: 1 cm of tracking error ~ 0.2 rad ~ 1 rad of joint margin; each
        colliding step counts as 5 cm."""
        return self.position_error + 0.05 * self.rotation_error + 0.05 * self.collisions - 0.01 * min(self.joint_margin, 1.0)


def _rollout(sim: FR3KitchenSim, plan: Plan):
    """Yield (step, IK joints, IK TCP pose) for each plan step, the IK restored afterwards."""
    ik = sim.ik
    saved = ik.configuration.q.copy()
    try:
        for step in plan.steps:
            q = ik.step(step.pose)
            yield step, q, ik.tcp_pose()
    finally:
        ik.configuration.update(saved)


def check_plan(sim: FR3KitchenSim, plan: Plan, *, collision_every: int = 3, give_up_above: float = np.inf) -> PlanCheck:
    """Run ``plan`` through the simulation's differential IK, one IK step per control step as
    :meth:`FR3KitchenSim.step` does, from the IK's present configuration (restored afterwards).
    The commanded poses reach the IK unchanged as long as the arm keeps within
    ``COMMAND_WINDUP`` of them, so this is what the robot will be asked to do: a plan the IK
    cannot follow is one the arm can follow only by lagging behind, which makes the expert's
    catch-up actions jump.

    The cost only grows along the plan, so the check stops as soon as it exceeds
    ``give_up_above`` (the best candidate's so far); the cost returned is then a lower bound."""
    lower, upper = sim.ik.model.jnt_range[:7, 0], sim.ik.model.jnt_range[:7, 1]
    position = rotation = 0.0
    margin = np.inf
    collisions = 0
    with closing(_rollout(sim, plan)) as rollout:  # closing restores the IK, also on break
        for i, (step, q, tcp) in enumerate(rollout):
            position = max(position, float(np.linalg.norm(tcp[:3, 3] - step.pose[:3, 3])))
            rotation = max(rotation, rotation_angle(tcp[:3, :3] @ step.pose[:3, :3].T))
            margin = min(margin, float(np.min(np.minimum(q - lower, upper - q))))
            if step.collide and i % collision_every == 0:
                collisions += sim.arm_collisions(q, microwave_angle=step.microwave_angle, kettle=step.avoid_kettle) > 0
            if PlanCheck(position, rotation, collisions, margin).cost > give_up_above:
                break
    return PlanCheck(position, rotation, collisions, margin)


def plan_end_joints(sim: FR3KitchenSim, plan: Plan) -> np.ndarray:
    """The IK's arm joints once ``plan`` has run (its present ones for an empty plan)."""
    q = sim.ik.q_arm
    for _, q, _ in _rollout(sim, plan):
        pass
    return q


def joint_segment(sim: FR3KitchenSim, q_from: np.ndarray, q_to: np.ndarray, *, speed: float = JOINT_SPEED, min_steps: int = 4) -> list[np.ndarray]:
    """TCP poses along a minimum-jerk straight line in joint space from ``q_from`` (excluded)
    to ``q_to`` (included): for moves in free space, where a straight line of the hand can
    take the arm through a wrist flip or into a joint limit while the joints' own line
    cannot. No joint moves faster than ``speed`` rad/step on average, nor the hand faster than
    the Cartesian segments."""
    start, end = sim.ik.tcp_pose_of(q_from), sim.ik.tcp_pose_of(q_to)
    cartesian = len(segment(start, end, min_steps=min_steps))
    steps = max(cartesian, int(np.ceil(np.max(np.abs(q_to - q_from)) / speed)))
    return [sim.ik.tcp_pose_of(q_from + si * (q_to - q_from)) for si in min_jerk(np.arange(1, steps + 1) / steps)]


def best_plan(sim: FR3KitchenSim, plans: list[Plan]) -> tuple[Plan, PlanCheck]:
    """The candidate the IK follows best and its (complete) check (:func:`check_plan`); ties go
    to the first. A new best never exceeds the previous best's cost, so its check runs to the end."""
    best, best_check = plans[0], None
    for plan in plans:
        check = check_plan(sim, plan, give_up_above=np.inf if best_check is None else best_check.cost)
        if best_check is None or check.cost < best_check.cost:
            best, best_check = plan, check
    return best, best_check


class MicrowaveKettleExpert:
    """``act(sim)`` returns the next 7-d action; ``phase`` says where it is.

    Each phase is planned when it starts, as a few candidate plans (hand orientations and
    via points) that differ only in how the arm gets there; the expert executes the one that
    the robot's IK follows best, with fewest contacts with the kitchen (:func:`best_plan`)."""

    def __init__(self) -> None:
        self.queue: deque[PlanStep] = deque()
        self.phase = "start"
        self.checks: dict[str, PlanCheck] = {}  # the executed plan's check, per phase

    def reset(self) -> None:
        self.queue.clear()
        self.phase = "start"
        self.checks = {}

    def _execute(self, sim: FR3KitchenSim, plans: list[Plan]) -> None:
        plan, self.checks[self.phase] = best_plan(sim, plans)
        self.queue.extend(plan.steps)

    # ----- planning -----
    def _microwave_plans(self, sim: FR3KitchenSim) -> list[Plan]:
        base_inv = invert(sim.base_pose())
        m, d = sim.model, sim.data
        door = m.body("microdoorroot").id
        door_pose = base_inv @ make_pose(d.xmat[door].reshape(3, 3), d.xpos[door])
        hinge = door_pose[:3, 3]
        handle = door_pose[:3, :3] @ HANDLE_IN_DOOR + hinge
        outward = -door_pose[:3, 1]  # the door's front (its local -y), horizontal
        along = door_pose[:3, 0]  # along the door, horizontal
        angle0 = sim.microwave_angle()
        steps = int(np.ceil(abs(DOOR_TARGET - angle0) * np.linalg.norm(handle[:2] - hinge[:2]) / APPROACH_SPEED / 1.3))
        plans = []
        # Candidates: the two symmetric finger orders (a half turn of the wrist apart: it
        # decides whether joint 7 runs into its limit), the hand's pitch below horizontal (the
        # handle is below the arm's base: a horizontal hand there needs the shoulder at its
        # limit), and how much of the door's turn the hand follows about the vertical handle
        # (the fingers hold the handle either way; following it fully runs the wrist out of
        # reach for doors close to the robot).
        for sign, pitch, follow, staging in itertools.product((1.0, -1.0), DOOR_PITCHES, DOOR_FOLLOW, ("cartesian", "joints")):
            z = np.cos(pitch) * -outward + np.sin(pitch) * np.array([0.0, 0.0, -1.0])
            y = sign * along  # fingers close along the door plane, across the vertical handle
            grasp_rot = np.stack([np.cross(y, z), y, z], axis=1)
            plan = Plan(sim.commanded_pose)
            if staging == "joints":  # a straight line in joint space to the IK solution from the home pose
                plan.go_joints(sim, make_pose(grasp_rot, handle - 0.13 * z), 0.0, solve_from=IK_HOME)
            else:
                plan.go(make_pose(grasp_rot, handle - 0.13 * z), 0.0)
            plan.go(make_pose(grasp_rot, handle), 0.0, APPROACH_SPEED, collide=False)
            plan.hold(8, 1.0, collide=False)
            for s in min_jerk(np.arange(1, steps + 1) / steps):
                turn = s * (DOOR_TARGET - angle0)
                pose = make_pose(rotation_z(follow * turn) @ grasp_rot, hinge + rotation_z(turn) @ (handle - hinge))
                plan.add([pose], 1.0, collide=False)
            plan.hold(6, 0.0, collide=False)
            pulled = plan.last
            # back off along the approach, then up and clear of the open door, the hand turning
            # to point down, before the kettle
            backed = make_pose(pulled[:3, :3], pulled[:3, 3] - 0.15 * pulled[:3, 2])
            plan.go(backed, 0.0, APPROACH_SPEED, microwave_angle=DOOR_TARGET)
            plan.go(make_pose(POINTING_DOWN, backed[:3, 3] + [0.0, 0.0, DOOR_CLEAR_HEIGHT]), 0.0, microwave_angle=DOOR_TARGET)
            plans.append(plan)
        return plans

    def _kettle_plans(self, sim: FR3KitchenSim) -> list[Plan]:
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
        # In transport the hand turns about the vertical by the kettle's yaw error, so that the
        # kettle arrives with the goal's orientation (the kitchen's 7-d test counts the
        # quaternion: a kettle kept at a randomised yaw of 0.5 rad fails it).
        goal_rot = base_inv[:3, :3] @ Rotation.from_quat([*KETTLE_GOAL[4:], KETTLE_GOAL[3]]).as_matrix()
        turn = np.arctan2(goal_rot[1, 0], goal_rot[0, 0]) - np.arctan2(k_rot[1, 0], k_rot[0, 0])
        turn = rotation_z((turn + np.pi) % (2 * np.pi) - np.pi)
        plans = []
        # Candidates: pitch azimuths, each with the two symmetric finger orders, and three ways
        # to the pre-grasp pose (a straight line, through a point nearer the base, a straight
        # line in joint space).
        lift = np.array([0.0, 0.0, KETTLE_LIFT])
        for azimuth, sign, staging in itertools.product(KETTLE_AZIMUTHS, (1.0, -1.0), ("cartesian", "via_near", "joints")):
            tilt = np.cos(azimuth) * away + np.sin(azimuth) * bar
            z = np.cos(KETTLE_PITCH) * np.array([0.0, 0.0, -1.0]) + np.sin(KETTLE_PITCH) * tilt
            y = np.cross(z, bar)
            y = sign * y / np.linalg.norm(y)
            grasp_rot = np.stack([np.cross(y, z), y, z], axis=1)
            place_rot = turn @ grasp_rot
            plan = Plan(sim.commanded_pose)
            pre = handle - 0.12 * z
            if staging == "joints":  # a straight line in joint space to the IK solution from here
                plan.go_joints(sim, make_pose(grasp_rot, pre), 0.0, avoid_kettle=True)
            else:
                if staging == "via_near":  # through a point nearer the base: a straight line can need the arm fully stretched
                    via = 0.5 * (plan.last[:3, 3] + pre) * np.array([VIA_NEAR, VIA_NEAR, 1.0])
                    plan.go(make_pose(grasp_rot, via), 0.0, avoid_kettle=True)
                plan.go(make_pose(grasp_rot, pre), 0.0, avoid_kettle=True)
            plan.go(make_pose(grasp_rot, handle), 0.0, APPROACH_SPEED)
            plan.hold(8, 1.0)
            plan.go(make_pose(grasp_rot, handle + lift), 1.0, APPROACH_SPEED)
            plan.go(make_pose(place_rot, goal_handle + lift), 1.0, CARRY_SPEED)
            plan.go(make_pose(place_rot, goal_handle), 1.0, APPROACH_SPEED)
            plan.hold(8, 0.0)
            # Let go cleanly: in the pitched hand the handle rests on the lower finger, which
            # would drag the kettle along when the hand backs off; first drop that finger away.
            y_down = place_rot[:, 1] * (-1.0 if place_rot[2, 1] > 0 else 1.0)
            clear = goal_handle + RELEASE_SHIFT * y_down
            plan.go(make_pose(place_rot, clear), 0.0, APPROACH_SPEED)
            plan.go(make_pose(place_rot, clear - 0.10 * place_rot[:, 2]), 0.0, APPROACH_SPEED)
            plans.append(plan)
        return plans

    # ----- acting -----
    def act(self, sim: FR3KitchenSim) -> np.ndarray:
        if not self.queue:
            if self.phase == "start":
                self.phase = "microwave"
                self._execute(sim, self._microwave_plans(sim))
            elif self.phase == "microwave":
                self.phase = "kettle"
                self._execute(sim, self._kettle_plans(sim))
            else:
                self.phase = "done"
                self.queue.append(PlanStep(sim.commanded_pose, 0.0))
        step = self.queue.popleft()
        action = np.concatenate([delta_action(sim.commanded_pose, step.pose), [step.gripper]])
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
            "actions": np.stack(actions), "plan_checks": dict(expert.checks),
            **{k: v for k, v in sim.info().items() if k not in ("is_success",)}}  # fmt: skip
