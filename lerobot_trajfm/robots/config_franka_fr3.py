"""``--robot.type=franka_fr3``: Franka FR3 with an agent-view and an eye-in-hand RealSense."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig

from .config_trajfm_robot import TrajFMRobotConfig


@RobotConfig.register_subclass("franka_fr3")
@dataclass(kw_only=True)
class FrankaFR3Config(TrajFMRobotConfig):
    """Franka FR3 (7-DOF arm, Franka Hand), 20 Hz; see :mod:`lerobot_trajfm.robots.embodiments`."""
