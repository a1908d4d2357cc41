"""Observation encoder shapes/invariances and the EMA warm-up."""

from __future__ import annotations

import pytest
import torch

from lerobot_trajfm.core.ema import WarmupEMA, ema_decay
from lerobot_trajfm.core.encoders import DualViewObservationEncoder, PointNetEncoder


def test_pointnet_is_permutation_invariant():
    torch.manual_seed(0)
    enc = PointNetEncoder(6)
    pts = torch.randn(2, 100, 6)
    perm = torch.randperm(100)
    assert torch.allclose(enc(pts), enc(pts[:, perm]), atol=1e-6)
    assert enc(pts).shape == (2, 64)
    with pytest.raises(ValueError, match="6 channels"):
        enc(torch.randn(2, 100, 3))


def test_dual_view_condition_is_384_for_the_paper_setup():
    enc = DualViewObservationEncoder({"agent": 6, "eye": 6}, state_dim=21)
    c = enc({"agent": torch.randn(4, 2, 128, 6), "eye": torch.randn(4, 2, 128, 6)}, torch.randn(4, 2, 21))
    assert enc.feature_dim == 192 and c.shape == (4, 384)
    # separate weights per view
    a, e = enc.encoder_for("agent"), enc.encoder_for("eye")
    assert a is not e and not torch.equal(a.point_mlp[0].weight, e.point_mlp[0].weight)


def test_shared_point_encoder_ablation():
    enc = DualViewObservationEncoder({"agent": 3, "eye": 3}, state_dim=5, share_point_encoders=True)
    assert enc.encoder_for("agent") is enc.encoder_for("eye")
    n_shared = sum(p.numel() for p in enc.parameters())
    n_dual = sum(p.numel() for p in DualViewObservationEncoder({"agent": 3, "eye": 3}, state_dim=5).parameters())
    assert n_shared < n_dual
    with pytest.raises(ValueError, match="same channels"):
        DualViewObservationEncoder({"agent": 3, "eye": 6}, state_dim=5, share_point_encoders=True)


def test_merged_cloud_ablation_is_one_pointnet_over_the_union_of_the_views():
    """The paper's "single encoder from a merged cloud": exchanging points between the views
    (same common frame) leaves the condition unchanged, unlike the dual-view encoder."""
    torch.manual_seed(0)
    enc = DualViewObservationEncoder({"agent": 3, "eye": 3}, state_dim=2, merge_point_clouds=True)
    assert enc.feature_dim == 64 + 64 and list(enc.point_encoders) == ["shared"]
    a, e, s = torch.randn(2, 1, 40, 3), torch.randn(2, 1, 30, 3), torch.randn(2, 1, 2)
    union = torch.cat([a, e], dim=-2)
    swapped = {"agent": union[..., 10:50, :], "eye": torch.cat([union[..., :10, :], union[..., 50:, :]], dim=-2)}
    c = enc({"agent": a, "eye": e}, s)
    assert c.shape == (2, 128) and torch.allclose(c, enc(swapped, s))
    dual = DualViewObservationEncoder({"agent": 3, "eye": 3}, state_dim=2)
    assert not torch.allclose(dual({"agent": a, "eye": e}, s), dual(swapped, s))
    with pytest.raises(ValueError, match="two different ablations"):
        DualViewObservationEncoder({"agent": 3, "eye": 3}, state_dim=2, merge_point_clouds=True, share_point_encoders=True)


def test_each_view_changes_the_condition():
    torch.manual_seed(0)
    enc = DualViewObservationEncoder({"agent": 3, "eye": 3}, state_dim=2)
    clouds = {"agent": torch.randn(1, 1, 50, 3), "eye": torch.randn(1, 1, 50, 3)}
    state = torch.randn(1, 1, 2)
    base = enc(clouds, state)
    moved = enc({**clouds, "eye": clouds["eye"] + 0.5}, state)
    assert not torch.allclose(base[:, 64:128], moved[:, 64:128]) and torch.allclose(base[:, :64], moved[:, :64])


def test_ema_decay_warmup_and_cap():
    kw = dict(max_decay=0.9999, power=0.75, inv_gamma=1.0, min_decay=0.0)
    assert ema_decay(0, **kw) == 0.0
    assert ema_decay(1000, **kw) == pytest.approx(1 - 1001**-0.75)
    assert 0.99 < ema_decay(1000, **kw) < 0.995
    assert ema_decay(10**7, **kw) == 0.9999


def test_ema_tracks_the_formula():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    ema = WarmupEMA(model, max_decay=0.9, power=1.0, inv_gamma=1.0, min_decay=0.0)
    expected = model.weight.detach().clone()
    ema.update_parameters(model)  # first update copies
    assert torch.equal(ema.module.weight, expected)
    for _ in range(5):
        with torch.no_grad():
            model.weight.add_(1.0)
        d = ema_decay(int(ema.n_averaged), max_decay=0.9, power=1.0, inv_gamma=1.0, min_decay=0.0)
        expected = d * expected + (1 - d) * model.weight.detach()
        ema.update_parameters(model)
    assert torch.allclose(ema.module.weight, expected, atol=1e-6)
    assert not any(p.requires_grad for p in ema.module.parameters())
