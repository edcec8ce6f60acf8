"""PFNN and VINN: three phase-functioned layers, any of them variational (eq. 1-4).

A variational layer computes twice its width and splits it into mu and sigma; its output
is mu + eps * sigma (eq. 1-3). One eps of the hidden size is drawn per pass by the
caller and shared by all variational layers (cut to a layer's width), so a controller can
hold one eps for a whole step. A variational output layer is 2m x h here (the paper's
parameter list writes m x h, which leaves no room for sigma). The noise baselines are a
PFNN that adds s * eps at the same places instead.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ..config import NetworkConfig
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

    def flops_per_frame(self) -> int:
        """Multiply-adds x 2 of one avatar-frame with eq. 9 evaluated exactly (all control
        points in one product, as PhaseTable's `exact` layout runs it)."""
        return sum(2 * layer.weight.shape[0] * layer.weight.shape[1] * layer.weight.shape[2] for layer in self.layers)

    @property
    def stochastic(self) -> bool:
        return any(self.var) or any(self.noisy)

    def forward(self, x: Tensor, phase: Tensor, eps: Tensor | None = None,
                return_stats: bool = False):
        """x (B, n) normalised, phase (B,) radians, eps (B, eps_dim) or None for the mean."""
        blend = catmull_rom_weights(phase, self.cfg.control_points).to(x.dtype)
        stats = []
        for i, layer in enumerate(self.layers):
            x = self.activate(i, layer(self.drop(x), blend), eps, stats)
        return (x, stats) if return_stats else x

    def activate(self, i: int, a: Tensor, eps: Tensor | None, stats: list | None = None) -> Tensor:
        """What follows layer i's product: ELU on the hidden layers (eq. 3, before the
        split), then mu + eps * sigma where the layer is variational (eq. 1). Training's
        form; the run-time pass does the same in vinn/runtime/activation.py."""
        if i < 2:
            a = F.elu(a)
        if self.var[i]:
            h = a.shape[-1] // 2
            mu, sigma = a[:, :h], a[:, h:]
            if self.cfg.sigma_floor:
                sigma = sigma.abs().clamp_min(self.cfg.sigma_floor)
            if stats is not None:
                stats.append((mu, sigma))
            return mu if eps is None else torch.addcmul(mu, eps[:, : mu.shape[-1]].to(a.dtype), sigma)
        if self.noisy[i] and eps is not None:
            return a + self.cfg.noise_std * eps[:, : a.shape[-1]].to(a.dtype)
        return a

    def sample_eps(self, batch: int, generator: torch.Generator | None = None) -> Tensor | None:
        if not self.stochastic:
            return None
        return torch.randn(batch, self.eps_dim, generator=generator)
