"""MetaWorld v3 as an RGB-D environment: two cameras with metric depth and calibration.

Built on LeRobot's own ``MetaworldEnv`` (task set-up, seeded initial states, success and
reward, expert policies), with rendering replaced by a ``mujoco.Renderer`` that draws colour
and depth for every camera with shadows, reflections and multi-sampling off (~5x faster).

Observation of one env (``preprocess_observation`` turns it into LeRobot's keys):

- ``pixels``: {camera: (H, W, 3) uint8} -> ``observation.images.<camera>``
- ``images.<camera>_depth``: (1, H, W) float32 depth in millimetres (LeRobot's unit; 0 =
  invalid) -> ``observation.images.<camera>_depth``
- ``camera_pose.<camera>``: (4, 4) camera-to-world, OpenCV camera axes
- ``camera_intrinsics.<camera>``: (3, 3) pinhole intrinsics in pixels
- ``agent_pos``: (4,) hand xyz + gripper opening -> ``observation.state``

``corner2`` is mounted upside down in MetaWorld; as LeRobot does, its images are rotated by
180 degrees for display, and its pose is adjusted to match, so back-projection needs no
special case.
"""

from __future__ import annotations

import os

# Headless machines: render offscreen with EGL unless the user chose a backend (must happen
# before mujoco is first imported).
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS, MetaworldEnv  # noqa: E402

from ..geometry.pointcloud import intrinsics_from_fovy, opengl_to_opencv_pose, rotate_image_180  # noqa: E402
from .configs import DEFAULT_VISUALIZATION_SIZE  # noqa: E402

DEFAULT_CAMERAS = ("corner2", "gripperPOV")
# Workspace box (world frame, metres) that keeps the drawer, objects and gripper of the
# table-top tasks and drops the table top, floor and background.
WORKSPACE_CROP_MIN = (-0.5, 0.25, 0.005)
WORKSPACE_CROP_MAX = (0.5, 1.05, 0.6)
ROTATED_CAMERAS = ("corner2",)  # shown rotated by 180 degrees, as LeRobot does


def metaworld_tasks(task: str) -> list[str]:
    """Expand a task name, a LeRobot task group ("easy", "medium", ...) or a comma list."""
    names: list[str] = []
    for item in (t.strip() for t in task.split(",") if t.strip()):
        names.extend(DIFFICULTY_TO_TASKS.get(item, [item]))
    unknown = [n for n in names if n.replace("metaworld-", "") not in TASK_DESCRIPTIONS]
    if unknown or not names:
        raise ValueError(
            f"Unknown MetaWorld task(s) {unknown or task!r}; use v3 task names such as 'drawer-open-v3' "
            f"or the groups {sorted(DIFFICULTY_TO_TASKS)}"
        )
    return names


class MetaworldRGBDEnv(MetaworldEnv):
    """One MetaWorld task rendered as RGB-D from several cameras, with calibration."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str,
        cameras: tuple[str, ...] = DEFAULT_CAMERAS,
        image_size: int = 128,
        visualization_size: int = DEFAULT_VISUALIZATION_SIZE,
        fast_render: bool = True,
        max_episode_steps: int = 500,
        full_episodes: bool = False,
        video_from_observation: bool = False,
    ):
        super().__init__(
            task=task,
            camera_name="corner2",
            obs_type="pixels_agent_pos",
            observation_width=image_size,
            observation_height=image_size,
            visualization_width=visualization_size,
            visualization_height=visualization_size,
        )
        self.cameras = tuple(cameras)
        self.image_size = image_size
        self.fast_render = fast_render
        self._max_episode_steps = max_episode_steps
        # DP3's evaluation protocol: run every episode to its step limit (no stop at the first
        # success), so the summed reward covers the whole episode; is_success stays True once any
        # step succeeded.
        self.full_episodes = full_episodes
        self._succeeded = False
        self._renderer = None
        self._vis_renderer = None
        self.last_raw_obs: np.ndarray | None = None
        self.video_from_observation = video_from_observation
        self._last_frame: np.ndarray | None = None  # the observation's first-camera colour frame
        h = w = image_size
        obs_spaces = {
            "pixels": spaces.Dict(
                {cam: spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8) for cam in self.cameras}
            ),
            "agent_pos": spaces.Box(-1000.0, 1000.0, shape=(4,), dtype=np.float64),
        }
        for cam in self.cameras:
            obs_spaces[f"images.{cam}_depth"] = spaces.Box(0.0, np.inf, shape=(1, h, w), dtype=np.float32)
            obs_spaces[f"camera_pose.{cam}"] = spaces.Box(-np.inf, np.inf, shape=(4, 4), dtype=np.float32)
            obs_spaces[f"camera_intrinsics.{cam}"] = spaces.Box(-np.inf, np.inf, shape=(3, 3), dtype=np.float32)
        self.observation_space = spaces.Dict(obs_spaces)

    def reset(self, seed: int | None = None, **kwargs):
        self._succeeded = False
        return super().reset(seed=seed, **kwargs)

    def step(self, action):
        if not self.full_episodes:
            return super().step(action)  # LeRobot's: the episode ends at the first success
        action = np.asarray(action, dtype=np.float32)
        if action.ndim != 1:
            raise ValueError(f"Expected action to be 1-D (shape (action_dim,)), but got shape {action.shape}")
        raw_obs, reward, done, truncated, info = self._env.step(action)
        self._succeeded = self._succeeded or bool(info.get("success", 0))
        info.update({"task": self.task, "done": done, "is_success": self._succeeded})
        observation = self._format_raw_obs(raw_obs)
        if done:
            info["final_info"] = {"task": self.task, "done": bool(done), "is_success": self._succeeded}
            self.reset()
        return observation, reward, bool(done), truncated, info

    # ----- rendering -----
    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        super()._ensure_env()
        import mujoco

        model = self._env.model
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        missing = [cam for cam in self.cameras if cam not in names]
        if missing:
            raise ValueError(f"MetaWorld has no camera(s) {missing}; cameras are {names}")
        if self.fast_render:
            # Read when a rendering context is created: set before making the renderers.
            model.vis.quality.shadowsize = 0
            model.vis.quality.offsamples = 0
        self._renderer = self._make_renderer(self.image_size, self.image_size)
        self._camera_ids = {cam: names.index(cam) for cam in self.cameras}
        self._intrinsics = {
            cam: intrinsics_from_fovy(float(model.cam_fovy[i]), self.image_size, self.image_size)
            for cam, i in self._camera_ids.items()
        }

    def _make_renderer(self, height: int, width: int):
        import mujoco

        renderer = mujoco.Renderer(self._env.model, height, width)
        if self.fast_render:
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return renderer

    def intrinsics(self, camera: str) -> np.ndarray:
        self._ensure_env()
        return self._intrinsics[camera]

    def camera_moves(self, camera: str) -> bool:
        """Whether the camera is attached to a moving body (not the world)."""
        self._ensure_env()
        return int(self._env.model.cam_bodyid[self._camera_ids[camera]]) != 0

    def camera_pose(self, camera: str) -> np.ndarray:
        """Camera-to-world of the displayed image (OpenCV camera axes)."""
        i = self._camera_ids[camera]
        data = self._env.data
        pose_gl = np.eye(4)
        pose_gl[:3, :3] = data.cam_xmat[i].reshape(3, 3)
        pose_gl[:3, 3] = data.cam_xpos[i]
        pose = opengl_to_opencv_pose(pose_gl)
        return rotate_image_180(pose) if camera in ROTATED_CAMERAS else pose

    def render_rgbd(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 colour and (H, W) metric depth in metres, as displayed."""
        r = self._renderer
        r.update_scene(self._env.data, camera=camera)
        rgb = r.render()
        r.enable_depth_rendering()
        r.update_scene(self._env.data, camera=camera)
        depth = r.render()
        r.disable_depth_rendering()
        if camera in ROTATED_CAMERAS:
            rgb, depth = np.flip(rgb, (0, 1)), np.flip(depth, (0, 1))
        return np.ascontiguousarray(rgb), np.ascontiguousarray(depth)

    def render(self) -> np.ndarray:
        """The agent-view colour frame for lerobot-eval's videos: the last observation's (with
        ``video_from_observation``) or a render at visualization size."""
        if self.video_from_observation and self._last_frame is not None:
            return self._last_frame
        self._ensure_env()
        if self._vis_renderer is None:
            self._vis_renderer = self._make_renderer(self.visualization_height, self.visualization_width)
        camera = self.cameras[0]
        self._vis_renderer.update_scene(self._env.data, camera=camera)
        image = self._vis_renderer.render()
        return np.ascontiguousarray(np.flip(image, (0, 1)) if camera in ROTATED_CAMERAS else image)

    def _format_raw_obs(self, raw_obs: np.ndarray) -> dict:
        self.last_raw_obs = np.asarray(raw_obs)
        obs: dict = {"pixels": {}, "agent_pos": np.asarray(raw_obs[:4], dtype=np.float64)}
        for cam in self.cameras:
            rgb, depth = self.render_rgbd(cam)
            obs["pixels"][cam] = rgb
            obs[f"images.{cam}_depth"] = (depth * 1000.0).astype(np.float32)[None]
            obs[f"camera_pose.{cam}"] = self.camera_pose(cam).astype(np.float32)
            obs[f"camera_intrinsics.{cam}"] = self._intrinsics[cam].astype(np.float32)
        self._last_frame = obs["pixels"][self.cameras[0]]
        return obs

    def close(self):
        for renderer in (self._renderer, self._vis_renderer):
            if renderer is not None:
                renderer.close()
        self._renderer = self._vis_renderer = None
        super().close()


def create_metaworld_rgbd_envs(task: str, n_envs: int, gym_kwargs: dict, use_async_envs: bool = False):
    """{task_group: {task_id: VectorEnv}} as LeRobot's create_metaworld_envs, with this env.

    Each sub-env is wrapped in LeRobot's FreezeAfterEpisodeEnd, so one that has finished
    stops rendering while the others run on.
    """
    import gymnasium as gym

    from lerobot.envs.utils import freeze_after_episode_end

    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    out: dict[str, dict[int, gym.vector.VectorEnv]] = {}
    for group in (t.strip() for t in task.split(",") if t.strip()):
        for task_id, name in enumerate(metaworld_tasks(group)):
            fns = [freeze_after_episode_end(lambda n=name: MetaworldRGBDEnv(task=n, **gym_kwargs)) for _ in range(n_envs)]
            if use_async_envs and n_envs > 1:
                vec = gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
            else:
                vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
            out.setdefault(group, {})[task_id] = vec
    return out
