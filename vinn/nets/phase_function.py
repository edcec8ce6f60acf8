"""The cyclic cubic Catmull-Rom phase function (paper eq. 9)."""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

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
    Compiled, in float64: one call rather than a dozen array operations on a one-avatar
    pass (docs/history/performance.md). A tensor (no gradient
    flows to the phase) comes back as a tensor of its dtype and device."""
    if isinstance(phase, Tensor):
        w = catmull_rom_weights(phase.detach().cpu().numpy(), points)
        return torch.from_numpy(w).to(phase.device, phase.dtype)
    p = np.asarray(phase, np.float64)
    return _weights(p.reshape(-1), points).reshape(p.shape + (points,))


@njit(cache=True)
def _weights(phase: np.ndarray, points: int) -> np.ndarray:
    out = np.zeros((len(phase), points))
    for r in range(len(phase)):
        s = phase[r] * (points / (2 * math.pi))
        base = math.floor(s)
        w = s - base
        powers = (1.0, w, w * w, w * w * w)
        for n in range(4):
            c = 0.0
            for d in range(4):
                c += powers[d] * BASIS[d, n]
            out[r, int((base + n - 1) % points)] = c
    return out


def catmull_rom_weights_graph(phase: Tensor, points: int = 4) -> Tensor:
    """catmull_rom_weights in tensor operations alone, for a traced graph (ONNX export): the
    same eq. 9, each control point's coefficient picked by comparing indices."""
    s = phase * (points / (2 * math.pi))  # float32 phases: a cast here renames the graph's input
    base = torch.floor(s)
    w = (s - base)[:, None]
    coef = torch.cat([torch.ones_like(w), w, w * w, w * w * w], 1) @ torch.from_numpy(BASIS).float()  # (B, 4): n
    index = torch.remainder(base[:, None] + torch.arange(4.0) - 1, points)  # (B, 4): k_n
    hits = (index[:, :, None] == torch.arange(float(points))[None, None, :]).float()  # (B, 4, points)
    return (coef[:, :, None] * hits).sum(1)
