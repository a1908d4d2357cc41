"""The paper's two embodiments as LeRobot robots: ``franka_fr3`` and ``spot``.

Importing this package registers ``--robot.type=franka_fr3`` and ``--robot.type=spot`` with
LeRobot. Both run on the simulated ``replay`` backend (``--robot.backend=replay``), which
streams one episode of a LeRobotDataset as the sensor stream and takes the policy's
actions; ``lerobot-trajfm-make-robot-dataset`` generates such datasets. See docs/robots.md.
"""

from .config_franka_fr3 import FrankaFR3Config
from .config_spot import SpotConfig
from .config_trajfm_robot import TrajFMRobotConfig
from .franka_fr3 import FrankaFR3
from .robot import ActionError, ActionLimitError, TrajFMRobot
from .spot import Spot

__all__ = [
    "ActionError",
    "ActionLimitError",
    "FrankaFR3",
    "FrankaFR3Config",
    "Spot",
    "SpotConfig",
    "TrajFMRobot",
    "TrajFMRobotConfig",
]
