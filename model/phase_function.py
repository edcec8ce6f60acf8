"""The cyclic cubic Catmull-Rom phase function (paper eq. 9)."""
from __future__ import annotations

import math

import numpy as np
import torch

Tensor = torch.Tensor

# Eq. 9 as a basis: the coefficients of a_k0..a_k3 for 1, w, w^2 and w^3 (one row each):
# Theta = a_k1 + w (a_k2 - a_k0) / 2 + w^2 (a_k0 - 5/2 a_k1 + 2 a_k2 - a_k3 / 2)
#         + w^3 (3/2 a_k1 - 3/2 a_k2 + a_k3 / 2 - a_k0 / 2)
BASIS = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-0.5, 0.0, 0.5, 0.0],
                  [1.0, -2.5, 2.0, -0.5],
                  [-0.5, 1.5, -1.5, 0.5]])


def catmull_rom_weights(phase: np.ndarray | Tensor, points: int = 4) -> np.ndarray | Tensor:
    """Blend weights (..., points) such that Theta(p) = sum_k weights_k * alpha_k.

    Eq. 9: w = (4p / 2pi) mod 1 and k_n = (floor(4p / 2pi) + n - 1) mod 4: control point j
    takes the coefficient of n = (j - floor + 1) mod points (none beyond the four).
    In numpy (float64), which is several times faster than torch for the one-avatar passes
    of the run time; a tensor (no gradient flows to the phase) comes back as a tensor of
    its dtype and device."""
    if isinstance(phase, Tensor):
        w = catmull_rom_weights(phase.detach().cpu().numpy(), points)
        return torch.from_numpy(w).to(phase.device, phase.dtype)
    s = np.asarray(phase, np.float64) * (points / (2 * math.pi))
    base = np.floor(s)
    coef = ((s - base)[..., None] ** np.arange(4)) @ BASIS
    if points > 4:
        coef = np.pad(coef, [(0, 0)] * (coef.ndim - 1) + [(0, points - 4)])
    n = np.remainder(np.arange(points) - base.astype(np.int64)[..., None] + 1, points)
    return np.take_along_axis(coef, n, -1)
