"""The ``trajfm`` policy: Trajectory-Consistent Flow Matching as a LeRobot policy.

Thin glue around :mod:`lerobot_trajfm.core`: the observation encoder and the objectives are
plain torch; the velocity network is LeRobot's own 1D conditional UNet (FiLM-conditioned
on the time embedding and the observation, paper section V-F). The baselines of section
VI-C (``objective=consistency_fm`` and ``objective=ddpm``) run through the same encoder
and UNet, so only the objective and the solver differ.
"""

from __future__ import annotations

import logging
import math
import os
from collections import deque
from types import SimpleNamespace

import numpy as np
import torch
from torch import Tensor, nn

from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE

from ..core import objectives as obj
from ..core.diffusion import ddim_sample, ddpm_loss, make_schedulers
from ..core.ema import WarmupEMA
from ..core.encoders import DualViewObservationEncoder
from ..core.solvers import integrate
from .configuration_trajfm import TrajFMConfig

ACTION_IS_PAD = "action_is_pad"


class VelocityUNet(nn.Module):
    """v_theta(x, t, C): LeRobot's ``DiffusionConditionalUnet1d`` over the action horizon.

    ``x`` is (B, H, D), ``t`` is (B,) on the UNet's time scale, ``cond`` is (B, cond_dim).
    """

    def __init__(self, action_dim: int, cond_dim: int, config: TrajFMConfig):
        super().__init__()
        unet_config = SimpleNamespace(
            diffusion_step_embed_dim=config.time_embed_dim,
            down_dims=tuple(config.down_dims),
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            use_film_scale_modulation=config.use_film_scale_modulation,
            gradient_checkpointing=False,
            action_feature=SimpleNamespace(shape=(action_dim,)),
        )
        self.unet = DiffusionConditionalUnet1d(unet_config, global_cond_dim=cond_dim)

    def forward(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        return self.unet(x, t, global_cond=cond)


class TrajFMModel(nn.Module):
    """Observation encoder + velocity network, with the training objective and the sampler."""

    def __init__(self, config: TrajFMConfig):
        super().__init__()
        self.config = config
        clouds = config.point_cloud_features
        self.cloud_keys = sorted(clouds)
        self.encoder = DualViewObservationEncoder(
            {key: int(clouds[key].shape[1]) for key in self.cloud_keys},
            state_dim=int(config.robot_state_feature.shape[0]),
            point_feature_dim=config.point_feature_dim,
            state_feature_dim=config.state_feature_dim,
            pointnet_hidden_dims=tuple(config.pointnet_hidden_dims),
            share_point_encoders=config.share_point_encoders,
            merge_point_clouds=config.merge_point_clouds,
        )
        self.action_dim = int(config.action_feature.shape[0])
        self.velocity_net = VelocityUNet(
            self.action_dim, self.encoder.feature_dim * config.n_obs_steps, config
        )
        if config.objective == "ddpm":
            self.ddpm_scheduler, self.ddim_scheduler = make_schedulers(
                num_train_timesteps=config.ddpm_num_train_timesteps,
                beta_schedule=config.ddpm_beta_schedule,
                prediction_type=config.ddpm_prediction_type,
                clip_sample=config.ddpm_clip_sample,
                clip_sample_range=config.ddpm_clip_sample_range,
                timestep_spacing=config.ddpm_timestep_spacing,
            )

    # ----- networks -----
    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """C = [c_1; ...; c_{n_obs}]: (B, n_obs_steps * feature_dim). Inputs carry a time axis."""
        clouds = {key: batch[key] for key in self.cloud_keys}
        return self.encoder(clouds, batch[OBS_STATE])

    def velocity(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """v_theta(x, t, C) with flow time t in [0, 1]."""
        return self.velocity_net(x, t * self.config.time_embed_scale, cond)

    # ----- training -----
    def compute_loss(
        self, batch: dict[str, Tensor], reduction: str = "mean", generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The training loss and its terms.

        ``reduction="mean"``: the scalar loss of eq. (12) and scalar terms. ``reduction="none"``:
        the per-sample loss (B,) and per-sample terms ((b,) for the rollout terms when
        ``aux_batch_fraction`` < 1; see :func:`~lerobot_trajfm.core.objectives.total_loss` for
        what the other rows get). The random draws do not depend on ``reduction``; they come
        from ``generator`` (on the batch's device) when given, else from torch's global RNG.
        """
        if reduction not in obj.REDUCTIONS:
            raise ValueError(f"trajfm: reduction must be one of {obj.REDUCTIONS}, got {reduction!r}")
        x1 = batch[ACTION]
        valid = ~batch[ACTION_IS_PAD] if ACTION_IS_PAD in batch else None
        cond = self.encode(batch)  # encoded once; every query below reuses it
        x0 = torch.randn(x1.shape, generator=generator, device=x1.device, dtype=x1.dtype)
        if self.config.objective == "ddpm":
            steps = torch.randint(
                0, self.config.ddpm_num_train_timesteps, x1.shape[:1], device=x1.device, dtype=torch.long,
                generator=generator,
            )  # fmt: skip
            loss = ddpm_loss(
                lambda x, k: self.velocity_net(x, k, cond), x1, x0, steps, self.ddpm_scheduler,
                valid=valid, reduction=reduction,
            )  # fmt: skip
            return loss, {"loss_ddpm": loss}

        objectives = self._objectives(x0, x1, valid, reduction, generator)
        terms = obj.evaluate_objectives(objectives, self._batched_velocity(cond))
        return obj.total_loss(terms, self.config.loss_weights, batch_size=x1.shape[0]), terms

    def _objectives(
        self, x0: Tensor, x1: Tensor, valid: Tensor | None, reduction: str = "mean", generator=None
    ) -> dict[str, obj.Objective]:
        """The terms of eq. (12) this configuration trains with (a zero lambda removes a term)."""
        c, batch, device, g = self.config, x1.shape[0], x1.device, generator
        terms = {
            "loss_cfm": obj.consistency_fm_loss(
                x0, x1, obj.sample_cfm_times(batch, c.cfm_eps, device=device, generator=g),
                num_segments=c.cfm_segments, delta=c.cfm_delta, alpha=c.cfm_alpha,
                stop_gradient_target=c.cfm_stop_gradient, velocity_mask=c.cfm_velocity_mask, valid=valid,
                reduction=reduction,
            )
        }  # fmt: skip
        if c.objective != "trajfm":
            return terms
        if c.lambda_rect > 0:
            terms["loss_rect"] = obj.rectified_flow_loss(
                x0, x1, obj.sample_uniform_times(batch, device=device, generator=g), valid=valid, reduction=reduction
            )
        # The rollout terms cost ~22 network calls per sample; `aux_batch_fraction` < 1 (an
        # explicit, non-paper option) computes them on the first part of the batch only.
        m = max(1, math.ceil(c.aux_batch_fraction * batch))
        x0a, x1a, valida = x0[:m], x1[:m], None if valid is None else valid[:m]
        if c.lambda_multistep > 0:
            t0, t1 = obj.sample_segment_times(c.multistep_segments, m, device=device, generator=g)
            terms["loss_multistep"] = obj.multistep_consistency_loss(
                x0a, x1a, t0, t1, num_steps=c.multistep_steps, valid=valida, reduction=reduction
            )
        if c.lambda_vel > 0:
            terms["loss_vel"] = obj.velocity_smoothness_loss(
                x0a, x1a, obj.sample_smoothness_times(c.vel_points, m, device=device, generator=g), valid=valida,
                reduction=reduction,
            )  # fmt: skip
        if c.lambda_action > 0:
            terms["loss_action"] = obj.action_endpoint_loss(
                x0a, x1a, num_steps=c.action_rollout_steps, valid=valida, reduction=reduction
            )
        return terms

    def _batched_velocity(self, cond: Tensor) -> obj.VelocityFn:
        """v_theta for the flattened queries of all objectives; ``row`` picks each one's condition."""

        def velocity_fn(x: Tensor, t: Tensor, row: Tensor) -> Tensor:
            return self.velocity(x, t, obj.select_rows(cond, row))

        return velocity_fn

    # ----- inference -----
    def sample_horizon(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """All ``horizon`` actions (normalized) for a batch whose inputs carry a time axis."""
        cond = self.encode(batch)
        shape = (cond.shape[0], self.config.horizon, self.action_dim)
        if noise is None:
            noise = torch.randn(shape, device=cond.device, dtype=cond.dtype)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
        if self.config.objective == "ddpm":
            return ddim_sample(
                lambda x, k: self.velocity_net(x, k, cond),
                noise,
                self.ddim_scheduler,
                num_inference_steps=self.config.num_inference_steps,
            )
        return integrate(
            lambda x, t: self.velocity(x, t, cond),
            noise,
            method=self.config.solver,
            num_steps=self.config.num_inference_steps,
        )

    def generate_actions(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The ``n_action_steps`` actions to execute, starting at the current step."""
        actions = self.sample_horizon(batch, noise=noise)
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]


class TrajFMPolicy(PreTrainedPolicy):
    """Trajectory-Consistent Flow Matching policy (and its two baselines, by ``objective``).

    Training: ``forward(batch)`` returns the total loss of eq. (12) and every term separately.
    ``update()`` (called by lerobot-train after each optimizer step) updates the EMA weights.
    Inference: ``select_action`` keeps the last ``n_obs_steps`` observations and a queue of
    ``n_action_steps`` actions; a new chunk is integrated from x0 ~ N(0, I) with the
    configured solver when the queue runs empty. Inference uses the EMA weights.
    """

    config_class = TrajFMConfig
    name = "trajfm"

    def __init__(self, config: TrajFMConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        if config.use_ema and os.environ.get("ACCELERATE_USE_FSDP", "false").lower() in ("1", "true", "yes"):
            # FSDP shards and flattens the parameters of the wrapped policy, the EMA copy inside it
            # included, and the per-step EMA update reads the unwrapped module's full parameters.
            raise ValueError(
                "trajfm does not support FSDP with policy.use_ema=true (the EMA copy of the weights "
                "lives inside the policy and is updated from the unsharded parameters). Use DDP "
                "(torchrun / accelerate launch --multi_gpu without an FSDP config): the models fit one GPU."
            )
        self.config = config
        self.model = TrajFMModel(config)
        self.ema = (
            WarmupEMA(
                self.model,
                max_decay=config.ema_decay,
                power=config.ema_power,
                inv_gamma=config.ema_inv_gamma,
                min_decay=config.ema_min_decay,
            )
            if config.use_ema
            else None
        )
        # Training randomness (noise x0, flow times, DDPM steps) comes from a generator seeded by
        # (train_seed, train_step, process rank), not from torch's global RNG: LeRobot's loop
        # draws from the global RNG between steps (a DataLoader iterator takes a seed when it is
        # created, i.e. at start and after a resume), so a resumed run would otherwise see other
        # noise than the uninterrupted one. Both are buffers, saved with the weights: resume
        # continues the same noise sequence. train_seed is drawn from the global RNG here, so
        # lerobot-train's --seed fixes it; train_step counts optimizer steps (update()).
        self.register_buffer("train_seed", torch.randint(0, 2**62, (), dtype=torch.int64))
        self.register_buffer("train_step", torch.zeros((), dtype=torch.int64))
        self._observation_keys = [OBS_STATE, *self.model.cloud_keys]
        if config.compile:
            self._compile_networks()
        self.reset()

    def _compile_networks(self) -> None:
        """``torch.compile`` the UNet and the encoder of the trained and the EMA model, in
        place (``nn.Module.compile``), so parameter names and checkpoints are unchanged."""
        models = [self.model] + ([self.ema.module] if self.ema is not None else [])
        for model in models:
            model.velocity_net.compile(dynamic=False)
            model.encoder.compile(dynamic=False)

    @property
    def inference_model(self) -> TrajFMModel:
        """The EMA weights when EMA is on (what is evaluated and deployed), else the trained ones."""
        return self.ema.module if self.ema is not None else self.model

    def get_optim_params(self):
        return self.model.parameters()

    def reset(self):
        """Clear the observation and action queues; call on every environment reset."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self._observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def update(self):
        """EMA step and step count; lerobot-train calls this once after every optimizer step, on
        the unwrapped policy (also under DDP, where every process holds the same weights)."""
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        self.train_step += 1

    def training_generator(self, device: torch.device | str) -> torch.Generator:
        """The generator of this step's training draws: a function of (train_seed, train_step,
        process rank) only. Under DDP each process draws its own noise for its own samples."""
        rank = torch.distributed.get_rank() if torch.distributed.is_available() and torch.distributed.is_initialized() else 0
        words = np.random.SeedSequence([int(self.train_seed), int(self.train_step), rank]).generate_state(2, np.uint32)
        seed = (int(words[0]) << 31) ^ int(words[1])  # < 2**63
        return torch.Generator(device=device).manual_seed(seed)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """Training loss and its logged terms.

        Args:
            batch: a training batch (observations with their time axis, ``action``,
                ``action_is_pad``).
            reduction: ``"mean"`` (default) returns the scalar loss of eq. (12); ``"none"``
                returns the per-sample total loss (B,), as LeRobot's sample weighting
                (``update_policy`` with a sample weighter) asks for. Its mean is the scalar
                loss when every sample has the same number of valid (non-padded) action steps.
                With ``aux_batch_fraction`` < 1 the rollout terms, computed on the first
                b = ceil(fraction * B) rows only, enter those rows scaled by B / b and the
                other rows not at all (so the means still agree).

        The logged terms are scalars in both cases (for "none", each term's mean over the rows
        it was computed on).
        """
        batch = self._prepare_inputs(batch, training=True)
        generator = self.training_generator(batch[ACTION].device)
        loss, terms = self.model.compute_loss(batch, reduction=reduction, generator=generator)
        return loss, {name: float(value.detach().mean()) for name, value in terms.items()}

    @torch.inference_mode()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """(B, n_action_steps, action_dim) normalized actions.

        Inputs either carry the time axis (B, n_obs_steps, ...) or are single steps (B, ...),
        which are repeated ``n_obs_steps`` times (as the queues do on the first step).
        """
        batch = self._prepare_inputs(batch, training=False)
        return self.inference_model.generate_actions(batch, noise=noise)

    @torch.inference_mode()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, action_dim) for the current observation."""
        missing = [key for key in self._observation_keys if key not in batch]
        if missing:
            raise KeyError(f"trajfm.select_action: observation is missing {missing}")
        checked = self._prepare_inputs({key: batch[key] for key in self._observation_keys}, training=False)
        for key in self._observation_keys:  # one step per call: (B, *shape), float32, finite
            if batch[key].ndim != len(self.config.input_features[key].shape) + 1:
                raise ValueError(
                    f"trajfm.select_action: '{key}' must be one step (B, *{tuple(self.config.input_features[key].shape)}), "
                    f"got {tuple(batch[key].shape)}"
                )
            if self._queues[key] and self._queues[key][-1].shape[0] != batch[key].shape[0]:
                raise ValueError(
                    f"trajfm.select_action: '{key}' has batch size {batch[key].shape[0]}, the previous step had "
                    f"{self._queues[key][-1].shape[0]} (call reset() between episodes)"
                )
        self._queues = populate_queues(self._queues, {key: checked[key][:, -1] for key in self._observation_keys})
        if len(self._queues[ACTION]) == 0:
            stacked = {key: torch.stack(list(self._queues[key]), dim=1) for key in self._observation_keys}
            actions = self.predict_action_chunk(stacked, noise=noise)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    # ----- input checks -----
    def _prepare_inputs(self, batch: dict[str, Tensor], *, training: bool) -> dict[str, Tensor]:
        """Check presence, shape and finiteness; give observations a time axis."""
        n_obs = self.config.n_obs_steps
        required = list(self._observation_keys) + ([ACTION] if training else [])
        prepared = dict(batch)
        batch_size = None
        for key in required:
            if key not in batch:
                raise KeyError(f"trajfm: batch is missing feature '{key}' (has {sorted(batch)})")
            value = batch[key]
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"trajfm: batch feature '{key}' must be a torch.Tensor, got {type(value).__name__}")
            if not value.is_floating_point():
                raise TypeError(f"trajfm: batch feature '{key}' must be a floating-point tensor, got {value.dtype}")
            if value.ndim == 0 or value.shape[0] == 0:
                raise ValueError(f"trajfm: batch feature '{key}' has no samples (shape {tuple(value.shape)})")
            if batch_size is None:
                batch_size = value.shape[0]
            elif value.shape[0] != batch_size:
                raise ValueError(f"trajfm: batch feature '{key}' has {value.shape[0]} samples, other features {batch_size}")
            if value.dtype != torch.float32:  # float64 / float16 inputs: the networks' dtype
                value = value.float()
                prepared[key] = value
            if not torch.isfinite(value).all():
                raise ValueError(f"trajfm: batch feature '{key}' contains NaN or inf values")
            if key == ACTION:
                expected = (self.config.horizon, self.model.action_dim)
                if tuple(value.shape[1:]) != expected:
                    raise ValueError(f"trajfm: '{key}' must be (B, {expected[0]}, {expected[1]}), got {tuple(value.shape)}")
                continue
            feature_shape = tuple(self.config.input_features[key].shape)
            if tuple(value.shape[-len(feature_shape) :]) != feature_shape:
                raise ValueError(
                    f"trajfm: feature '{key}' must end in shape {feature_shape}, got {tuple(value.shape)}"
                )
            if value.ndim == len(feature_shape) + 1:  # single step: (B, *shape)
                value = value.unsqueeze(1).expand(-1, n_obs, *feature_shape)
            elif value.ndim != len(feature_shape) + 2 or value.shape[1] != n_obs:
                raise ValueError(
                    f"trajfm: feature '{key}' must be (B, {n_obs}, *{feature_shape}) or (B, *{feature_shape}), "
                    f"got {tuple(value.shape)}"
                )
            prepared[key] = value
        if training and ACTION_IS_PAD in batch:
            pad = batch[ACTION_IS_PAD]
            expected = (batch_size, self.config.horizon)
            if not isinstance(pad, torch.Tensor) or pad.dtype != torch.bool or tuple(pad.shape) != expected:
                raise ValueError(
                    f"trajfm: '{ACTION_IS_PAD}' must be a bool tensor of shape {expected}, got "
                    f"{getattr(pad, 'dtype', type(pad).__name__)} {tuple(getattr(pad, 'shape', ()))}"
                )
        return prepared

    # ----- loading -----
    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        # Load strictly: a checkpoint that does not match this configuration is an error,
        # not a warning followed by randomly initialised weights.
        from safetensors.torch import load_model

        from lerobot.utils.device_utils import resolve_safetensors_device

        try:
            missing, unexpected = load_model(
                model, model_file, strict=False, device=resolve_safetensors_device(map_location)
            )
        except RuntimeError as error:  # shape mismatches
            first = next((line.strip() for line in str(error).splitlines() if "mismatch" in line), str(error)[:300])
            raise RuntimeError(
                f"Checkpoint {model_file} does not match the trajfm configuration ({first} ...): was it "
                "trained with other down_dims / camera / state / action settings?"
            ) from None
        rng_keys = [key for key in missing if key in ("train_seed", "train_step")]
        if rng_keys:
            # Written by 0.1.0 (no training-RNG buffers): keep the seed drawn at construction
            # (fixed by --seed) and count the steps the EMA has seen, if any.
            missing = [key for key in missing if key not in rng_keys]
            if "train_step" in rng_keys and model.ema is not None and "ema.n_averaged" not in missing:
                model.train_step.copy_(model.ema.n_averaged.to(model.train_step.dtype))
            logging.info("trajfm: %s has no training-RNG state (older checkpoint); starting one", model_file)
        if model.ema is None:
            # use_ema=false on an EMA checkpoint: evaluate the raw trained weights.
            unexpected = [key for key in unexpected if not key.startswith("ema.")]
        elif missing and all(key.startswith("ema.") for key in missing):
            # A checkpoint trained without EMA: start the average from its weights.
            logging.warning("trajfm: %s holds no EMA weights; using the trained weights", model_file)
            model.ema.module.load_state_dict(model.model.state_dict())
            missing = []
        if missing or unexpected:
            raise RuntimeError(
                f"Checkpoint {model_file} does not match the trajfm configuration: missing keys "
                f"{missing[:8]}{'...' if len(missing) > 8 else ''}, unexpected keys "
                f"{unexpected[:8]}{'...' if len(unexpected) > 8 else ''} (was it trained with other "
                "use_ema / down_dims / camera settings?)"
            )
        return model
