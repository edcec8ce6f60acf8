"""The distilled network's pass at run time (model/nets/distilled.py), held to its training
pass by tests/test_distilled.py.

The same pieces as PhaseTable's one-table `exact` layout: each layer's [W; b] is one
Product and the compiled activation appends the bias's column of ones after the ELU
(a blend of one point, 1), so a crowd is three dense products whatever its phases, cut
over both cores once per pass (model/runtime/rows.py).
"""
from __future__ import annotations

import numpy as np
import torch

from . import activation
from . import rows
from .phase_table import Product, stacked
from ..nets.distilled import DistilledNetwork, harmonics

Tensor = torch.Tensor


class DistilledPass:
    """forward(x, phase, eps) -> y (B, m) float32, as PhaseTable.forward."""

    def __init__(self, net: DistilledNetwork, dtype: torch.dtype = torch.float32):
        self.net, self.dtype = net, dtype
        with torch.no_grad():
            self.eps_map = Product(net.eps_map.weight.t(), dtype)  # packed bf16: a row's bits its own
            self.tables = [Product(stacked(l.weight.t()[None], l.bias[None]), dtype) for l in net.layers]
        self.widths = [l.out_features for l in net.layers]

    @torch.no_grad()
    def forward(self, x: Tensor, phase: Tensor, eps: Tensor | None = None, inputs: list | None = None) -> Tensor:
        cfg = self.net.cfg
        n = len(x)
        a = torch.empty(n, self.net.n_in + 2 * cfg.harmonics + cfg.eps_rank + 1, dtype=torch.float32)
        a[:, :self.net.n_in] = x
        a[:, self.net.n_in:self.net.n_in + 2 * cfg.harmonics] = harmonics(phase, cfg.harmonics)
        a[:, -1] = 1.0
        e = a[:, self.net.n_in + 2 * cfg.harmonics:-1]
        if eps is None:
            e.zero_()
        else:
            e.copy_(self.eps_map(eps.to(self.dtype)).float())
        return rows.split(lambda lo, hi: self._rows(a[lo:hi].to(self.dtype), inputs), n)

    def _rows(self, a: Tensor, inputs: list | None) -> Tensor:
        one = np.ones((len(a), 1), np.float32)
        for i, width in enumerate(self.widths):
            if inputs is not None:
                inputs.append(a)
            a = self.tables[i](a)
            if i < 2:
                a = activation.blended(a, one, self.dtype, width, True)
        return torch.from_numpy(activation.output(a, width))
