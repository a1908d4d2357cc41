"""Entry point for LeRobot's plugin discovery.

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_``
under that very name; this module is that name and registers everything by importing
:mod:`lerobot_trajfm`.
"""

import lerobot_trajfm  # noqa: F401
