"""Training-step and inference-latency benchmark of trajfm against its two baselines.

Prints (and optionally writes as JSON) two tables for one model size:

- training step time (forward + backward + AdamW step + EMA update) of ``trajfm``,
  ``consistency_fm`` and ``ddpm`` at the same batch, and trajfm's ratio to consistency_fm
  (the paper reports ~+35% per epoch on an RTX 4090 at batch 64);
- milliseconds per action chunk at batch 1 (encoder included) for RK4-30 (trajfm), Euler-1
  (consistency_fm) and DDIM-20 (ddpm), through ``predict_action_chunk``, next to the same
  integration under plain ``torch.no_grad`` (how 0.1.0 ran it), with the largest difference
  between the two action chunks for the same noise (0: identical);
- on CUDA, the peak GPU memory of each.

``--compile=inference`` (or ``all``: training steps too) measures ``--policy.compile=true`` as
well: the time of the first (compiling) call, then the compiled chunk / step time and the largest
difference to eager.

Examples::

    lerobot-trajfm-benchmark --preset=cpu
    lerobot-trajfm-benchmark --preset=paper --n_points=8192 --device=cuda --compile=all
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import torch

from lerobot.configs.types import FeatureType, PolicyFeature

from ..policy import TrajFMConfig, TrajFMPolicy


@dataclass
class BenchmarkConfig:
    preset: str = "cpu"  # "paper" (68.5 M UNet) or "cpu" (5.8 M)
    batch_size: int = 64  # the paper's batch
    n_points: int | None = None  # per camera; default 512 (cpu) / 8192 (paper, section VI-A)
    point_channels: int = 6  # xyz + rgb
    state_dim: int = 21  # section VI-A
    action_dim: int = 7
    cameras: list[str] = field(default_factory=lambda: ["agentview", "eye_in_hand"])
    train_repeats: int = 5
    inference_repeats: int = 10
    warmup: int = 2
    aux_batch_fraction: float = 1.0  # trajfm's rollout terms on part of the batch (1.0 = paper)
    compile: str = "none"  # also measure policy.compile=true: "none", "inference" or "all"
    device: str = "cpu"
    threads: int | None = None  # torch.set_num_threads; default: torch's choice
    seed: int = 0
    output: Path | None = None  # JSON file for the results


def _features(cfg: BenchmarkConfig, n_points: int):
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (cfg.state_dim,))}
    for camera in cfg.cameras:
        inputs[f"observation.point_cloud.{camera}"] = PolicyFeature(FeatureType.STATE, (n_points, cfg.point_channels))
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (cfg.action_dim,))}


def _batch(policy: TrajFMPolicy, batch_size: int, device: str, with_action: bool) -> dict:
    c = policy.config
    batch = {k: torch.randn(batch_size, c.n_obs_steps, *ft.shape, device=device) for k, ft in c.input_features.items()}
    if with_action:
        batch["action"] = torch.randn(batch_size, c.horizon, c.action_feature.shape[0], device=device)
        batch["action_is_pad"] = torch.zeros(batch_size, c.horizon, dtype=torch.bool, device=device)
    return batch


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _time(fn, repeats: int, warmup: int, device: str) -> list[float]:
    for _ in range(warmup):
        fn()
    _sync(device)
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        out.append(time.perf_counter() - start)
    return out


def _policy(cfg: BenchmarkConfig, n_points: int, **overrides) -> TrajFMPolicy:
    inputs, outputs = _features(cfg, n_points)
    config = TrajFMConfig(
        input_features=inputs, output_features=outputs, device=cfg.device, preset=cfg.preset, **overrides
    )
    return TrajFMPolicy(config).to(cfg.device)


def _peak_reset(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def _peak_gb(device: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 1e9 if device.startswith("cuda") else None


def _train_once(cfg: BenchmarkConfig, n_points: int, objective: str, compile: bool) -> dict:
    torch.manual_seed(cfg.seed)
    extra = {"aux_batch_fraction": cfg.aux_batch_fraction} if objective == "trajfm" else {}
    _peak_reset(cfg.device)
    policy = _policy(cfg, n_points, objective=objective, compile=compile, **extra).train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())  # as lerobot-train builds it
    batch = _batch(policy, cfg.batch_size, cfg.device, with_action=True)

    def step():
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        policy.update()

    out = {}
    if compile:
        start = time.perf_counter()
        step()
        _sync(cfg.device)
        out["first_step_s"] = time.perf_counter() - start
    times = _time(step, cfg.train_repeats, cfg.warmup, cfg.device)
    out.update(
        step_s_median=statistics.median(times),
        step_s_min=min(times),
        params_M=sum(p.numel() for p in policy.model.parameters()) / 1e6,
    )
    if (peak := _peak_gb(cfg.device)) is not None:
        out["peak_mem_GB"] = peak
    del policy, optimizer, batch
    return out


def benchmark_training(cfg: BenchmarkConfig, n_points: int) -> dict:
    results = {}
    for objective in ("trajfm", "consistency_fm", "ddpm"):
        results[objective] = _train_once(cfg, n_points, objective, compile=False)
        logging.info("train %-15s %.3f s/step", objective, results[objective]["step_s_median"])
        if cfg.compile == "all":
            results[objective]["compiled"] = _train_once(cfg, n_points, objective, compile=True)
            logging.info("train %-15s compiled %.3f s/step", objective, results[objective]["compiled"]["step_s_median"])
    results["trajfm_over_consistency_fm"] = (
        results["trajfm"]["step_s_median"] / results["consistency_fm"]["step_s_median"]
    )
    if "peak_mem_GB" in results["trajfm"]:
        results["trajfm_over_consistency_fm_memory"] = (
            results["trajfm"]["peak_mem_GB"] / results["consistency_fm"]["peak_mem_GB"]
        )
    return results


INFERENCE_SETTINGS = {
    "rk4-30": dict(objective="trajfm", solver="rk4", num_inference_steps=30),
    "euler-1": dict(objective="consistency_fm", solver="euler", num_inference_steps=1),
    "ddim-20": dict(objective="ddpm", solver="ddim", num_inference_steps=20),
}


def benchmark_inference(cfg: BenchmarkConfig, n_points: int) -> dict:
    results = {}
    for name, overrides in INFERENCE_SETTINGS.items():
        torch.manual_seed(cfg.seed)
        _peak_reset(cfg.device)
        policy = _policy(cfg, n_points, **overrides).eval()
        batch = _batch(policy, 1, cfg.device, with_action=False)
        noise = torch.randn(1, policy.config.horizon, cfg.action_dim, device=cfg.device)
        chunk = policy.predict_action_chunk(batch, noise=noise)
        times = _time(lambda p=policy, b=batch: p.predict_action_chunk(b, noise=noise), cfg.inference_repeats, cfg.warmup, cfg.device)
        results[name] = {"ms_per_chunk_median": 1e3 * statistics.median(times), "ms_min": 1e3 * min(times)}
        if (peak := _peak_gb(cfg.device)) is not None:
            results[name]["peak_mem_GB"] = peak

        # The same integration as 0.1.0 ran it: autograd's no_grad instead of inference_mode.
        prepared = policy._prepare_inputs(batch, training=False)

        def reference(p=policy, b=prepared):
            with torch.no_grad():
                return p.inference_model.generate_actions(b, noise=noise)

        results[name]["no_grad_ms_median"] = 1e3 * statistics.median(
            _time(reference, cfg.inference_repeats, cfg.warmup, cfg.device)
        )
        results[name]["max_abs_diff_to_no_grad"] = float((reference() - chunk).abs().max())
        logging.info("infer %-8s %.1f ms/chunk (no_grad %.1f)", name, results[name]["ms_per_chunk_median"], results[name]["no_grad_ms_median"])
        if cfg.compile in ("inference", "all"):
            torch.manual_seed(cfg.seed)
            compiled = _policy(cfg, n_points, compile=True, **overrides).eval()
            compiled.load_state_dict(policy.state_dict())
            start = time.perf_counter()
            out = compiled.predict_action_chunk(batch, noise=noise)
            _sync(cfg.device)
            first = time.perf_counter() - start
            ctimes = _time(lambda p=compiled, b=batch: p.predict_action_chunk(b, noise=noise), cfg.inference_repeats, cfg.warmup, cfg.device)
            results[name]["compiled"] = {
                "first_call_s": first,
                "ms_per_chunk_median": 1e3 * statistics.median(ctimes),
                "max_abs_diff_to_eager": float((out - chunk).abs().max()),
            }
            logging.info("infer %-8s compiled %.1f ms/chunk", name, results[name]["compiled"]["ms_per_chunk_median"])
            del compiled
        del policy
    return results


def machine() -> dict:
    from ..experiments.harness import git_commit

    info = {"platform": platform.platform(), "processor": _cpu_model(), "torch": torch.__version__, "git_commit": git_commit()}
    info["threads"] = torch.get_num_threads()
    info["cpus"] = os.cpu_count()
    # Which CPU exactly, and which of torch's kernels it runs: "AMD EPYC" alone names VMs whose
    # trainings differ in the last digits (docs/results.md), so cells record family / model /
    # stepping, a digest of the instruction-set flags, and torch's CPU capability (e.g. AVX512).
    info["cpu_id"] = _cpu_id()
    info["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def _cpu_id(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """``family F model M stepping S flags <sha256 of its sorted flags, 8 hex>`` of the first CPU in
    ``cpuinfo`` (None where there is none: not Linux, or no x86 fields)."""
    try:
        fields = {}
        for line in Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if not key and fields:
                break  # the first processor's block only
            fields.setdefault(key, value.strip())
    except OSError:
        return None
    if "cpu family" not in fields:
        return None
    flags = hashlib.sha256(" ".join(sorted(fields.get("flags", "").split())).encode()).hexdigest()[:8]
    return f"family {fields['cpu family']} model {fields.get('model')} stepping {fields.get('stepping')} flags {flags}"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def run(cfg: BenchmarkConfig) -> dict:
    if cfg.compile not in ("none", "inference", "all"):
        raise ValueError(f"--compile must be 'none', 'inference' or 'all', got {cfg.compile!r}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    n_points = cfg.n_points or (8192 if cfg.preset == "paper" else 512)
    result = {
        "command": " ".join(["lerobot-trajfm-benchmark", *sys.argv[1:]]),
        "config": {**asdict(cfg), "n_points": n_points, "output": str(cfg.output) if cfg.output else None},
        "machine": machine(),
        "train": benchmark_training(cfg, n_points),
        "inference": benchmark_inference(cfg, n_points),
    }
    print(format_tables(result))
    if cfg.output:
        cfg.output.parent.mkdir(parents=True, exist_ok=True)
        cfg.output.write_text(json.dumps(result, indent=2))
    return result


def format_tables(result: dict) -> str:
    c, train, infer, m = result["config"], result["train"], result["inference"], result["machine"]
    gpu = m.get("gpu")
    lines = [
        f"preset={c['preset']} batch={c['batch_size']} points/camera={c['n_points']} cameras={len(c['cameras'])} "
        f"aux_batch_fraction={c['aux_batch_fraction']} device={c['device']} threads={m['threads']}"
        + (f" gpu={gpu}" if gpu else f" cpu={m['processor']}"),
        "",
        "| objective | params (M) | train step (s, median) | peak memory (GB) | compiled step (s) |",
        "|---|---|---|---|---|",
    ]
    for objective in ("trajfm", "consistency_fm", "ddpm"):
        r = train[objective]
        lines.append(
            f"| {objective} | {r['params_M']:.1f} | {r['step_s_median']:.3f} | {_fmt(r.get('peak_mem_GB'), '.2f')} "
            f"| {_fmt(r.get('compiled', {}).get('step_s_median'), '.3f')} |"
        )
    ratio = f"trajfm / consistency_fm: step time {train['trajfm_over_consistency_fm']:.2f}x"
    if "trajfm_over_consistency_fm_memory" in train:
        ratio += f", peak memory {train['trajfm_over_consistency_fm_memory']:.2f}x"
    lines += [
        ratio + " (paper, RTX 4090: +35% time, +20% memory)",
        "",
        "| inference (batch 1) | ms per chunk (median) | no_grad path (ms) | max diff | compiled (ms) |",
        "|---|---|---|---|---|",
    ]
    for name, r in infer.items():
        lines.append(
            f"| {name} | {r['ms_per_chunk_median']:.1f} | {_fmt(r.get('no_grad_ms_median'), '.1f')} "
            f"| {_fmt(r.get('max_abs_diff_to_no_grad'), '.1e')} | {_fmt(r.get('compiled', {}).get('ms_per_chunk_median'), '.1f')} |"
        )
    return "\n".join(lines)


def _fmt(value, spec: str) -> str:
    return "" if value is None else format(value, spec)


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    run(draccus.parse(BenchmarkConfig))


if __name__ == "__main__":
    main()
