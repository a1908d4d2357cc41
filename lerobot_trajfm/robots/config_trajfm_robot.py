"""Configuration shared by the ``franka_fr3`` and ``spot`` robots (LeRobot ``RobotConfig``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.robots.config import RobotConfig

from .backends import BACKENDS

LIMIT_MODES = ("clip", "refuse")


@dataclass(kw_only=True)
class TrajFMRobotConfig(RobotConfig):
    """Fields common to both robots; see ``docs/robots.md``.

    Backend:
        backend: where observations come from and actions go. "replay" (simulated) plays one
            episode of a LeRobotDataset back as the sensor stream and takes the actions. A
            hardware backend plugs in behind the same interface (``backends.RobotBackend``).

    Replay backend:
        dataset_root: the LeRobotDataset to replay (opened read-only, never written).
        dataset_repo_id: its repo id (default ``local/<folder name>``; only a label offline).
        episode: the episode index to stream.
        pace: sleep in ``get_observation`` so frames come at the dataset's fps (LeRobot's
            control loops already pace themselves at ``--fps``, so this is off by default).
        stop_at_end: when the recording runs out, ask the running LeRobot control loop to
            stop (a graceful shutdown through the signal handler that lerobot-rollout
            installs); without such a handler the last frame is repeated.
        report_path: write the deviation report (JSON: every sent action, per-step and
            episode deviation from the recorded actions) here when the episode ends.
        log_every: log the per-step deviation every N steps (0: only the episode summary).

    Sim backend (franka_fr3 only; the FR3 in the Franka Kitchen, MuJoCo, closed loop):
        sim_task: the two-phase task ("microwave-kettle").
        sim_seed: seed of the first episode (the next episode, if any, takes seed + 1).
        sim_episode_steps: step limit of an episode at 20 Hz.
        sim_image_height, sim_image_width: camera image size.
        stop_at_end / report_path apply as for replay (per-episode S1 / overall success).

    Safety (every backend):
        action_low, action_high: per-axis limits of the 7-d action (default: the robot's).
        limit_mode: "clip" (clip to the limits and log a warning) or "refuse" (raise, send
            nothing). Non-finite actions are always refused.
    """

    backend: str = "replay"
    dataset_root: Path | None = None
    dataset_repo_id: str | None = None
    episode: int = 0
    pace: bool = False
    stop_at_end: bool = True
    report_path: Path | None = None
    log_every: int = 1
    action_low: list[float] | None = None
    action_high: list[float] | None = None
    limit_mode: str = "clip"
    sim_task: str = "microwave-kettle"
    sim_seed: int = 0
    sim_episode_steps: int = 400
    sim_image_height: int = 96
    sim_image_width: int = 128

    def __post_init__(self):
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ValueError(f"--robot.backend={self.backend!r} is not available; choose one of {sorted(BACKENDS)}")
        if self.limit_mode not in LIMIT_MODES:
            raise ValueError(f"--robot.limit_mode must be one of {list(LIMIT_MODES)}, got {self.limit_mode!r}")
        if self.episode < 0:
            raise ValueError(f"--robot.episode must be >= 0, got {self.episode}")
        if self.log_every < 0:
            raise ValueError(f"--robot.log_every must be >= 0, got {self.log_every}")
        for name in ("action_low", "action_high"):
            value = getattr(self, name)
            if value is not None and len(value) != 7:
                raise ValueError(f"--robot.{name} needs 7 values (one per action axis), got {len(value)}")
        if self.action_low is not None and self.action_high is not None:
            bad = [i for i, (lo, hi) in enumerate(zip(self.action_low, self.action_high, strict=True)) if lo > hi]
            if bad:
                raise ValueError(f"--robot.action_low > --robot.action_high on action axes {bad}")
        if self.dataset_root is not None:
            self.dataset_root = Path(self.dataset_root)
        if self.report_path is not None:
            self.report_path = Path(self.report_path)
