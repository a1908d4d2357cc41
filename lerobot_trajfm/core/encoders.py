"""Observation encoders (paper section V-E), plain torch.

- :class:`PointNetEncoder`: DP3's lightweight PointNet. Per point Linear C->64->128->256,
  each followed by LayerNorm + ReLU, max-pool over points, then Linear 256->64 + LayerNorm.
- :class:`StateEncoder`: proprioception MLP s -> 64.
- :class:`DualViewObservationEncoder`: one PointNet per camera (identical architecture,
  separate weights), concatenated with the state feature: c = [f_a; f_e; f_s] (192-d for two
  cameras), for each of the n_obs steps. Two ablations: ``share_point_encoders`` (one PointNet
  applied to each view separately, C keeps its size) and ``merge_point_clouds`` (the paper's
  "single encoder from a merged cloud": the views' clouds, already in one common frame, are
  concatenated into one cloud for one PointNet, c = [f_merged; f_s], 128-d).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


class PointNetEncoder(nn.Module):
    """Order-invariant point-cloud encoder: (..., N, C) -> (..., out_dim)."""

    def __init__(
        self,
        in_channels: int,
        out_dim: int = 64,
        hidden_dims: Sequence[int] = (64, 128, 256),
        use_layernorm: bool = True,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_channels
        for hidden in hidden_dims:
            layers.append(nn.Linear(width, hidden))
            if use_layernorm:
                layers.append(nn.LayerNorm(hidden))
            # in place: LayerNorm's backward needs its input, not its output, and the next
            # Linear saves the ReLU output anyway: one activation fewer per layer (same math)
            layers.append(nn.ReLU(inplace=True))
            width = hidden
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(
            nn.Linear(width, out_dim), nn.LayerNorm(out_dim) if use_layernorm else nn.Identity()
        )
        self.in_channels = in_channels
        self.out_dim = out_dim

    def forward(self, points: Tensor) -> Tensor:
        if points.shape[-1] != self.in_channels:
            raise ValueError(
                f"PointNetEncoder expects {self.in_channels} channels per point, got shape {tuple(points.shape)}"
            )
        features = self.point_mlp(points)  # (..., N, hidden)
        return self.projection(features.max(dim=-2).values)


class StateEncoder(nn.Module):
    """Proprioception MLP: Linear(s, 64) -> ReLU -> Linear(64, out_dim), as DP3."""

    def __init__(self, state_dim: int, out_dim: int = 64, hidden_dim: int = 64):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))
        self.out_dim = out_dim

    def forward(self, state: Tensor) -> Tensor:
        return self.mlp(state)


class DualViewObservationEncoder(nn.Module):
    """Encodes per-camera point clouds and proprioception into the conditioning vector C.

    Args:
        cloud_channels: camera name -> channels per point (3 for xyz, 6 for xyz+rgb), in the
            order their features are concatenated.
        state_dim: size of the proprioceptive state.
        share_point_encoders: one PointNet for all views instead of one per view. Each view is
            still encoded separately, so C keeps its size.
        merge_point_clouds: the paper's "w/o dual-view" ablation (section VI-D): concatenate all
            views' points into one cloud (they share the base/world frame) and encode it with one
            PointNet; C then has one point feature instead of one per view.
    """

    def __init__(
        self,
        cloud_channels: dict[str, int],
        state_dim: int,
        *,
        point_feature_dim: int = 64,
        state_feature_dim: int = 64,
        pointnet_hidden_dims: Sequence[int] = (64, 128, 256),
        share_point_encoders: bool = False,
        merge_point_clouds: bool = False,
    ):
        super().__init__()
        if not cloud_channels:
            raise ValueError("DualViewObservationEncoder needs at least one point cloud")
        if share_point_encoders and merge_point_clouds:
            raise ValueError("share_point_encoders and merge_point_clouds are two different ablations; choose one")
        self.cameras = list(cloud_channels)
        self.share_point_encoders = share_point_encoders or merge_point_clouds
        self.merge_point_clouds = merge_point_clouds
        if self.share_point_encoders:
            channels = set(cloud_channels.values())
            if len(channels) != 1:
                raise ValueError(
                    "share_point_encoders / merge_point_clouds need the same channels for every cloud, got "
                    f"{cloud_channels}"
                )
            shared = PointNetEncoder(channels.pop(), point_feature_dim, pointnet_hidden_dims)
            self.point_encoders = nn.ModuleDict({"shared": shared})
        else:
            self.point_encoders = nn.ModuleDict(
                {
                    _module_key(camera): PointNetEncoder(c, point_feature_dim, pointnet_hidden_dims)
                    for camera, c in cloud_channels.items()
                }
            )
        self.state_encoder = StateEncoder(state_dim, state_feature_dim)
        views = 1 if merge_point_clouds else len(self.cameras)
        self.feature_dim = point_feature_dim * views + state_feature_dim

    def encoder_for(self, camera: str) -> PointNetEncoder:
        return self.point_encoders["shared" if self.share_point_encoders else _module_key(camera)]

    def forward(self, clouds: dict[str, Tensor], state: Tensor) -> Tensor:
        """clouds[camera]: (B, T, N, C); state: (B, T, S) -> C: (B, T * feature_dim)."""
        if self.merge_point_clouds:
            merged = torch.cat([clouds[camera] for camera in self.cameras], dim=-2)  # (B, T, sum N, C)
            features = [self.point_encoders["shared"](merged)]
        else:
            features = [self.encoder_for(camera)(clouds[camera]) for camera in self.cameras]
        features.append(self.state_encoder(state))
        per_step = torch.cat(features, dim=-1)  # (B, T, feature_dim)
        return per_step.flatten(start_dim=1)


def _module_key(camera: str) -> str:
    # ModuleDict keys may not contain dots.
    return camera.replace(".", "_")
