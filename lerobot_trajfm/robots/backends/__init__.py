"""Backends of the TrajFM robots: what produces observations and executes actions.

``--robot.backend=<name>`` picks one from :data:`BACKENDS`. Only ``replay`` exists so far;
a hardware backend implements :class:`RobotBackend` and is added here.
"""

from __future__ import annotations

from .base import CameraInfo, RobotBackend, SensorFrame


def _replay():
    from .replay import ReplayBackend

    return ReplayBackend


BACKENDS = {"replay": _replay}


def make_backend(name: str, embodiment, config) -> RobotBackend:
    if name not in BACKENDS:
        raise ValueError(f"unknown robot backend {name!r}; choose one of {sorted(BACKENDS)}")
    return BACKENDS[name]()(embodiment, config)


__all__ = ["BACKENDS", "CameraInfo", "RobotBackend", "SensorFrame", "make_backend"]
