"""Write the frozen tiny trajfm checkpoint that tests/test_checkpoint_compat.py loads.

The checkpoint under tests/data/frozen_0.1.0/ was written by release 0.1.0 (commit adb97a3) and
must keep loading, with the same actions, in every later version. Regenerate it only to add a
checkpoint of a new release (new directory), never to "fix" an old one:

    git archive adb97a3 lerobot_trajfm lerobot_policy_trajfm.py | tar -x -C /tmp/rel
    PYTHONPATH=/tmp/rel .venv/bin/python tests/data/make_frozen_checkpoint.py tests/data/frozen_0.1.0

It holds config.json, model.safetensors (trained and EMA weights after 2 SGD steps),
both processor pipelines, and reference.safetensors: a raw observation, what the saved
pre-processor makes of it, a noise tensor, and the actions the policy gave on them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot.configs.types import FeatureType, PolicyFeature

import lerobot_trajfm
from lerobot_trajfm import TrajFMConfig
from lerobot_trajfm.policy.modeling_trajfm import TrajFMPolicy
from lerobot_trajfm.policy.processor_trajfm import make_trajfm_pre_post_processors

N_POINTS = 16


def tiny_frozen_config() -> TrajFMConfig:
    inputs = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.point_cloud.front": PolicyFeature(FeatureType.STATE, (N_POINTS, 3)),
        "observation.point_cloud.wrist": PolicyFeature(FeatureType.STATE, (N_POINTS, 6)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (3,))}
    return TrajFMConfig(
        input_features=inputs, output_features=outputs, device="cpu", horizon=8, n_action_steps=4,
        down_dims=(8, 16), kernel_size=3, n_groups=4, time_embed_dim=8, point_feature_dim=8,
        state_feature_dim=8, pointnet_hidden_dims=(8, 8), num_inference_steps=3,
    )  # fmt: skip


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=False)
    torch.manual_seed(0)
    config = tiny_frozen_config()
    policy = TrajFMPolicy(config)
    g = torch.Generator().manual_seed(1)
    batch = {key: torch.randn(4, config.n_obs_steps, *ft.shape, generator=g) for key, ft in config.input_features.items()}
    batch["action"] = torch.randn(4, config.horizon, 3, generator=g)
    batch["action_is_pad"] = torch.zeros(4, config.horizon, dtype=torch.bool)
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=0.05)
    for _ in range(2):
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
    policy.eval()
    policy.save_pretrained(out)

    stats = {
        "observation.state": {"min": np.array([-1.0, -1.0, -1.0, 1.0]), "max": np.array([1.0, 1.0, 1.0, 1.0])},
        "observation.point_cloud.front": {"min": -np.ones((N_POINTS, 3)), "max": np.ones((N_POINTS, 3))},
        "observation.point_cloud.wrist": {"min": -np.ones((N_POINTS, 6)), "max": 2 * np.ones((N_POINTS, 6))},
        "action": {"min": -0.1 * np.ones(3), "max": 0.1 * np.ones(3)},
    }
    pre, post = make_trajfm_pre_post_processors(config, dataset_stats=stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)

    raw = {key: torch.rand(1, *ft.shape, generator=g) for key, ft in config.input_features.items()}
    processed = pre(dict(raw))
    noise = torch.randn(1, config.horizon, 3, generator=g)
    actions = policy.predict_action_chunk({k: processed[k] for k in raw}, noise=noise)
    reference = {f"raw.{k}": v for k, v in raw.items()}
    reference.update({f"processed.{k}": processed[k].contiguous() for k in raw})
    reference.update({"noise": noise, "actions": actions.contiguous(), "unnormalized": post(actions).contiguous()})
    save_file(reference, out / "reference.safetensors", metadata={"written_by": lerobot_trajfm.__name__})
    print(f"wrote {out}: {sum(p.stat().st_size for p in out.iterdir()) / 1024:.0f} kB")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
