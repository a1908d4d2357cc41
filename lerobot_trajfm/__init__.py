"""lerobot_trajfm: Trajectory-Consistent Flow Matching for LeRobot.

Importing this package registers with LeRobot:
- the policy type ``trajfm`` (``--policy.type=trajfm``) and its processor steps.

LeRobot imports it by itself through the ``lerobot_policy_trajfm`` distribution.
"""

from .policy import TrajFMConfig, TrajFMPolicy, make_trajfm_pre_post_processors

__version__ = "0.1.0"

__all__ = ["TrajFMConfig", "TrajFMPolicy", "make_trajfm_pre_post_processors", "__version__"]
