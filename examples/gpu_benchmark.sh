#!/usr/bin/env bash
# The paper-size benchmark on one GPU (a few minutes on an H100 / RTX 4090-class card):
# training step at batch 64 for trajfm (the paper's objective, aux_batch_fraction 1.0),
# consistency_fm and ddpm with the peak GPU memory of each, and RK4-30 / Euler-1 / DDIM-20
# latency per action chunk at batch 1; printed as one table and saved as JSON under docs/.
# The paper reports +35% step time and +20% memory for trajfm over consistency_fm (RTX 4090).
#   bash examples/gpu_benchmark.sh                 # eager
#   COMPILE=all bash examples/gpu_benchmark.sh    # also --policy.compile=true (adds compile time)
# Regenerate the docs' tables afterwards: .venv/bin/lerobot-trajfm-benchmark-report
set -euo pipefail
cd "$(dirname "$0")/.."
bash examples/bootstrap.sh
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
gpu=$(.venv/bin/python -c "import torch; assert torch.cuda.is_available(), 'no CUDA GPU visible'; print(torch.cuda.get_device_name().replace(' ', '_'))")
out="${OUTPUT:-docs/benchmark_paper_gpu_${gpu}.json}"
.venv/bin/lerobot-trajfm-benchmark --preset=paper --device=cuda --batch_size=64 --aux_batch_fraction=1.0 \
    --train_repeats="${TRAIN_REPEATS:-10}" --warmup=3 --inference_repeats="${INFERENCE_REPEATS:-20}" \
    --compile="${COMPILE:-none}" --output="$out"
echo "wrote $out"
