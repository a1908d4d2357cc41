"""lerobot_trajfm: Trajectory-Consistent Flow Matching for LeRobot.

Importing this package registers with LeRobot:
- the policy type ``trajfm`` (``--policy.type=trajfm``) and its processor steps
  (``trajfm_point_cloud_batch``, ``trajfm_rgbd_to_point_cloud``);
- the environment ``metaworld_rgbd`` (``--env.type=metaworld_rgbd``);
- a column-wise read path for LeRobot's dataset reader on this plugin's point-cloud
  datasets (:mod:`lerobot_trajfm.datasets.column_cache`; items are unchanged, only faster).

LeRobot imports it by itself through the ``lerobot_policy_trajfm`` distribution.
"""

import os

# Offscreen rendering without a display: MuJoCo picks its GL backend when it is first imported,
# and LeRobot's own imports below can be the first, so choose EGL before any of them.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

from .envs import MetaworldRGBDEnvConfig  # noqa: E402
from .policy import TrajFMConfig, TrajFMPolicy, make_trajfm_pre_post_processors  # noqa: E402
from .processors.rgbd_to_point_cloud import RGBDToPointCloudStep  # noqa: E402
from . import robots  # noqa: F401, E402  registers the robots franka_fr3 and spot
from .datasets import column_cache as _column_cache  # noqa: E402

_column_cache.install()

__version__ = "0.1.0"

__all__ = [
    "MetaworldRGBDEnvConfig",
    "RGBDToPointCloudStep",
    "TrajFMConfig",
    "TrajFMPolicy",
    "make_trajfm_pre_post_processors",
    "__version__",
]
