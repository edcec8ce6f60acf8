"""The controller's per-avatar state as columns: each array defined once, by its shape per
avatar, its type and a new avatar's value, so that adding, removing, gathering and copying
avatars treat every array alike."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Column:
    """One per-avatar array: (avatars,) + shape of dtype."""

    shape: tuple[int, ...]
    dtype: type
    new: object = 0  # a new avatar's value, broadcast to shape
    carried: bool = True  # whether an avatar started from another's snapshot takes it (else `new`)


def blank(columns: dict[str, Column], n: int) -> dict[str, np.ndarray]:
    """The state of n new avatars."""
    out = {}
    for name, c in columns.items():
        a = np.empty((n,) + c.shape, c.dtype)
        a[...] = c.new
        out[name] = a
    return out
