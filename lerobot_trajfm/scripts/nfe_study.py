"""Integration error of trained policies' velocity fields vs the number of network evaluations.

    lerobot-trajfm-nfe-study \
        --policy_paths='[outputs/.../trajfm/checkpoints/last/pretrained_model, outputs/.../cfm/...]' \
        --dataset_repo_id=local/assembly-v3_pointclouds \
        --dataset_root=outputs/experiments/metaworld_cpu/data/assembly-v3/demos_pointclouds \
        --output_dir=docs/results/nfe_assembly-v3 \
        --labels='[trajfm seed 0, consistency_fm seed 0]'   # optional: the legend's names

The paper's claim behind RK4 at few steps: a trajectory-consistent field (Traj-Consistent FM)
can be integrated with far fewer evaluations than a field trained with the Consistency-FM loss
alone. This measures it on trained checkpoints, offline (no simulator): for ``--num_samples``
observation windows drawn from the dataset (seeded), each policy's field (EMA weights, as at
inference) is integrated from the same noise with Euler and RK4 at each NFE budget in ``--nfe``
and compared with

- the same field's fine-step solution (RK4 with ``--reference_steps`` steps): the
  *integration error*, how far the solver's composition of predictions drifts from the field's
  own flow (the train/inference gap of the paper's Fig. 2b, here in the normalised action
  space, RMS over the horizon and action dimensions, mean over samples);
- the demonstration's own action chunk for that window: the *error to the demo*, which also
  contains what the field itself got wrong.

Policies trained with ``objective=ddpm`` (DP3's baseline) have no velocity field; their DDIM
sampler (deterministic, eta = 0) is a solver of its own: for them the curve ``ddim`` gives, at
each budget in ``--nfe`` up to ``ddpm_num_train_timesteps`` (one network call per DDIM step), the
error to the demo and the *integration error* against DDIM over every training timestep (the
finest schedule it has), on the same windows and noise, plus the error to the demo at the
configured step count (``sampler_to_demo``). Each row also records the budget's first timestep:
DDIM's "leading" spacing (diffusers' default, DP3's) starts N steps at (N - 1) * (T // N), so at
one step the network is asked to denoise pure noise as if it were at t = 0. The success
rate at each NFE is a closed-loop question (``lerobot-eval --policy.num_inference_steps=N``);
this script answers the offline one. Writes ``nfe_study.json`` (every number, the commands'
inputs, machine) and ``nfe_study.png`` (error vs NFE, log-log, one curve per policy x solver).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import torch
from torch import Tensor

from ..core.solvers import NFE_PER_STEP, integrate

logger = logging.getLogger(__name__)
SOLVERS = ("euler", "rk4")


@dataclass
class NFEStudyConfig:
    policy_paths: list[Path] = field(default_factory=list)  # pretrained_model directories (flow objectives)
    # one name per policy for the JSON and the PNG legend (default: the objective, its L_CFM delta and
    # alpha where they are not the paper's, and the training directory's name)
    labels: list[str] = field(default_factory=list)
    dataset_repo_id: str = ""
    dataset_root: Path | None = None
    output_dir: Path = Path("outputs/nfe_study")
    nfe: list[int] = field(default_factory=lambda: [4, 8, 16, 40, 120])  # network evaluations per action chunk
    reference_steps: int = 240  # RK4 steps (4 evaluations each) of the reference solution
    num_samples: int = 64  # observation windows drawn from the dataset
    seed: int = 0  # which windows, and the initial noise (the same for every policy)
    batch_size: int = 32
    threads: int = 2  # torch threads
    device: str = "cpu"

    def __post_init__(self):
        if not self.policy_paths:
            raise ValueError("--policy_paths: give at least one pretrained_model directory")
        for path in self.policy_paths:
            if not (Path(path) / "config.json").is_file():
                raise FileNotFoundError(f"--policy_paths: {path} has no config.json (a pretrained_model directory?)")
        if self.labels and len(self.labels) != len(self.policy_paths):
            raise ValueError(f"--labels: {len(self.labels)} labels for {len(self.policy_paths)} --policy_paths (one each)")
        if len(set(self.labels)) != len(self.labels):
            raise ValueError(f"--labels must be distinct, got {self.labels}")
        if not self.dataset_repo_id:
            raise ValueError("--dataset_repo_id is required (the dataset the observation windows come from)")
        if not self.nfe or min(self.nfe) < 1:
            raise ValueError(f"--nfe must be a non-empty list of positive counts, got {self.nfe}")
        if self.num_samples < 1 or self.batch_size < 1 or self.reference_steps < 1:
            raise ValueError("--num_samples, --batch_size and --reference_steps must be >= 1")


def steps_for(method: str, nfe: int) -> int | None:
    """Solver steps spending exactly ``nfe`` evaluations (None if ``nfe`` is not a multiple)."""
    per = NFE_PER_STEP[method]
    return nfe // per if nfe % per == 0 else None


def rms(a: Tensor, b: Tensor) -> Tensor:
    """Per-sample RMS difference (B,) of two batches of action chunks."""
    return (a - b).pow(2).flatten(1).mean(1).sqrt()


def chunk_errors(velocity_fn, noise: Tensor, target: Tensor, nfe: list[int], reference_steps: int) -> dict:
    """Per-sample RMS errors (B,) of each solver x NFE against the fine-step reference and ``target``."""
    reference = integrate(velocity_fn, noise, method="rk4", num_steps=reference_steps)
    out = {"reference_to_demo": rms(reference, target)}
    for method in SOLVERS:
        for n in nfe:
            steps = steps_for(method, n)
            if steps is None:
                continue
            end = integrate(velocity_fn, noise, method=method, num_steps=steps)
            out[(method, n)] = {"integration_error": rms(end, reference), "error_to_demo": rms(end, target)}
    return out


def ddim_chunk_errors(denoiser, noise: Tensor, target: Tensor, nfe: list[int], scheduler) -> dict:
    """Per-sample RMS errors (B,) of DDIM at each step count in ``nfe`` (at most the scheduler's
    training timesteps; larger budgets are skipped) against DDIM over every training timestep and
    ``target``, and each budget's first timestep (``"first_timestep"``)."""
    from ..core.diffusion import ddim_sample

    total = scheduler.config.num_train_timesteps
    reference = ddim_sample(denoiser, noise, scheduler, num_inference_steps=total)
    out = {"reference_to_demo": rms(reference, target)}
    for n in nfe:
        if n > total:
            continue
        end = ddim_sample(denoiser, noise, scheduler, num_inference_steps=n)
        out[("ddim", n)] = {"integration_error": rms(end, reference), "error_to_demo": rms(end, target),
                            "first_timestep": int(scheduler.timesteps[0])}  # fmt: skip
    return out


def load_windows(cfg: NFEStudyConfig, policy_cfg) -> tuple[list[int], object]:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(cfg.dataset_repo_id, root=cfg.dataset_root)
    dataset = LeRobotDataset(cfg.dataset_repo_id, root=cfg.dataset_root, delta_timestamps=resolve_delta_timestamps(policy_cfg, meta))
    g = torch.Generator().manual_seed(cfg.seed)
    count = min(cfg.num_samples, len(dataset))
    indices = torch.randperm(len(dataset), generator=g)[:count].sort().values.tolist()
    return indices, dataset


def study_policy(cfg: NFEStudyConfig, path: Path, indices: list[int] | None) -> dict:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    policy_cfg = PreTrainedConfig.from_pretrained(path)
    if getattr(policy_cfg, "objective", None) is None:
        raise ValueError(f"{path}: not a trajfm checkpoint (its config has no 'objective')")
    flow = policy_cfg.objective != "ddpm"
    policy_cfg.pretrained_path = path
    policy_cfg.device = cfg.device
    sample_indices, dataset = load_windows(cfg, policy_cfg)
    if indices is not None and indices != sample_indices:
        raise ValueError(f"{path}: its observation windows differ from the first policy's (other n_obs_steps / horizon?)")
    policy = make_policy(policy_cfg, ds_meta=dataset.meta).eval()
    pre, _ = make_pre_post_processors(policy_cfg, pretrained_path=str(path))
    model = policy.inference_model
    horizon, action_dim = policy_cfg.horizon, model.action_dim
    g = torch.Generator().manual_seed(cfg.seed + 1)
    noise_all = torch.randn(len(sample_indices), horizon, action_dim, generator=g)
    per_sample: dict = {}
    first_timesteps: dict = {}  # DDIM: each budget's first timestep
    start = time.perf_counter()
    with torch.inference_mode():
        for lo in range(0, len(sample_indices), cfg.batch_size):
            rows = sample_indices[lo : lo + cfg.batch_size]
            frames = [dataset[i] for i in rows]
            batch = {k: torch.stack([f[k] for f in frames]) for k, v in frames[0].items() if isinstance(v, torch.Tensor)}
            batch = pre(batch)
            inputs = policy._prepare_inputs(batch, training=True)
            noise = noise_all[lo : lo + len(rows)]
            cond = model.encode(inputs)
            if flow:
                velocity_fn = lambda x, t, c=cond: model.velocity(x, t, c)  # noqa: E731
                errors = chunk_errors(velocity_fn, noise, inputs["action"], cfg.nfe, cfg.reference_steps)
            else:  # DDIM, DP3's sampler: at each budget, and at the configured one
                denoiser = lambda x, k, c=cond: model.velocity_net(x, k, c)  # noqa: E731
                errors = ddim_chunk_errors(denoiser, noise, inputs["action"], cfg.nfe, model.ddim_scheduler)
                chunk = model.sample_horizon(inputs, noise=noise)
                errors["sampler_to_demo"] = rms(chunk, inputs["action"])
            for key, value in errors.items():
                if isinstance(value, dict):
                    first_timesteps[key] = value.pop("first_timestep", None)
                    slot = per_sample.setdefault(key, {"integration_error": [], "error_to_demo": []})
                    for name in slot:
                        slot[name].extend(value[name].tolist())
                else:
                    per_sample.setdefault(key, []).extend(value.tolist())
    seconds = time.perf_counter() - start
    result = {"path": str(path), "objective": policy_cfg.objective, "solver_configured": policy_cfg.solver,
              "num_inference_steps_configured": policy_cfg.num_inference_steps, "seconds": round(seconds, 1),
              "curves": {}}  # fmt: skip
    if flow:  # L_CFM's hyperparameters tell Consistency FM as the paper configures it from FlowPolicy's
        result.update(cfm_delta=policy_cfg.cfm_delta, cfm_alpha=policy_cfg.cfm_alpha)
    else:
        result["sampler_to_demo"] = _summary(per_sample.pop("sampler_to_demo"))
        result["reference"] = f"DDIM at all {policy_cfg.ddpm_num_train_timesteps} training timesteps"
    result["reference_to_demo"] = _summary(per_sample.pop("reference_to_demo"))
    for (method, n), values in sorted(per_sample.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        row = {"nfe": n, "steps": n if method == "ddim" else steps_for(method, n)}
        if first_timesteps.get((method, n)) is not None:
            row["first_timestep"] = first_timesteps[(method, n)]
        result["curves"].setdefault(method, []).append({**row, **{name: _summary(v) for name, v in values.items()}})
    return result, sample_indices


def _summary(values: list[float]) -> dict:
    t = torch.tensor(values, dtype=torch.float64)
    half = 1.96 * float(t.std(unbiased=True)) / len(values) ** 0.5 if len(values) > 1 else float("nan")
    return {"mean": float(t.mean()), "ci95_half_width": half, "n": len(values)}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for k, policy in enumerate(result["policies"]):
        for method, line in (("rk4", "-"), ("euler", "--"), ("ddim", "-.")):
            rows = policy["curves"].get(method, [])
            if not rows:
                continue
            for ax, name in zip(axes, ("integration_error", "error_to_demo"), strict=True):
                # DDIM's reference is one of its budgets: its zero error has no place on a log axis
                shown = [r for r in rows if r[name]["mean"] > 0]
                nfe = [r["nfe"] for r in shown]
                mean = [r[name]["mean"] for r in shown]
                half = [r[name]["ci95_half_width"] for r in shown]
                ax.errorbar(nfe, mean, yerr=half, fmt=line, color=f"C{k}", marker="o", ms=3, capsize=2,
                            label=f"{policy['label']}, {method}")  # fmt: skip
        if "reference_to_demo" in policy:
            axes[1].axhline(policy["reference_to_demo"]["mean"], color=f"C{k}", lw=0.8, ls=":")
    for ax, title in zip(axes, ("vs the field's own RK4 fine-step solution (DDIM: at every timestep)", "vs the demonstration's actions (dotted: fine-step)"), strict=True):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("network evaluations per action chunk (NFE)")
        ax.set_ylabel("RMS error, normalised actions")
        ax.set_title(title, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{result['config']['dataset_repo_id']}: {result['config']['num_samples']} windows (bars: 95% CI)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def default_label(policy: dict, path: Path) -> str:
    """``"trajfm (3780482d9d_seed1)"``: the objective, then L_CFM's delta and alpha where they differ
    from the paper's (``"consistency_fm, delta 0.01, alpha 1e-05 (...)"``: FlowPolicy's, which the
    objective alone does not tell from the paper's Consistency FM), and the training directory."""
    from ..policy.configuration_trajfm import TrajFMConfig

    name = policy["objective"]
    paper = (TrajFMConfig.cfm_delta, TrajFMConfig.cfm_alpha)
    if "cfm_delta" in policy and (policy["cfm_delta"], policy["cfm_alpha"]) != paper:
        name += f", delta {policy['cfm_delta']:g}, alpha {policy['cfm_alpha']:g}"
    parts = Path(path).parts
    return f"{name} ({parts[-4] if len(parts) >= 4 else path})"


def run(cfg: NFEStudyConfig) -> dict:
    from .benchmark import machine

    torch.set_num_threads(cfg.threads)
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    config["policy_paths"] = [str(p) for p in cfg.policy_paths]
    result = {"config": config, "machine": machine(), "policies": []}
    indices = None
    for k, path in enumerate(cfg.policy_paths):
        logger.info("NFE study: %s", path)
        policy, indices = study_policy(cfg, Path(path), indices)
        policy["label"] = cfg.labels[k] if cfg.labels else default_label(policy, Path(path))
        result["policies"].append(policy)
        for method, rows in policy["curves"].items():
            logger.info("  %s: %s", method, ", ".join(f"NFE {r['nfe']}: {r['integration_error']['mean']:.4f}" for r in rows))
        if "sampler_to_demo" in policy:
            logger.info("  own sampler to the demo: %.4f", policy["sampler_to_demo"]["mean"])
    result["sample_indices"] = indices
    (cfg.output_dir / "nfe_study.json").write_text(json.dumps(result, indent=2) + "\n")
    plot(result, cfg.output_dir / "nfe_study.png")
    logger.info("wrote %s", cfg.output_dir)
    return result


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()
    run(draccus.parse(NFEStudyConfig))


if __name__ == "__main__":
    main()
