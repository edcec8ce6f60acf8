"""The cyclic cubic Catmull-Rom phase function (paper eq. 9)."""
from __future__ import annotations

import math

import torch

Tensor = torch.Tensor


def catmull_rom_weights(phase: Tensor, points: int = 4) -> Tensor:
    """Blend weights (..., points) such that Theta(p) = sum_k weights_k * alpha_k.

    Eq. 9: w = (4p / 2pi) mod 1, k_n = (floor(4p / 2pi) + n - 1) mod 4, and
    Theta = a_k1 + w (a_k2 - a_k0) / 2 + w^2 (a_k0 - 5/2 a_k1 + 2 a_k2 - a_k3 / 2)
            + w^3 (3/2 a_k1 - 3/2 a_k2 + a_k3 / 2 - a_k0 / 2).
    """
    s = phase * points / (2 * math.pi)
    base = torch.floor(s)
    w = (s - base)[..., None]
    w2, w3 = w * w, w * w * w
    coef = torch.cat([
        -0.5 * w + w2 - 0.5 * w3,          # a_k0
        1.0 - 2.5 * w2 + 1.5 * w3,         # a_k1
        0.5 * w + 2.0 * w2 - 1.5 * w3,     # a_k2
        -0.5 * w2 + 0.5 * w3,              # a_k3
    ], dim=-1)
    k = torch.remainder(base.long()[..., None] + torch.arange(-1, 3, device=phase.device), points)
    return torch.zeros(phase.shape + (points,), dtype=coef.dtype, device=phase.device).scatter_add_(-1, k, coef)
