"""LeRobot env configs registered by this plugin (``--env.type=metaworld_rgbd``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_STATE


def rgbd_env_features(
    cameras: list[str], height: int, width: int, *, action_dim: int, state_dim: int
) -> tuple[dict[str, PolicyFeature], dict[str, str]]:
    """The env features of an RGB-D env and their LeRobot names (``EnvConfig.features_map``).

    Per camera: ``pixels/<cam>`` (H, W, 3) -> ``observation.images.<cam>``, ``images.<cam>_depth``
    (H, W, 1, metres) -> ``observation.images.<cam>_depth`` and ``camera_pose.<cam>`` (4, 4
    camera-to-world) -> ``observation.camera_pose.<cam>``; plus ``agent_pos`` -> ``observation.state``
    and the action.
    """
    features = {
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
    }
    features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
    for cam in cameras:
        features[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(height, width, 3))
        features_map[f"pixels/{cam}"] = f"observation.images.{cam}"
        features[f"images.{cam}_depth"] = PolicyFeature(type=FeatureType.VISUAL, shape=(height, width, 1))
        features_map[f"images.{cam}_depth"] = f"observation.images.{cam}_depth"
        features[f"camera_pose.{cam}"] = PolicyFeature(type=FeatureType.STATE, shape=(4, 4))
        features_map[f"camera_pose.{cam}"] = f"observation.camera_pose.{cam}"
    return features, features_map


DEFAULT_VISUALIZATION_SIZE = 256


@dataclass
class RGBDEnvConfig(EnvConfig):
    """What every RGB-D env of this plugin shares (an abstract base, not an ``--env.type``).

    Args:
        cameras: rendered cameras, in the order of the policy's point-cloud views.
        visualization_size: size of the square frames rendered for lerobot-eval's videos
            (``DEFAULT_VISUALIZATION_SIZE`` when unset). It has no effect with
            ``video_from_observation``, so setting both is an error.
        video_from_observation: the videos film the observation's first-camera colour frame (at
            the camera's image size) instead of rendering a ``visualization_size`` frame per step,
            which costs about as much as the observation's own renders on a CPU. The episodes and
            results are the same either way.
        fast_render: shadows, reflections and multi-sampling off (~17 ms instead of ~100 ms
            per RGB-D pair at 128x128 on MetaWorld, measured here).
        episode_length: step limit per episode.
    """

    cameras: list[str] = field(default_factory=list)
    visualization_size: int | None = None
    video_from_observation: bool = False
    fast_render: bool = True
    episode_length: int = 1

    def _check_rgbd_fields(self, image_sizes: dict[str, int]) -> None:
        """Clear errors at parse time, naming the field, for what would fail deep in a rollout."""
        if not self.cameras:
            raise ValueError("env.cameras must name at least one camera")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"env.cameras names a camera twice: {self.cameras}")
        for name, value in {**image_sizes, "episode_length": self.episode_length}.items():
            if value <= 0:
                raise ValueError(f"env.{name} must be positive, got {value}")
        if self.visualization_size is not None:
            if self.video_from_observation:
                raise ValueError(
                    "env.visualization_size has no effect with env.video_from_observation=true (the videos "
                    "film the observation's frame at the camera's image size): set one of them, not both"
                )
            if self.visualization_size <= 0:
                raise ValueError(f"env.visualization_size must be positive, got {self.visualization_size}")

    def _shared_gym_kwargs(self) -> dict:
        """The env arguments built from the shared fields (each subclass adds its own)."""
        return {
            "visualization_size": self.visualization_size or DEFAULT_VISUALIZATION_SIZE,
            "video_from_observation": self.video_from_observation,
            "fast_render": self.fast_render,
            "max_episode_steps": self.episode_length,
        }


@EnvConfig.register_subclass("metaworld_rgbd")
@dataclass
class MetaworldRGBDEnvConfig(RGBDEnvConfig):
    """MetaWorld v3 with RGB + metric depth + calibration from several cameras.

    Args (and those of ``RGBDEnvConfig``):
        task: a MetaWorld v3 task ("drawer-open-v3"), one of LeRobot's task groups ("easy",
            "medium", "hard", "very_hard") or a comma-separated list of either.
        cameras: ``corner2`` is the agent view, ``gripperPOV`` the eye-in-hand view that moves
            with the gripper.
        image_size: square image size of every camera (DP3 uses 128).
        episode_length: MetaWorld's step limit is 500.
        full_episodes: DP3's evaluation protocol (off by default): every episode runs to
            ``episode_length`` instead of ending at its first success, so ``sum_reward`` is the
            reward of the whole fixed-length episode; success = any step succeeded. Compare
            rewards across methods under the same protocol only.
    """

    task: str = "drawer-open-v3"
    fps: int = 80  # MetaWorld's control rate (frame_skip 5 x 2.5 ms)
    cameras: list[str] = field(default_factory=lambda: ["corner2", "gripperPOV"])
    image_size: int = 128
    episode_length: int = 500
    full_episodes: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        try:
            from .metaworld_rgbd import metaworld_tasks
        except ImportError as error:  # metaworld is an optional extra
            raise ImportError(
                "env.type=metaworld_rgbd needs MetaWorld: pip install 'lerobot_policy_trajfm[metaworld]'"
            ) from error
        metaworld_tasks(self.task)  # a clear error for unknown task names, at parse time
        self._check_rgbd_fields({"image_size": self.image_size})
        self.features, self.features_map = rgbd_env_features(
            self.cameras, self.image_size, self.image_size, action_dim=4, state_dim=4
        )

    @property
    def gym_kwargs(self) -> dict:
        return {
            "cameras": tuple(self.cameras),
            "image_size": self.image_size,
            **self._shared_gym_kwargs(),
            "full_episodes": self.full_episodes,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from .metaworld_rgbd import create_metaworld_rgbd_envs

        return create_metaworld_rgbd_envs(self.task, n_envs, self.gym_kwargs, use_async_envs=use_async_envs)


@EnvConfig.register_subclass("fr3_kitchen_rgbd")
@dataclass
class FR3KitchenRGBDEnvConfig(RGBDEnvConfig):
    """The Franka FR3 in the Franka Kitchen (MuJoCo), RGB-D from two cameras, two-phase task.

    Args (and those of ``RGBDEnvConfig``):
        task: "microwave-kettle" (S1 open the microwave, S2 kettle onto the top-left burner).
        cameras: ``agentview`` (static, D435-like) and ``eye_in_hand`` (D405-like, on the hand).
        image_height, image_width: camera image size (the recorder's default 96 x 128).
        episode_length: step limit at 20 Hz.
    """

    task: str = "microwave-kettle"
    fps: int = 20
    cameras: list[str] = field(default_factory=lambda: ["agentview", "eye_in_hand"])
    image_height: int = 96
    image_width: int = 128
    episode_length: int = 400
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        from ..sim.fr3_kitchen import check_task

        check_task(self.task)
        self._check_rgbd_fields({"image_height": self.image_height, "image_width": self.image_width})
        self.features, self.features_map = rgbd_env_features(
            self.cameras, self.image_height, self.image_width, action_dim=7, state_dim=21
        )

    @property
    def gym_kwargs(self) -> dict:
        return {
            "cameras": tuple(self.cameras),
            "image_height": self.image_height,
            "image_width": self.image_width,
            **self._shared_gym_kwargs(),
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from .fr3_kitchen_rgbd import create_fr3_kitchen_envs

        return create_fr3_kitchen_envs(self.task, n_envs, self.gym_kwargs, use_async_envs=use_async_envs)
