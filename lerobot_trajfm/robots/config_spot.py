"""``--robot.type=spot``: Boston Dynamics Spot arm with a body RealSense and the hand camera."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig

from .config_trajfm_robot import TrajFMRobotConfig


@RobotConfig.register_subclass("spot")
@dataclass(kw_only=True)
class SpotConfig(TrajFMRobotConfig):
    """Spot's 6-DOF arm + gripper in the body frame, 20 Hz; see :mod:`lerobot_trajfm.robots.embodiments`."""
