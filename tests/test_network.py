import math

import numpy as np
import pytest
import torch

from vinn.config import PLACEMENTS, NetworkConfig
from vinn.nets.network import PhaseFunctionedNetwork, PhaseLinear
from vinn.nets.phase_function import catmull_rom_weights
from vinn.runtime import activation, rows
from vinn.runtime.phase_table import PhaseTable


def eq9(p: float, a: list[torch.Tensor]) -> torch.Tensor:
    """Eq. 9 of the paper, written out."""
    w = (4 * p / (2 * math.pi)) % 1
    k = [(math.floor(4 * p / (2 * math.pi)) + n - 1) % 4 for n in range(4)]
    a0, a1, a2, a3 = (a[i] for i in k)
    return (a1 + w * (0.5 * a2 - 0.5 * a0) + w ** 2 * (a0 - 2.5 * a1 + 2 * a2 - 0.5 * a3)
            + w ** 3 * (1.5 * a1 - 1.5 * a2 + 0.5 * a3 - 0.5 * a0))


def test_phase_function_matches_eq9():
    alpha = [torch.randn(5, dtype=torch.float64) for _ in range(4)]
    stack = torch.stack(alpha)
    for p in torch.linspace(0, 2 * math.pi, 97, dtype=torch.float64)[:-1]:
        w = catmull_rom_weights(p[None])
        assert torch.allclose(w @ stack, eq9(float(p), alpha)[None], atol=1e-12)


def test_phase_function_is_cyclic_and_continuous():
    alpha = torch.randn(4, 3, dtype=torch.float64)
    at = lambda p: catmull_rom_weights(torch.tensor([p], dtype=torch.float64)) @ alpha
    assert torch.allclose(at(0.0), at(2 * math.pi - 1e-9), atol=1e-7)
    assert torch.allclose(at(2 * math.pi), at(0.0), atol=1e-12)
    # control points are interpolated at their knots
    for k in range(4):
        assert torch.allclose(at(k * math.pi / 2), alpha[k][None], atol=1e-12)
    # continuous first derivative across knots
    h = 1e-6
    for k in range(4):
        p = k * math.pi / 2
        left = (at(p) - at(p - h)) / h
        right = (at(p + h) - at(p)) / h
        assert torch.allclose(left, right, atol=1e-4)


def test_phase_linear_equals_explicit_blend():
    layer = PhaseLinear(6, 4)
    x, p = torch.randn(8, 6), torch.rand(8) * 2 * math.pi
    blend = catmull_rom_weights(p)
    w, b = layer.at_phase(blend)
    ref = torch.einsum("bi,bio->bo", x, w) + b
    assert torch.allclose(layer(x, blend), ref, atol=1e-5)


@pytest.mark.parametrize("name", list(PLACEMENTS))
def test_every_placement_builds_and_samples(name):
    net = PhaseFunctionedNetwork(10, 7, NetworkConfig(variational=PLACEMENTS[name], hidden=16)).eval()
    x, p = torch.randn(4, 10), torch.rand(4) * 6
    y0 = net(x, p)
    e = torch.randn(4, 16)
    assert y0.shape == (4, 7)
    assert not torch.allclose(net(x, p, e), y0)
    assert torch.equal(net(x, p, e), net(x, p, e))  # eps from the caller: no hidden randomness


def test_variational_layer_mean_and_spread():
    net = PhaseFunctionedNetwork(5, 3, NetworkConfig(variational=(3,), hidden=8)).eval()
    x = torch.randn(1, 5).expand(20000, 5)
    p = torch.full((20000,), 1.3)
    with torch.no_grad():
        _, stats = net(x[:1], p[:1], None, return_stats=True)
    mu, sigma = stats[0]
    y = net(x, p, torch.randn(20000, net.eps_dim, generator=torch.Generator().manual_seed(0)))
    assert torch.allclose(net(x[:1], p[:1]), mu, atol=1e-6)  # eps = 0 gives the mean
    assert torch.allclose(y.mean(0), mu[0], atol=0.05 * float(sigma.abs().max()) + 1e-4)
    assert torch.allclose(y.std(0), sigma[0].abs(), rtol=0.05, atol=1e-5)


def test_pfnn_ignores_eps_and_noise_baseline_adds_it():
    x, p, e = torch.randn(3, 10), torch.rand(3), torch.randn(3, 16)
    pfnn = PhaseFunctionedNetwork(10, 7, NetworkConfig(kind="pfnn", variational=(), hidden=16)).eval()
    assert not pfnn.stochastic and torch.equal(pfnn(x, p, e), pfnn(x, p))
    noise = PhaseFunctionedNetwork(10, 7, NetworkConfig(kind="noise", variational=(1, 2, 3),
                                                        hidden=16, noise_std=0.5)).eval()
    assert noise.stochastic and not torch.allclose(noise(x, p, e), noise(x, p))
    # same parameter count as PFNN: noise adds no sigma outputs
    assert sum(t.numel() for t in noise.parameters()) == sum(t.numel() for t in pfnn.parameters())


KINDS = {"vinn": NetworkConfig(hidden=16), "pfnn": NetworkConfig(kind="pfnn", variational=(), hidden=16),
         "noise": NetworkConfig(kind="noise", variational=(1, 3), hidden=16, noise_std=0.5),
         "vinn-floor": NetworkConfig(variational=(2,), hidden=16, sigma_floor=0.1)}


@pytest.mark.parametrize("kind", KINDS)
def test_run_time_pass_equals_the_training_pass(kind):
    """The run-time pass (vinn/runtime/activation.py's kernels between packed products) against
    the training pass in torch, for every kind of network, sampled and at the mean."""
    torch.manual_seed(0)
    net = PhaseFunctionedNetwork(10, 7, KINDS[kind]).eval()
    x, e = torch.randn(150, 10), torch.randn(150, net.eps_dim)
    p = torch.rand(150) * 2 * math.pi
    for eps in (e, None):
        with torch.no_grad():
            ref = net(x, p, eps)
        assert torch.allclose(PhaseTable(net, mode="exact").forward(x, p, eps), ref, atol=1e-5)
        bf16 = PhaseTable(net, mode="exact", dtype=torch.bfloat16).forward(x, p, eps)
        assert (bf16 - ref).abs().max() < 0.05 * ref.abs().max()  # bf16 keeps 8 bits of mantissa
    on_bins = torch.arange(150) % 50 * (2 * math.pi / 50)  # where the tables are exact
    with torch.no_grad():
        ref = net(x, on_bins, e)
    for table in (PhaseTable(net, 50, "nearest"), PhaseTable(net, 50, "linear")):
        assert torch.allclose(table.forward(x, on_bins, e), ref, atol=1e-5)


def test_run_time_elu_and_bf16_rounding():
    """The kernels' ELU (a polynomial exp) within 1e-6 of torch's, and their bf16 stores
    rounded to nearest even as torch's conversion is."""
    a = torch.linspace(-30, 5, 20001).reshape(-1, 1)
    y = activation.output(a, 1)  # a PLAIN output layer: a as it is
    assert torch.equal(torch.from_numpy(y), a)
    v = activation.blended(a, np.ones((len(a), 1), np.float32), torch.float32, 1, hidden=True)
    assert (v[:, 0] - torch.nn.functional.elu(a[:, 0])).abs().max() < 1e-6
    r = torch.randn(4000, 1) * 10.0 ** torch.randint(-6, 6, (4000, 1))
    b = activation.blended(r, np.ones((len(r), 1), np.float32), torch.bfloat16, 1)
    assert torch.equal(b[:, 0], r[:, 0].bfloat16())


@pytest.mark.parametrize("mode", ["exact", "nearest"])
def test_bf16_rows_keep_their_bits_whatever_the_batch(mode):
    """Seeds reproduce across sessions only if an avatar's row does not depend on the
    batch it shares. A plain bf16 product breaks that at some batch sizes (37, 100, 500),
    and so did oneDNN's own two threads with the packed one (257 to 408 and 769 to 816
    rows); the rows run as the controller runs them (vinn/runtime/rows.py: one PyTorch thread,
    cut in halves from 256 rows) must not. The network has the shipped model's sizes."""
    torch.manual_seed(0)
    net = PhaseFunctionedNetwork(217, 284, NetworkConfig()).eval()
    table = PhaseTable(net, 50, mode, torch.bfloat16)
    x, e = torch.randn(1000, 217), torch.randn(1000, net.eps_dim)
    p = torch.rand(1000) * 2 * math.pi

    def forward(rows_) -> torch.Tensor:
        with rows.cores(len(x[rows_]) >= 256):
            return table.forward(x[rows_], p[rows_], e[rows_])

    full = forward(slice(None))
    for n in (1, 2, 17, 37, 100, 257, 300, 408, 500, 800):
        assert torch.equal(forward(slice(-n, None)), full[-n:]), n
    perm = torch.randperm(1000)
    assert torch.equal(forward(perm), full[perm])
    with rows.cores(False):  # one thread, uncut
        assert torch.equal(table.forward(x, p, e), full)
