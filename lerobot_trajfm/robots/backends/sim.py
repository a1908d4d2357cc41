"""The ``sim`` backend of ``franka_fr3``: the FR3 in the Franka Kitchen, closed loop in MuJoCo.

``--robot.type=franka_fr3 --robot.backend=sim [--robot.sim_task=microwave-kettle]
[--robot.sim_seed=0] [--robot.sim_episode_steps=400]``. Observations come from the
simulation (:class:`lerobot_trajfm.sim.fr3_kitchen.FR3KitchenSim`) and every action moves
it, exactly as the real arm would be driven. The robot class validates and limits actions as
for every backend. An episode ends at overall success (S1 then S2) or at the step limit: the
backend logs S1 / overall success and, like the replay backend, asks ``lerobot-rollout`` to
stop through its SIGINT handler (``stop_at_end``); without a handler the scene is reset to
the next seed and the next episode starts. ``--robot.report_path`` gets the per-episode
results as JSON.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path

import numpy as np

from ...datasets.io import write_json_atomic
from ..embodiments import Embodiment
from .base import CameraInfo, RobotBackend, SensorFrame

logger = logging.getLogger(__name__)


class SimBackend(RobotBackend):
    name = "sim"

    def __init__(self, embodiment: Embodiment, config) -> None:
        super().__init__(embodiment, config)
        if embodiment.name != "franka_fr3":
            raise ValueError(f"--robot.backend=sim simulates the Franka FR3 only (no {embodiment.name} model ships in any "
                             "package reachable here); use --robot.backend=replay")  # fmt: skip
        from ...sim.fr3_kitchen import check_task
        from ...sim.record_fr3_kitchen import FR3_KITCHEN
        from ..dataset_format import camera_calibration

        self.task = check_task(config.sim_task)
        self.label = f"{embodiment.name} sim"
        h, w = config.sim_image_height, config.sim_image_width
        self._cameras = {
            cam.name: CameraInfo(cam.name, h, w, calibration=camera_calibration(FR3_KITCHEN, cam.name, h, w, "base"),
                                 sensor=cam.sensor)  # fmt: skip
            for cam in FR3_KITCHEN.cameras
        }
        self.sim = None
        self.seed = int(config.sim_seed)
        self.results: list[dict] = []
        self._finished = False

    @property
    def cameras(self) -> dict[str, CameraInfo]:
        return self._cameras

    @property
    def is_connected(self) -> bool:
        return self.sim is not None

    @property
    def finished(self) -> bool:
        return self._finished

    def connect(self) -> None:
        from ...sim.fr3_kitchen import FR3KitchenSim

        cfg = self.config
        self.sim = FR3KitchenSim(self.task, image_height=cfg.sim_image_height, image_width=cfg.sim_image_width,
                                 max_steps=cfg.sim_episode_steps)  # fmt: skip
        self._start_episode()

    def _start_episode(self) -> None:
        self.sim.reset(self.seed)
        self._finished = False
        logger.info("%s: episode with seed %d (%s), step limit %d", self.label, self.seed, self.sim.description,
                    self.sim.max_steps)  # fmt: skip

    def read(self) -> SensorFrame:
        sim = self.sim
        rgb, depth, poses = {}, {}, {}
        for name in self._cameras:
            rgb[name], depth[name] = sim.render_rgbd(name)
            poses[name] = sim.camera_pose(name)
        return SensorFrame(state=sim.state(), rgb=rgb, depth=depth, camera_poses=poses, index=sim.steps)

    def send(self, action: np.ndarray, *, requested: np.ndarray, clipped: list[str]) -> None:
        sim = self.sim
        if self._finished:
            return
        sim.step(action)
        if sim.done:
            self._end_episode()

    def _end_episode(self) -> None:
        sim = self.sim
        result = {"seed": self.seed, "steps": sim.steps, "s1_success": sim.s1, "success": sim.success,
                  "s1_step": sim.s1_step, "s2_step": sim.s2_step, "microwave_angle": sim.microwave_angle()}  # fmt: skip
        self.results.append(result)
        logger.info("%s: episode (seed %d) over after %d steps: S1 (microwave open) %s, overall (kettle on the burner) %s",
                    self.label, self.seed, sim.steps, "success" if sim.s1 else "failure",
                    "success" if sim.success else "failure")  # fmt: skip
        self._write_report()
        self._finished = True
        if self.config.stop_at_end and _graceful_handler_installed():
            logger.info("%s: asking the control loop to stop (graceful shutdown via its SIGINT handler)", self.label)
            signal.raise_signal(signal.SIGINT)
        else:
            self.seed += 1
            self._start_episode()

    def move_to(self, targets: dict[str, float]) -> None:
        logger.info("%s: ignoring position targets %s (return-to-initial is not simulated)", self.label, sorted(targets)[:3])

    def disconnect(self) -> None:
        if self.sim is not None:
            if self.sim.steps and not self._finished:
                logger.info("%s: stopped after %d steps: S1 %s, overall %s", self.label, self.sim.steps,
                            self.sim.s1, self.sim.success)  # fmt: skip
            self.sim.close()
        self.sim = None

    def _write_report(self) -> None:
        if self.config.report_path is None:
            return
        path = Path(self.config.report_path).expanduser()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, {"robot": self.embodiment.name, "backend": self.name, "task": self.task,
                                 "episodes": self.results}, indent=1)  # fmt: skip


def _graceful_handler_installed() -> bool:
    handler = signal.getsignal(signal.SIGINT)
    return callable(handler) and handler is not signal.default_int_handler
