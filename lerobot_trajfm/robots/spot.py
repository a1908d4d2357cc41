"""The ``spot`` robot (LeRobot finds it by name: ``SpotConfig`` -> ``Spot``)."""

from __future__ import annotations

from .config_spot import SpotConfig
from .embodiments import SPOT
from .robot import TrajFMRobot


class Spot(TrajFMRobot):
    """Spot arm: body RealSense + hand camera RGB-D, 21-d proprioception, 7-d EE delta action, 20 Hz."""

    config_class = SpotConfig
    name = "spot"
    embodiment = SPOT
