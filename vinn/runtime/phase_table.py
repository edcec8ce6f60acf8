"""The network's pass at run time (eq. 4 with eq. 9 laid out for speed), held to the
training pass of vinn/nets/network.py by tests/test_network.py.

PhaseTable stacks each layer's phase points into one matrix per table; Product is the
one place that calls PyTorch's private oneDNN ops (packed bf16 weights), with a plain
product where they are missing.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..nets.network import PhaseFunctionedNetwork
from ..nets.phase_function import catmull_rom_weights
from . import activation, rows

Tensor = torch.Tensor


def _can_pack() -> bool:
    mk = torch.ops.mkldnn
    return (torch.backends.mkldnn.is_available() and hasattr(mk, "_reorder_linear_weight")
            and hasattr(mk, "_linear_pointwise") and mk._is_mkldnn_bf16_supported())


def run_dtype(name: str) -> str:
    """The dtype a run-time pass uses for a setting: "auto" is bf16 where oneDNN runs it
    natively (AVX-512 or AMX: fast, and a row's bits independent of its batch), else fp32."""
    if name == "auto":
        return "bf16" if _can_pack() else "fp32"
    return name


class Product:
    """x @ w at run time (the biases are rows of w: PhaseTable's [c (x) x | c]). In bf16,
    oneDNN's copy of the weights is packed once, for a batch of one: that saves the reorder
    a plain product does on every call, and it fixes the kernel's blocking, so that on one
    thread a row's bits do not depend on how many rows share the call (a plain bf16
    product's do, for some batch sizes: tests/test_network.py). Both cores come from
    cutting the pass's rows (PhaseTable.forward, vinn/runtime/rows.py), not from oneDNN's threads."""

    def __init__(self, w: Tensor, dtype: torch.dtype):
        self.packed = dtype == torch.bfloat16 and _can_pack()
        if self.packed:
            self.w = torch.ops.mkldnn._reorder_linear_weight(w.t().contiguous().to(dtype), 1)
        else:
            self.w = w.to(dtype).contiguous()

    def __call__(self, x: Tensor) -> Tensor:
        x = x.contiguous()
        if self.packed:
            if len(x) == 1:  # oneDNN takes another kernel for one row (on AVX-512 without AMX its
                # sums differ in the last bit for some shapes): one avatar goes as two rows, as in a crowd
                return torch.ops.mkldnn._linear_pointwise(x.expand(2, -1).contiguous(), self.w, None, "none",
                                                          [], "")[:1]
            return torch.ops.mkldnn._linear_pointwise(x, self.w, None, "none", [], "")
        return x @ self.w


def stacked(w: Tensor, b: Tensor) -> Tensor:
    """[W_1; ..; W_k; b_1; ..; b_k] (k n + k, m): the weight that [c (x) x | c] multiplies."""
    return torch.cat([w.reshape(-1, w.shape[-1]), b])


class PhaseTable:
    """The network's pass at run time, with the phase function laid out for speed.

    Every mode is tables of k stacked phase points, and a row's product is
    [c (x) x | c] @ [W_1; ..; W_k; b_1; ..; b_k] for its blend c (activation.blended):
    `exact` is one table of eq. 9's four control points, c the Catmull-Rom weights (four
    times the work of one layer); `nearest` evaluates the function at `bins` phases ahead
    of time and reads one (k 1, c 1: PFNN's 50 bins); `linear` blends the two neighbouring
    ones (k 2, c the fraction: PFNN's 10 bins). For the tables, rows are sorted by bin once
    per pass, so that every bin is one contiguous matrix product per layer. From
    ControllerConfig.parallel_rows rows up, the two halves of the rows each run the whole
    pass at once, on one PyTorch thread each (vinn/runtime/rows.py)."""

    def __init__(self, net: PhaseFunctionedNetwork, bins: int = 50, mode: str = "nearest",
                 dtype: torch.dtype = torch.float32):
        if mode not in ("exact", "nearest", "linear"):
            raise ValueError(f"unknown phase table mode {mode!r}")
        self.net, self.bins, self.mode, self.dtype = net, bins, mode, dtype
        cfg = net.cfg
        self.widths = (cfg.hidden, cfg.hidden, net.n_out)
        self.kinds = tuple(activation.VARIATIONAL if v else activation.NOISE if z else activation.PLAIN
                           for v, z in zip(net.var, net.noisy))
        stack = lambda w, b: Product(stacked(w, b), dtype)
        with torch.no_grad():
            if mode == "exact":
                self.tables = [[stack(layer.weight, layer.bias)] for layer in net.layers]
            else:
                phases = torch.arange(bins, dtype=torch.float64) * (2 * math.pi / bins)
                blend = catmull_rom_weights(phases, cfg.control_points).float()
                nxt = 1 if mode == "linear" else 0  # the neighbouring table, or none
                self.tables = []
                for layer in net.layers:
                    w, b = layer.at_phase(blend)
                    pick = lambda k: torch.arange(k, k + nxt + 1) % bins
                    self.tables.append([stack(w[pick(k)], b[pick(k)]) for k in range(bins)])

    @property
    def sorts_rows(self) -> bool:
        """Whether a pass sorts its rows by bin (the tables; `exact` has one table)."""
        return self.mode != "exact"

    @torch.no_grad()
    def forward(self, x: Tensor, phase: Tensor, eps: Tensor | None = None,
                inputs: list[Tensor] | None = None, scale: tuple | None = None) -> Tensor:
        """x (B, n) normalised, phase (B,) radians, eps (B, eps_dim) or None: y (B, m), float32,
        normalised, or y * std + mean where scale = (std, mean) is given (within each half).
        `inputs`, where given, collects each product's input (for vinn/tools/bench_model.py; call it
        outside rows.cores, or each half appends its own)."""
        blend, order, spans = self._blend(phase)
        if order is not None:
            x, eps = x[order], (None if eps is None else eps[order])
        e = None if eps is None else np.ascontiguousarray(eps.numpy(), np.float32)
        x = x.float().contiguous()
        y = rows.split(lambda lo, hi: self._rows(x[lo:hi], blend[lo:hi], None if e is None else e[lo:hi],
                                                  _within(spans, lo, hi), inputs, scale), len(x))
        if order is None:
            return y
        out = torch.empty_like(y)
        out[order] = y
        return out

    def _rows(self, x: Tensor, blend: np.ndarray, e: np.ndarray | None, spans, inputs, scale) -> Tensor:
        """The pass for some rows, on the calling thread: blend, product, ELU and sample per layer."""
        c = self.net.cfg
        a = activation.blended(x, blend, self.dtype, x.shape[1])
        for i, (width, kind) in enumerate(zip(self.widths, self.kinds)):
            if inputs is not None:
                inputs.append(a)
            a = self._product(i, a, spans)
            if i < 2:
                a = activation.blended(a, blend, self.dtype, width, True, kind, e, c.noise_std, c.sigma_floor)
        return torch.from_numpy(scaled(activation.output(a, width, kind, e, c.noise_std, c.sigma_floor), scale))

    def _blend(self, phase: Tensor) -> tuple[np.ndarray, Tensor | None, list[tuple[int, int, int]]]:
        """Each row's blend c (B, k), the row order (bins sorted, stable; None when one table
        serves all) and the (table, first, end) spans of the sorted rows."""
        if self.mode == "exact":
            blend = catmull_rom_weights(phase.numpy(), self.net.cfg.control_points).astype(np.float32)
            return blend, None, [(0, 0, len(phase))]
        s = phase.numpy().astype(np.float64) * (self.bins / (2 * math.pi))
        b = (np.round(s) if self.mode == "nearest" else np.floor(s)).astype(np.int64) % self.bins
        f = (s - np.floor(s)).astype(np.float32)
        if (b == b[0]).all():  # one avatar, or a crowd in step
            order, spans = None, [(int(b[0]), 0, len(b))]
        else:
            order = np.argsort(b, kind="stable")
            b, f = b[order], f[order]
            cut = (np.flatnonzero(b[1:] != b[:-1]) + 1).tolist()
            spans = list(zip(b[[0] + cut].tolist(), [0] + cut, cut + [len(b)]))
            order = torch.from_numpy(order)
        blend = np.stack([1 - f, f], 1) if self.mode == "linear" else np.ones((len(b), 1), np.float32)
        return blend, order, spans

    def _product(self, i: int, a: Tensor, spans) -> Tensor:
        t = self.tables[i]
        if len(spans) == 1:
            return t[spans[0][0]](a)
        return torch.cat([t[k](a[lo:hi]) for k, lo, hi in spans])


def scaled(y: np.ndarray, scale: tuple | None) -> np.ndarray:
    """y * std + mean in place (a half's rows, on its own thread), or y as it is."""
    if scale is not None:
        y *= scale[0]
        y += scale[1]
    return y


def _within(spans: list[tuple[int, int, int]], lo: int, hi: int) -> list[tuple[int, int, int]]:
    """The (table, first, end) spans of rows lo..hi, counted from lo."""
    return [(k, max(s, lo) - lo, min(e, hi) - lo) for k, s, e in spans if s < hi and e > lo]
