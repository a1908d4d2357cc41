"""The simulated ``replay`` backend: one recorded episode of a LeRobotDataset as the sensor stream.

Frame k of the episode is the observation until the k-th action arrives; each action is
compared with the recorded action of that frame (the deviation is logged per step and
summarised for the episode) and moves the stream on to frame k + 1. So an observation does
not depend on the actions taken: this is open-loop replay, which answers "what would the
policy have done in the demonstrator's situations", not whether it would succeed.

When the recording runs out the backend logs the episode's deviation summary, writes the
report (``report_path``), and, if ``stop_at_end``, asks the running LeRobot control loop to
stop: ``lerobot-rollout`` installs a signal handler that turns SIGINT into its graceful
shutdown (finish the episode, save and finalize the dataset, disconnect), and the backend
raises SIGINT only when such a handler is installed. Later observations repeat the last
frame; later actions are counted and ignored.

The source dataset is opened read-only and never written to.
"""

from __future__ import annotations

import logging
import signal
import time
from pathlib import Path

import numpy as np
import torch

from ...datasets.io import write_json_atomic
from ..dataset_format import DEPTH, IMAGE, DatasetFormatError, camera_pose, check_features
from ..embodiments import Embodiment
from .base import CameraInfo, RobotBackend, SensorFrame

logger = logging.getLogger(__name__)

INVALID_DEPTH_M = 0.0101  # LeRobot returns invalid depth as its depth_min (0.01 m)


class ReplayBackend(RobotBackend):
    name = "replay"

    def __init__(self, embodiment: Embodiment, config) -> None:
        super().__init__(embodiment, config)
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        label = f"{embodiment.name} replay"
        if config.dataset_root is None:
            raise ValueError(
                f"{label}: --robot.dataset_root is required with --robot.backend=replay "
                f"(a LeRobotDataset in the {embodiment.name} format, e.g. from lerobot-trajfm-make-robot-dataset)"
            )
        self.root = Path(config.dataset_root).expanduser().resolve()
        if not (self.root / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"{label}: {self.root} is not a LeRobotDataset (no meta/info.json)")
        if config.report_path is not None:
            report = Path(config.report_path).expanduser().resolve()
            if report == self.root or self.root in report.parents:
                raise ValueError(f"{label}: --robot.report_path={report} is inside the source dataset {self.root}; "
                                 "the replay never writes into it")  # fmt: skip
        self.repo_id = config.dataset_repo_id or f"local/{self.root.name}"
        self.meta = LeRobotDatasetMetadata(self.repo_id, root=self.root)
        shapes = check_features(embodiment, self.meta.features, self.meta.fps, source=self.root)
        total = int(self.meta.total_episodes)
        if not 0 <= config.episode < total:
            raise DatasetFormatError(
                f"{label}: --robot.episode={config.episode} is out of range: {self.root} has {total} "
                f"episode{'s' if total != 1 else ''} (0..{total - 1})"
            )
        self.episode = int(config.episode)
        self._cameras = {
            cam.name: CameraInfo(
                cam.name, *shapes[cam.name],
                calibration=self.meta.features[DEPTH.format(camera=cam.name)]["info"]["calibration"],
                sensor=cam.sensor,
            )
            for cam in embodiment.cameras
        }  # fmt: skip
        self.label = label
        self._dataset = None
        self._connected = False
        self._reset_episode_state()

    def _reset_episode_state(self) -> None:
        self.cursor = 0
        self.num_frames = 0
        self.recorded_actions = np.zeros((0, 7), dtype=np.float32)
        self.sent_actions: list[np.ndarray] = []
        self.requested_actions: list[np.ndarray] = []
        self.deviations: list[np.ndarray] = []
        self.clipped: list[list[str]] = []
        self.ignored_after_end = 0
        self.position_targets_ignored = 0
        self._finished = False
        self._cache: tuple[int, SensorFrame] | None = None
        self._warned_hold = False
        self._t0 = 0.0
        self.task = ""

    # ----- RobotBackend -----
    @property
    def cameras(self) -> dict[str, CameraInfo]:
        return self._cameras

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def finished(self) -> bool:
        return self._finished

    def connect(self) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._reset_episode_state()
        self._dataset = LeRobotDataset(self.repo_id, root=self.root, episodes=[self.episode], depth_output_unit="m")
        self.recorded_actions = np.stack([np.asarray(a, dtype=np.float32) for a in self._dataset.hf_dataset["action"]])
        self.num_frames = len(self.recorded_actions)
        if self.num_frames == 0:
            raise DatasetFormatError(f"{self.label}: episode {self.episode} of {self.root} has no frames")
        first = self._dataset[0]
        self.task = str(first.get("task", ""))
        self._connected = True
        self._t0 = time.perf_counter()
        logger.info(
            "%s: streaming episode %d of %s (%d frames at %d fps, task %r; cameras %s)",
            self.label, self.episode, self.root, self.num_frames, self.meta.fps, self.task,
            {n: f"{c.height}x{c.width}" for n, c in self._cameras.items()},
        )  # fmt: skip

    def read(self) -> SensorFrame:
        if self.config.pace:
            wait = self._t0 + self.cursor / self.meta.fps - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        if self.cursor >= self.num_frames and not self._warned_hold:
            self._warned_hold = True
            logger.warning("%s: the recording is over; repeating its last frame", self.label)
        index = min(self.cursor, self.num_frames - 1)
        if self._cache is None or self._cache[0] != index:
            self._cache = (index, self._frame(index))
        return self._cache[1]

    def send(self, action: np.ndarray, *, requested: np.ndarray, clipped: list[str]) -> None:
        if self.cursor >= self.num_frames:
            self.ignored_after_end += 1
            if self.ignored_after_end == 1:
                logger.warning("%s: the recording is over; further actions are not replayed", self.label)
            return
        recorded = self.recorded_actions[self.cursor]
        deviation = np.asarray(action, dtype=np.float64) - recorded
        self.sent_actions.append(np.asarray(action, dtype=np.float64).copy())
        self.requested_actions.append(np.asarray(requested, dtype=np.float64).copy())
        self.deviations.append(deviation)
        self.clipped.append(list(clipped))
        step = self.cursor
        self.cursor += 1
        every = self.config.log_every
        if every and (step % every == 0 or self.cursor == self.num_frames):
            logger.info(
                "%s step %d/%d: action deviation |dp| %.4f m, |dr| %.4f rad, |dgripper| %.3f (l2 %.4f)%s",
                self.label, step + 1, self.num_frames, np.linalg.norm(deviation[:3]), np.linalg.norm(deviation[3:6]),
                abs(deviation[6]), np.linalg.norm(deviation), f"; clipped {clipped}" if clipped else "",
            )  # fmt: skip
        if self.cursor == self.num_frames:
            self._finish()

    def move_to(self, targets: dict[str, float]) -> None:
        self.position_targets_ignored += 1
        if self.position_targets_ignored == 1:
            logger.info("%s: ignoring position targets %s (the replay has no arm to move)", self.label, sorted(targets)[:3])

    def disconnect(self) -> None:
        if self._connected and self.sent_actions and not self._finished:
            logger.warning("%s: stopped before the end of the recording (%d of %d frames)",
                           self.label, len(self.sent_actions), self.num_frames)  # fmt: skip
            self._log_summary()
            self._write_report()
        self._connected = False
        self._dataset = None
        self._cache = None

    # ----- reporting -----
    def summary(self) -> dict:
        """Deviation of the sent actions from the recorded ones, over the steps so far."""
        names = list(self.embodiment.action_names)
        out = {
            "steps": len(self.deviations),
            "recorded_frames": self.num_frames,
            "finished": self._finished,
            "clipped_steps": sum(1 for c in self.clipped if c),
            "ignored_after_end": self.ignored_after_end,
        }
        if not self.deviations:
            return out
        dev = np.stack(self.deviations)
        l2 = np.linalg.norm(dev, axis=1)
        translation, rotation, gripper = np.linalg.norm(dev[:, :3], axis=1), np.linalg.norm(dev[:, 3:6], axis=1), np.abs(dev[:, 6])
        out.update(
            mean_l2=float(l2.mean()), max_l2=float(l2.max()),
            translation_mean_m=float(translation.mean()), translation_max_m=float(translation.max()),
            rotation_mean_rad=float(rotation.mean()), rotation_max_rad=float(rotation.max()),
            gripper_mean_abs=float(gripper.mean()), gripper_max_abs=float(gripper.max()),
            per_axis_rmse=dict(zip(names, np.sqrt((dev**2).mean(axis=0)).tolist(), strict=True)),
            per_axis_mae=dict(zip(names, np.abs(dev).mean(axis=0).tolist(), strict=True)),
        )  # fmt: skip
        return out

    def report(self) -> dict:
        names = list(self.embodiment.action_names)
        steps = [
            {
                "frame": i,
                "recorded": self.recorded_actions[i].tolist(),
                "requested": self.requested_actions[i].tolist(),
                "sent": self.sent_actions[i].tolist(),
                "clipped": self.clipped[i],
                "deviation": self.deviations[i].tolist(),
                "l2": float(np.linalg.norm(self.deviations[i])),
            }
            for i in range(len(self.sent_actions))
        ]
        return {
            "robot": self.embodiment.name,
            "backend": self.name,
            "dataset_root": str(self.root),
            "episode": self.episode,
            "task": self.task,
            "fps": self.meta.fps,
            "action_names": names,
            "summary": self.summary(),
            "position_targets_ignored": self.position_targets_ignored,
            "steps": steps,
        }

    def _log_summary(self) -> None:
        s = self.summary()
        if "mean_l2" not in s:
            return
        rmse = ", ".join(f"{k}={v:.4f}" for k, v in s["per_axis_rmse"].items())
        logger.info(
            "%s: episode %d action deviation over %d/%d steps: mean l2 %.4f, max l2 %.4f | translation mean %.4f m, "
            "max %.4f m | rotation mean %.4f rad, max %.4f rad | gripper mean abs %.3f | per-axis RMSE %s | "
            "clipped on %d steps",
            self.label, self.episode, s["steps"], s["recorded_frames"], s["mean_l2"], s["max_l2"],
            s["translation_mean_m"], s["translation_max_m"], s["rotation_mean_rad"], s["rotation_max_rad"],
            s["gripper_mean_abs"], rmse, s["clipped_steps"],
        )  # fmt: skip

    def _write_report(self) -> None:
        if self.config.report_path is None:
            return
        path = Path(self.config.report_path).expanduser()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, self.report(), indent=1)
        logger.info("%s: wrote the deviation report to %s", self.label, path)

    def _finish(self) -> None:
        self._finished = True
        logger.info("%s: END OF RECORDING - episode %d of %s is over after %d frames",
                    self.label, self.episode, self.root, self.num_frames)  # fmt: skip
        self._log_summary()
        self._write_report()
        if self.config.stop_at_end:
            self._request_stop()

    def _request_stop(self) -> None:
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler) and handler is not signal.default_int_handler:
            logger.info("%s: asking the control loop to stop (graceful shutdown via its SIGINT handler)", self.label)
            signal.raise_signal(signal.SIGINT)
        else:
            logger.info("%s: no graceful-shutdown handler installed; later observations repeat the last frame", self.label)

    # ----- dataset frames -----
    def _frame(self, index: int) -> SensorFrame:
        item = self._dataset[index]
        state = _numpy(item["observation.state"]).astype(np.float32)
        rgb, depth, poses = {}, {}, {}
        for name, info in self._cameras.items():
            colour = _numpy(item[IMAGE.format(camera=name)])
            if colour.shape[0] == 3:  # LeRobot loads (3, H, W) floats in [0, 1]
                colour = np.moveaxis(colour, 0, -1)
            if colour.dtype != np.uint8:
                colour = np.clip(np.round(colour * 255.0), 0, 255).astype(np.uint8)
            rgb[name] = np.ascontiguousarray(colour)
            d = _numpy(item[DEPTH.format(camera=name)]).astype(np.float32).reshape(info.height, info.width)
            depth[name] = np.where(np.isfinite(d) & (d > INVALID_DEPTH_M), d, 0.0).astype(np.float32)
            frame_values = {k: _numpy(v) for k, v in item.items() if k.startswith("observation.camera_pose.")}
            poses[name] = camera_pose(info.calibration, state, self.embodiment.state_names, frame_values)
        return SensorFrame(state=state, rgb=rgb, depth=depth, camera_poses=poses, index=index)


def _numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)
