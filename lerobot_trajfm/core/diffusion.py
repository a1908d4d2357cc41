"""The DP3 baseline's denoising objective and DDIM sampler (paper section VI-C), via diffusers.

DP3's recipe: a DDPM forward process with 100 training steps and the squaredcos_cap_v2
schedule, the network predicting the clean sample (``prediction_type="sample"``), sampled
at inference with DDIM. Plain torch + diffusers; nothing here knows about LeRobot.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .objectives import masked_mse

DenoiserFn = Callable[[Tensor, Tensor], Tensor]


def make_schedulers(
    *,
    num_train_timesteps: int = 100,
    beta_schedule: str = "squaredcos_cap_v2",
    prediction_type: str = "sample",
    clip_sample: bool = True,
    clip_sample_range: float = 1.0,
    timestep_spacing: str = "leading",
):
    """A (DDPMScheduler, DDIMScheduler) pair sharing one noise schedule; ``timestep_spacing``
    places DDIM's inference steps ("leading", DP3's: N steps start at (N - 1) * (T // N))."""
    from diffusers import DDIMScheduler, DDPMScheduler

    kwargs = dict(
        num_train_timesteps=num_train_timesteps,
        beta_schedule=beta_schedule,
        prediction_type=prediction_type,
        clip_sample=clip_sample,
        clip_sample_range=clip_sample_range,
    )
    ddim = DDIMScheduler(set_alpha_to_one=True, steps_offset=0, timestep_spacing=timestep_spacing, **kwargs)
    return DDPMScheduler(**kwargs), ddim


def ddpm_loss(
    denoiser: DenoiserFn,
    x1: Tensor,
    noise: Tensor,
    timesteps: Tensor,
    scheduler,
    *,
    valid: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    """Denoising loss: corrupt x1 to step k, regress the clean sample (or the noise).

    ``reduction`` as :func:`~lerobot_trajfm.core.objectives.masked_mse` ("none": (B,))."""
    noisy = scheduler.add_noise(x1, noise, timesteps)
    prediction = denoiser(noisy, timesteps)
    prediction_type = scheduler.config.prediction_type
    if prediction_type == "sample":
        target = x1
    elif prediction_type == "epsilon":
        target = noise
    else:
        raise ValueError(f"Unsupported prediction_type {prediction_type!r}")
    return masked_mse(prediction, target, valid, reduction)


def ddim_sample(denoiser: DenoiserFn, noise: Tensor, scheduler, *, num_inference_steps: int) -> Tensor:
    """Run DDIM from pure noise with ``num_inference_steps`` denoising steps."""
    scheduler.set_timesteps(num_inference_steps)
    x = noise
    for k in scheduler.timesteps:
        timesteps = torch.full(x.shape[:1], int(k), device=x.device, dtype=torch.long)
        x = scheduler.step(denoiser(x, timesteps), k, x).prev_sample
    return x
