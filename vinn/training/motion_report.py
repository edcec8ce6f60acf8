"""Plain figures of motion, the same for generated clips and the real capture.

Everything is measured on joint positions from forward kinematics of the rotations a
client receives (BVH written and read back), so a flipped rotation cannot hide behind a
predicted position. Units: m, m/s, cm, degrees, steps per minute; 60 fps.

Per clip: speed, cadence, step length, hand swing, pelvis bob, trunk lean, flight share,
foot skate, hand jerk. Per model besides: the gap between the network's positions and the
FK of its rotations, how well commanded speeds are met, stand drift, and the spread of
cadence and hand swing over seeds under one command (against take-to-take and
style-to-style spreads of the capture).
"""
from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import FeatureConfig
from ..data.features import foot_contacts, global_pose, parse_name, resample, root_frame
from ..motion.bvh import format_bvh, parse_bvh, read_bvh
from ..motion.skeleton import Skeleton
from ..nets.checkpoint import TrainedModel
from .evaluation import touch_downs

SKATE_H = 2.5  # cm: the skate weight 2 - 2^(h/H) falls to 0 at this height above the foot's floor
METRICS = ("speed", "cadence", "step_length", "hand_swing", "pelvis_bob", "trunk_lean", "flight",
           "skate", "skate_contact", "jerk")


# ------------------------------------------------------------------ one clip


def foot_skate(fp: np.ndarray, height: float = SKATE_H) -> tuple[float, float]:
    """Skate of foot joints (F, feet, 3): each frame's horizontal slide weighted by
    2 - 2^(h/height), h above the joint's own floor (its 2nd percentile), the mean over
    all frames and over those under `height` (skate, skate_contact), per frame."""
    h = fp[..., 1] - np.percentile(fp[..., 1], 2, axis=0)
    slide = np.linalg.norm(np.diff(fp[..., [0, 2]], axis=0), axis=-1)  # (F-1, feet) per frame
    hm = h[1:]
    w = np.clip(2 - 2 ** (hm / height), 0, None)
    low = hm < height
    return float((slide * w).mean()), float((slide * w)[low].mean()) if low.any() else 0.0


def steps_per_minute(touch_downs: np.ndarray, fps: float) -> float:
    """Cadence over the whole span of steps (a median interval would be quantised to whole
    frames); 0 with fewer than three touch-downs."""
    td = touch_downs
    return 60.0 * fps * (len(td) - 1) / float(td[-1] - td[0]) if len(td) >= 3 else 0.0


def hand_swing(hands_xz: np.ndarray, hips_xz: np.ndarray, heading: np.ndarray) -> float:
    """The hands' fore-aft range about the hips (p5 to p95 along the heading), their mean:
    hands (F, hands, 2), hips (F, 2), heading (F,), in the positions' units."""
    fwd = np.stack([np.sin(heading), np.cos(heading)], 1)
    a = ((hands_xz - hips_xz[:, None]) * fwd[:, None]).sum(-1)
    return float((np.percentile(a, 95, axis=0) - np.percentile(a, 5, axis=0)).mean())


def clip_metrics(gpos: np.ndarray, skel: Skeleton, cfg: FeatureConfig) -> dict[str, float]:
    """The figures of one clip from global joint positions (F, J, 3) in the skeleton's units."""
    fps, u = cfg.fps, cfg.units_per_metre
    g = torch.from_numpy(gpos)
    root, heading = root_frame(g, skel, cfg)
    root, heading = root.numpy(), heading.numpy()
    contacts = foot_contacts(g, skel, cfg)
    F = len(gpos)
    hips = gpos[:, 0]
    v = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1) * fps / u
    speed = float(np.mean(v)) if len(v) else 0.0
    td = touch_downs(contacts)
    cadence = steps_per_minute(td, fps)
    fwd = np.stack([np.sin(heading), np.cos(heading)], 1)
    swing = hand_swing(gpos[:, [skel.index(h) for h in cfg.hand_joints]][..., [0, 2]], hips[:, [0, 2]], heading)
    neck = gpos[:, skel.index("Neck")] if "Neck" in skel.names else gpos[:, 1]
    up = neck - hips
    lean = np.degrees(np.arctan2((up[:, [0, 2]] * fwd).sum(1), up[:, 1]))
    skate, skate_contact = foot_skate(gpos[:, [skel.index(n) for n in cfg.foot_joints]])
    hands = gpos[:, [skel.index(n) for n in cfg.hand_joints]] / u
    jerk = np.linalg.norm(np.diff(hands, 3, axis=0), axis=-1) * fps ** 3 if F > 3 else np.zeros((0, 2))
    return {
        "speed": speed, "cadence": cadence,
        "step_length": speed * 60.0 / cadence if cadence else 0.0,
        "hand_swing": swing,
        "pelvis_bob": float(np.percentile(hips[:, 1], 95) - np.percentile(hips[:, 1], 5)),
        "trunk_lean": float(np.mean(lean)),
        "flight": float((~contacts.any(1)).mean()),
        "skate": skate,
        "skate_contact": skate_contact,
        "jerk": float(jerk.mean()) if len(jerk) else 0.0,
        "steps": int(len(td)),
        "drift": float(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]])),
    }


def bvh_positions(text: str, cfg: FeatureConfig) -> tuple[Skeleton, np.ndarray]:
    """FK positions of a BVH as a client reads it (its rotations, its offsets)."""
    motion = resample(parse_bvh(text), cfg.fps)
    skel, _, gpos = global_pose(motion, cfg.root_joint)
    return skel, gpos.numpy()


# ------------------------------------------------------------------ the capture


def _capture_clip(args: tuple[str, dict]) -> dict | None:
    from ..config import feature_config_from_dict
    path, cfg_dict = args
    cfg = feature_config_from_dict(cfg_dict)
    f = Path(path)
    try:
        content, style = parse_name(f.stem, cfg)
    except ValueError:
        return None
    motion = resample(read_bvh(f), cfg.fps)
    skel, _, gpos = global_pose(motion, cfg.root_joint)
    return {"clip": f.name, "content": content, "style": style,
            "gait": cfg.content_gait.get(content or "", "walk"), **clip_metrics(gpos.numpy(), skel, cfg)}


def capture_metrics(folder: str | Path, cfg: FeatureConfig, progress: bool = True, workers: int = 2) -> list[dict]:
    """Per real clip: its name's content and style and its figures."""
    from ..config import to_dict
    from ..data.dataset import bvh_files, clip_map
    jobs = [(str(f), to_dict(cfg)) for f in bvh_files(folder)]
    return [r for r in clip_map(_capture_clip, jobs, workers, "capture", progress) if r is not None]


# ------------------------------------------------------------------ a model


def _clip_texts(model: TrainedModel, specs: list) -> list[str]:
    """BVH texts of generated clips, all in one batch."""
    from ..runtime.synthesis import clip_motion, generate
    return [format_bvh(clip_motion(model, c, name="clip")) for c in generate(model, specs)]


def network_gap(model: TrainedModel, seconds: float = 10.0, seeds: int = 10) -> dict:
    """Distance (cm) between the network's predicted joint positions and the FK of its
    predicted rotations, over seeds, gaits, a turn and the styles: how much the two halves
    of its output disagree (the frames a client gets are FK of the rotations)."""
    from ..motion.skeleton import forward_kinematics
    from ..runtime.controller import Controller, sixd_to_quat
    ctl = Controller(model)
    offsets = model.skeleton.offsets_tensor(torch.float32) / model.features.units_per_metre
    styles = list(model.features.styles)
    plan = [(g, t, s) for g in ("walk", "run") for t in (0.0, 45.0) for s in styles]
    ids = ctl.add(seeds=[k for _ in plan for k in range(seeds)],
                  styles=[s for (_, _, s) in plan for _ in range(seeds)])
    speed = np.concatenate([ctl.natural(ctl.style_vectors([s], seeds), g) for (g, _, s) in plan])
    turn = np.radians([t for (_, t, _) in plan for _ in range(seeds)]).astype(np.float32)
    gaps = []
    fps = model.features.fps
    for t in range(round(seconds * fps)):
        ang = turn * t / fps
        ctl.set_controls(ids, velocity=np.stack([np.sin(ang), np.cos(ang)], 1) * speed[:, None])
        fr = ctl.tick(rotations=False)
        if t >= fps:  # after the first second
            rot = torch.from_numpy(sixd_to_quat(np.ascontiguousarray(fr.sixd), fr.heading))
            local = offsets.expand(len(rot), -1, -1).clone()
            local[:, 0] = torch.from_numpy(fr.positions[:, 0])
            fk = forward_kinematics(model.skeleton.parents, rot, local)[1].numpy()
            gaps.append(np.linalg.norm(fk - fr.positions, axis=-1).max(1) * 100)
    gaps = np.concatenate(gaps)
    return {"p50": float(np.percentile(gaps, 50)), "p99": float(np.percentile(gaps, 99)),
            "max": float(gaps.max()), "share_over_10cm": float((gaps >= 10).mean())}


def model_metrics(model: TrainedModel, seeds: int = 10, seconds: float = 10.0, progress: bool = True) -> dict:
    """A model's clips per gait and style (10 seeds each), commanded speeds, standing."""
    from ..runtime.synthesis import ClipSpec
    cfg, fps = model.features, model.features.fps
    frames, skip = round(seconds * fps), round(2 * fps)
    specs, keys = [], []
    for gait in ("walk", "run"):
        for style in cfg.styles:
            for s in range(seeds):
                specs.append(ClipSpec(frames=frames, gait=gait, style=style, seed=s))
                keys.append(("clip", gait, style, s))
    top = model.speed_limit()
    for v in sorted({v for v in (0.5, 0.8, 1.3, 1.8, 2.2, 3.0) if v < top} | {math.floor(top * 100) / 100}):
        for s in range(3):
            specs.append(ClipSpec(frames=round(1.5 * frames), speed=round(v, 2), seed=s))
            keys.append(("speed", v, "normal", s))
    for style in cfg.styles:
        specs.append(ClipSpec(frames=frames, gait="stand", style=style, seed=0))
        keys.append(("stand", "stand", style, 0))
    rows: list[dict] = []
    texts = _clip_texts(model, specs)
    for (kind, a, style, seed), text in tqdm(list(zip(keys, texts)), desc=model.name, unit="clip",
                                             disable=not progress):
        skel, gpos = bvh_positions(text, cfg)
        m = clip_metrics(gpos[skip if kind != "speed" else round(5 * fps):], skel, cfg)  # speeds once settled
        rows.append({"kind": kind, "gait": a if kind != "speed" else "speed", "command": a,
                     "style": style, "seed": seed, **m})
    return {"rows": rows, "fk_gap": network_gap(model, seeds=seeds), "run_to_walk": run_to_walk(model)}


def run_to_walk(model: TrainedModel) -> dict:
    """3 s of the fastest run, then 1.2 m/s: the speed over the last 3 s of 10 s."""
    from ..runtime.controller import Controller
    ctl = Controller(model)
    ids = ctl.add(seeds=list(range(5)))
    fps = model.features.fps
    pos = []
    for t in range(round(10 * fps)):
        ctl.set_controls(ids, speed=model.speed_limit(3.0) if t < 3 * fps else 1.2)
        pos.append(ctl.tick(rotations=False).root_position[:, [0, 2]])
    p = np.stack(pos, 1)
    tail = p[:, -round(3 * fps):]
    v = np.linalg.norm(np.diff(tail, axis=1), axis=-1).mean(1) * fps
    return {"commanded": 1.2, "speed": float(v.mean())}


# ------------------------------------------------------------------ summaries


def _group(rows: list[dict], keys: tuple[str, ...]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def summarise(capture: list[dict], models: dict[str, dict]) -> dict:
    """Medians per gait (and per gait and style), spreads, commands and standing."""
    loco = [r for r in capture if r["gait"] in ("walk", "run") and r["content"] in ("walk", "run")]
    out: dict = {"per_gait": {}, "per_style": {}, "spread": {}, "speed": {}, "stand": {}, "fk_gap": {},
                 "run_to_walk": {}}

    def med(rs, k):
        return float(np.median([r[k] for r in rs])) if rs else float("nan")

    def add(name, rows):
        for (g,), rs in _group(rows, ("gait",)).items():
            out["per_gait"].setdefault(g, {})[name] = {k: med(rs, k) for k in METRICS}
        for (g, s), rs in _group(rows, ("gait", "style")).items():
            out["per_style"].setdefault(f"{g} {s}", {})[name] = {
                k: med(rs, k) for k in ("speed", "cadence", "hand_swing")
            }

    add("capture", loco)
    # the capture's spreads: between takes of one style (per style, then the median) and between styles
    for g in ("walk", "run"):
        rs = [r for r in loco if r["gait"] == g]
        # styles with several takes only (dataset-1 has one of each content and style)
        takes = {k: float(np.median([np.std([r[k] for r in grp]) for (_, grp) in _group(rs, ("style",)).items()
                                     if len(grp) >= 3]))
                 for k in ("cadence", "hand_swing")}
        styles = {k: float(np.std([med(grp, k) for (_, grp) in _group(rs, ("style",)).items()]))
                  for k in ("cadence", "hand_swing")}
        out["spread"].setdefault(g, {})["capture takes"] = takes
        out["spread"][g]["capture styles"] = styles
    stand = [r for r in capture if r["gait"] == "stand"]
    out["stand"]["capture"] = {"drift_cm": med(stand, "drift"), "steps": med(stand, "steps")}
    for name, m in models.items():
        clips = [r for r in m["rows"] if r["kind"] == "clip"]
        add(name, clips)
        for g in ("walk", "run"):
            per = [np.std([r[k] for r in grp]) for k in ("cadence",) for (_, grp) in
                   _group([r for r in clips if r["gait"] == g], ("style",)).items()]
            hs = [np.std([r["hand_swing"] for r in grp]) for (_, grp) in
                  _group([r for r in clips if r["gait"] == g], ("style",)).items()]
            out["spread"].setdefault(g, {})[f"{name} seeds"] = {"cadence": float(np.median(per)),
                                                                "hand_swing": float(np.median(hs))}
        sp = [r for r in m["rows"] if r["kind"] == "speed"]
        out["speed"][name] = {f"{c:.2f}": med(rs, "speed") for (c,), rs in _group(sp, ("command",)).items()}
        st = [r for r in m["rows"] if r["kind"] == "stand"]
        out["stand"][name] = {"drift_cm": med(st, "drift") * 1.0, "steps": med(st, "steps"),
                              "speed": med(st, "speed")}
        out["fk_gap"][name] = m["fk_gap"]
        out["run_to_walk"][name] = m["run_to_walk"]
    return out


UNITS = {"speed": "m/s", "cadence": "steps/min", "step_length": "m", "hand_swing": "cm", "pelvis_bob": "cm",
         "trunk_lean": "deg", "flight": "share", "skate": "cm/frame", "skate_contact": "cm/frame",
         "jerk": "m/s^3"}


def markdown(summary: dict) -> str:
    """The tables docs/evaluation.md shows."""
    lines = []
    for g, by in summary["per_gait"].items():
        names = list(by)
        lines += [f"**{g}** (medians over clips)", "", "| figure | " + " | ".join(names) + " |",
                  "| --- |" + " --- |" * len(names)]
        for k in METRICS:
            lines.append(f"| {k} ({UNITS[k]}) | " + " | ".join(f"{by[n][k]:.3g}" for n in names) + " |")
        lines.append("")
    lines += ["**spread** (SD of cadence in steps/min and hand swing in cm)", "",
              "| gait | what | cadence | hand swing |", "| --- | --- | --- | --- |"]
    for g, by in summary["spread"].items():
        for what, v in by.items():
            lines.append(f"| {g} | {what} | {v['cadence']:.2f} | {v['hand_swing']:.2f} |")
    lines += ["", "**commanded speed** (m/s achieved, seconds 5-15, normal style)", "",
              "| model | " + " | ".join(next(iter(summary["speed"].values()), {}).keys()) + " |",
              "| --- |" + " --- |" * len(next(iter(summary["speed"].values()), {}))]
    for name, by in summary["speed"].items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in by.values()) + " |")
    lines += ["", "**standing and the network's own consistency**", "",
              "| | stand drift (cm, 8 s) | steps while standing | run then 1.2 m/s | FK gap p50 / p99 / max (cm) |",
              "| --- | --- | --- | --- | --- |"]
    for name in summary["stand"]:
        st = summary["stand"][name]
        rw = summary["run_to_walk"].get(name)
        gap = summary["fk_gap"].get(name)
        lines.append(f"| {name} | {st['drift_cm']:.1f} | {st['steps']:.0f} | "
                     + (f"{rw['speed']:.2f} m/s" if rw else "") + " | "
                     + (f"{gap['p50']:.2f} / {gap['p99']:.2f} / {gap['max']:.2f}" if gap else "") + " |")
    return "\n".join(lines) + "\n"


def plot(summary: dict, path: Path) -> Path:
    """One panel per figure: the capture beside each model, walk and run."""
    from ..motion.render import pyplot
    plt = pyplot()
    fig, axes = plt.subplots(2, 5, figsize=(17, 6.5))
    gaits = list(summary["per_gait"])
    names = list(next(iter(summary["per_gait"].values())))
    width = 0.8 / max(1, len(names))
    for ax, k in zip(axes.ravel(), METRICS):
        for i, n in enumerate(names):
            vals = [summary["per_gait"][g].get(n, {}).get(k, np.nan) for g in gaits]
            ax.bar(np.arange(len(gaits)) + i * width, vals, width, label=n)
        ax.set_xticks(np.arange(len(gaits)) + width * (len(names) - 1) / 2, gaits)
        ax.set_title(f"{k} ({UNITS[k]})", fontsize=9)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def report(models: list[TrainedModel], data: str | Path, out: str | Path, seeds: int = 10,
           progress: bool = True) -> dict:
    """Measure the capture and the models, write summary JSON, markdown and the plot."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = models[0].features
    cache = out / "capture.json"  # the capture's figures do not change between runs
    if cache.exists() and json.loads(cache.read_text()).get("data") == str(data):
        capture = json.loads(cache.read_text())["clips"]
    else:
        capture = capture_metrics(data, cfg, progress)
        cache.write_text(json.dumps({"data": str(data), "clips": capture}))
    per_model = {m.name: model_metrics(m, seeds, progress=progress) for m in models}
    summary = summarise(capture, per_model)
    (out / "motion.json").write_text(json.dumps({"summary": summary, "models": per_model}, indent=1, default=float))
    (out / "motion.md").write_text(markdown(summary))
    plot(summary, out / "motion.png")
    return summary
