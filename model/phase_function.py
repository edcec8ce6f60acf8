"""The cyclic cubic Catmull-Rom phase function (paper eq. 9)."""
from __future__ import annotations

import math

import torch

Tensor = torch.Tensor

# Eq. 9 as a basis: the coefficients of a_k0..a_k3 for 1, w, w^2 and w^3 (one row each):
# Theta = a_k1 + w (a_k2 - a_k0) / 2 + w^2 (a_k0 - 5/2 a_k1 + 2 a_k2 - a_k3 / 2)
#         + w^3 (3/2 a_k1 - 3/2 a_k2 + a_k3 / 2 - a_k0 / 2)
BASIS = torch.tensor([[0.0, 1.0, 0.0, 0.0],
                      [-0.5, 0.0, 0.5, 0.0],
                      [1.0, -2.5, 2.0, -0.5],
                      [-0.5, 1.5, -1.5, 0.5]], dtype=torch.float64)


def catmull_rom_weights(phase: Tensor, points: int = 4) -> Tensor:
    """Blend weights (..., points) such that Theta(p) = sum_k weights_k * alpha_k.

    Eq. 9: w = (4p / 2pi) mod 1 and k_n = (floor(4p / 2pi) + n - 1) mod 4: control point j
    takes the coefficient of n = (j - floor + 1) mod points (none beyond the four)."""
    s = phase * (points / (2 * math.pi))
    base = torch.floor(s)
    coef = ((s - base)[..., None] ** torch.arange(4, device=phase.device)) @ BASIS.to(s.dtype)
    if points > 4:
        coef = torch.nn.functional.pad(coef, (0, points - 4))
    n = torch.remainder(torch.arange(points, device=phase.device) - base.long()[..., None] + 1, points)
    return coef.gather(-1, n)
