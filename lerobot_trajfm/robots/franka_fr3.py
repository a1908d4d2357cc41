"""The ``franka_fr3`` robot (LeRobot finds it by name: ``FrankaFR3Config`` -> ``FrankaFR3``)."""

from __future__ import annotations

from .config_franka_fr3 import FrankaFR3Config
from .embodiments import FRANKA_FR3
from .robot import TrajFMRobot


class FrankaFR3(TrajFMRobot):
    """Franka FR3: agent-view + eye-in-hand RealSense RGB-D, 21-d proprioception, 7-d EE delta action, 20 Hz."""

    config_class = FrankaFR3Config
    name = "franka_fr3"
    embodiment = FRANKA_FR3
