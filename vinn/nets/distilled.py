"""A crowd network distilled from a VINN: its outputs learnt, at a fraction of its cost.

The teacher (eq. 4 with eq. 9 on every layer) reads four control points' weights per
layer; here three plain layers read the phase as harmonics beside x, and optionally eps
(drawn at the teacher's width, so an avatar's seed gives both the same noise) through a
learnt low-rank map. One dense product per layer serves a whole crowd, whatever its
phases (no tables, no sorting). eps_rank 0 reads no eps: a student much smaller than its
teacher learns the teacher's mean over eps either way (docs/crowd.md).
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ..config import NetworkConfig

Tensor = torch.Tensor


def harmonics(phase: Tensor, k: int) -> Tensor:
    """(B, 2 k) float32: cos(j p), sin(j p) for j = 1..k, the phase (radians) as an input
    (tensor operations alone: the ONNX export traces them)."""
    a = phase.reshape(-1, 1).float() * torch.arange(1, k + 1, dtype=torch.float32)
    return torch.cat([torch.cos(a), torch.sin(a)], 1)


class DistilledNetwork(nn.Module):
    """y = L3(elu(L2(elu(L1([x | harmonics(p) | P eps]))))): what the controller calls a
    network (n_in, n_out, eps_dim, forward(x, phase, eps)), without the phase function."""

    def __init__(self, n_in: int, n_out: int, cfg: NetworkConfig):
        super().__init__()
        self.cfg, self.n_in, self.n_out = cfg, n_in, n_out
        h = cfg.hidden
        self.eps_map = nn.Linear(cfg.eps_width, cfg.eps_rank, bias=False) if cfg.eps_rank else None
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in
                                    ((n_in + 2 * cfg.harmonics + cfg.eps_rank, h), (h, h), (h, n_out)))

    @property
    def eps_dim(self) -> int:
        return self.cfg.eps_width if self.stochastic else 0

    @property
    def stochastic(self) -> bool:
        """eps_rank 0: no eps at all (the teacher's mean over eps is what it learns)."""
        return self.cfg.eps_rank > 0

    def flops_per_frame(self) -> int:
        """Multiply-adds x 2 of one avatar-frame: the eps map and the three layers."""
        return 2 * (
            (self.eps_map.weight.numel() if self.stochastic else 0) + sum(layer.weight.numel() for layer in self.layers)
        )

    def inputs(self, x: Tensor, phase: Tensor, eps: Tensor | None) -> Tensor:
        """[x | harmonics | P eps]; eps None is the teacher's mean (eps = 0)."""
        e = (torch.zeros(len(x), self.cfg.eps_rank, dtype=x.dtype) if eps is None or not self.stochastic
             else self.eps_map(eps.to(x.dtype)))
        return torch.cat([x, harmonics(phase, self.cfg.harmonics).to(x.dtype), e], 1)

    def forward(self, x: Tensor, phase: Tensor, eps: Tensor | None = None, return_stats: bool = False):
        a = self.inputs(x, phase, eps)
        for i, layer in enumerate(self.layers):
            a = layer(a)
            if i < 2:
                a = F.elu(a)
        return (a, []) if return_stats else a

    def sample_eps(self, batch: int, generator: torch.Generator | None = None) -> Tensor | None:
        return torch.randn(batch, self.eps_dim, generator=generator) if self.stochastic else None


def build(n_in: int, n_out: int, cfg: NetworkConfig) -> nn.Module:
    """The network a config names: the distilled one, or eq. 4's (PFNN, VINN, noise)."""
    if cfg.kind == "distilled":
        return DistilledNetwork(n_in, n_out, cfg)
    from .network import PhaseFunctionedNetwork
    return PhaseFunctionedNetwork(n_in, n_out, cfg)
