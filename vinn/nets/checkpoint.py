"""Checkpoints: safetensors weights beside a JSON of everything needed to use them.

The JSON holds the network config, feature layout, normalisation statistics, skeleton,
training data summary and licence; loading refuses a file whose layout does not match.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ..config import (
    PHASE_FUNCTIONS,
    ClipConfig,
    ControllerConfig,
    FeatureConfig,
    ModelConfig,
    feature_config_from_dict,
    model_config_from_dict,
    to_dict,
)
from ..data.features import Layout, layouts
from ..motion.skeleton import Skeleton
from .distilled import build
from .network import PhaseFunctionedNetwork

WEIGHTS_DIR = Path(__file__).parents[1] / "weights"  # vinn/weights
FORMAT_VERSION = 1
LICENCE = ("Weights trained on the Bandai-Namco-Research-Motiondatasets (Bandai Namco Research "
           "Inc.), licensed CC BY-NC 4.0: attribution required, no commercial use. The weights "
           "inherit that non-commercial condition.")


class CheckpointError(ValueError):
    pass


@dataclass
class TrainedModel:
    """A network with the settings and statistics it was trained with."""

    name: str
    config: ModelConfig
    features: FeatureConfig
    skeleton: Skeleton
    net: PhaseFunctionedNetwork  # or a DistilledNetwork (nets.distilled.build)
    x_layout: Layout
    y_layout: Layout
    stats: dict[str, torch.Tensor]
    meta: dict
    # the run-time layout of its phase function (config.PHASE_FUNCTIONS) where the model is
    # one ("" where a controller's setting decides): a model may be another's network laid
    # out otherwise, such as vinn-crowd, the default's network as 50 precomputed tables
    phase_function: str = ""

    def flops_per_frame(self, phase_function: str = "exact") -> int:
        """The network's multiply-adds x 2 per avatar-frame in its run-time layout: the
        tables of a point or two instead of eq. 9's four control points at once."""
        if self.config.network.kind == "distilled":  # no phase function to lay out
            return self.net.flops_per_frame()
        mode, _ = PHASE_FUNCTIONS[self.phase_function or phase_function]
        points = {"exact": self.config.network.control_points, "nearest": 1, "linear": 2}[mode]
        return self.net.flops_per_frame() * points // self.config.network.control_points

    def normalise_x(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.stats["x_mean"]) / self.stats["x_std"]

    def _speeds(self) -> dict:
        return self.meta.get("data_summary", {}).get("speeds", {})

    def speed_limit(self, limit: float = ControllerConfig().max_speed) -> float:
        """The fastest speed a command may ask (m/s): the capture's fastest run, since the
        network does not extrapolate past it, within a controller's own limit."""
        return min(limit, self._speeds().get("fastest", {}).get("run", limit))

    def natural_speed(self, style: str, gait: str) -> float:
        """The capture's median speed (m/s) of a style in a gait; stand is 0. A model saved
        without the capture's speeds moves at ClipConfig's."""
        if gait == "stand":
            return 0.0
        fallback = ClipConfig().gait_speed.get(gait, 0.0)
        return float(self._speeds().get("natural", {}).get(style, {}).get(gait, fallback))


def save_checkpoint(out: str | Path, name: str, cfg: ModelConfig, net: PhaseFunctionedNetwork,
                    data_meta: dict, extra: dict | None = None) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().float() for k, v in net.state_dict().items()},
              str(out / "model.safetensors"))
    meta = {
        "format_version": FORMAT_VERSION, "name": name, "config": to_dict(cfg),
        "features": data_meta["features"], "x_layout": data_meta["x_layout"],
        "y_layout": data_meta["y_layout"], "stats": data_meta["stats"],
        "skeleton": data_meta["skeleton"], "mirror_reflections": data_meta["mirror_reflections"],
        "data_summary": data_meta["summary"], "licence": LICENCE, **(extra or {}),
    }
    tmp = out / "model.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(out / "model.json")


def resolve(name_or_dir: str | Path) -> Path:
    p = Path(name_or_dir)
    if (p / "model.json").exists():
        return p
    if (WEIGHTS_DIR / str(name_or_dir) / "model.json").exists():
        return WEIGHTS_DIR / str(name_or_dir)
    raise CheckpointError(f"no model {str(name_or_dir)!r}: not a checkpoint folder, and the "
                          f"shipped models are {', '.join(shipped_models()) or 'none'}")


def shipped_models() -> list[str]:
    return sorted(p.parent.name for p in WEIGHTS_DIR.glob("*/model.json"))


def load_checkpoint(name_or_dir: str | Path) -> TrainedModel:
    d = resolve(name_or_dir)
    meta = json.loads((d / "model.json").read_text())
    if "base" in meta:  # another model's network in another run-time layout
        return _layout_of(meta, d)
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{d}: format version {meta.get('format_version')}, "
                              f"this code reads {FORMAT_VERSION}")
    cfg = model_config_from_dict(meta["config"])
    feats = feature_config_from_dict(meta["features"])
    skel = Skeleton.from_dict(meta["skeleton"])
    xl, yl = layouts(feats, len(skel))
    for what, want, got in (("x", xl, meta["x_layout"]), ("y", yl, meta["y_layout"])):
        if want.to_list() != [list(g) for g in got]:
            raise CheckpointError(f"{d}: {what} layout {got} does not match this code's "
                                  f"{want.to_list()} for that feature config")
    net = build(xl.size, yl.size, cfg.network)
    state = load_file(str(d / "model.safetensors"))
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if want != got:
        raise CheckpointError(f"{d}: weights do not match the network config "
                              f"(expected {want}, file has {got})")
    net.load_state_dict(state)
    net.eval()
    stats = {k: torch.tensor(np.asarray(v, dtype=np.float32)) for k, v in meta["stats"].items()}
    for k, n in (("x_mean", xl.size), ("x_std", xl.size), ("y_mean", yl.size), ("y_std", yl.size)):
        if stats[k].shape != (n,):
            raise CheckpointError(f"{d}: statistic {k} has shape {tuple(stats[k].shape)}, want ({n},)")
    return TrainedModel(meta["name"], cfg, feats, skel, net, xl, yl, stats, meta)


def _layout_of(meta: dict, d: Path) -> TrainedModel:
    """A model.json that names a `base` model and a `phase_function`: the base's network,
    weights and statistics under its own name, run in that layout."""
    if meta.get("phase_function") not in PHASE_FUNCTIONS:
        raise CheckpointError(f"{d}: phase_function must be one of {', '.join(PHASE_FUNCTIONS)}")
    base = load_checkpoint(meta["base"])
    info = {k: meta[k] for k in ("about",) if k in meta}
    return replace(base, name=meta["name"], phase_function=meta["phase_function"],
                   meta={**base.meta, "name": meta["name"], "base": base.name,
                         "phase_function": meta["phase_function"], **info})
