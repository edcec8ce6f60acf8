"""`vinn preprocess`: a folder of BVH files to training pairs, statistics and a summary."""
from __future__ import annotations

import json
from collections import Counter
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .bvh import read_bvh
from .config import FeatureConfig, feature_config_from_dict, to_dict
from .features import (Layout, clip_features, global_pose, layouts, mirror_pose,
                       mirror_reflections, parse_name, resample)
from .skeleton import Skeleton

# Groups whose dimensions share one standard deviation (PFNN's per-group scaling), so
# that the loss weighs a group as a whole rather than each of its noisy dimensions.
SHARED_STD = ("traj_pos", "traj_dir", "joint_pos", "joint_vel", "joint_rot")


@dataclass
class Dataset:
    x: np.ndarray
    y: np.ndarray
    phase: np.ndarray
    clip: np.ndarray  # clip index of every pair (mirrored copies share their source's)
    meta: dict = field(default_factory=dict)

    @property
    def x_layout(self) -> Layout:
        return Layout(tuple(tuple(g) for g in self.meta["x_layout"]))

    @property
    def y_layout(self) -> Layout:
        return Layout(tuple(tuple(g) for g in self.meta["y_layout"]))

    def save(self, path: str | Path) -> None:
        np.savez(path, x=self.x, y=self.y, phase=self.phase, clip=self.clip,
                 meta=np.array(json.dumps(self.meta)))

    @classmethod
    def load(cls, path: str | Path) -> "Dataset":
        with np.load(path) as z:
            return cls(z["x"], z["y"], z["phase"], z["clip"], json.loads(str(z["meta"])))


def bvh_files(folder: str | Path) -> list[Path]:
    files = sorted(Path(folder).rglob("*.bvh"))
    if not files:
        raise FileNotFoundError(f"no .bvh files under {folder}")
    return files


def _one_clip(args: tuple[str, dict, list | None]) -> dict:
    path, cfg_dict, reflections = args
    cfg = feature_config_from_dict(cfg_dict)
    content, style = parse_name(Path(path).stem, cfg)
    gait = cfg.content_gait[content] if content else None
    motion = resample(read_bvh(path), cfg.fps)
    skel, grot, gpos = global_pose(motion, cfg.root_joint)
    pairs = skel.mirror_pairs(cfg.left_suffix, cfg.right_suffix)
    if reflections is None:
        reflections = mirror_reflections(skel, grot, pairs).tolist()
    variants = [(grot, gpos)]
    if cfg.mirror:
        variants.append(mirror_pose(grot, gpos, pairs, torch.tensor(reflections, dtype=grot.dtype)))
    feats = [clip_features(r, p, skel, gait, style, cfg) for r, p in variants]
    return {"x": [f.x for f in feats], "y": [f.y for f in feats], "phase": [f.phase for f in feats],
            "gait": feats[0].gait, "content": content, "style": style, "skeleton": skel,
            "reflections": reflections, "frames": motion.frames}


def normalisation(x: np.ndarray, y: np.ndarray, xl: Layout, yl: Layout) -> dict:
    def stats(a: np.ndarray, lay: Layout) -> tuple[np.ndarray, np.ndarray]:
        mean, std = a.mean(0, dtype=np.float64), a.std(0, dtype=np.float64)
        for g, _ in lay.groups:
            if g in SHARED_STD:
                std[lay.slice(g)] = std[lay.slice(g)].mean()
        std[std < 1e-5] = 1.0
        return mean.astype(np.float32), std.astype(np.float32)

    xm, xs = stats(x, xl)
    ym, ys = stats(y, yl)
    return {"x_mean": xm.tolist(), "x_std": xs.tolist(), "y_mean": ym.tolist(), "y_std": ys.tolist()}


def preprocess(folder: str | Path, cfg: FeatureConfig | None = None, workers: int = 2,
               progress: bool = True, reflections: list | None = None,
               stats: dict | None = None) -> Dataset:
    """Features of every clip in a folder. `reflections` and `stats` come from a model
    when its own settings are to be reused (fit-report); otherwise they are computed."""
    cfg = cfg or FeatureConfig()
    files = bvh_files(folder)
    if reflections is None:  # one rig: take the mirroring from the first clip, for all
        reflections = _one_clip((str(files[0]), to_dict(cfg), None))["reflections"]
    jobs = [(str(f), to_dict(cfg), reflections) for f in files]
    results = []
    # spawn, not fork: a forked child of a process that has used torch's thread pool hangs
    pool_ctx = (ProcessPoolExecutor(workers, mp.get_context("spawn"), initializer=_worker_init)
                if workers > 1 else _Serial())
    with pool_ctx as pool:
        it = pool.map(_one_clip, jobs, chunksize=8) if workers > 1 else map(_one_clip, jobs)
        for r in tqdm(it, total=len(jobs), desc="preprocess", unit="clip", disable=not progress):
            results.append(r)
    skel: Skeleton = results[0]["skeleton"]
    for f, r in zip(files, results):
        if r["skeleton"].names != skel.names:
            raise ValueError(f"{f}: skeleton differs from {files[0].name}'s")
    xs, ys, ps, cs = [], [], [], []
    for i, r in enumerate(results):
        for x, y, p in zip(r["x"], r["y"], r["phase"]):
            xs.append(x), ys.append(y), ps.append(p), cs.append(np.full(len(x), i, np.int32))
    x, y = np.concatenate(xs), np.concatenate(ys)
    xl, yl = layouts(cfg, len(skel))
    gait_frames = sum(r["gait"].sum(0) for r in results) * (2 if cfg.mirror else 1)
    meta = {
        "features": to_dict(cfg), "x_layout": xl.to_list(), "y_layout": yl.to_list(),
        "skeleton": skel.to_dict(), "mirror_reflections": reflections,
        "clips": [f.name for f in files],
        "stats": stats or normalisation(x, y, xl, yl),
        "summary": {
            "clips": len(files), "frame_pairs": int(len(x)), "x_dim": int(x.shape[1]),
            "y_dim": int(y.shape[1]), "source_frames_60fps": int(sum(r["frames"] for r in results)),
            "frames_per_gait": {g: round(float(v)) for g, v in zip(cfg.gaits, gait_frames)},
            "pairs_per_style": dict(sum((Counter({r["style"]: sum(len(x) for x in r["x"])}) for r in results),
                                        Counter())),
            "clips_per_content": dict(Counter(r["content"] or "unnamed" for r in results)),
        },
    }
    return Dataset(x, y, np.concatenate(ps), np.concatenate(cs), meta)


def _worker_init() -> None:
    torch.set_num_threads(1)


class _Serial:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def format_summary(meta: dict) -> str:
    s = meta["summary"]
    lines = [f"clips {s['clips']}, frame pairs {s['frame_pairs']}, x {s['x_dim']}, y {s['y_dim']}",
             "frames per gait: " + ", ".join(f"{k} {v}" for k, v in s["frames_per_gait"].items()),
             "pairs per style: " + ", ".join(f"{k} {v}" for k, v in sorted(s["pairs_per_style"].items())),
             "clips per content: " + ", ".join(f"{k} {v}" for k, v in sorted(s["clips_per_content"].items()))]
    return "\n".join(lines)
