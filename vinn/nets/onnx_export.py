"""A trained network as an ONNX graph (`vinn export-onnx`): eq. 4 with the phase function of
eq. 9, the blend weights computed in the graph from the phase, so that any ONNX runtime
runs the same network the engine runs. Inputs x (B, n_in) normalised as in training, phase
(B,) radians, and eps (B, eps_dim) where the network samples (zeros give the mean);
output y (B, n_out), normalised."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from .checkpoint import TrainedModel
from .distilled import DistilledNetwork
from .phase_function import catmull_rom_weights_graph

OPSET = 17


class _Graph(torch.nn.Module):
    """The network in inference form (no dropout), one signature whatever its kind."""

    def __init__(self, model: TrainedModel):
        super().__init__()
        self.net = model.net.eval()

    def forward(self, x: torch.Tensor, phase: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        if isinstance(self.net, DistilledNetwork):  # no phase function: harmonics in its graph
            return self.net(x, phase, eps)
        blend = catmull_rom_weights_graph(phase, self.net.cfg.control_points)
        eps = eps if self.net.stochastic else None
        for i, layer in enumerate(self.net.layers):
            x = self.net.activate(i, layer(x, blend), eps)
        return x


def example_inputs(model: TrainedModel, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Inputs of the graph's shapes (x from the training statistics' scale)."""
    rng = np.random.default_rng(seed)
    return {"x": rng.standard_normal((batch, model.net.n_in)).astype(np.float32),
            "phase": rng.uniform(0, 2 * np.pi, batch).astype(np.float32),
            "eps": rng.standard_normal((batch, max(model.net.eps_dim, 1))).astype(np.float32)}


def export_onnx(model: TrainedModel, path: str | Path) -> Path:
    """Write the graph (dynamic batch) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ex = {k: torch.from_numpy(v) for k, v in example_inputs(model, 4).items()}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(_Graph(model), (ex["x"], ex["phase"], ex["eps"]), str(path), dynamo=False,
                          input_names=["x", "phase", "eps"], output_names=["y"], opset_version=OPSET,
                          dynamic_axes={"x": {0: "batch"}, "phase": {0: "batch"}, "eps": {0: "batch"},
                                        "y": {0: "batch"}})
    return path


def reference(model: TrainedModel, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """The network's own fp32 output for the graph's inputs, to check a runtime against."""
    with torch.no_grad():
        eps = torch.from_numpy(inputs["eps"]) if model.net.stochastic else None
        return model.net.eval()(torch.from_numpy(inputs["x"]), torch.from_numpy(inputs["phase"]), eps).numpy()
