"""Exponential moving average of network weights (paper section V-F: decay 0.9999).

A decay of 0.9999 averages over ~10k updates, which would leave a run of a few thousand
steps dominated by its random initial weights. As DP3 (and diffusers' ``EMAModel`` with
``use_ema_warmup``) we warm the decay up and cap it at the paper's value:

    decay(n) = clip(1 - (1 + n / inv_gamma) ** -power, min_decay, max_decay)

where n counts EMA updates. With power 0.75 the decay is 0.994 after 1k updates, 0.999
after 10k and reaches the 0.9999 cap after ~216k. The averaging itself is torch's
:class:`torch.optim.swa_utils.AveragedModel`, whose ``n_averaged`` counter is saved with
the weights, so resumed runs continue the warm-up where they stopped.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel


def ema_decay(num_updates: int, *, max_decay: float, power: float, inv_gamma: float, min_decay: float) -> float:
    """The warmed-up EMA decay after ``num_updates`` updates."""
    if num_updates <= 0:
        return 0.0
    value = 1.0 - (1.0 + num_updates / inv_gamma) ** -power
    return float(min(max(value, min_decay), max_decay))


class WarmupEMA(AveragedModel):
    """AveragedModel whose decay follows :func:`ema_decay`; parameters never require grad."""

    def __init__(
        self,
        model: nn.Module,
        *,
        max_decay: float = 0.9999,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
    ):
        super().__init__(model, multi_avg_fn=self._lerp, use_buffers=True)
        self.schedule = {"max_decay": max_decay, "power": power, "inv_gamma": inv_gamma, "min_decay": min_decay}
        self.module.requires_grad_(False)

    @property
    def decay(self) -> float:
        """Decay the next update will use."""
        return ema_decay(int(self.n_averaged.item()), **self.schedule)

    def _lerp(self, averaged: list[Tensor], current: list[Tensor], n_averaged: Tensor) -> None:
        decay = ema_decay(int(n_averaged.item()), **self.schedule)
        # ema <- decay * ema + (1 - decay) * current
        torch._foreach_lerp_(averaged, current, 1.0 - decay)
