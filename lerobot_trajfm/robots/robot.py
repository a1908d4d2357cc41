"""The LeRobot ``Robot`` shared by ``franka_fr3`` and ``spot``: features, observations, safe actions.

Observations (``get_observation``), as LeRobot's recorders and ``lerobot-rollout`` expect:

- the 21 proprioception entries as floats (``joint_1.pos``, ..., see :mod:`.embodiments`),
  which LeRobot gathers into ``observation.state``;
- ``<cam>``: (H, W, 3) uint8 colour and ``<cam>_depth``: (H, W, 1) uint16 depth in
  millimetres, 0 = no return - exactly what LeRobot's own RealSense camera returns. LeRobot
  records uint16 depth with the unit "mm", and ``prepare_observation_for_inference`` passes
  it to the policy unscaled, as (1, 1, H, W) millimetres: the unit of the trajfm point-cloud
  recipe (``depth_unit="mm"``, how ``lerobot-trajfm-build-point-clouds`` builds clouds).

Camera calibrations are in :attr:`TrajFMRobot.camera_calibrations`; the poses of the last
observation's cameras (the eye-in-hand one moves) in :meth:`TrajFMRobot.camera_poses`.
LeRobot 0.6.1's deployment loop can carry only scalar robot features and (H, W, C) images
to the policy and into recorded datasets, so neither travels as a per-frame observation.

Actions (``send_action``): a dict with exactly the 7 action names (or a 7-vector). Wrong
names or size, non-numbers and NaN/inf are refused with an error naming the entry; values
outside the per-axis limits are clipped (logged) or refused (``limit_mode``). What was
executed is returned, as LeRobot's API asks. Position targets made of proprioception
``.pos`` names (LeRobot's return-to-initial-position) go to the backend's ``move_to``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from .backends import make_backend
from .backends.base import SensorFrame
from .embodiments import Embodiment

logger = logging.getLogger(__name__)


class ActionError(ValueError):
    """An action the robot refuses (wrong entries or size, not a number, NaN, outside limits)."""


class ActionLimitError(ActionError):
    """An action outside the configured per-axis limits with ``limit_mode="refuse"``."""


def depth_to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """float metres (H, W), 0 = invalid -> uint16 millimetres (H, W, 1), 0 = invalid."""
    depth = np.asarray(depth_m, dtype=np.float64)
    mm = np.where(np.isfinite(depth) & (depth > 0), np.round(depth * 1000.0), 0.0)
    mm = np.where(mm > np.iinfo(np.uint16).max, 0.0, mm)  # beyond 65.535 m: no return
    return mm.astype(np.uint16)[..., None]


class TrajFMRobot(Robot):
    """Base of :class:`~lerobot_trajfm.robots.FrankaFR3` and :class:`~lerobot_trajfm.robots.Spot`."""

    embodiment: Embodiment

    def __init__(self, config):
        super().__init__(config)
        self.config = config
        emb = self.embodiment
        self.action_low = np.asarray(config.action_low if config.action_low is not None else emb.action_low, dtype=np.float64)
        self.action_high = np.asarray(config.action_high if config.action_high is not None else emb.action_high, dtype=np.float64)
        if np.any(self.action_low > self.action_high):
            raise ValueError(f"{self.name}: action_low must not exceed action_high")
        self.backend = make_backend(config.backend, emb, config)
        self.cameras = dict(self.backend.cameras)  # name -> CameraInfo (LeRobot counts these)
        self._last_frame: SensorFrame | None = None
        self._position_names = {n for n in emb.state_names if n.endswith(".pos")}

    # ----- features -----
    @property
    def observation_features(self) -> dict:
        features: dict = {name: float for name in self.embodiment.state_names}
        for name, cam in self.cameras.items():
            features[name] = (cam.height, cam.width, 3)
            features[f"{name}_depth"] = (cam.height, cam.width, 1)
        return features

    @property
    def action_features(self) -> dict:
        return {name: float for name in self.embodiment.action_names}

    @property
    def camera_calibrations(self) -> dict[str, dict]:
        """Camera -> calibration (intrinsics, extrinsics or per-frame pose, frame, hand-eye)."""
        return {name: cam.calibration for name, cam in self.cameras.items()}

    def camera_poses(self) -> dict[str, np.ndarray]:
        """Camera-to-base poses (OpenCV axes) of the cameras at the last observation."""
        if self._last_frame is None:
            raise RuntimeError(f"{self.name}: no observation yet; call get_observation() first")
        return {k: v.copy() for k, v in self._last_frame.camera_poses.items()}

    # ----- connection -----
    @property
    def is_connected(self) -> bool:
        return self.backend.is_connected

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        self.backend.connect()
        self.configure()
        logger.info("%s connected (backend %s)", self.name, self.backend.name)

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to do: the camera calibration comes with the backend (replay: the dataset)."""

    def configure(self) -> None:
        """Nothing to configure for the replay backend."""

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self.backend.disconnect()
        logger.info("%s disconnected", self.name)

    # ----- I/O -----
    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        frame = self.backend.read()
        self._last_frame = frame
        state = np.asarray(frame.state, dtype=np.float32).reshape(-1)
        if state.shape != (21,):
            raise RuntimeError(f"{self.name}: backend {self.backend.name} returned a {state.shape} state, expected (21,)")
        observation: dict[str, Any] = {name: float(v) for name, v in zip(self.embodiment.state_names, state, strict=True)}
        for name in self.cameras:
            observation[name] = frame.rgb[name]
            observation[f"{name}_depth"] = depth_to_millimetres(frame.depth[name])
        return observation

    def send_action(self, action) -> dict[str, float]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        targets = self._position_targets(action)
        if targets is not None:
            self.backend.move_to(targets)
            return dict(targets)
        requested = self._action_vector(action)
        executed, clipped = self._apply_limits(requested)
        self.backend.send(executed, requested=requested, clipped=clipped)
        return {name: float(v) for name, v in zip(self.embodiment.action_names, executed, strict=True)}

    # ----- action checks -----
    def _position_targets(self, action) -> dict[str, float] | None:
        if not isinstance(action, Mapping) or not action:
            return None
        keys = set(action)
        if keys <= self._position_names and not keys & set(self.embodiment.action_names):
            return {k: float(_scalar(v, k, self.name)) for k, v in action.items()}
        return None

    def _action_vector(self, action) -> np.ndarray:
        names = self.embodiment.action_names
        if isinstance(action, Mapping):
            missing = [n for n in names if n not in action]
            unexpected = sorted(set(action) - set(names))
            if missing or unexpected:
                raise ActionError(
                    f"{self.name}: an action needs exactly the {len(names)} entries {list(names)}; "
                    f"missing {missing}, unexpected {unexpected}"
                )
            vector = np.array([_scalar(action[n], n, self.name) for n in names], dtype=np.float64)
        else:
            if isinstance(action, torch.Tensor):
                action = action.detach().cpu().numpy()
            try:
                vector = np.asarray(action, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError) as error:
                raise ActionError(f"{self.name}: an action must be a dict or a vector of numbers ({error})") from None
            if vector.size != len(names):
                raise ActionError(
                    f"{self.name}: an action needs {len(names)} values {list(names)}, got {vector.size} "
                    f"(shape {np.shape(action)})"
                )
        bad = [f"{names[i]}={vector[i]}" for i in np.flatnonzero(~np.isfinite(vector))]
        if bad:
            raise ActionError(f"{self.name}: refusing a non-finite action ({', '.join(bad)}); nothing was sent")
        return vector

    def _apply_limits(self, vector: np.ndarray) -> tuple[np.ndarray, list[str]]:
        names = self.embodiment.action_names
        outside = np.flatnonzero((vector < self.action_low) | (vector > self.action_high))
        if not len(outside):
            return vector, []
        detail = ", ".join(
            f"{names[i]}={vector[i]:.4f} not in [{self.action_low[i]:g}, {self.action_high[i]:g}]" for i in outside
        )
        if self.config.limit_mode == "refuse":
            raise ActionLimitError(f"{self.name}: refusing an action outside the limits: {detail} (limit_mode=refuse)")
        logger.warning("%s: action outside the limits, clipped: %s", self.name, detail)
        return np.clip(vector, self.action_low, self.action_high), [names[i] for i in outside]


def _scalar(value, name: str, robot: str) -> float:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ActionError(f"{robot}: action entry '{name}' is not a number: {value!r}") from None
    if array.size != 1:
        raise ActionError(f"{robot}: action entry '{name}' must be one number, got shape {array.shape}")
    return float(array.reshape(()))
