#!/usr/bin/env bash
# The paper's simulation table (Table I: drawer-open, assembly, bin-picking; DP3 vs Consistency FM
# vs Traj-Consistent FM, success and reward over 50 episodes) and its ablations, as commands.
#
#   bash examples/reproduce_sim_table.sh                 # paper sizes: meant for a GPU
#   DEVICE=cpu PRESET=cpu STEPS=1500 EPISODES=20 bash examples/reproduce_sim_table.sh   # CPU-sized
#
# Every run is a plain lerobot-train / lerobot-eval command; results land in $OUT and the table
# is printed at the end by lerobot-trajfm-collect-results. Seeds: demos 0.., evaluation 100000..
set -euo pipefail
cd "$(dirname "$0")/.."
bash examples/bootstrap.sh
export HF_HUB_OFFLINE=1 WANDB_MODE="${WANDB_MODE:-disabled}" MUJOCO_GL="${MUJOCO_GL:-egl}"
BIN=.venv/bin
OUT=${OUT:-outputs/sim_table}
TASKS=${TASKS:-"drawer-open-v3 assembly-v3 bin-picking-v3"}
METHODS=${METHODS:-"ddpm consistency_fm trajfm"}
ABLATIONS=${ABLATIONS:-"no_multistep no_vel euler merged_cloud"}
ABLATION_TASK=${ABLATION_TASK:-assembly-v3}
DEMOS=${DEMOS:-10}; POINTS=${POINTS:-512}; STEPS=${STEPS:-20000}; BATCH=${BATCH:-64}
EPISODES=${EPISODES:-50}; DEVICE=${DEVICE:-cuda}; PRESET=${PRESET:-paper}; SEED=${SEED:-1000}
EVAL_BATCH=${EVAL_BATCH:-$(( EPISODES < 10 ? EPISODES : 10 ))}
CROP="--crop_min=[-0.5,0.25,0.005] --crop_max=[0.5,1.05,0.6]"

train_eval() {  # name task extra-train-flags extra-eval-flags
  local name=$1 task=$2 train_flags=$3 eval_flags=$4 run="$OUT/$2/$1"
  if [ ! -f "$run/train/checkpoints/last/pretrained_model/model.safetensors" ]; then
    $BIN/lerobot-train --policy.type=trajfm --policy.preset="$PRESET" --policy.device="$DEVICE" \
      --dataset.repo_id="local/${task}_pc" --dataset.root="$OUT/$task/demos_pc" --output_dir="$run/train" \
      --steps="$STEPS" --batch_size="$BATCH" --save_freq="$STEPS" --seed="$SEED" $train_flags
  fi
  if [ ! -f "$run/eval/eval_info.json" ]; then
    $BIN/lerobot-eval --policy.path="$run/train/checkpoints/last/pretrained_model" --policy.device="$DEVICE" \
      --env.type=metaworld_rgbd --env.task="$task" --eval.n_episodes="$EPISODES" --eval.batch_size="$EVAL_BATCH" \
      --eval.use_async_envs=false \
      --seed=100000 --output_dir="$run/eval" $eval_flags
  fi
}

for task in $TASKS; do
  [ -d "$OUT/$task/demos_rgbd" ] || $BIN/lerobot-trajfm-record-metaworld --task="$task" \
    --num_episodes="$DEMOS" --root="$OUT/$task/demos_rgbd" --seed=0
  [ -d "$OUT/$task/demos_pc" ] || $BIN/lerobot-trajfm-build-point-clouds --root="$OUT/$task/demos_rgbd" \
    --output_root="$OUT/$task/demos_pc" --num_points="$POINTS" $CROP
  for method in $METHODS; do
    train_eval "$method" "$task" "--policy.objective=$method" ""
  done
done

for ablation in $ABLATIONS; do
  case $ablation in
    no_multistep)    train_eval "$ablation" "$ABLATION_TASK" "--policy.lambda_multistep=0" "" ;;
    no_vel)          train_eval "$ablation" "$ABLATION_TASK" "--policy.lambda_vel=0" "" ;;
    shared_pointnet) train_eval "$ablation" "$ABLATION_TASK" "--policy.share_point_encoders=true" "" ;;
    merged_cloud)    train_eval "$ablation" "$ABLATION_TASK" "--policy.merge_point_clouds=true" "" ;;
    euler)           # the full model's checkpoint, integrated with Euler instead of RK4
      mkdir -p "$OUT/$ABLATION_TASK/euler/train/checkpoints/last"
      ln -sfn "$(realpath "$OUT/$ABLATION_TASK/trajfm/train/checkpoints/last/pretrained_model")" \
        "$OUT/$ABLATION_TASK/euler/train/checkpoints/last/pretrained_model"
      train_eval "$ablation" "$ABLATION_TASK" "" "--policy.solver=euler" ;;
  esac
done

$BIN/lerobot-trajfm-collect-results --root="$OUT"
