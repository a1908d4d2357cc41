"""Environments for lerobot-eval / lerobot-train: ``metaworld_rgbd``, ``fr3_kitchen_rgbd``."""

from .configs import FR3KitchenRGBDEnvConfig, MetaworldRGBDEnvConfig

__all__ = ["FR3KitchenRGBDEnvConfig", "MetaworldRGBDEnvConfig"]
