#!/usr/bin/env bash
# The project's test command: set up .venv if needed, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash examples/bootstrap.sh
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python -m pytest tests "$@"
