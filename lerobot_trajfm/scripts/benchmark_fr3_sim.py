"""Speed of the FR3 kitchen simulation: one episode simulated + rendered, and demo recording.

    python -m lerobot_trajfm.scripts.benchmark_fr3_sim --output=docs/benchmark_fr3_sim.json
    python -m lerobot_trajfm.scripts.benchmark_fr3_sim --record_episodes=50   # + record 50 demos

Measures, on this machine (single-threaded: run it with OMP_NUM_THREADS=1):

- ``episode``: a 300-step episode of the scripted expert (reset, IK, physics) with both RGB-D
  cameras (``agentview`` and ``eye_in_hand``, 128x96 colour + depth) rendered every step, as
  the recorder and ``lerobot-eval`` do; split into simulation (expert + IK + physics) and
  rendering. Budget: <= 30 s.
- ``sim_only``: the same 300 steps without rendering (what ``python -m
  lerobot_trajfm.sim.evaluate_expert`` runs).
- ``record`` (``--record_episodes=N``): ``lerobot-trajfm-record-fr3-kitchen`` writing N
  successful demos to a temporary directory (video encoding included), wall clock; the
  budget for 50 demos is <= 25 min. ``--record_workers='[1,2]'`` times the recording once per
  worker count (``--num_workers`` of the recorder; unset: its default), back to back, and checks
  that the recordings are the same dataset (frame tables by content).

Prints the numbers and writes them as JSON to ``--output``.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import draccus

EPISODE_STEPS = 300
CAMERAS = ("agentview", "eye_in_hand")


@dataclass
class BenchmarkFR3SimConfig:
    seed: int = 0
    steps: int = EPISODE_STEPS
    record_episodes: int = 0  # > 0: also time recording this many demos
    record_workers: list[int] | None = None  # recorder --num_workers to time, one recording each
    output: Path | None = Path("docs/benchmark_fr3_sim.json")


def time_episode(seed: int, steps: int, render: bool) -> dict:
    from lerobot_trajfm.sim.expert import MicrowaveKettleExpert
    from lerobot_trajfm.sim.fr3_kitchen import FR3KitchenSim

    t0 = time.perf_counter()
    sim = FR3KitchenSim(render=render, max_steps=steps)
    build = time.perf_counter() - t0
    try:
        if render:  # the first frame uploads textures (~0.7 s): timed apart
            t = time.perf_counter()
            for cam in CAMERAS:
                sim.render_rgbd(cam)
            first_frame = time.perf_counter() - t
        t = time.perf_counter()
        sim.reset(seed)
        reset = time.perf_counter() - t
        expert = MicrowaveKettleExpert()
        sim_s = render_s = 0.0
        for _ in range(steps):
            t = time.perf_counter()
            action = expert.act(sim)
            sim.step(action)
            sim_s += time.perf_counter() - t
            if render:
                t = time.perf_counter()
                for cam in CAMERAS:
                    rgb, depth = sim.render_rgbd(cam)
                render_s += time.perf_counter() - t
    finally:
        sim.close()
    out = {"steps": steps, "build_model_s": round(build, 3), "reset_s": round(reset, 3), "simulate_s": round(sim_s, 3),
           "ms_per_step_simulate": round(1e3 * sim_s / steps, 2)}  # fmt: skip
    if render:
        out |= {"first_frame_s": round(first_frame, 3), "render_s": round(render_s, 3),
                "ms_per_step_render_both_cameras": round(1e3 * render_s / steps, 2),
                "image_size": "128x96 RGB + depth per camera"}  # fmt: skip
    out["total_s"] = round(build + reset + sim_s + render_s + (first_frame if render else 0.0), 3)
    return out


def time_recording(episodes: int, seed: int, workers: int | None = None) -> dict:
    from lerobot_trajfm.experiments.harness import table_fingerprint

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "fr3_kitchen_rgbd"
        cmd = [str(Path(sys.executable).parent / "lerobot-trajfm-record-fr3-kitchen"), f"--num_episodes={episodes}",
               f"--root={root}", f"--seed={seed}"]  # fmt: skip
        if workers is not None:
            cmd.append(f"--num_workers={workers}")
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(Path(tmp) / "home")}
        t = time.perf_counter()
        result = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t
        if result.returncode != 0:
            raise RuntimeError(result.stderr[-3000:])
        meta = json.loads((root / "meta" / "trajfm_recording.json").read_text())
        frames = sum(e["length"] for e in meta["kept"])
        tables = table_fingerprint(root)
    return {"episodes": episodes, "workers": workers, "frames": frames, "dropped_seeds": meta["dropped_seeds"],
            "wall_clock_s": round(wall, 1), "s_per_episode": round(wall / episodes, 2), "tables_fingerprint": tables,
            "command": " ".join(["lerobot-trajfm-record-fr3-kitchen", *cmd[1:]])}  # fmt: skip


def main() -> None:
    cfg = draccus.parse(BenchmarkFR3SimConfig)
    report: dict = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores_visible": os.cpu_count(),
                    "affinity": len(os.sched_getaffinity(0)), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
                    "MUJOCO_GL": os.environ.get("MUJOCO_GL")},  # fmt: skip
        "budgets": {"episode_300_steps_with_both_cameras_s": 30.0, "record_50_demos_min": 25.0},
    }
    report["episode"] = time_episode(cfg.seed, cfg.steps, render=True)
    print(f"episode ({cfg.steps} steps, both cameras rendered): {report['episode']['total_s']:.1f} s "
          f"(simulate {report['episode']['simulate_s']:.1f} s, render {report['episode']['render_s']:.1f} s)")  # fmt: skip
    report["sim_only"] = time_episode(cfg.seed, cfg.steps, render=False)
    print(f"episode ({cfg.steps} steps, no rendering): {report['sim_only']['total_s']:.1f} s")
    if cfg.record_episodes > 0:
        runs = [time_recording(cfg.record_episodes, cfg.seed, w) for w in (cfg.record_workers or [None])]
        for run in runs:
            print(f"recording {cfg.record_episodes} demos, workers {run['workers'] or 'default'}: {run['wall_clock_s']:.0f} s "
                  f"({run['s_per_episode']:.1f} s per demo)")  # fmt: skip
        report["record"] = min(runs, key=lambda r: r["wall_clock_s"])
        if len(runs) > 1:
            report["record_by_workers"] = runs
            report["record_same_dataset"] = len({r["tables_fingerprint"] for r in runs}) == 1
            print(f"same dataset for every worker count: {report['record_same_dataset']}")
    report["within_budget"] = {"episode": report["episode"]["total_s"] <= 30.0}
    if "record" in report:
        projected = report["record"]["s_per_episode"] * 50 / 60
        report["within_budget"]["record_50_demos"] = projected <= 25.0
        report["record"]["projected_50_demos_min"] = round(projected, 1)
    if cfg.output is not None:
        cfg.output.parent.mkdir(parents=True, exist_ok=True)
        old = json.loads(cfg.output.read_text()) if cfg.output.is_file() else {}
        if "record" in old and "record" not in report:  # keep an earlier recording measurement
            report["record"] = old["record"]
        cfg.output.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {cfg.output}")


if __name__ == "__main__":
    main()
