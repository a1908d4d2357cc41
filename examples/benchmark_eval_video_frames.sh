#!/bin/bash
# lerobot-eval with its videos rendered at 256 x 256 (--env.video_from_observation=false, LeRobot's
# way) vs filmed from the observation's own colour frame (=true, the harness's default): the same
# checkpoint, the same 10 seeded episodes, alternating, one process. Prints each run's time and
# summed rewards (equal in every run if the flag changes nothing but the video) and writes them to
# $OUT/eval_video_frames.json. Defaults: MetaWorld drawer-open-v3, 10 episodes x 100 steps, batch 10
# (all 10 filmed, as lerobot-eval films its first 10), with CK= the policy checkpoint to evaluate.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
OUT=${OUT:-/tmp/eval_video_frames}; mkdir -p "$OUT"
export PATH=.venv/bin:$PATH MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
: "${CK:?set CK=<path to the pretrained_model dir of a checkpoint>}"
ENV_ARGS=${ENV_ARGS:---env.type=metaworld_rgbd --env.task=drawer-open-v3 --env.full_episodes=true --env.episode_length=100}
common="--policy.path=$CK --policy.device=cpu $ENV_ARGS --eval.n_episodes=10 --eval.batch_size=10 --eval.use_async_envs=false --seed=100000"
for flag in false true false true; do
  n=$(find "$OUT" -maxdepth 1 -type d -name "run_*" | wc -l); run="$OUT/run_${n}_$flag"
  s=$(date +%s.%N)
  lerobot-eval $common --env.video_from_observation=$flag --output_dir="$run" > "$run.log" 2>&1
  e=$(date +%s.%N)
  python - "$run" "$flag" "$(echo "$e - $s" | bc)" <<'PY'
import json, sys
run, flag, wall = sys.argv[1], sys.argv[2] == "true", float(sys.argv[3])
info = json.load(open(f"{run}/eval_info.json"))
rec = {"run": run, "video_from_observation": flag, "wall_s": round(wall, 1),
       "eval_s": round(info["overall"]["eval_s"], 1),
       "sum_rewards": [round(x, 6) for x in info["per_task"][0]["metrics"]["sum_rewards"]]}
print(json.dumps(rec))
with open(f"{run.rsplit('/', 1)[0]}/eval_video_frames.jsonl", "a") as f:
    f.write(json.dumps(rec) + "\n")
PY
done
python - "$OUT" "$ENV_ARGS" "$CK" <<'PY'
import json, sys
from lerobot_trajfm.scripts.benchmark import machine
out, env_args, ck = sys.argv[1:4]
runs = [json.loads(line) for line in open(f"{out}/eval_video_frames.jsonl")]
same = len({json.dumps(r["sum_rewards"]) for r in runs}) == 1
summary = {"checkpoint": ck, "env_args": env_args, "episodes": 10, "machine": machine(),
           "runs": runs, "sum_rewards_equal_in_every_run": same}
for flag in (False, True):
    e = [r["eval_s"] for r in runs if r["video_from_observation"] == flag]
    summary[f"mean_eval_s_video_from_observation_{str(flag).lower()}"] = round(sum(e) / len(e), 1)
json.dump(summary, open(f"{out}/eval_video_frames.json", "w"), indent=2)
print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))
PY
