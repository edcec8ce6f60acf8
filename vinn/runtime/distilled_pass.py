"""The distilled network's pass at run time (vinn/nets/distilled.py), held to its training
pass by tests/test_distilled.py.

The same pieces as PhaseTable's one-table `exact` layout: each layer's [W; b] is one
Product and the compiled activation appends the bias's column of ones after the ELU
(a blend of one point, 1), so a crowd is three dense products whatever its phases, cut
over both cores once per pass (vinn/runtime/rows.py).
"""
from __future__ import annotations

import numpy as np
import torch

from ..nets.distilled import DistilledNetwork, harmonics
from . import activation, rows
from .phase_table import Product, scaled, stacked

Tensor = torch.Tensor


class DistilledPass:
    """forward(x, phase, eps) -> y (B, m) float32, as PhaseTable.forward."""

    sorts_rows = False  # one dense product per layer whatever the phases

    def __init__(self, net: DistilledNetwork, dtype: torch.dtype = torch.float32):
        self.net, self.dtype = net, dtype
        with torch.no_grad():
            # packed bf16: a row's bits its own
            self.eps_map = Product(net.eps_map.weight.t(), dtype) if net.stochastic else None
            self.tables = [Product(stacked(layer.weight.t()[None], layer.bias[None]), dtype) for layer in net.layers]
        self.widths = [layer.out_features for layer in net.layers]

    @torch.no_grad()
    def forward(self, x: Tensor, phase: Tensor, eps: Tensor | None = None, inputs: list | None = None,
                scale: tuple | None = None) -> Tensor:
        """As PhaseTable.forward: each half builds its own input and scales its own output."""
        return rows.split(lambda lo, hi: self._rows(x[lo:hi], phase[lo:hi], None if eps is None else eps[lo:hi],
                                                    inputs, scale), len(x))

    def _rows(self, x: Tensor, phase: Tensor, eps: Tensor | None, inputs: list | None, scale) -> Tensor:
        cfg, n_in = self.net.cfg, self.net.n_in
        h = n_in + 2 * cfg.harmonics
        a = torch.empty(len(x), h + cfg.eps_rank + 1, dtype=self.dtype)  # [x | harmonics | P eps | 1]
        a[:, :n_in] = x
        a[:, n_in:h] = harmonics(phase, cfg.harmonics)
        a[:, -1] = 1.0
        if cfg.eps_rank:
            a[:, h:-1] = 0.0 if eps is None else self.eps_map(eps.to(self.dtype))
        one = np.ones((len(a), 1), np.float32)
        for i, width in enumerate(self.widths):
            if inputs is not None:
                inputs.append(a)
            a = self.tables[i](a)
            if i < 2:
                a = activation.blended(a, one, self.dtype, width, True)
        return torch.from_numpy(scaled(activation.output(a, width), scale))
