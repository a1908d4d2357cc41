"""Backends of the TrajFM robots: what produces observations and executes actions.

``--robot.backend=<name>`` picks one from :data:`BACKENDS`: ``replay`` (a recorded episode) and
``sim`` (the FR3 in MuJoCo's Franka Kitchen, closed loop);
a hardware backend implements :class:`RobotBackend` and is added here.
"""

from __future__ import annotations

from .base import CameraInfo, RobotBackend, SensorFrame


def _replay():
    from .replay import ReplayBackend

    return ReplayBackend


def _sim():
    from .sim import SimBackend

    return SimBackend


BACKENDS = {"replay": _replay, "sim": _sim}


def make_backend(name: str, embodiment, config) -> RobotBackend:
    if name not in BACKENDS:
        raise ValueError(f"unknown robot backend {name!r}; choose one of {sorted(BACKENDS)}")
    return BACKENDS[name]()(embodiment, config)


__all__ = ["BACKENDS", "CameraInfo", "RobotBackend", "SensorFrame", "make_backend"]
