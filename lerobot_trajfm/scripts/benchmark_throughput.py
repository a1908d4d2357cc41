"""Training throughput through the real ``lerobot-train``: data loading against the update.

Runs ``lerobot-train --policy.type=trajfm`` for a few steps on a point-cloud dataset under
several loader / thread settings, one after the other on the same machine, and reports what
LeRobot's own log says (``updt_s``, ``data_s``, samples/s, averaged over the log windows after
the first) together with the CPU time a data worker spends per batch (``dataset[i]`` for a
batch of indices plus collation, measured in this process with and without the column cache).

The settings (``--settings``, any subset, in this order by default):

- ``0.1.0``: 0.1.0 itself: its code (commit ``--baseline_commit``, extracted from this
  checkout's git history with ``git archive`` and put first on ``PYTHONPATH``, so the same
  lerobot-train imports the old plugin) with its loader and threads (one worker,
  ``OMP_NUM_THREADS=1``). Skipped, with a log line, where the package is not a git checkout;
- ``v0.1``: 0.1.0's loader and threads on today's model code: LeRobot's own reader
  (``LEROBOT_TRAJFM_COLUMN_CACHE=off``), one data worker, ``OMP_NUM_THREADS=1``;
- ``cache_1worker_1thread``: the column cache, otherwise as v0.1;
- ``cache_0workers_2threads``: the column cache, loading in the training process, two threads;
- ``cache_1worker_2threads``: the column cache, one worker, two threads.

Without ``--root`` it first records 10 scripted drawer-open-v3 demos and builds their clouds
(the main job's data: 256 xyz+rgb points per camera), ~1 min.

    lerobot-trajfm-benchmark-throughput --output=docs/benchmark_throughput_cpu.json
"""

from __future__ import annotations

import json
import logging
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus

SETTINGS = {
    "0.1.0": {"cache": "off", "num_workers": 1, "threads": 1, "code": "baseline"},
    "v0.1": {"cache": "off", "num_workers": 1, "threads": 1},
    "cache_1worker_1thread": {"cache": "auto", "num_workers": 1, "threads": 1},
    "cache_0workers_2threads": {"cache": "auto", "num_workers": 0, "threads": 2},
    "cache_1worker_2threads": {"cache": "auto", "num_workers": 1, "threads": 2},
}


@dataclass
class ThroughputConfig:
    root: Path | None = None  # a point-cloud dataset; None: record + build the main job's data
    steps: int = 60
    log_freq: int = 10
    batch_size: int = 32
    preset: str = "cpu"
    aux_batch_fraction: float = 0.25  # the main job's setting
    settings: list[str] = field(default_factory=lambda: list(SETTINGS))
    loader_batches: int = 20  # batches timed for the data worker's CPU time per batch
    work_dir: Path | None = None  # where the runs go (default: a temporary directory)
    seed: int = 1000
    baseline_commit: str = "adb97a3"  # the code of the "0.1.0" setting: release 0.1.0 (the last commit before issues 7-10)
    output: Path | None = None


def _bin(name: str) -> str:
    path = Path(sys.executable).parent / name
    return str(path) if path.exists() else name


def _env(**extra) -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def make_main_job_dataset(work: Path) -> Path:
    from ..envs.metaworld_rgbd import WORKSPACE_CROP_MAX, WORKSPACE_CROP_MIN

    demos, clouds = work / "demos_rgbd", work / "demos_pointclouds"
    subprocess.run(
        [_bin("lerobot-trajfm-record-metaworld"), "--task=drawer-open-v3", "--num_episodes=10", f"--root={demos}", "--seed=0"],
        check=True, env=_env(), capture_output=True,
    )  # fmt: skip
    subprocess.run(
        [_bin("lerobot-trajfm-build-point-clouds"), f"--root={demos}", f"--output_root={clouds}", "--num_points=256",
         f"--crop_min=[{','.join(map(str, WORKSPACE_CROP_MIN))}]", f"--crop_max=[{','.join(map(str, WORKSPACE_CROP_MAX))}]"],
        check=True, env=_env(), capture_output=True,
    )  # fmt: skip
    return clouds


def loader_cpu_per_batch(root: Path, batch_size: int, batches: int, cache: str, seed: int) -> float:
    """CPU seconds a data worker spends on one batch: items with trajfm's delta timestamps + collate."""
    import random

    import torch

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from .. import TrajFMConfig
    from ..datasets import column_cache

    os.environ[column_cache.ENV_MODE] = cache
    meta = LeRobotDataset("local/bench", root=root).meta
    cfg = TrajFMConfig()
    dt = {k: [i / meta.fps for i in cfg.observation_delta_indices] for k in meta.features if k.startswith("observation.")}
    dt["action"] = [i / meta.fps for i in cfg.action_delta_indices]
    ds = LeRobotDataset("local/bench", root=root, delta_timestamps=dt)
    rng = random.Random(seed)
    ds[0]  # build the cache (as a worker does once)
    start = time.process_time()
    for _ in range(batches):
        torch.utils.data.default_collate([ds[rng.randrange(len(ds))] for _ in range(batch_size)])
    os.environ.pop(column_cache.ENV_MODE, None)
    return (time.process_time() - start) / batches


def extract_code(commit: str, dest: Path) -> Path | None:
    """This package's code at ``commit`` (``git archive`` of the checkout it runs from) in
    ``dest``; None where the package is not inside a git checkout that has the commit."""
    repo = Path(__file__).resolve().parents[2]
    if (dest / "lerobot_trajfm").is_dir():
        return dest
    probe = subprocess.run(["git", "-C", str(repo), "rev-parse", "--verify", f"{commit}^{{commit}}"], capture_output=True, text=True)
    if probe.returncode != 0:
        logging.warning("no git checkout with commit %s at %s: the 0.1.0 baseline is skipped", commit, repo)
        return None
    dest.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(repo), "archive", commit, "lerobot_trajfm", "lerobot_policy_trajfm.py"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def imported_from(env: dict, cwd: Path) -> str:
    """Where ``lerobot_trajfm`` is imported from under ``env`` (proves which code ran). Run
    from ``cwd`` outside any checkout: ``python -c`` puts its working directory first on
    ``sys.path``, which a console script such as lerobot-train does not."""
    code = "import lerobot_policy_trajfm, lerobot_trajfm; print(lerobot_trajfm.__file__)"
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True, cwd=cwd
    ).stdout.strip()


def run_training(cfg: ThroughputConfig, root: Path, name: str, out: Path, code: Path | None = None) -> dict:
    s = {k: v for k, v in SETTINGS[name].items() if k != "code"}
    cmd = [
        _bin("lerobot-train"), "--policy.type=trajfm", f"--policy.preset={cfg.preset}",
        f"--policy.aux_batch_fraction={cfg.aux_batch_fraction}", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.scheduler_warmup_steps=50", "--dataset.repo_id=local/bench", f"--dataset.root={root}",
        f"--output_dir={out}", f"--steps={cfg.steps}", f"--batch_size={cfg.batch_size}", f"--save_freq={cfg.steps}",
        f"--log_freq={cfg.log_freq}", f"--num_workers={s['num_workers']}", f"--seed={cfg.seed}", "--save_checkpoint=false",
    ]  # fmt: skip
    env = _env(OMP_NUM_THREADS=s["threads"], LEROBOT_TRAJFM_COLUMN_CACHE=s["cache"])
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(code), env.get("PYTHONPATH")]))
    out.parent.mkdir(parents=True, exist_ok=True)
    package = imported_from(env, out.parent)
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot-train failed for {name}:\n{log[-3000:]}")
    windows = [
        {"updt_s": float(u), "data_s": float(d)}
        for u, d in re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", log)
    ]
    steady = windows[1:] or windows  # the first window holds start-up (worker spawn, first batch)
    updt = statistics.mean(w["updt_s"] for w in steady)
    data = statistics.mean(w["data_s"] for w in steady)
    return {
        **s,
        "code": package,
        "updt_s": updt,
        "data_s": data,
        "samples_per_s": cfg.batch_size / (updt + data),
        "data_over_updt": data / updt,
        "wall_s": wall,
        "log_windows": windows,
    }


def run(cfg: ThroughputConfig) -> dict:
    from .benchmark import machine

    unknown = [s for s in cfg.settings if s not in SETTINGS]
    if unknown:
        raise ValueError(f"unknown --settings {unknown}; choose from {list(SETTINGS)}")
    work = Path(cfg.work_dir) if cfg.work_dir else Path(tempfile.mkdtemp(prefix="trajfm_throughput_"))
    work.mkdir(parents=True, exist_ok=True)
    root = Path(cfg.root) if cfg.root else make_main_job_dataset(work)
    result = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "config": {**asdict(cfg), "root": str(root), "work_dir": str(work), "output": str(cfg.output) if cfg.output else None},
        "machine": machine(),
        "loader_cpu_s_per_batch": {
            "lerobot_reader": loader_cpu_per_batch(root, cfg.batch_size, cfg.loader_batches, "off", cfg.seed),
            "column_cache": loader_cpu_per_batch(root, cfg.batch_size, cfg.loader_batches, "auto", cfg.seed),
        },
        "runs": {},
    }
    for name in cfg.settings:
        code = None
        if SETTINGS[name].get("code") == "baseline":
            code = extract_code(cfg.baseline_commit, work / f"code_{cfg.baseline_commit}")
            if code is None:
                continue
            result["baseline_commit"] = cfg.baseline_commit
        logging.info("lerobot-train, %s ...", name)
        result["runs"][name] = run_training(cfg, root, name, work / name, code)
        r = result["runs"][name]
        logging.info("%s: updt_s %.3f data_s %.3f -> %.1f samples/s", name, r["updt_s"], r["data_s"], r["samples_per_s"])
    for base_name in ("0.1.0", "v0.1"):
        if base_name in result["runs"]:
            base = result["runs"][base_name]["samples_per_s"]
            for r in result["runs"].values():
                r[f"speedup_over_{base_name}"] = r["samples_per_s"] / base
    print(format_table(result))
    if cfg.output:
        cfg.output.parent.mkdir(parents=True, exist_ok=True)
        cfg.output.write_text(json.dumps(result, indent=2))
    return result


def format_table(result: dict) -> str:
    c, loader = result["config"], result["loader_cpu_s_per_batch"]
    lines = [
        f"lerobot-train, trajfm preset={c['preset']} batch={c['batch_size']} aux_batch_fraction={c['aux_batch_fraction']} "
        f"steps={c['steps']}, cpu={result['machine']['processor']} x{result['machine']['cpus']}",
        f"data worker CPU per batch: LeRobot reader {loader['lerobot_reader']:.3f} s, column cache {loader['column_cache']:.4f} s",
        "",
    ]
    lines += table_rows(result["runs"])
    return "\n".join(lines)


def table_rows(runs: dict) -> list[str]:
    """The markdown table of the settings' runs (also used by lerobot-trajfm-benchmark-report)."""
    lines = [
        "| setting | workers | OMP threads | updt_s | data_s | data / updt | samples/s | vs 0.1.0 | vs v0.1 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in runs.items():
        lines.append(
            f"| {name} | {r['num_workers']} | {r['threads']} | {r['updt_s']:.3f} | {r['data_s']:.3f} | "
            f"{100 * r['data_over_updt']:.0f}% | {r['samples_per_s']:.1f} | {_ratio(r, '0.1.0')} | {_ratio(r, 'v0.1')} |"
        )
    return lines


def _ratio(run: dict, base: str) -> str:
    value = run.get(f"speedup_over_{base}")
    return "-" if value is None else f"{value:.2f}x"


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()
    run(draccus.parse(ThroughputConfig))


if __name__ == "__main__":
    main()
