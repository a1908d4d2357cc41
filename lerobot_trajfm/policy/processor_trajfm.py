"""Pre- and post-processors of the ``trajfm`` policy, built from LeRobot's processor steps.

Pre-processing: rename -> add batch dim (LeRobot's, for state and images) -> build point
clouds from RGB-D frames (when the training clouds came with a recipe, see
:mod:`lerobot_trajfm.processors.rgbd_to_point_cloud`; observations that already hold clouds
pass through) -> add batch dim to point clouds -> device -> min-max normalisation to
[-1, 1] of state, point-cloud channels and action (as DP3). Post-processing: unnormalise
the action -> CPU.

Two things differ from LeRobot's default statistics, and both are fixed here, once, in the
statistics the normaliser is built with (and saved with the checkpoint):

- Point clouds: LeRobot computes per-feature statistics over frames, which for an (N, C)
  cloud means one min/max per point *index*. Points are unordered, so the statistics are
  reduced over the point axis to one min/max per channel (x, y, z[, r, g, b]).
- Constant dimensions (e.g. a gripper command that is -1 in every demo frame): a zero range
  would be divided by epsilon, so any deviation at deployment would explode. Ranges below
  ``MIN_RANGE`` are widened to +-1 around their value (scale 1), as DP3 does.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.factory import make_policy_processor_pipelines

from ..processors.rgbd_to_point_cloud import RGBDToPointCloudStep
from .configuration_trajfm import POINT_CLOUD_PREFIX, TrajFMConfig

logger = logging.getLogger(__name__)

MIN_RANGE = 1e-4


@ProcessorStepRegistry.register(name="trajfm_point_cloud_batch")
@dataclass
class AddPointCloudBatchDimStep(ObservationProcessorStep):
    """Give unbatched point clouds ``(N, C)`` a batch axis, converting numpy to float32 tensors;
    check the policy's inputs before they reach the normaliser.

    LeRobot's ``AddBatchDimensionProcessorStep`` only knows state and image keys, so a single
    observation at deployment would otherwise reach the policy without its batch axis.

    ``features`` (feature key -> shape, filled by :func:`make_trajfm_pre_post_processors`; empty
    in pipelines saved by 0.1.0, which then skip the check): each present feature must be a
    floating-point tensor or array whose shape ends in that shape, with finite values; float64
    / float16 become float32. Anything else is a ``ValueError`` / ``TypeError`` naming the
    feature, instead of a broadcasting error from inside the normaliser.
    """

    features: dict[str, list[int]] = field(default_factory=dict)

    def get_config(self) -> dict[str, Any]:
        return {"features": {key: list(shape) for key, shape in self.features.items()}}

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        observation = dict(observation)
        for key, value in observation.items():
            if not key.startswith(POINT_CLOUD_PREFIX) and key not in self.features:
                continue
            if isinstance(value, np.ndarray):
                if not np.issubdtype(value.dtype, np.floating):
                    raise TypeError(f"trajfm: observation '{key}' must hold floats, got numpy {value.dtype}")
                value = torch.from_numpy(np.ascontiguousarray(value, dtype=np.float32))
            if key in self.features:
                value = self._checked(key, value, tuple(self.features[key]))
            if isinstance(value, torch.Tensor) and key.startswith(POINT_CLOUD_PREFIX) and value.ndim == 2:
                value = value.unsqueeze(0)
            observation[key] = value
        return observation

    @staticmethod
    def _checked(key: str, value: Any, shape: tuple[int, ...]) -> torch.Tensor:
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"trajfm: observation '{key}' must be a tensor or numpy array, got {type(value).__name__}")
        if not value.is_floating_point():
            raise TypeError(f"trajfm: observation '{key}' must hold floats, got {value.dtype}")
        if value.ndim < len(shape) or tuple(value.shape[value.ndim - len(shape) :]) != shape:
            raise ValueError(f"trajfm: observation '{key}' must end in shape {shape}, got {tuple(value.shape)}")
        if value.numel() == 0:
            raise ValueError(f"trajfm: observation '{key}' is empty (shape {tuple(value.shape)})")
        if value.dtype != torch.float32:
            value = value.float()
        if not torch.isfinite(value).all():
            raise ValueError(f"trajfm: observation '{key}' contains NaN or inf values")
        return value

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def trajfm_normalization_stats(
    dataset_stats: dict[str, dict[str, Any]] | None, config: TrajFMConfig
) -> dict[str, dict[str, np.ndarray]] | None:
    """The statistics the normaliser uses: per-channel for clouds, no zero ranges."""
    if dataset_stats is None:
        return None
    stats: dict[str, dict[str, np.ndarray]] = {}
    for key, feature_stats in dataset_stats.items():
        stats[key] = {name: _to_numpy(value) for name, value in feature_stats.items()}
    for key, ft in config.point_cloud_features.items():
        if key in stats:
            stats[key] = _reduce_over_points(stats[key], channels=int(ft.shape[-1]), key=key)
    normalized = [*config.point_cloud_features, "observation.state", "action"]
    for key in normalized:
        if key in stats and "min" in stats[key] and "max" in stats[key]:
            stats[key] = _guard_zero_range(stats[key], key)
    return stats


def _to_numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _reduce_over_points(feature_stats: dict[str, np.ndarray], channels: int, key: str) -> dict[str, np.ndarray]:
    reduced: dict[str, np.ndarray] = {}
    for name, value in feature_stats.items():
        if name == "count" or value.ndim < 1 or value.shape[-1] != channels:
            reduced[name] = value
            continue
        flat = value.reshape(-1, channels)
        if name == "min":
            reduced[name] = flat.min(axis=0)
        elif name == "max":
            reduced[name] = flat.max(axis=0)
        elif name == "mean":
            reduced[name] = flat.mean(axis=0)
        elif name == "std":
            means = feature_stats["mean"].reshape(-1, channels)
            reduced[name] = np.sqrt((flat**2 + (means - means.mean(axis=0)) ** 2).mean(axis=0))
        # Per-index quantiles have no per-channel meaning; min-max normalisation does not use them.
    return reduced


def _guard_zero_range(feature_stats: dict[str, np.ndarray], key: str) -> dict[str, np.ndarray]:
    low = feature_stats["min"].astype(np.float64)
    high = feature_stats["max"].astype(np.float64)
    flat = (high - low) < MIN_RANGE
    if not np.any(flat):
        return feature_stats
    centre = (low + high) / 2
    logger.info("trajfm: '%s' has %d constant dimension(s); using range [v-1, v+1] there", key, int(flat.sum()))
    out = dict(feature_stats)
    out["min"] = np.where(flat, centre - 1.0, low).astype(np.float32)
    out["max"] = np.where(flat, centre + 1.0, high).astype(np.float32)
    return out


def make_trajfm_pre_post_processors(
    config: TrajFMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the trajfm pipelines (saved with checkpoints as ``policy_{pre,post}processor``)."""
    stats = trajfm_normalization_stats(dataset_stats, config)
    input_steps = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
        *([RGBDToPointCloudStep(cameras=config.point_cloud_recipes)] if config.point_cloud_recipes else []),
        AddPointCloudBatchDimStep(
            features={key: list(ft.shape) for key, ft in config.input_features.items() if ft.type is not FeatureType.VISUAL}
        ),
        DeviceProcessorStep(device=config.device),
        NormalizerProcessorStep(
            features={**config.input_features, **config.output_features},
            norm_map=config.normalization_mapping,
            stats=stats,
        ),
    ]
    output_steps = [
        UnnormalizerProcessorStep(
            features=config.output_features, norm_map=config.normalization_mapping, stats=stats
        ),
        DeviceProcessorStep(device="cpu"),
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
