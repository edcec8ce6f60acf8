"""Per-avatar random numbers that batch: a counter-based generator.

Each avatar's stream is a pure function of (seed, draw index), so drawing eps for a
thousand avatars is one vectorised call, and an avatar's motion never depends on which
other avatars share its batch. SplitMix64 mixes the counter; Box-Muller makes normals.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, nogil=True, inline="always")
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True)
def _uniforms(seeds, draws, half, out):
    """out (n, 2 half) float32 in (0, 1): lane j of draw draws[i] of stream seeds[i]; the
    second half already times 2 pi. One pass (NumPy's took a temporary per operation); the
    integer steps wrap as NumPy's uint64 do and the float32 steps round as NumPy's, so the
    bits are NumPy's."""
    two_pi = np.float32(2 * math.pi)
    for i in range(out.shape[0]):
        base = _mix(_mix(np.uint64(seeds[i]) * _GOLDEN + np.uint64(1)) ^ (np.uint64(draws[i]) * _M2))
        for j in range(2 * half):
            bits = _mix(base + np.uint64(j) * _GOLDEN)
            u = (np.float32(bits >> np.uint64(40)) + np.float32(0.5)) * np.float32(1.0 / (1 << 24))
            out[i, j] = u * two_pi if j >= half else u


def normals(seeds: np.ndarray, draws: np.ndarray, dim: int) -> np.ndarray:
    """N(0, 1) samples (len(seeds), dim), float32: row i is draw `draws[i]` of stream `seeds[i]`.
    The logarithm and the sines stay NumPy's (a compiled libm's would round otherwise)."""
    half = (dim + 1) // 2
    u = np.empty((len(seeds), 2 * half), np.float32)
    _uniforms(seeds.astype(np.uint64), draws.astype(np.int64), half, u)
    r = np.sqrt(np.float32(-2.0) * np.log(u[:, :half]))
    z = np.concatenate([r * np.cos(u[:, half:]), r * np.sin(u[:, half:])], axis=1)
    return z[:, :dim]
