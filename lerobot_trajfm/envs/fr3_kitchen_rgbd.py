"""The FR3 kitchen simulation as a gymnasium env for ``lerobot-eval`` (``--env.type=fr3_kitchen_rgbd``).

Observation (``preprocess_observation`` maps it to LeRobot keys, see the config):

- ``pixels``: {camera: (H, W, 3) uint8} -> ``observation.images.<camera>``
- ``images.<camera>_depth``: (1, H, W) float32 millimetres (0 = no return)
- ``camera_pose.<camera>``: (4, 4) camera-to-base, OpenCV axes
- ``agent_pos``: the 21-d ``franka_fr3`` state -> ``observation.state``

Action: the 7-d ``franka_fr3`` action, clipped to the robot's per-axis limits; a non-finite
action raises (as the robot does). ``info``: ``is_success`` (overall: S1 then S2, what
LeRobot's eval counts), ``s1_success`` and the phase steps (-1 until reached); the episode terminates at
overall success and is truncated at the step limit. The reward is the graded task progress
(:meth:`FR3KitchenSim.progress`: the door's share of its goal angle below 0.5, 0.5 from S1 on
plus up to 0.45 for bringing the kettle towards its goal, 1.0 at overall success), so the
per-episode ``max_reward`` that ``lerobot-eval`` writes to ``eval_info.json`` tells which phase
each episode reached (``>= 0.5``: S1) and how far it got where it succeeded at nothing;
``lerobot-trajfm-fr3-kitchen-phases`` (:func:`add_phase_summary`) adds per-episode S1 and
overall success, progress and the aggregates (S1 %, S2-given-S1 %, overall %, mean progress) to that file.
"""

from __future__ import annotations

import numpy as np
from gymnasium import Env, spaces

from ..robots.embodiments import FRANKA_FR3
from ..sim.fr3_kitchen import TASKS, FR3KitchenSim, check_task
from .configs import DEFAULT_VISUALIZATION_SIZE


class FR3KitchenRGBDEnv(Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str, cameras=("agentview", "eye_in_hand"), image_height: int = 96, image_width: int = 128,
                 visualization_size: int = DEFAULT_VISUALIZATION_SIZE, fast_render: bool = True,
                 max_episode_steps: int = 400, video_from_observation: bool = False):  # fmt: skip
        super().__init__()
        self.task = check_task(task)
        self.task_description = TASKS[task]
        self.cameras = tuple(cameras)
        self.render_mode = "rgb_array"
        self.visualization_size = visualization_size
        self.video_from_observation = video_from_observation
        self._last_frame: np.ndarray | None = None  # the observation's first-camera colour frame
        self._sim_kwargs = dict(image_height=image_height, image_width=image_width, fast_render=fast_render,
                                max_steps=max_episode_steps)  # fmt: skip
        self._max_episode_steps = max_episode_steps
        self.sim: FR3KitchenSim | None = None
        h, w = image_height, image_width
        obs = {
            "pixels": spaces.Dict({c: spaces.Box(0, 255, (h, w, 3), np.uint8) for c in self.cameras}),
            "agent_pos": spaces.Box(-np.inf, np.inf, (21,), np.float64),
        }
        for c in self.cameras:
            obs[f"images.{c}_depth"] = spaces.Box(0.0, np.inf, (1, h, w), np.float32)
            obs[f"camera_pose.{c}"] = spaces.Box(-np.inf, np.inf, (4, 4), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(np.array(FRANKA_FR3.action_low, np.float32),
                                       np.array(FRANKA_FR3.action_high, np.float32))  # fmt: skip

    def _ensure_sim(self) -> FR3KitchenSim:
        if self.sim is None:
            self.sim = FR3KitchenSim(self.task, **self._sim_kwargs)
            unknown = [c for c in self.cameras if c not in self.sim.mounts]
            if unknown:
                raise ValueError(f"fr3_kitchen_rgbd has no camera(s) {unknown}; cameras are {sorted(self.sim.mounts)}")
        return self.sim

    def _observation(self) -> dict:
        sim = self.sim
        obs: dict = {"pixels": {}, "agent_pos": sim.state().astype(np.float64)}
        for c in self.cameras:
            rgb, depth = sim.render_rgbd(c)
            obs["pixels"][c] = rgb
            obs[f"images.{c}_depth"] = (depth * 1000.0).astype(np.float32)[None]
            obs[f"camera_pose.{c}"] = sim.camera_pose(c).astype(np.float32)
        self._last_frame = obs["pixels"][self.cameras[0]]
        return obs

    def reset(self, seed: int | None = None, options=None):
        super().reset(seed=seed)
        sim = self._ensure_sim()
        sim.reset(int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1)))
        return self._observation(), {"is_success": False, "s1_success": False, "task_params": sim.params.to_dict()}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (7,):
            raise ValueError(f"fr3_kitchen_rgbd: an action needs 7 values {list(FRANKA_FR3.action_names)}, got {action.shape}")
        bad = [f"{FRANKA_FR3.action_names[i]}={action[i]}" for i in np.flatnonzero(~np.isfinite(action))]
        if bad:
            raise ValueError(f"fr3_kitchen_rgbd: refusing a non-finite action ({', '.join(bad)})")
        action = np.clip(action, self.action_space.low, self.action_space.high)
        sim = self.sim
        sim.step(action)
        info = _vector_safe(sim.info())
        terminated = bool(sim.success)
        truncated = bool(not terminated and sim.steps >= self._max_episode_steps)
        # reward = graded progress (>= 0.5 once S1 is reached, 1 at overall success), so LeRobot's
        # per-episode max_reward in eval_info.json says which phase an episode reached, and how far
        reward = float(info["progress"])  # sim.info() computed it: not twice per step
        return self._observation(), reward, terminated, truncated, info

    def render(self):
        """The first camera's colour frame for lerobot-eval's videos: the last observation's (with
        ``video_from_observation``) or a render at ``visualization_size``."""
        if self.video_from_observation and self._last_frame is not None:
            return self._last_frame
        sim = self._ensure_sim()
        return sim.render_view(self.cameras[0], self.visualization_size, self.visualization_size)

    def close(self):
        if self.sim is not None:
            self.sim.close()
            self.sim = None


def _vector_safe(info: dict) -> dict:
    """One type per key, whatever the episode's phase: gymnasium's vector envs size a key's array
    from the first env that reports it, so an int ``s1_step`` from an env past S1 next to a None
    from one that is not crashed ``lerobot-eval``. A phase not reached yet is step -1."""
    info = dict(info)
    for key in ("s1_step", "s2_step"):
        info[key] = -1 if info[key] is None else int(info[key])
    info["kettle_pose"] = np.asarray(info["kettle_pose"], dtype=np.float64)
    return info


def create_fr3_kitchen_envs(task: str, n_envs: int, gym_kwargs: dict, use_async_envs: bool = False):
    """{task: {0: VectorEnv}}, as LeRobot's env factories return."""
    import gymnasium as gym

    from lerobot.envs.utils import freeze_after_episode_end

    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    fns = [freeze_after_episode_end(lambda: FR3KitchenRGBDEnv(task=task, **gym_kwargs)) for _ in range(n_envs)]
    if use_async_envs and n_envs > 1:
        vec = gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    else:
        vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    return {task: {0: vec}}


def add_phase_summary(eval_info_path) -> dict:
    """Add per-phase results to a ``lerobot-eval`` ``eval_info.json`` of ``fr3_kitchen_rgbd``
    (atomically) and return them: per episode ``s1_success`` / ``success`` and ``progress`` (the
    episode's max_reward: its best graded progress), and ``s1_pc``, ``s2_given_s1_pc``,
    ``overall_pc``, ``mean_progress``."""
    import json
    from pathlib import Path

    from ..datasets.io import write_json_atomic

    path = Path(eval_info_path)
    info = json.loads(path.read_text())
    rows = []
    for task in info.get("per_task") or []:
        metrics = task.get("metrics") or {}
        for max_reward, success in zip(metrics.get("max_rewards") or [], metrics.get("successes") or [], strict=True):
            rows.append({"episode_ix": len(rows), "s1_success": float(max_reward) >= 0.5, "success": bool(success),
                         "progress": float(max_reward)})  # fmt: skip
    if not rows:
        raise ValueError(f"{path} has no per-episode results (per_task[].metrics.max_rewards / successes of lerobot-eval)")
    s1 = sum(r["s1_success"] for r in rows)
    both = sum(r["success"] for r in rows)
    summary = {
        "n_episodes": len(rows),
        "s1_pc": 100.0 * s1 / len(rows),
        "s2_given_s1_pc": 100.0 * both / s1 if s1 else 0.0,
        "overall_pc": 100.0 * both / len(rows),
        "mean_progress": sum(r["progress"] for r in rows) / len(rows),
        "per_episode": rows,
    }
    info["fr3_kitchen_phases"] = summary
    write_json_atomic(path, info, indent=2)
    return summary


def phases_main() -> None:
    """``lerobot-trajfm-fr3-kitchen-phases --eval_info=outputs/eval/eval_info.json``"""
    import argparse

    parser = argparse.ArgumentParser(description=phases_main.__doc__)
    parser.add_argument("--eval_info", required=True)
    args = parser.parse_args()
    s = add_phase_summary(args.eval_info)
    print(f"fr3_kitchen: S1 {s['s1_pc']:.1f}% | S2 given S1 {s['s2_given_s1_pc']:.1f}% | overall {s['overall_pc']:.1f}% "
          f"| mean progress {s['mean_progress']:.3f} over {s['n_episodes']} episodes")
