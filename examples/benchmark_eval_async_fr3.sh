#!/bin/bash
# FR3 lerobot-eval: one-process vs worker-process environments, and a profile of the one-process run.
# 10 episodes x 80 steps, batch 10, trajfm seed 1 checkpoint (RK4 30 steps, paper default).
cd "$(git rev-parse --show-toplevel)"
OUT=${OUT:-/tmp/eval_async_ab}; mkdir -p $OUT
export PATH=.venv/bin:$PATH MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
CK=${CK:-outputs/experiments/fr3_long_horizon_cpu/train/microwave-kettle/3780482d9d_seed1/checkpoints/last/pretrained_model}
common="--policy.path=$CK --policy.device=cpu --env.type=fr3_kitchen_rgbd --env.task=microwave-kettle --env.episode_length=80 --eval.n_episodes=10 --eval.batch_size=10 --seed=100000"
for a in false true false true; do
  rm -rf $OUT/bench_$a
  s=$(date +%s.%N)
  lerobot-eval $common --eval.use_async_envs=$a --output_dir=$OUT/bench_$a > $OUT/bench_$a.log 2>&1
  e=$(date +%s.%N)
  echo "async=$a wall=$(echo "$e - $s" | bc) s sum_rewards=$(python3 -c "import json;print([round(x,4) for x in json.load(open('$OUT/bench_$a/eval_info.json'))['per_task'][0]['metrics']['sum_rewards']])")"
done
rm -rf $OUT/bench_prof
python -m cProfile -o $OUT/eval.prof -m lerobot.scripts.lerobot_eval $common --eval.use_async_envs=false --output_dir=$OUT/bench_prof > $OUT/bench_prof.log 2>&1
python - <<PY
import pstats
p = pstats.Stats('$OUT/eval.prof'); p.sort_stats('cumulative').print_stats(45)
PY
