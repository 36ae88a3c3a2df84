"""Exponential-moving-average copies that build the stop-gradient targets (paper 3.4, 3.5, A.2.3, A.9).

``EMA(module, rate)`` holds a frozen deep copy; ``update(online)`` applies
``shadow <- rate * shadow + (1 - rate) * online`` to every parameter (buffers are copied) and nothing
else ever changes it: it has no trainable parameters, is always in eval mode (no dropout in targets)
and its forward runs without gradients. GeoMamba-WM keeps two: the fusion EMA (rate 0.999) that fuses
the observation with the *uncorrected* geometry into z_target, and the EMA of the SSM corrector
(rate 0.999) whose hidden states are the auxiliary targets (and, in the A.9 ablation, correct the
target geometry).
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA(nn.Module):
    def __init__(self, module: nn.Module, rate: float) -> None:
        super().__init__()
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"EMA rate {rate} outside [0, 1]")
        self.rate = float(rate)
        self.shadow = copy.deepcopy(module)
        self.shadow.requires_grad_(False)
        self.shadow.eval()

    def train(self, mode: bool = True) -> EMA:
        return super().train(False)  # targets never use dropout

    @torch.no_grad()
    def update(self, online: nn.Module) -> None:
        for s, p in zip(self.shadow.parameters(), online.parameters(), strict=True):
            s.lerp_(p.detach().to(s.dtype), 1.0 - self.rate)
        for s, b in zip(self.shadow.buffers(), online.buffers(), strict=True):
            s.copy_(b)

    @torch.no_grad()
    def copy_from(self, online: nn.Module) -> None:
        """Reset the shadow to the online weights (e.g. at the start of a from-scratch run)."""
        for s, p in zip(self.shadow.parameters(), online.parameters(), strict=True):
            s.copy_(p)

    def forward(self, *args, **kwargs):
        with torch.no_grad():
            return self.shadow(*args, **kwargs)
