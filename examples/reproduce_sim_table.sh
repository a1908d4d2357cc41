#!/usr/bin/env bash
# The paper's simulation table (Table I: drawer-open, assembly, bin-picking; DP3 vs Consistency FM
# vs Traj-Consistent FM over 50 full-length episodes, DP3's reward protocol) through the experiment
# harness, at paper size: a thin wrapper of lerobot-trajfm-experiment and its report.
#
#   bash examples/reproduce_sim_table.sh                      # paper sizes: meant for a GPU
#   DEVICE=cpu PRESET=cpu STEPS=2400 BATCH=32 POINTS=256 AUX=0.25 EPISODES=20 \
#       bash examples/reproduce_sim_table.sh                  # the CPU budget of docs/results.md
#   bash examples/reproduce_sim_table.sh --cells='[assembly-v3__trajfm__seed0]'   # extra flags pass through
#
# Resumable: finished cells (one JSON each under $OUT) are skipped, so rerunning continues the grid.
# Seeds: demos 0.., training 0-2, evaluation 100000.. (held out: docs/results.md). The paper's
# ablations ran on its long-horizon task: GRID=fr3_long_horizon_cpu runs them (with its methods).
set -euo pipefail
cd "$(dirname "$0")/.."
bash examples/bootstrap.sh
export HF_HUB_OFFLINE=1 WANDB_MODE="${WANDB_MODE:-disabled}" MUJOCO_GL="${MUJOCO_GL:-egl}"
GRID=${GRID:-metaworld_cpu}
DEVICE=${DEVICE:-cuda}; PRESET=${PRESET:-paper}; STEPS=${STEPS:-20000}; BATCH=${BATCH:-64}
POINTS=${POINTS:-512}; AUX=${AUX:-1.0}; EPISODES=${EPISODES:-50}; DEMOS=${DEMOS:-10}
OUT=${OUT:-docs/results/${GRID}_${PRESET}_${STEPS}steps}
.venv/bin/lerobot-trajfm-experiment --grid="$GRID" --device="$DEVICE" --preset="$PRESET" --steps="$STEPS" \
    --batch_size="$BATCH" --num_points="$POINTS" --aux_batch_fraction="$AUX" --eval_episodes="$EPISODES" \
    --num_demos="$DEMOS" --results_dir="$OUT" "$@"
if compgen -G "$OUT/*.json" >/dev/null; then  # nothing to report after a --dry_run=true on a new grid
  .venv/bin/lerobot-trajfm-experiment-report --results_dir="$OUT"
fi
