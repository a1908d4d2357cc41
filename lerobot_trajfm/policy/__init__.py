"""The ``trajfm`` LeRobot policy: configuration, modeling and processors (LeRobot's split)."""

from .configuration_trajfm import TrajFMConfig
from .modeling_trajfm import TrajFMPolicy
from .processor_trajfm import make_trajfm_pre_post_processors

__all__ = ["TrajFMConfig", "TrajFMPolicy", "make_trajfm_pre_post_processors"]
