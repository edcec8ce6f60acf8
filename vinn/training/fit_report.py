"""`vinn fit-report`: one-step prediction error of a model on a folder of BVH clips."""
from __future__ import annotations

import numpy as np
import torch

from ..data.dataset import Dataset, preprocess
from ..nets.checkpoint import TrainedModel

REPORT_GROUPS = {"root": ("root",), "phase": ("phase",), "contacts": ("contacts",),
                 "trajectory": ("traj_pos", "traj_dir"), "joint positions": ("joint_pos",),
                 "velocities": ("joint_vel",), "rotations": ("joint_rot",)}


def model_dataset(model: TrainedModel, folder: str, progress: bool = True, style_map: dict | None = None,
                  content_map: dict | None = None) -> Dataset:
    """Preprocess clips with the model's own feature settings, mirroring and statistics.
    Clips whose style or content the model does not know (after the maps) are left out and
    listed in the dataset's meta["excluded"]."""
    return preprocess(folder, model.features, progress=progress,
                      reflections=model.meta["mirror_reflections"],
                      stats={k: v.tolist() for k, v in model.stats.items()},
                      style_map=style_map, content_map=content_map, unknown="exclude")


@torch.no_grad()
def fit_report(model: TrainedModel, data: Dataset, clips: set[str] | None = None,
               seed: int = 1234, batch: int = 4096) -> dict:
    """Normalised MSE overall and per output group.

    eps is drawn from N(0, I) with a fixed seed, as in training's validation loss, so the
    figure compares with the training curve."""
    keep = np.ones(len(data.x), bool) if clips is None else np.isin(
        data.clip, [i for i, c in enumerate(data.meta["clips"]) if c in clips])
    if not keep.any():
        raise ValueError("no frame pairs to report on (no clip matched)")
    x = model.normalise_x(torch.from_numpy(data.x[keep]))
    y = (torch.from_numpy(data.y[keep]) - model.stats["y_mean"]) / model.stats["y_std"]
    phase = torch.from_numpy(data.phase[keep])
    gen = torch.Generator().manual_seed(seed)
    sq = torch.zeros(y.shape[1], dtype=torch.float64)
    for i in range(0, len(x), batch):
        xb = x[i:i + batch]
        eps = model.net.sample_eps(len(xb), gen)
        sq += (model.net(xb, phase[i:i + batch], eps) - y[i:i + batch]).double().square().sum(0)
    per_dim = sq / len(x)
    groups = {}
    for name, parts in REPORT_GROUPS.items():
        idx = torch.cat([torch.arange(model.y_layout.size)[model.y_layout.slice(p)] for p in parts])
        groups[name] = float(per_dim[idx].mean())
    return {"model": model.name, "pairs": int(len(x)), "clips": int(len(np.unique(data.clip[keep]))),
            "mse": float(per_dim.mean()), "groups": groups, "excluded": data.meta.get("excluded", [])}


def format_report(r: dict) -> str:
    lines = [f"model {r['model']}: {r['clips']} clips, {r['pairs']} frame pairs",
             f"normalised MSE {r['mse']:.4f}"]
    lines += [f"  {k:16s} {v:.4f}" for k, v in r["groups"].items()]
    if r.get("excluded"):
        lines.append(f"left out {len(r['excluded'])} clips (map them with --map-style/--map-content):")
        reasons: dict[str, int] = {}
        for e in r["excluded"]:
            reasons[e["reason"]] = reasons.get(e["reason"], 0) + 1
        lines += [f"  {n:4d} x {why}" for why, n in sorted(reasons.items())]
    return "\n".join(lines)
