#!/usr/bin/env bash
# The main job on its embedded default: set up .venv if needed, then record 10 scripted
# drawer-open-v3 demos (RGB-D), build the dual-view point clouds, train trajfm (CPU preset)
# with lerobot-train, evaluate 20 episodes with lerobot-eval on metaworld_rgbd, and print
# success rate, mean reward, time taken and where the videos and checkpoint are.
# Extra flags go to lerobot-trajfm-main-job, e.g. --work_dir=... --train_steps=... --overwrite=true
set -euo pipefail
cd "$(dirname "$0")/.."
bash examples/bootstrap.sh
export HF_HUB_OFFLINE=1 WANDB_MODE="${WANDB_MODE:-disabled}" MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/lerobot-trajfm-main-job "$@"
