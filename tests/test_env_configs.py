"""The RGB-D env configs (``--env.type=metaworld_rgbd`` / ``fr3_kitchen_rgbd``) refuse bad fields
when they are parsed, naming the field, instead of failing in the middle of a rollout."""

from dataclasses import dataclass

import draccus
import pytest
from lerobot.envs.configs import EnvConfig

from lerobot_trajfm.envs.configs import (
    DEFAULT_VISUALIZATION_SIZE,
    FR3KitchenRGBDEnvConfig,
    MetaworldRGBDEnvConfig,
)

SIZE_FIELDS = {
    MetaworldRGBDEnvConfig: ["image_size"],
    FR3KitchenRGBDEnvConfig: ["image_height", "image_width"],
}
CONFIGS = list(SIZE_FIELDS)


@dataclass
class _EvalLike:
    """The ``env`` part of lerobot-eval's config, parsed the way draccus parses it there."""

    env: EnvConfig


@pytest.mark.parametrize("config", CONFIGS)
def test_visualization_size_defaults_and_is_passed_to_the_env(config):
    assert config().gym_kwargs["visualization_size"] == DEFAULT_VISUALIZATION_SIZE
    assert config(visualization_size=64).gym_kwargs["visualization_size"] == 64
    assert config(video_from_observation=True).gym_kwargs["video_from_observation"] is True


@pytest.mark.parametrize("config", CONFIGS)
def test_visualization_size_with_video_from_observation_is_an_error(config):
    with pytest.raises(ValueError, match="visualization_size has no effect with env.video_from_observation"):
        config(visualization_size=64, video_from_observation=True)


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"cameras": []}, "env.cameras must name at least one camera"),
        ({"episode_length": 0}, "env.episode_length must be positive, got 0"),
        ({"visualization_size": -1}, "env.visualization_size must be positive, got -1"),
    ],
)
def test_bad_shared_fields_are_errors_naming_them(config, fields, message):
    with pytest.raises(ValueError, match=message):
        config(**fields)


@pytest.mark.parametrize("config", CONFIGS)
def test_a_camera_named_twice_and_a_zero_image_size_are_errors(config):
    camera = config().cameras[0]
    with pytest.raises(ValueError, match="env.cameras names a camera twice"):
        config(cameras=[camera, camera])
    for name in SIZE_FIELDS[config]:
        with pytest.raises(ValueError, match=f"env.{name} must be positive, got 0"):
            config(**{name: 0})


@pytest.mark.parametrize("env_type", ["metaworld_rgbd", "fr3_kitchen_rgbd"])
def test_the_cli_parse_refuses_both_video_settings(env_type):
    """What ``lerobot-eval --env.type=... --env.visualization_size=64 --env.video_from_observation=true``
    hits: draccus wraps the config's ValueError, which names the fields."""
    args = [f"--env.type={env_type}", "--env.video_from_observation=true"]
    assert draccus.parse(_EvalLike, args=args).env.video_from_observation is True
    with pytest.raises(Exception) as info:
        draccus.parse(_EvalLike, args=[*args, "--env.visualization_size=64"])
    causes, error = [], info.value
    while error is not None:
        causes.append(error)
        error = error.__cause__ or error.__context__
    assert any(isinstance(e, ValueError) and "env.visualization_size" in str(e) for e in causes), causes
