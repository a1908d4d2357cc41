"""Configuration of the ``trajfm`` policy: Trajectory-Consistent Flow Matching.

Every hyperparameter the paper states is a field here with the paper's value. Sizes meant
for a CPU are an explicit preset (``--policy.preset=cpu``), never a silent change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig
from lerobot.optim.optimizers import OptimizerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

POINT_CLOUD_PREFIX = "observation.point_cloud."

OBJECTIVES = ("trajfm", "consistency_fm", "ddpm")
SOLVERS = {"trajfm": ("rk4", "euler"), "consistency_fm": ("rk4", "euler"), "ddpm": ("ddim",)}

# What each objective's paper row runs at inference (section VI-C) when `solver` /
# `num_inference_steps` are left unset: Traj-Consistent FM integrates with 30 RK4 steps
# (section V-D), FlowPolicy (Consistency FM) with one Euler step, DP3 with 20 DDIM steps.
DDIM_TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")  # diffusers' DDIMScheduler options
INFERENCE_DEFAULTS = {"trajfm": ("rk4", 30), "consistency_fm": ("euler", 1), "ddpm": ("ddim", 20)}

# Explicit size presets. A preset only changes fields still at their paper value.
PRESETS: dict[str, dict] = {
    "paper": {},
    # Fits a 2-core CPU: a 5.8 M-parameter UNet instead of 68.5 M (LeRobot's UNet, H=16).
    "cpu": {"down_dims": (64, 128, 256)},
}


@PreTrainedConfig.register_subclass("trajfm")
@dataclass
class TrajFMConfig(PreTrainedConfig):
    """Configuration for :class:`~lerobot_trajfm.policy.modeling_trajfm.TrajFMPolicy`.

    Inputs are point clouds ``observation.point_cloud.<camera>`` of shape (N, 3) xyz or
    (N, 6) xyz+rgb (one PointNet per camera) and proprioception ``observation.state``;
    the output is ``action``. Image features present in a dataset are ignored.

    Objective and inference:
        objective: "trajfm" (the paper: L_CFM + the four auxiliary terms, eq. 12),
            "consistency_fm" (FlowPolicy baseline: L_CFM alone) or "ddpm" (DP3 baseline:
            DDPM denoising, DDIM sampling). All share the encoder and the UNet.
        solver: "rk4" or "euler" for the flow objectives, "ddim" for "ddpm". Unset means the
            objective's paper setting: rk4 (trajfm), euler (consistency_fm), ddim (ddpm).
        num_inference_steps: solver steps per action chunk (RK4 costs 4 network calls a step).
            Unset means 30 (trajfm, section V-D), 1 (consistency_fm), 20 DDIM steps (ddpm).
        lambda_rect, lambda_multistep, lambda_vel, lambda_action: weights of L_rect, L_multistep,
            L_vel and L_action in eq. (12). 0 removes the term (no network calls): ablations.
        cfm_segments: K, segments of [0, 1] in L_CFM (not stated in the paper; 3 as L_multistep).
        cfm_delta: delta, r = min(t + delta, 1). cfm_alpha: weight of the velocity term of
            eq. (5). cfm_eps: t ~ U[eps, 1].
        cfm_stop_gradient: treat the r branch of L_CFM as a fixed target (Consistency-FM code;
            FlowPolicy's code backpropagates through it).
        cfm_velocity_mask: apply L_CFM's velocity term only where r stays inside t's segment,
            tau(t) - t > 1.01 delta, as both reference codes do (off: eq. 5 as the paper prints it).
        multistep_steps: S, Euler steps per segment in L_multistep (eq. 9).
        multistep_segments: K, independent segments per sample in L_multistep.
        vel_points: S, evenly spaced times on one path in L_vel (eq. 11).
        action_rollout_steps: S_act, Euler steps from noise to t = 1 in L_action.
        time_embed_scale: flow time t in [0, 1] enters the UNet's sinusoidal embedding as
            t * time_embed_scale (FlowPolicy: 99, the DDPM step range).
        aux_batch_fraction: share of each batch on which the rollout terms (L_multistep, L_vel,
            L_action: ~22 of the ~25 network calls per sample) are computed. 1.0 is the paper;
            lower is a documented speed option for small machines, not the method.

    Shapes:
        horizon: H, actions predicted per chunk (16). n_obs_steps: observation steps stacked
            into the condition (2). n_action_steps: actions executed per chunk (DP3: 8); must
            be <= horizon - n_obs_steps + 1.
        drop_n_last_frames: frames at the end of each episode not used as sample start
            (DP3's pad_after = n_action_steps - 1).

    Networks (section V-E, V-F):
        down_dims: UNet channels per resolution level (256, 512, 1024). kernel_size: 5.
        n_groups: GroupNorm groups. time_embed_dim: sinusoidal time embedding size (128).
        use_film_scale_modulation: FiLM with scale and bias (as DP3).
        point_feature_dim: per-camera PointNet output (64). state_feature_dim: state MLP
            output (64). pointnet_hidden_dims: per-point MLP widths (64, 128, 256).
        share_point_encoders: one PointNet applied to each camera's cloud separately (an ablation
            of this project; the condition keeps its size).
        merge_point_clouds: the paper's "w/o dual-view" ablation (section VI-D): all cameras'
            clouds (in one common frame) concatenated into one cloud for a single PointNet.

    EMA (section V-F):
        use_ema: keep an EMA of the weights; saved with the checkpoint and used for inference.
        ema_decay: the cap on the decay (0.9999). ema_power, ema_inv_gamma, ema_min_decay:
            the warm-up of :func:`lerobot_trajfm.core.ema.ema_decay` (DP3's 0.75, 1, 0).

    DDPM baseline (objective="ddpm", DP3's recipe):
        ddpm_num_train_timesteps (100), ddpm_beta_schedule ("squaredcos_cap_v2"),
        ddpm_prediction_type ("sample"), ddpm_clip_sample (True), ddpm_clip_sample_range (1).
        ddpm_timestep_spacing: where DDIM's num_inference_steps steps lie among the training
            timesteps T. "leading" (DP3's and diffusers' default) puts N steps at multiples of
            T // N from (N - 1) * (T // N) down, so DDIM-20 of T = 100 starts at 95, DDIM-40 at
            78 and DDIM-1 at 0 (pure noise denoised as if it were clean); "trailing" always
            starts at T - 1; "linspace" spreads them over [0, T - 1]. num_inference_steps
            must be at most ddpm_num_train_timesteps.

    Speed:
        compile: compile the velocity UNet and the observation encoder with ``torch.compile``
            (static shapes; the trajfm objective's batched calls have a few fixed sizes, each
            compiled once) for training and inference. Off by default: on this project's 2-core
            CPU compiling costs minutes and barely pays (docs/benchmarks.md); meant for GPUs.

    Hub:
        push_to_hub: push the final checkpoint at the end of lerobot-train (needs repo_id);
            off by default, unlike LeRobot's base config.

    Preset:
        preset: "paper" (default) or "cpu". "cpu" sets down_dims=(64, 128, 256) if down_dims
            is left at its paper value; nothing else changes.
    """

    # Inputs / outputs.
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    drop_n_last_frames: int = 7

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Objective.
    objective: str = "trajfm"
    lambda_rect: float = 1.0
    lambda_multistep: float = 0.5
    lambda_vel: float = 0.1
    lambda_action: float = 0.1
    cfm_segments: int = 3
    cfm_delta: float = 0.7
    cfm_alpha: float = 0.8
    cfm_eps: float = 5e-3
    cfm_stop_gradient: bool = True
    cfm_velocity_mask: bool = False
    multistep_steps: int = 4
    multistep_segments: int = 3
    vel_points: int = 5
    action_rollout_steps: int = 5
    time_embed_scale: float = 99.0
    aux_batch_fraction: float = 1.0

    # Inference.
    solver: str | None = None
    num_inference_steps: int | None = None

    # Velocity network (1D conditional UNet, section V-F).
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    use_film_scale_modulation: bool = True

    # Observation encoder (section V-E).
    point_feature_dim: int = 64
    state_feature_dim: int = 64
    pointnet_hidden_dims: tuple[int, ...] = (64, 128, 256)
    share_point_encoders: bool = False
    merge_point_clouds: bool = False

    # EMA.
    use_ema: bool = True
    ema_decay: float = 0.9999
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_min_decay: float = 0.0

    # DDPM baseline.
    ddpm_num_train_timesteps: int = 100
    ddpm_beta_schedule: str = "squaredcos_cap_v2"
    ddpm_prediction_type: str = "sample"
    ddpm_clip_sample: bool = True
    ddpm_clip_sample_range: float = 1.0
    ddpm_timestep_spacing: str = "leading"

    # Optimisation (DP3's recipe; the paper does not state one).
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500

    preset: str = "paper"

    compile: bool = False

    # LeRobot defaults to pushing at the end of training, which makes a plain
    # `lerobot-train --policy.type=trajfm ...` fail without a repo id (and offline). Pushing
    # is opt-in here: --policy.push_to_hub=true --policy.repo_id=<user>/<name>.
    push_to_hub: bool = False

    # How each camera's cloud was built from RGB-D frames (calibration, crop, size,
    # sampling). Filled from the training dataset's meta/info.json by LeRobot's make_policy
    # (set_dataset_feature_metadata) and saved with the checkpoint; the pre-processor uses it
    # to build the same clouds from live RGB-D observations. Not meant to be set by hand.
    point_cloud_recipes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        super().__post_init__()
        self._apply_preset()
        if self.objective not in OBJECTIVES:
            raise ValueError(f"policy.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        default_solver, default_steps = INFERENCE_DEFAULTS[self.objective]
        if self.solver is None:
            self.solver = default_solver
        if self.num_inference_steps is None:
            self.num_inference_steps = default_steps
        if self.solver not in SOLVERS[self.objective]:
            raise ValueError(
                f"policy.solver={self.solver!r} does not apply to policy.objective={self.objective!r}; "
                f"choose one of {SOLVERS[self.objective]}"
            )
        self._check_positive_ints(
            "n_obs_steps", "horizon", "n_action_steps", "num_inference_steps", "cfm_segments",
            "multistep_steps", "multistep_segments", "action_rollout_steps", "kernel_size",
            "n_groups", "time_embed_dim", "point_feature_dim", "state_feature_dim",
            "ddpm_num_train_timesteps",
        )  # fmt: skip
        if self.ddpm_timestep_spacing not in DDIM_TIMESTEP_SPACINGS:
            raise ValueError(
                f"policy.ddpm_timestep_spacing must be one of {DDIM_TIMESTEP_SPACINGS}, "
                f"got {self.ddpm_timestep_spacing!r}"
            )
        if self.objective == "ddpm" and self.num_inference_steps > self.ddpm_num_train_timesteps:
            raise ValueError(
                f"policy.num_inference_steps={self.num_inference_steps}: DDIM takes at most "
                f"policy.ddpm_num_train_timesteps={self.ddpm_num_train_timesteps} steps"
            )
        if self.vel_points < 2:
            raise ValueError(f"policy.vel_points must be >= 2 (consecutive pairs), got {self.vel_points}")
        for name in ("lambda_rect", "lambda_multistep", "lambda_vel", "lambda_action", "cfm_alpha"):
            if getattr(self, name) < 0:
                raise ValueError(f"policy.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.aux_batch_fraction <= 1.0:
            raise ValueError(f"policy.aux_batch_fraction must be in (0, 1], got {self.aux_batch_fraction}")
        if not 0.0 < self.cfm_delta <= 1.0:
            raise ValueError(f"policy.cfm_delta must be in (0, 1], got {self.cfm_delta}")
        if not 0.0 <= self.cfm_eps < 1.0:
            raise ValueError(f"policy.cfm_eps must be in [0, 1), got {self.cfm_eps}")
        if not 0.0 <= self.ema_min_decay <= self.ema_decay < 1.0:
            raise ValueError(
                f"policy.ema_decay must be in [ema_min_decay, 1), got ema_decay={self.ema_decay}, "
                f"ema_min_decay={self.ema_min_decay}"
            )
        if len(self.down_dims) < 1:
            raise ValueError("policy.down_dims needs at least one level")
        factor = self.unet_downsampling_factor
        if self.horizon % factor != 0:
            raise ValueError(
                f"policy.horizon={self.horizon} must be a multiple of the UNet's down-sampling factor "
                f"{factor} (2 ** (len(down_dims) - 1) with down_dims={tuple(self.down_dims)})"
            )
        max_action_steps = self.horizon - self.n_obs_steps + 1
        if self.n_action_steps > max_action_steps:
            raise ValueError(
                f"policy.n_action_steps={self.n_action_steps} is too large: at most "
                f"horizon - n_obs_steps + 1 = {max_action_steps} predicted actions lie at or after the "
                f"current step (horizon={self.horizon}, n_obs_steps={self.n_obs_steps})"
            )
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"every policy.down_dims entry must be divisible by n_groups={self.n_groups}")

    def _apply_preset(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"policy.preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        defaults = {f.name: f.default for f in fields(self)}
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) == defaults[name] or (
                isinstance(value, tuple) and tuple(getattr(self, name)) == tuple(defaults[name])
            ):
                setattr(self, name, value)

    def _check_positive_ints(self, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"policy.{name} must be >= 1, got {value}")

    @property
    def unet_downsampling_factor(self) -> int:
        # LeRobot's UNet halves the sequence after every level but the last.
        return 2 ** (len(self.down_dims) - 1)

    @property
    def loss_weights(self) -> dict[str, float]:
        """Lambda of each term of eq. (12), keyed by the names the policy logs."""
        return {
            "loss_cfm": 1.0,
            "loss_rect": self.lambda_rect,
            "loss_multistep": self.lambda_multistep,
            "loss_vel": self.lambda_vel,
            "loss_action": self.lambda_action,
        }

    # ----- features -----
    @property
    def point_cloud_features(self) -> dict[str, PolicyFeature]:
        return {k: ft for k, ft in (self.input_features or {}).items() if k.startswith(POINT_CLOUD_PREFIX)}

    def validate_features(self) -> None:
        inputs = self.input_features or {}
        outputs = self.output_features or {}
        clouds = self.point_cloud_features
        if not clouds:
            raise ValueError(
                "trajfm needs at least one point-cloud input feature named "
                f"'{POINT_CLOUD_PREFIX}<camera>' (float32, shape (N, 3) or (N, 6)); input features are "
                f"{sorted(inputs)}. Build them from RGB-D frames first."
            )
        for key, ft in clouds.items():
            shape = tuple(ft.shape)
            if len(shape) != 2 or shape[1] not in (3, 6) or shape[0] < 1:
                raise ValueError(
                    f"Point-cloud feature '{key}' must have shape (N, 3) xyz or (N, 6) xyz+rgb, got {shape}"
                )
        if self.share_point_encoders and self.merge_point_clouds:
            raise ValueError("policy.share_point_encoders and policy.merge_point_clouds are two ablations; choose one")
        if (self.share_point_encoders or self.merge_point_clouds) and len({tuple(ft.shape)[1] for ft in clouds.values()}) > 1:
            raise ValueError(
                "policy.share_point_encoders / merge_point_clouds need the same channels in every point cloud, got "
                + ", ".join(f"{k}: {tuple(ft.shape)}" for k, ft in clouds.items())
            )
        state = inputs.get(OBS_STATE)
        if state is None:
            raise ValueError(f"trajfm needs the proprioception feature '{OBS_STATE}'; inputs are {sorted(inputs)}")
        if len(state.shape) != 1:
            raise ValueError(f"'{OBS_STATE}' must be a 1-D vector, got shape {tuple(state.shape)}")
        action = outputs.get(ACTION)
        if action is None or action.type is not FeatureType.ACTION:
            raise ValueError(f"trajfm needs an '{ACTION}' output feature; outputs are {sorted(outputs)}")
        if len(action.shape) != 1:
            raise ValueError(f"'{ACTION}' must be a 1-D vector, got shape {tuple(action.shape)}")

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """Called by LeRobot's make_policy with the dataset's features: keep the cloud recipes."""
        from ..processors.rgbd_to_point_cloud import RECIPE_INFO

        recipes = {}
        for key, ft in features.items():
            info = ft.get("info") or {}
            if not key.startswith(POINT_CLOUD_PREFIX) or RECIPE_INFO not in info:
                continue  # a cloud without a recipe: trained on as is, deployed with clouds only
            recipe = info[RECIPE_INFO]
            if not isinstance(recipe, dict) or not isinstance(recipe.get("calibration"), dict):
                raise ValueError(
                    f"dataset feature '{key}': info['{RECIPE_INFO}'] in meta/info.json must be the cloud's recipe "
                    f"(a dict with 'calibration', 'spec', ...), got {type(recipe).__name__}"
                )
            recipes[key.removeprefix(POINT_CLOUD_PREFIX)] = dict(recipe)
        self.point_cloud_recipes = recipes

    # ----- LeRobot hooks -----
    def get_optimizer_preset(self) -> AdamWConfig:
        return FusedAdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None


FUSED_DEVICES = ("cpu", "cuda")


@OptimizerConfig.register_subclass("fused_adamw")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """LeRobot's AdamW (same fields, same update rule) built with torch's fused kernel.

    ``fused=True`` runs the whole update as one kernel over all parameters instead of
    torch's default multi-tensor ("foreach") loop: on the project's 2-core CPU it took 7 ms
    instead of 22 ms per step for the CPU preset's 5.9 M parameters. Parameters on a device
    without a fused AdamW (anything but CPU and CUDA) fall back to torch's default silently,
    as that is only a speed difference. ``--optimizer.type=adamw`` selects LeRobot's own.
    """

    fused: bool = True

    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        fused = kwargs.pop("fused")
        params = list(params)
        tensors = [t for p in params for t in (p["params"] if isinstance(p, dict) else [p])]
        if fused and not all(t.device.type in FUSED_DEVICES and t.is_floating_point() for t in tensors):
            fused = False
        return torch.optim.AdamW(params, **kwargs, fused=fused or None)

