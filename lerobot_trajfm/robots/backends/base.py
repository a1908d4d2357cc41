"""The interface between a TrajFM robot (LeRobot side) and what drives it (hardware or replay).

The robot class (:class:`lerobot_trajfm.robots.robot.TrajFMRobot`) owns everything LeRobot
and the policy see: feature names, the conversion of sensor frames into LeRobot
observations (depth as uint16 millimetres, like LeRobot's RealSense camera), action parsing,
validation and per-axis limits. A backend only moves SI-unit arrays:

- :meth:`RobotBackend.read` returns a :class:`SensorFrame` (21-d state, RGB uint8, depth
  float32 metres with 0 = no return, camera-to-base poses);
- :meth:`RobotBackend.send` receives the 7-d action after validation and limits.

A hardware backend (e.g. libfranka / Spot SDK + RealSense) implements the same six methods
and is added to :data:`lerobot_trajfm.robots.backends.BACKENDS`; the policy side is untouched.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from ..embodiments import Embodiment


@dataclass
class CameraInfo:
    """What is known about a camera before connecting: image size and calibration
    (the dataset calibration format, see :mod:`lerobot_trajfm.robots.dataset_format`)."""

    name: str
    height: int
    width: int
    calibration: dict
    sensor: str = ""


@dataclass
class SensorFrame:
    state: np.ndarray  # (21,) float32, the robot's proprioception layout
    rgb: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8
    depth: dict[str, np.ndarray]  # camera -> (H, W) float32 metres, 0 = no return
    camera_poses: dict[str, np.ndarray]  # camera -> (4, 4) camera-to-base, OpenCV axes
    index: int = 0  # frame counter (replay: the frame of the recorded episode)
    extra: dict = field(default_factory=dict)


class RobotBackend(abc.ABC):
    name: str = "backend"

    def __init__(self, embodiment: Embodiment, config) -> None:
        self.embodiment = embodiment
        self.config = config

    @property
    @abc.abstractmethod
    def cameras(self) -> dict[str, CameraInfo]:
        """Camera name -> :class:`CameraInfo`; available before :meth:`connect`."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool: ...

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def read(self) -> SensorFrame:
        """The current sensor frame."""

    @abc.abstractmethod
    def send(self, action: np.ndarray, *, requested: np.ndarray, clipped: list[str]) -> None:
        """Execute one validated 7-d action (``requested`` is what the caller asked for before
        the limits; ``clipped`` names the axes the limits changed)."""

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    def move_to(self, targets: dict[str, float]) -> None:
        """Joint/pose position targets (LeRobot's return-to-initial-position sends these)."""
        raise NotImplementedError(f"the {self.name} backend does not take position targets ({sorted(targets)})")

    @property
    def finished(self) -> bool:
        """True once the backend has nothing more to stream (replay: the recording ran out)."""
        return False
