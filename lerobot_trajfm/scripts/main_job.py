"""The main job: record MetaWorld demos, build point clouds, train trajfm, evaluate, report.

    lerobot-trajfm-main-job                      # drawer-open-v3, CPU-sized, ~20 min on 2 cores
    lerobot-trajfm-main-job --task=microwave-kettle   # the two-phase Franka FR3 kitchen task
    lerobot-trajfm-main-job --train_steps=3000 --preset=paper --device=cuda   # on a GPU

``--task`` is a MetaWorld v3 task (demos and evaluation on ``metaworld_rgbd``) or the FR3
kitchen's two-phase ``microwave-kettle`` (``lerobot-trajfm-record-fr3-kitchen`` and
``fr3_kitchen_rgbd``, with first-phase (S1) and overall success reported).

Stages (each one a real LeRobot-style command, printed before it runs):

1. ``lerobot-trajfm-record-metaworld``: scripted expert demos with seeds ``demo_seed, ...``
   (RGB-D from ``corner2`` and ``gripperPOV``, calibration, state, action).
2. ``lerobot-trajfm-build-point-clouds``: the dual-view clouds, once, for the whole dataset.
3. ``lerobot-train --policy.type=trajfm``: the paper's objective and networks, sized by
   ``--preset`` (``cpu`` = a 5.8 M-parameter UNet) and the speed options below.
4. ``lerobot-eval --env.type=metaworld_rgbd``: the trained (EMA) policy on episodes whose
   seeds start at ``eval_seed``; what those seeds randomise (object and goal positions, or the
   FR3 kitchen's layout) is compared with every demo's: the summary's ``held_out`` says how
   many distinct initial states were evaluated, how many equal a demo's, and the closest
   distance (:mod:`lerobot_trajfm.experiments.initial_states`).

Everything lands in ``--work_dir``; a summary is printed and written to ``summary.json``
together with a loss-curve PNG and a PNG of the point clouds the policy sees.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus

@dataclass
class MainJobConfig:
    task: str = "drawer-open-v3"
    num_demos: int = 10
    demo_seed: int = 0
    eval_seed: int = 100_000  # evaluation episodes use seeds eval_seed, eval_seed + 1, ...
    eval_episodes: int = 20
    eval_batch_size: int = 10  # environments stepped together
    eval_async_envs: bool = False  # one process per env; on a 2-core machine in-process is faster
    work_dir: Path = Path("outputs/main_job")
    overwrite: bool = False  # replace an existing work_dir
    # Point clouds (per camera).
    num_points: int = 256
    use_rgb: bool = True
    image_size: int = 128
    # Training.
    preset: str = "cpu"
    train_steps: int = 800
    batch_size: int = 32
    aux_batch_fraction: float = 0.25  # explicit CPU speed option; 1.0 is the paper
    warmup_steps: int = 50  # LR warm-up (DP3's 500 would outlast a short CPU run)
    num_inference_steps: int | None = None  # None: the paper's 30 RK4 steps
    # Loading is cheap with the column cache (lerobot_trajfm/datasets/column_cache.py), so it runs
    # in the training process and every core goes to the update (docs/benchmarks.md).
    num_workers: int = 0
    train_threads: int | None = None  # OpenMP threads of lerobot-train on a CPU; None: cores - workers
    device: str = "cpu"
    seed: int = 1000
    extra_train_args: str = ""  # more lerobot-train flags, space separated


def _bin(name: str) -> str:
    path = Path(sys.executable).parent / name
    return str(path) if path.exists() else name


def _run(cmd: list[str], log_path: Path, env: dict) -> str:
    """Run a command, teeing its output to a log file; return the output."""
    print("$ " + " ".join(cmd), flush=True)
    with open(log_path, "w", buffering=1) as log:  # line-buffered: the log follows the run
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        lines = []
        for line in proc.stdout:
            log.write(line)
            lines.append(line)
            if re.search(r"(step:\d+ .*loss:|Overall Aggregated|kept \d+ episodes|Wrote \d+)", line):
                print(line.rstrip()[-220:], flush=True)
        proc.wait()
    if proc.returncode != 0:
        tail = "".join(lines[-40:])
        raise RuntimeError(f"{cmd[0]} failed (exit {proc.returncode}); log: {log_path}\n{tail}")
    return "".join(lines)


# The FR3 kitchen's workspace box in the robot base frame (kitchen counter, microwave, burners,
# kettle; drops the floor, walls and cabinets).
FR3_KITCHEN_CROP_MIN = (-0.1, -0.35, -0.17)
FR3_KITCHEN_CROP_MAX = (0.95, 0.95, 0.5)


def is_fr3_kitchen_task(task: str) -> bool:
    from ..sim.fr3_kitchen import TASKS

    return task in TASKS


def _loss_curve(train_log: str, path: Path) -> list[dict]:
    rows = []
    for match in re.finditer(r"step:(\d+\S*) .*? loss:([\d.]+)(.*)", train_log):
        step = match.group(1)
        step = int(float(step[:-1]) * 1000) if step.endswith("K") else int(step)
        terms = dict((k, float(v)) for k, v in re.findall(r"(loss_\w+):([\d.]+)", match.group(3)))
        rows.append({"step": step, "loss": float(match.group(2)), **terms})
    if rows:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for key in [k for k in rows[-1] if k.startswith("loss")]:
            ax.plot([r["step"] for r in rows if key in r], [r[key] for r in rows if key in r], label=key)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.legend(fontsize=8)
        ax.set_title("trajfm training losses")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return rows


def kept_demo_seeds(demos: Path, task: str) -> list[int]:
    """Seeds of the recorded (kept) demos, from the recorder's summary."""
    recording = json.loads((demos / "meta" / "trajfm_recording.json").read_text())
    entry = recording.get("tasks", {}).get(task, recording)
    return [k["seed"] if isinstance(k, dict) else int(k) for k in entry["kept"]]


def run(cfg: MainJobConfig) -> dict:
    fr3 = is_fr3_kitchen_task(cfg.task)
    if fr3:
        crop_min, crop_max = FR3_KITCHEN_CROP_MIN, FR3_KITCHEN_CROP_MAX
    else:
        from ..envs.metaworld_rgbd import WORKSPACE_CROP_MAX as crop_max, WORKSPACE_CROP_MIN as crop_min, metaworld_tasks

        metaworld_tasks(cfg.task)  # a clear error for an unknown task, before anything runs

    work = Path(cfg.work_dir)
    if work.exists():
        if not cfg.overwrite:
            raise FileExistsError(f"{work} already exists; pass --overwrite=true to replace it, or another --work_dir")
        shutil.rmtree(work)
    work.mkdir(parents=True)
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "WANDB_MODE": os.environ.get("WANDB_MODE", "disabled"),
        "PYTHONUNBUFFERED": "1",  # stream the stages' progress instead of block-buffering it
    }
    env.setdefault("MUJOCO_GL", "egl")
    demos, clouds, train_dir, eval_dir = work / "demos_rgbd", work / "demos_pointclouds", work / "train", work / "eval"
    times: dict[str, float] = {}
    start = time.perf_counter()

    t = time.perf_counter()
    if fr3:
        record_cmd = [_bin("lerobot-trajfm-record-fr3-kitchen"), f"--task={cfg.task}", f"--num_episodes={cfg.num_demos}",
                      f"--root={demos}", f"--seed={cfg.demo_seed}"]  # fmt: skip
    else:
        record_cmd = [_bin("lerobot-trajfm-record-metaworld"), f"--task={cfg.task}", f"--num_episodes={cfg.num_demos}",
                      f"--root={demos}", f"--seed={cfg.demo_seed}", f"--image_size={cfg.image_size}"]  # fmt: skip
    _run(record_cmd, work / "record.log", env)
    times["record_s"] = time.perf_counter() - t

    t = time.perf_counter()
    _run(
        [_bin("lerobot-trajfm-build-point-clouds"), f"--root={demos}", f"--output_root={clouds}",
         f"--num_points={cfg.num_points}", f"--use_rgb={str(cfg.use_rgb).lower()}",
         f"--crop_min=[{','.join(map(str, crop_min))}]", f"--crop_max=[{','.join(map(str, crop_max))}]"],
        work / "build_point_clouds.log", env,
    )  # fmt: skip
    times["build_point_clouds_s"] = time.perf_counter() - t

    train_cmd = [
        _bin("lerobot-train"), "--policy.type=trajfm", f"--policy.preset={cfg.preset}",
        f"--policy.aux_batch_fraction={cfg.aux_batch_fraction}", f"--policy.device={cfg.device}",
        f"--policy.scheduler_warmup_steps={cfg.warmup_steps}",
        "--policy.push_to_hub=false", f"--dataset.repo_id=local/{cfg.task}_pointclouds", f"--dataset.root={clouds}",
        f"--output_dir={train_dir}", f"--steps={cfg.train_steps}", f"--batch_size={cfg.batch_size}",
        f"--save_freq={cfg.train_steps}", "--log_freq=25", f"--num_workers={cfg.num_workers}", f"--seed={cfg.seed}",
    ]  # fmt: skip
    if cfg.num_inference_steps is not None:
        train_cmd.append(f"--policy.num_inference_steps={cfg.num_inference_steps}")
    train_cmd += cfg.extra_train_args.split()
    train_env = dict(env)
    if cfg.device == "cpu" and "OMP_NUM_THREADS" not in os.environ:
        # Leave a core to each data-loading worker: OpenMP threads that share a core with
        # another busy process spin and slow the whole step down several times over.
        threads = cfg.train_threads or max(1, (os.cpu_count() or 1) - cfg.num_workers)
        train_env["OMP_NUM_THREADS"] = str(threads)
    t = time.perf_counter()
    train_log = _run(train_cmd, work / "train.log", train_env)
    times["train_s"] = time.perf_counter() - t
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"

    t = time.perf_counter()
    env_args = (["--env.type=fr3_kitchen_rgbd", f"--env.task={cfg.task}"] if fr3 else
                ["--env.type=metaworld_rgbd", f"--env.task={cfg.task}", f"--env.image_size={cfg.image_size}"])  # fmt: skip
    _run(
        [_bin("lerobot-eval"), f"--policy.path={checkpoint}", f"--policy.device={cfg.device}", *env_args,
         f"--eval.n_episodes={cfg.eval_episodes}", f"--eval.batch_size={cfg.eval_batch_size}",
         f"--eval.use_async_envs={str(cfg.eval_async_envs).lower()}",
         f"--seed={cfg.eval_seed}", f"--output_dir={eval_dir}"],
        work / "eval.log", env,
    )  # fmt: skip
    times["eval_s"] = time.perf_counter() - t
    times["total_s"] = time.perf_counter() - start

    phases = None
    if fr3:
        from ..envs.fr3_kitchen_rgbd import add_phase_summary

        phases = add_phase_summary(eval_dir / "eval_info.json")
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    demo_seeds = kept_demo_seeds(demos, cfg.task)
    eval_seeds = list(range(cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes))
    from ..experiments.initial_states import held_out_report

    held_out = held_out_report(cfg.task, demo_seeds, eval_seeds)
    min_dist = held_out["min_distance_to_a_demo"]

    from .show_point_clouds import ShowPointCloudsConfig, from_dataset, plot_point_clouds

    pc_png = plot_point_clouds(*from_dataset(ShowPointCloudsConfig(root=clouds, frame=40))[:2], work / "point_clouds.png", "what trajfm sees")
    curve = _loss_curve(train_log, work / "loss_curve.png")
    summary = {
        "task": cfg.task,
        "success_rate_pct": overall["pc_success"],
        **({"s1_success_pct": phases["s1_pc"], "s2_given_s1_pct": phases["s2_given_s1_pc"],
            "mean_progress": phases["mean_progress"]} if phases else {}),  # fmt: skip
        "avg_sum_reward": overall["avg_sum_reward"],
        "avg_max_reward": overall.get("avg_max_reward"),
        "n_episodes": overall["n_episodes"],
        "eval_seeds": [eval_seeds[0], eval_seeds[-1]],
        "demo_seeds": demo_seeds,
        "held_out": held_out,  # lerobot_trajfm.experiments.initial_states: what the seeds randomise
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "final_losses": curve[-1] if curve else None,
        "checkpoint": str(checkpoint),
        "videos": str(eval_dir / "videos"),
        "point_clouds_png": str(pc_png),
        "loss_curve_png": str(work / "loss_curve.png"),
        "config": {**asdict(cfg), "work_dir": str(cfg.work_dir)},
    }
    (work / "summary.json").write_text(json.dumps(summary, indent=2))
    print(
        "\n".join(
            [
                "",
                f"== trajfm main job: {cfg.task} ==",
                f"success rate      {overall['pc_success']:.1f}% over {overall['n_episodes']} episodes "
                f"(seeds {eval_seeds[0]}-{eval_seeds[-1]}; demos used seeds {demo_seeds[0]}-{demo_seeds[-1]}, "
                + f"{held_out['eval_states_equal_to_a_demo']} of {held_out['distinct_eval_initial_states']} distinct initial "
                f"states equal a demo's; closest {min_dist:.4f} away in "
                + ("(kettle x, y, yaw, microwave shift, door angle))" if fr3 else "the task's randomised positions, m)"),
                *([f"phases            S1 {phases['s1_pc']:.1f}%, S2 given S1 {phases['s2_given_s1_pc']:.1f}%, "
                   f"overall {phases['overall_pc']:.1f}%, mean progress {phases['mean_progress']:.3f}"] if phases else []),
                f"mean reward       {overall['avg_sum_reward']:.1f} (sum per episode), max {overall.get('avg_max_reward', float('nan')):.2f}",
                "time              " + ", ".join(f"{k.removesuffix('_s')} {v / 60:.1f} min" for k, v in times.items()),
                f"checkpoint        {checkpoint}",
                f"videos            {eval_dir / 'videos'}",
                f"pictures          {pc_png}, {work / 'loss_curve.png'}",
                f"summary           {work / 'summary.json'}",
            ]
        ),
        flush=True,
    )
    return summary


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    run(draccus.parse(MainJobConfig))


if __name__ == "__main__":
    main()
