"""Environments for lerobot-eval / lerobot-train: ``metaworld_rgbd``."""

from .configs import MetaworldRGBDEnvConfig

__all__ = ["MetaworldRGBDEnvConfig"]
