"""Per-avatar random numbers that batch: a counter-based generator.

Each avatar's stream is a pure function of (seed, draw index), so drawing eps for a
thousand avatars is one vectorised call, and an avatar's motion never depends on which
other avatars share its batch. SplitMix64 mixes the counter; Box-Muller makes normals.
"""
from __future__ import annotations

import numpy as np

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def normals(seeds: np.ndarray, draws: np.ndarray, dim: int) -> np.ndarray:
    """N(0, 1) samples (len(seeds), dim), float32: row i is draw `draws[i]` of stream `seeds[i]`."""
    with np.errstate(over="ignore"):
        key = _mix(seeds.astype(np.uint64) * _GOLDEN + np.uint64(1))
        base = _mix(key ^ (draws.astype(np.uint64) * _M2))
        half = (dim + 1) // 2
        lanes = np.arange(2 * half, dtype=np.uint64) * _GOLDEN
        bits = _mix(base[:, None] + lanes[None])
    u = ((bits >> np.uint64(40)).astype(np.float32) + np.float32(0.5)) * np.float32(1.0 / (1 << 24))
    u1, u2 = u[:, :half], u[:, half:] * np.float32(2 * np.pi)
    r = np.sqrt(np.float32(-2.0) * np.log(u1))
    z = np.concatenate([r * np.cos(u2), r * np.sin(u2)], axis=1)
    return z[:, :dim]
