"""Offscreen rendering works without MUJOCO_GL set: importing the package chooses EGL first.

The harness once failed after a 10-minute evaluation because the process that checks held-out
initial states had imported MuJoCo (through LeRobot) before the env module could pick EGL."""

from __future__ import annotations

import os
import subprocess
import sys


def test_importing_the_package_first_makes_metaworld_rendering_work_without_mujoco_gl():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    code = (
        "import lerobot_trajfm, os\n"
        "from lerobot_trajfm.experiments.initial_states import initial_state_vectors\n"
        "print(os.environ['MUJOCO_GL'], initial_state_vectors('drawer-open-v3', [0]).shape)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.split()[0] == "egl"
