"""`vinn preprocess`: a folder of BVH files to training pairs, statistics and a summary."""
from __future__ import annotations

import json
import multiprocessing as mp
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import FeatureConfig, feature_config_from_dict, to_dict
from ..motion.bvh import read_bvh
from ..motion.skeleton import Skeleton
from .features import (
    Layout,
    as_reflections,
    clip_features,
    global_pose,
    layouts,
    mirror_pose,
    mirror_reflections,
    mirrored_gestures,
    parse_name,
    resample,
    resolve_hands,
)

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
    take: np.ndarray | None = None  # take of every pair: 2 * clip, + 1 for the mirrored copy

    def __post_init__(self) -> None:
        if self.take is None:
            self.take = 2 * self.clip.astype(np.int64)

    @property
    def x_layout(self) -> Layout:
        return Layout(tuple(tuple(g) for g in self.meta["x_layout"]))

    @property
    def y_layout(self) -> Layout:
        return Layout(tuple(tuple(g) for g in self.meta["y_layout"]))

    def save(self, path: str | Path) -> None:
        np.savez(path, x=self.x, y=self.y, phase=self.phase, clip=self.clip, take=self.take,
                 meta=np.array(json.dumps(self.meta)))

    @classmethod
    def load(cls, path: str | Path) -> "Dataset":
        with np.load(path) as z:
            return cls(z["x"], z["y"], z["phase"], z["clip"], json.loads(str(z["meta"])),
                       z["take"] if "take" in z else None)


def bvh_files(folders: str | Path | list) -> list[Path]:
    """Every .bvh under a folder, or under each of several (two datasets of one rig)."""
    folders = [folders] if isinstance(folders, (str, Path)) else list(folders)
    files = [f for d in folders for f in sorted(Path(d).rglob("*.bvh"))]
    if not files:
        raise FileNotFoundError(f"no .bvh files under {', '.join(map(str, folders))}")
    return files


def labels(files: list[Path], cfg: FeatureConfig, style_map: dict[str, str] | None = None,
           content_map: dict[str, str] | None = None, unknown: str = "error") -> tuple[list, list[dict]]:
    """(file, content, style) of every usable clip and the excluded ones with the reason.

    Names go through the maps first (another dataset's "happy" can be read as "active");
    a style or content still unknown stops preprocessing (unknown="error", training: a
    typo must not drop data silently) or leaves the clip out, reported (unknown="exclude")."""
    keep, excluded = [], []
    for f in files:
        try:
            content, style = parse_name(f.stem, cfg, style_map or {}, content_map or {})
        except ValueError as e:
            if unknown != "exclude":
                raise
            excluded.append({"clip": f.name, "reason": str(e).split(": ", 1)[-1]})
            continue
        if content in cfg.skip_contents:
            excluded.append({"clip": f.name, "reason": f"content {content!r} is left out (skip_contents)"})
            continue
        keep.append((f, content, style))
    if not keep:
        raise ValueError(f"no clip left to read: {len(excluded)} excluded "
                         f"({excluded[0]['reason'] if excluded else 'none found'})")
    return keep, excluded


def _one_clip(args: tuple[str, str | None, str, dict, list | None]) -> dict:
    path, content, style, cfg_dict, reflections = args
    cfg = feature_config_from_dict(cfg_dict)
    gait = cfg.content_gait[content] if content else None
    motion = resample(read_bvh(path), cfg.fps)
    skel, grot, gpos = global_pose(motion, cfg.root_joint)
    pairs = skel.mirror_pairs(cfg.left_suffix, cfg.right_suffix)
    if reflections is None:
        reflections = mirror_reflections(skel, grot, pairs).tolist()
    variants = [(grot, gpos)]
    if cfg.mirror:
        variants.append(mirror_pose(grot, gpos, pairs, as_reflections(reflections)))
    acts = resolve_hands(gpos, skel, tuple(cfg.content_gestures.get(content, ())) if content else (), cfg)
    feats = [clip_features(r, p, skel, gait, style, cfg, g)
             for (r, p), g in zip(variants, (acts, mirrored_gestures(acts)))]
    return {"x": [f.x for f in feats], "y": [f.y for f in feats], "phase": [f.phase for f in feats],
            "gait": feats[0].gait, "content": content, "style": style, "skeleton": skel,
            "speed": _clip_speed(feats[0].root_pos, cfg), "moving_gait": gait,
            "reflections": reflections, "frames": motion.frames}


def rig_reflections(files: list[Path], cfg: FeatureConfig, clips: int = 24) -> torch.Tensor:
    """The rig's mirror reflections (features.mirror_reflections) from clips spread over
    the folder: the skeleton's offsets fix most of each S, and where they leave it open
    (a leaf's twist) one short clip can mislead, many agree."""
    pick = files[:: max(1, len(files) // clips)][:clips]
    grots = []
    for f in pick:
        skel, grot, _ = global_pose(resample(read_bvh(f), cfg.fps), cfg.root_joint)
        grots.append(grot[::4])
    return mirror_reflections(skel, torch.cat(grots), skel.mirror_pairs(cfg.left_suffix, cfg.right_suffix))


def normalisation(x: np.ndarray, y: np.ndarray, xl: Layout, yl: Layout) -> dict:
    def stats(a: np.ndarray, lay: Layout) -> tuple[np.ndarray, np.ndarray]:
        mean, std = a.mean(0, dtype=np.float64), a.std(0, dtype=np.float64)
        for g, _ in lay.groups:
            if g in SHARED_STD:
                std[lay.slice(g)] = std[lay.slice(g)].mean()
            if g == "code":  # learned in training, regularised towards N(0, I)
                mean[lay.slice(g)], std[lay.slice(g)] = 0.0, 1.0
        std[std < 1e-5] = 1.0
        return mean.astype(np.float32), std.astype(np.float32)

    xm, xs = stats(x, xl)
    ym, ys = stats(y, yl)
    return {"x_mean": xm.tolist(), "x_std": xs.tolist(), "y_mean": ym.tolist(), "y_std": ys.tolist()}


def preprocess(folder: str | Path | list, cfg: FeatureConfig | None = None, workers: int = 2,
               progress: bool = True, reflections: list | None = None,
               stats: dict | None = None, style_map: dict[str, str] | None = None,
               content_map: dict[str, str] | None = None, unknown: str = "error") -> Dataset:
    """Features of every clip in a folder (or several). `reflections` and `stats` come from a model
    when its own settings are to be reused (fit-report); otherwise they are computed.
    Names are read as `labels` says; the excluded clips are listed in meta["excluded"]."""
    cfg = cfg or FeatureConfig()
    kept, excluded = labels(bvh_files(folder), cfg, style_map, content_map, unknown)
    files = [f for f, _, _ in kept]
    if reflections is None:  # one rig: one mirroring for all its clips
        reflections = rig_reflections(files, cfg).tolist()
    jobs = [(str(f), c, st, to_dict(cfg), reflections) for f, c, st in kept]
    results = clip_map(_one_clip, jobs, workers, "preprocess", progress)
    skel: Skeleton = results[0]["skeleton"]
    for f, r in zip(files, results):
        if r["skeleton"].names != skel.names:
            raise ValueError(f"{f}: skeleton differs from {files[0].name}'s")
    xs, ys, ps, cs, ts = [], [], [], [], []
    for i, r in enumerate(results):
        for v, (x, y, p) in enumerate(zip(r["x"], r["y"], r["phase"])):
            xs.append(x), ys.append(y), ps.append(p), cs.append(np.full(len(x), i, np.int32))
            ts.append(np.full(len(x), 2 * i + v, np.int64))
    x, y = np.concatenate(xs), np.concatenate(ys)
    xl, yl = layouts(cfg, len(skel))
    gait_frames = sum(r["gait"].sum(0) for r in results) * (2 if cfg.mirror else 1)
    meta = {
        "features": to_dict(cfg), "x_layout": xl.to_list(), "y_layout": yl.to_list(),
        "skeleton": skel.to_dict(), "mirror_reflections": reflections,
        "clips": [f.name for f in files], "excluded": excluded,
        "stats": stats or normalisation(x, y, xl, yl),
        "summary": {
            "clips": len(files), "frame_pairs": int(len(x)), "x_dim": int(x.shape[1]),
            "y_dim": int(y.shape[1]), "source_frames_60fps": int(sum(r["frames"] for r in results)),
            "frames_per_gait": {g: round(float(v)) for g, v in zip(cfg.gaits, gait_frames)},
            "pairs_per_style": dict(sum((Counter({r["style"]: sum(len(x) for x in r["x"])}) for r in results),
                                        Counter())),
            "clips_per_content": dict(Counter(r["content"] or "unnamed" for r in results)),
            "speeds": speed_summary(results, cfg),
        },
    }
    return Dataset(x, y, np.concatenate(ps), np.concatenate(cs), meta, np.concatenate(ts))


def _clip_speed(root_pos: np.ndarray, cfg: FeatureConfig) -> float:
    """A clip's median ground speed, m/s."""
    v = np.linalg.norm(np.diff(root_pos[:, [0, 2]], axis=0), axis=-1) * cfg.fps / cfg.units_per_metre
    return float(np.median(v)) if len(v) else 0.0


def speed_summary(results: list[dict], cfg: FeatureConfig) -> dict:
    """What the capture says about speed: each style's natural walk and run (the median
    of its clips' median speeds) and the fastest clip of each gait, m/s, both of
    natural_contents only."""
    out: dict = {"natural": {}, "fastest": {}}
    for g in ("walk", "run"):  # the fastest a command may ask: sprints past the runs the networks do not reach
        speeds = [r["speed"] for r in results if r["moving_gait"] == g
                  and (r["content"] in cfg.natural_contents or not cfg.natural_contents)]
        if speeds:
            out["fastest"][g] = round(max(speeds), 3)
        for st in cfg.styles:
            ss = [r["speed"] for r in results if r["moving_gait"] == g and r["style"] == st
                  and (r["content"] in cfg.natural_contents or not cfg.natural_contents)]
            if ss:
                out["natural"].setdefault(st, {})[g] = round(float(np.median(ss)), 3)
    return out


def clip_map(fn, jobs: list, workers: int, desc: str, progress: bool = True) -> list:
    """fn over per-clip jobs, in `workers` processes, in order, with a progress bar."""
    # spawn, not fork: a forked child of a process that has used torch's thread pool hangs
    pool_ctx = (ProcessPoolExecutor(workers, mp.get_context("spawn"), initializer=_worker_init)
                if workers > 1 else _Serial())
    with pool_ctx as pool:
        it = pool.map(fn, jobs, chunksize=8) if workers > 1 else map(fn, jobs)
        return list(tqdm(it, total=len(jobs), desc=desc, unit="clip", disable=not progress))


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
