"""PFNN and VINN: three phase-functioned layers, any of them variational (eq. 1-4).

A variational layer computes twice its width and splits it into mu and sigma; its output
is mu + eps * sigma (eq. 1-3). One eps of the hidden size is drawn per pass by the
caller and shared by all variational layers (cut to a layer's width), so a controller can
hold one eps for a whole step. A variational output layer is 2m x h here (the paper's
parameter list writes m x h, which leaves no room for sigma). The noise baselines are a
PFNN that adds s * eps at the same places instead.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .config import NetworkConfig
from .phase_function import catmull_rom_weights

Tensor = torch.Tensor


class PhaseLinear(nn.Module):
    """y = Theta(p; W) x + Theta(p; b), the 4 control points as one batched product:
    the blend weights expand x to (B, 4 n) and one GEMM does all four at once."""

    def __init__(self, n_in: int, n_out: int, points: int = 4):
        super().__init__()
        bound = (6.0 / (n_in + n_out)) ** 0.5  # PFNN's uniform init
        self.weight = nn.Parameter(torch.empty(points, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(points, n_out))

    def forward(self, x: Tensor, blend: Tensor) -> Tensor:
        xa = (blend[:, :, None] * x[:, None, :]).reshape(x.shape[0], -1)
        w = self.weight.reshape(-1, self.weight.shape[-1])
        return xa @ w.to(xa.dtype) + blend @ self.bias.to(blend.dtype)

    def at_phase(self, blend: Tensor) -> tuple[Tensor, Tensor]:
        """Weights and biases at given blends (P, 4): PFNN's precomputed run-time tables."""
        return torch.einsum("pk,kio->pio", blend, self.weight), blend @ self.bias


class PhaseFunctionedNetwork(nn.Module):
    """Phi(x; A) of eq. 4, with the phase function of eq. 9 on every layer."""

    def __init__(self, n_in: int, n_out: int, cfg: NetworkConfig):
        super().__init__()
        self.cfg, self.n_in, self.n_out = cfg, n_in, n_out
        h, k = cfg.hidden, cfg.control_points
        self.var = tuple(i in cfg.variational and cfg.kind == "vinn" for i in (1, 2, 3))
        self.noisy = tuple(i in cfg.variational and cfg.kind == "noise" for i in (1, 2, 3))
        widths = (h, h, n_out)
        self.layers = nn.ModuleList(
            PhaseLinear(a, w * (2 if v else 1), k)
            for a, w, v in zip((n_in, h, h), widths, self.var))
        self.drop = nn.Dropout(1.0 - cfg.dropout_keep)

    @property
    def eps_dim(self) -> int:
        """The hidden size, or the output size if that is larger and the output samples."""
        return max(self.cfg.hidden, self.n_out if (self.var[2] or self.noisy[2]) else 0)

    @property
    def stochastic(self) -> bool:
        return any(self.var) or any(self.noisy)

    def forward(self, x: Tensor, phase: Tensor, eps: Tensor | None = None,
                return_stats: bool = False, table: "PhaseTable | None" = None):
        """x (B, n) normalised, phase (B,) radians, eps (B, eps_dim) or None for the mean.

        With a `table`, the phase function is read from precomputed weights (run time)."""
        if table is None:
            blend = catmull_rom_weights(phase, self.cfg.control_points).to(x.dtype)
            apply = lambda i, a: self.layers[i](self.drop(a), blend)
        else:
            x, apply, unsort, order = table.prepare(x, phase)
            if eps is not None and order is not None:
                eps = eps[order]
        stats = []
        for i in range(3):
            a = apply(i, x)
            if i < 2:
                a = F.elu(a)  # eq. 3: ELU before the split
            if self.var[i]:
                mu, sigma = a.chunk(2, dim=-1)
                if self.cfg.sigma_floor:
                    sigma = sigma.abs().clamp_min(self.cfg.sigma_floor)
                stats.append((mu, sigma))
                a = mu if eps is None else torch.addcmul(mu, eps[:, : mu.shape[-1]].to(a.dtype), sigma)  # eq. 1
            elif self.noisy[i] and eps is not None:
                a = a + self.cfg.noise_std * eps[:, : a.shape[-1]].to(a.dtype)
            x = a
        if table is not None:
            x = unsort(x)
        return (x, stats) if return_stats else x

    def sample_eps(self, batch: int, generator: torch.Generator | None = None) -> Tensor | None:
        if not self.stochastic:
            return None
        return torch.randn(batch, self.eps_dim, generator=generator)


class PhaseTable:
    """The phase function laid out for run time, in the run-time dtype.

    `exact` keeps eq. 9's four control points and blends per row (one matrix product of
    four times the work); `nearest` evaluates the function at `bins` phases ahead of time
    and reads one table per row (PFNN's 50 bins); `linear` blends the two neighbouring
    tables (PFNN's 10 bins). For the tables, rows are sorted by bin once per pass, so that
    every bin is one contiguous matrix product per layer."""

    def __init__(self, net: PhaseFunctionedNetwork, bins: int = 50, mode: str = "nearest",
                 dtype: torch.dtype = torch.float32):
        if mode not in ("exact", "nearest", "linear"):
            raise ValueError(f"unknown phase table mode {mode!r}")
        self.bins, self.mode, self.dtype, self.points = bins, mode, dtype, net.cfg.control_points
        with torch.no_grad():
            if mode == "exact":
                self.tables = [(l.weight.reshape(-1, l.weight.shape[-1]).to(dtype).contiguous(),
                                l.bias.to(dtype).contiguous()) for l in net.layers]
            else:
                phases = torch.arange(bins, dtype=torch.float64) * (2 * math.pi / bins)
                blend = catmull_rom_weights(phases, self.points).float()
                # one contiguous matrix per bin: a view into a 3-D table multiplies slower
                self.tables = [([t.to(dtype).contiguous() for t in w], [t.to(dtype) for t in b])
                               for w, b in (layer.at_phase(blend) for layer in net.layers)]

    def prepare(self, x: Tensor, phase: Tensor):
        """Rows in the order the tables want, a per-layer product, and the way back."""
        if self.mode == "exact":
            blend = catmull_rom_weights(phase, self.points).to(self.dtype)

            def apply_exact(i: int, a: Tensor) -> Tensor:
                w, b = self.tables[i]
                return (blend[:, :, None] * a[:, None, :]).reshape(a.shape[0], -1) @ w + blend @ b

            return x.to(self.dtype), apply_exact, lambda y: y, None
        s = phase.double() * (self.bins / (2 * math.pi))
        rounded = torch.round(s) if self.mode == "nearest" else torch.floor(s)
        b0 = torch.remainder(rounded.long(), self.bins)
        order = torch.argsort(b0, stable=True)
        bins, counts = torch.unique_consecutive(b0[order], return_counts=True)
        ends = torch.cumsum(counts, 0).tolist()
        spans = list(zip(bins.tolist(), [0] + ends[:-1], ends))
        frac = (s - torch.floor(s))[order].to(self.dtype)[:, None]

        def apply(i: int, a: Tensor) -> Tensor:
            w, b = self.tables[i]
            parts = []
            for k, lo, hi in spans:
                y = a[lo:hi] @ w[k] + b[k]
                if self.mode == "linear":
                    k1 = (k + 1) % self.bins
                    y = y + frac[lo:hi] * (a[lo:hi] @ w[k1] + b[k1] - y)
                parts.append(y)
            return parts[0] if len(parts) == 1 else torch.cat(parts)

        def unsort(y: Tensor) -> Tensor:
            res = torch.empty_like(y)
            res[order] = y
            return res

        return x[order].to(self.dtype), apply, unsort, order
