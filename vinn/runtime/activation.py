"""What runs between the network's products at run time, fused into one pass over memory.

After a layer's product come ELU (eq. 3, hidden layers), the sample mu + eps * sigma
(eq. 1; or the noise baselines' a + s * eps) and, for the next layer, the phase blend of
its input: [c (x) v | c] for the blend c of the row's tables (phase_table.PhaseTable). As
torch operations these are five or six passes over memory, the ELU among them slow (its
expm1 is not vectorised; docs/history/performance.md has the figures).
Here each is one compiled loop per row, in float32 whatever the storage, reading and
writing bf16 as its bits (uint16) or float32. Each row's result depends only on its own
inputs, so an avatar's bits never depend on its batch (vinn/runtime/rows.py runs the rows on
both cores). The training pass keeps torch (`PhaseFunctionedNetwork.activate`);
tests/test_network.py holds the two together.
"""
from __future__ import annotations

import numpy as np
import torch
from numba import njit, types
from numba.extending import intrinsic, overload

from .rows import over_rows

PLAIN, VARIATIONAL, NOISE = 0, 1, 2  # what follows a layer's product (its `kind` here)


@intrinsic
def _f32_bits(typingctx, x):
    """The float32's bits as a uint32 (no conversion)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.uint32))
    return types.uint32(types.float32), codegen


@intrinsic
def _bits_f32(typingctx, x):
    """The uint32's bits as a float32."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float32))
    return types.float32(types.uint32), codegen


def load(v):
    """A stored value as float32: bf16 (its uint16 bits) widens exactly."""


@overload(load)
def _load(v):
    if v == types.uint16:
        return lambda v: _bits_f32(np.uint32(v) << np.uint32(16))
    return lambda v: np.float32(v)


def store(out, i, j, f):
    """out[i, j] = f, rounded to nearest even where out holds bf16 bits (as torch rounds)."""


@overload(store)
def _store(out, i, j, f):
    if out.dtype == types.uint16:
        def impl(out, i, j, f):
            b = _f32_bits(f)
            r = (b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
            out[i, j] = np.uint16(0x7FC0) if f != f else np.uint16(r)
        return impl
    def impl(out, i, j, f):
        out[i, j] = f
    return impl


@njit
def elu(v):
    """ELU with exp as (a 6th-order Taylor polynomial of v / 16) ** 16, which compiles to
    vector code (libm's does not). Below -16, exp(v) < 1.2e-7 is dropped; the error is
    under 1e-6 everywhere, against bf16's step of 0.004 near 1."""
    x = min(max(v, np.float32(-16.0)), np.float32(0.0)) * np.float32(0.0625)
    p = np.float32(1.0) + x * (np.float32(1.0) + x * (np.float32(0.5) + x * (np.float32(1 / 6) + x * (
        np.float32(1 / 24) + x * (np.float32(1 / 120) + x * np.float32(1 / 720))))))
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return v if v > 0 else p - np.float32(1.0)


@njit
def sample(a, r, half, eps, hidden, kind, noise_std, sigma_floor, v):
    """v = row r's units after the product a: ELU on hidden layers (before the split), then
    eq. 1's mu + eps * sigma where the layer is variational. An empty eps takes the mean.
    (Each loop has no branch inside, so that it compiles to vector code.)"""
    for j in range(half):
        v[j] = load(a[r, j])
    if hidden:
        for j in range(half):
            v[j] = elu(v[j])
    if kind == VARIATIONAL and eps.shape[0]:
        for j in range(half):
            s = load(a[r, half + j])
            if hidden:
                s = elu(s)
            if sigma_floor > 0:
                s = max(abs(s), np.float32(sigma_floor))
            v[j] += np.float32(eps[r, j]) * s
    elif kind == NOISE and eps.shape[0]:
        for j in range(half):
            v[j] += np.float32(noise_std) * np.float32(eps[r, j])


@njit(nogil=True, fastmath=True, cache=True)
def _blended(lo, hi, a, eps, blend, out, width, hidden, kind, noise_std, sigma_floor):
    """out[r] = [c (x) v | c] for rows lo..hi: the next layer's input (phase_table.PhaseTable)."""
    k = blend.shape[1]
    v = np.empty(width, np.float32)
    for r in range(lo, hi):
        sample(a, r, width, eps, hidden, kind, noise_std, sigma_floor, v)
        for q in range(k):
            c, at = blend[r, q], q * width
            for j in range(width):
                store(out, r, at + j, c * v[j])
        for q in range(k):
            store(out, r, k * width + q, blend[r, q])


@njit(nogil=True, fastmath=True, cache=True)
def _output(lo, hi, a, eps, out, width, kind, noise_std, sigma_floor):
    """out[r] = y (float32) for rows lo..hi."""
    for r in range(lo, hi):
        sample(a, r, width, eps, False, kind, noise_std, sigma_floor, out[r])


def _bits(t: torch.Tensor) -> np.ndarray:
    """A tensor's storage as the kernels read it: bf16 as uint16 bits, float32 as is."""
    return t.view(torch.int16).numpy().view(np.uint16) if t.dtype == torch.bfloat16 else t.numpy()


_NO_EPS = np.zeros((0, 0), np.float32)


def blended(a: torch.Tensor, blend: np.ndarray, dtype: torch.dtype, width: int, hidden: bool = False,
            kind: int = PLAIN, eps: np.ndarray | None = None, noise_std: float = 0.0,
            sigma_floor: float = 0.0) -> torch.Tensor:
    """The next layer's input [c (x) v | c] (n, k width + k) in dtype, v from the product a
    (or the network's input, with hidden False and kind PLAIN) and c the blend (n, k)."""
    n, k = blend.shape
    out = torch.empty(n, k * width + k, dtype=dtype)
    over_rows(_blended, n, _bits(a), _NO_EPS if eps is None else eps, blend, _bits(out), width, hidden,
              kind, noise_std, sigma_floor)
    return out


def output(a: torch.Tensor, width: int, kind: int = PLAIN,
           eps: np.ndarray | None = None, noise_std: float = 0.0, sigma_floor: float = 0.0) -> np.ndarray:
    """The network's output y (n, width) float32 (normalised, as trained) from the last product a."""
    out = np.empty((a.shape[0], width), np.float32)
    over_rows(_output, a.shape[0], _bits(a), _NO_EPS if eps is None else eps, out, width, kind,
              noise_std, sigma_floor)
    return out
