"""Run under torchrun (tests/test_multiprocess.py): lerobot-train's own `train()` for each
objective in one set of processes (CPU, gloo), recording what every rank did.

    torchrun --nproc_per_node=2 --standalone tests/ddp_probe.py OUT_DIR DATASET_ROOT

One Accelerator serves the three runs, built as lerobot-train builds it except that DDP gets
``find_unused_parameters=False``: a parameter that requires grad but gets none would then make
the next step fail instead of being silently skipped. Per rank it writes OUT_DIR/rank<r>.json;
at checkpoint time the main process also writes the in-training model's actions on a fixed
observation and noise (OUT_DIR/<objective>_actions.pt), for the single-process load check.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

import lerobot_trajfm  # noqa: F401  (registers trajfm)

OBJECTIVES = ("trajfm", "consistency_fm", "ddpm")


def fixed_observation(config) -> tuple[dict, torch.Tensor]:
    g = torch.Generator().manual_seed(123)
    obs = {key: torch.randn(2, *ft.shape, generator=g) for key, ft in config.input_features.items()}
    noise = torch.randn(2, config.horizon, config.output_features["action"].shape[0], generator=g)
    return obs, noise


def main() -> None:
    out, root = Path(sys.argv[1]), Path(sys.argv[2])
    import accelerate
    from accelerate.utils import DistributedDataParallelKwargs

    from lerobot.scripts import lerobot_train as lt

    accelerator = accelerate.Accelerator(
        cpu=True, step_scheduler_with_optimizer=False,
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=False)],
    )  # fmt: skip
    rank = accelerator.process_index
    record: dict = {"rank": rank, "num_processes": accelerator.num_processes, "runs": {}}
    real_end_training = accelerator.end_training
    accelerator.end_training = lambda: None  # one process group for the three runs

    for objective in OBJECTIVES:
        run: dict = {"batch_sizes": [], "ema_counts": [], "train_steps": [], "saves": 0, "wrapped": None}
        record["runs"][objective] = run
        real_update, real_save = lt.update_policy, lt.save_checkpoint

        def update_policy(tracker, policy, batch, *args, run=run, real_update=real_update, **kwargs):
            run["wrapped"] = type(policy).__name__
            run["batch_sizes"].append(int(batch["action"].shape[0]))
            result = real_update(tracker, policy, batch, *args, **kwargs)
            unwrapped = accelerator.unwrap_model(policy)
            run["ema_counts"].append(int(unwrapped.ema.n_averaged))
            run["train_steps"].append(int(unwrapped.train_step))
            run["ema_digest"] = float(sum(p.double().sum() for p in unwrapped.ema.module.parameters()))
            run["model_digest"] = float(sum(p.double().sum() for p in unwrapped.model.parameters()))
            return result

        def save_checkpoint(*args, policy, run=run, objective=objective, real_save=real_save, **kwargs):
            run["saves"] += 1
            was_training = policy.training
            policy.eval()
            obs, noise = fixed_observation(policy.config)
            torch.save(policy.predict_action_chunk(obs, noise=noise), out / f"{objective}_actions.pt")
            policy.train(was_training)
            return real_save(*args, policy=policy, **kwargs)

        lt.update_policy, lt.save_checkpoint = update_policy, save_checkpoint
        sys.argv = [
            "lerobot-train", "--policy.type=trajfm", f"--policy.objective={objective}", "--policy.down_dims=[32,64]",
            "--policy.device=cpu", "--policy.optimizer_lr=1e-2", "--policy.scheduler_warmup_steps=0",
            "--dataset.repo_id=local/toy_pointcloud", f"--dataset.root={root}", f"--output_dir={out / objective}",
            "--steps=2", "--batch_size=4", "--log_freq=1", "--save_freq=2", "--num_workers=0", "--seed=7",
        ]  # fmt: skip
        try:
            lt.train(accelerator=accelerator)
        finally:
            lt.update_policy, lt.save_checkpoint = real_update, real_save
    (out / f"rank{rank}.json").write_text(json.dumps(record))
    real_end_training()


if __name__ == "__main__":
    main()
