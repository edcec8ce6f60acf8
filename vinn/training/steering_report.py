"""`vinn steering-report`: how avatars obey steering, measured as a client sees them.

Every avatar of every scenario runs in one controller, as a stream's would; the figures
come from what a client receives: the root, the heading, the local rotations and the
joint positions that are their forward kinematics. Beside them, the same figures of the
capture where the capture has them. Units: m, m/s, m/s^2, degrees, cm.

Scenarios: velocity with facing held (backwards, diagonals, sideways), a continuum of
commanded speeds, each style's run, a stop from a run, goals with and without a facing to
end in, a path clip, slow walks, starts from standing, standing, a gesture.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import ControllerConfig, FeatureConfig
from ..motion.rotations import largest_turn
from ..nets.checkpoint import TrainedModel

SPEEDS = (0.3, 0.5, 1.0, 1.4, 1.8, 2.0, 2.2, 2.6, 3.0, 3.4)
DIRECTIONS = {"forward": 0.0, "diagonal 30": 30.0, "diagonal 45": 45.0, "sideways": 90.0, "back diagonal 135": 135.0,
              "backwards": 180.0}  # degrees of travel off the facing, left and right alike
GOALS = (((0.0, 4.0), None), ((3.0, 3.0), 90.0), ((-2.0, 6.0), 180.0), ((0.0, 1.5), 0.0))


@dataclass
class Scenario:
    """Avatars under one plan: controls at frames (frame, kwargs of set_controls)."""

    name: str
    seeds: list[int]
    frames: int
    events: list[tuple[int, dict]]
    styles: list[str] | None = None
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _run(model: TrainedModel, scenarios: list[Scenario], cfg: ControllerConfig | None,
         progress: bool) -> dict[str, np.ndarray]:
    """All scenarios in one controller; per frame and avatar what a client receives."""
    from ..runtime.controller import Controller
    ctl = Controller(model, cfg)
    for sc in scenarios:
        sc.rows = ctl.add(seeds=sc.seeds, styles=sc.styles)
    total = max(sc.frames for sc in scenarios)
    out = {k: [] for k in ("root", "heading", "positions", "rotations", "contacts")}
    for t in tqdm(range(total), desc=f"{model.name} steering", unit="frame", disable=not progress):
        for sc in scenarios:
            for at, kw in sc.events:
                if at == t:
                    ctl.set_controls(sc.rows, **kw)
        fr = ctl.tick()
        out["root"].append(fr.root_position[:, [0, 2]])
        out["heading"].append(fr.heading)
        out["positions"].append(fr.positions)
        out["rotations"].append(fr.rotations)
        out["contacts"].append(fr.contacts)
    return {k: np.stack(v, 1) for k, v in out.items()}  # (avatars, frames, ...)


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _window_speeds(root: np.ndarray, fps: float, window: float) -> np.ndarray:
    """(avatars, windows) mean ground speed over consecutive windows of `window` s."""
    n = round(window * fps)
    k = (root.shape[1] - 1) // n
    ends = root[:, ::n][:, :k + 1]
    return np.linalg.norm(np.diff(ends, axis=1), axis=-1) / window


def _hips_decel(hips_xz: np.ndarray, fps: float, window: float = 0.2) -> np.ndarray:
    """(avatars,) the largest fall of the hips' mean speed over `window` s, from one window
    to the next, per second (m/s^2): the hips sway within a stride, so a window's mean."""
    n = round(window * fps)
    v = np.linalg.norm(hips_xz[:, n:] - hips_xz[:, :-n], axis=-1) / window  # speed over each window
    return ((v[:, :-n] - v[:, n:]) / window).max(1)


def _contact_feet_speed(positions: np.ndarray, contacts: np.ndarray, feet: list[int], fps: float) -> np.ndarray:
    """(avatars,) the fastest a foot joint moves over the ground while the network says it
    touches (contact > 0.5)."""
    p = positions[:, :, feet][..., [0, 2]]
    v = np.linalg.norm(np.diff(p, axis=1), axis=-1) * fps
    on = contacts[:, 1:, :len(feet)] > 0.5
    return np.where(on, v, 0.0).max((1, 2))


def scenarios(model: TrainedModel, fps: float) -> list[Scenario]:
    """The plans, 8 seeds each unless said (32 for the starts, 20 for the slow walks)."""
    f, seeds = model.features, list(range(8))
    sec = lambda s: round(s * fps)
    top = model.speed_limit()
    out = []
    for name, off in DIRECTIONS.items():
        for side in ((1, -1) if off not in (0.0, 180.0) else (1,)):
            a = math.radians(off * side)
            out.append(Scenario(f"dir {name} {'left' if side > 0 else 'right'}", seeds, sec(6),
                                [(0, {"velocity": [math.sin(a), math.cos(a)], "facing": 0.0})]))
    for v in sorted({v for v in SPEEDS if v <= top} | {math.floor(top * 100) / 100}):
        out.append(Scenario(f"speed {v:.2f}", seeds, sec(8), [(0, {"speed": v})]))
    for s in f.styles:
        for g in ("run", "walk"):  # 8 seeds: a take code that goes the wrong way is one seed in a few
            out.append(Scenario(f"{g} {s}", seeds, sec(8), [(0, {"gait": g})], styles=[s] * len(seeds)))
    out.append(Scenario("stop from run", seeds, sec(9), [(0, {"speed": min(3.0, top)}), (sec(4), {"speed": 0.0})]))
    for k, (goal, face) in enumerate(GOALS):
        kw = {"goal": list(goal)} | ({} if face is None else {"goal_facing": math.radians(face)})
        out.append(Scenario(f"goal {k}", seeds[:4], sec(15), [(sec(0.5), kw)]))
    for v in (0.3, 0.4, 0.5):
        out.append(Scenario(f"slow {v:.1f}", list(range(20)), sec(10), [(0, {"speed": v})]))
    for g in ("walk", "run"):
        out.append(
            Scenario(f"start {g}", list(range(100, 132)), sec(5), [(0, {"gait": "stand"}), (sec(2), {"gait": g})])
        )
    out.append(Scenario("stand", seeds, sec(8), [(0, {"gait": "stand"})]))
    if "wave-right" in model.features.gestures:
        out.append(Scenario("wave-right", seeds, sec(6), [(0, {"gait": "stand"}),
                                                          (sec(1), {"gesture": "wave-right", "gesture_seconds": 4})]))
    return out


def model_figures(model: TrainedModel, cfg: ControllerConfig | None = None, progress: bool = True) -> dict:
    """Every figure of the steering issue for one model (its scenarios in one run)."""
    f = model.features
    fps, skel = f.fps, model.skeleton
    plans = scenarios(model, fps)
    rec = _run(model, plans, cfg, progress)
    feet = [skel.index(n) for n in f.foot_joints]
    hands = [skel.index(n) for n in f.hand_joints]
    by = {sc.name: sc for sc in plans}
    get = lambda name, k: rec[k][by[name].rows]
    half = lambda name: slice(by[name].frames // 2, by[name].frames)
    out: dict = {"directions": {}, "speeds": {}, "styles": {}, "goals": {}, "slow": {}}

    for name in [n for n in by if n.startswith("dir ")]:
        root, head = get(name, "root")[:, half(name)], get(name, "heading")[:, half(name)]
        d = root[:, -1] - root[:, 0]
        secs = (root.shape[1] - 1) / fps
        want = np.degrees(math.atan2(*by[name].events[0][1]["velocity"]))
        travel = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
        out["directions"][name[4:]] = {
            "direction_error_deg": float(np.abs(_wrap_deg(travel - want)).max()),
            "speed": float(np.median(np.linalg.norm(d, axis=1) / secs)),
            "speed_error": float(np.abs(np.linalg.norm(d, axis=1) / secs - 1.0).max()),
            "facing_deg": float(np.median(np.degrees(head.mean(1)))),
            "contact_foot_speed": float(
                np.median(
                    _contact_feet_speed(
                        get(name, "positions")[:, half(name)], get(name, "contacts")[:, half(name)], feet, fps
                    )
                )
            ),
        }
    for name in [n for n in by if n.startswith("speed ")]:
        v = float(name.split()[1])
        root = get(name, "root")[:, half(name)]
        got = np.linalg.norm(root[:, -1] - root[:, 0], axis=1) / ((root.shape[1] - 1) / fps)
        flight = (get(name, "contacts")[:, half(name)] < 0.5).all(-1).mean()
        out["speeds"][f"{v:.2f}"] = {"speed": float(np.median(got)), "error": float(np.abs(got / v - 1).max()),
                                     "flight": float(flight)}
    for name in [n for n in by if n.startswith(("run ", "walk "))]:
        gait, style = name.split(" ", 1)
        root = get(name, "root")[:, half(name)]
        got = np.linalg.norm(root[:, -1] - root[:, 0], axis=1) / ((root.shape[1] - 1) / fps)
        h0 = get(name, "heading")[:, 0]  # told a gait alone, an avatar walks the way it faces
        along = ((root[:, -1] - root[:, 0]) * np.stack([np.sin(h0), np.cos(h0)], 1)).sum(1) \
            / ((root.shape[1] - 1) / fps)
        pos, con = get(name, "positions")[:, half(name)], get(name, "contacts")[:, half(name)]
        natural = model.natural_speed(style, gait)
        out["styles"][f"{gait} {style}"] = {
            "speed": float(np.median(got)),
            "natural": natural,
            "worst_along": float(along.min() / max(natural, 1e-6)),
            "wrong_way": int((along < 0).sum()),
            "cadence": float(np.median([_cadence(c, fps) for c in con])),
            "hand_swing": float(
                np.median([_hand_swing(p, h, hands) for p, h in zip(pos, get(name, "heading")[:, half(name)])])
            ),
            "flight": float((con < 0.5).all(-1).mean()),
        }
    told = list(out["styles"].values())
    out["wrong_way"] = {"seeds": sum(r["wrong_way"] for r in told),
                        "of": sum(len(by[n].rows) for n in by if n.startswith(("run ", "walk "))),
                        "worst_along": min(r["worst_along"] for r in told)}
    out["style_spread"] = {gait: {k: float(np.std([r[k] for n, r in out["styles"].items() if n.startswith(gait + " ")]))
                                  for k in ("cadence", "hand_swing")} for gait in ("walk", "run")}

    name = "stop from run"
    t0 = round(4 * fps)
    hips = get(name, "positions")[:, :, 0][..., [0, 2]]
    root = get(name, "root")
    after = _window_speeds(root[:, t0:], fps, 0.1)
    stopped = np.array([np.argmax(a < 0.05) if (a < 0.05).any() else len(a) for a in after]) * 0.1
    out["stop"] = {"from_speed": float(np.median(np.linalg.norm(root[:, t0] - root[:, t0 - 60], axis=1))),
                   "max_decel": float(_hips_decel(hips[:, t0 - 30:], fps).max()),
                   "distance": float(np.median(np.linalg.norm(root[:, -1] - root[:, t0], axis=1))),
                   "seconds": float(np.median(stopped)),
                   "contact_foot_speed": float(_contact_feet_speed(get(name, "positions")[:, t0:],
                                                                   get(name, "contacts")[:, t0:], feet, fps).max())}

    for k, (goal, face) in enumerate(GOALS):
        name = f"goal {k}"
        root, head = get(name, "root"), get(name, "heading")
        hips = get(name, "positions")[:, :, 0][..., [0, 2]]
        dist = np.linalg.norm(hips[:, -1] - np.array(goal), axis=1)
        near = np.linalg.norm(root - np.array(goal), axis=-1) < 0.15
        arrive = np.array([np.argmax(n) / fps if n.any() else float("nan") for n in near])
        out["goals"][f"{goal[0]:g},{goal[1]:g}" + ("" if face is None else f" facing {face:g}")] = {
            "hips_distance": float(dist.max()),
            "facing_error_deg": float(np.abs(_wrap_deg(np.degrees(head[:, -1]) - face)).max())
            if face is not None
            else None,
            "creep_last_3s": float(np.linalg.norm(root[:, -1] - root[:, -round(3 * fps)], axis=1).max()),
            "arrive_s": float(np.nanmedian(arrive)) if np.isfinite(arrive).any() else None,
        }

    for v in (0.3, 0.4, 0.5):
        name = f"slow {v:.1f}"
        w = _window_speeds(get(name, "root")[:, round(4 * fps):], fps, 1.0)
        out["slow"][f"{v:.1f}"] = {"mean": float(w.mean()), "window_sd": float(np.median(w.std(1))),
                                   "window_range_p90": float(np.percentile(w.max(1) - w.min(1), 90))}
    out["starts"] = {g: float(np.degrees(max(largest_turn(torch.from_numpy(r[round(1.5 * fps):]))
                                              for r in get(f"start {g}", "rotations"))))
                     for g in ("walk", "run")}
    pos = get("stand", "positions")[:, round(2 * fps):]
    ankles = pos[:, :, [skel.index(n) for n in f.foot_joints[::2]], 1]
    out["stand"] = {
        "ankle_bob_cm": float(np.median((ankles.max(1) - ankles.min(1)).max(-1)) * 100),
        "lowest_foot_cm": float(pos[:, :, feet, 1].min() * 100),
        "drift_cm": float(
            np.linalg.norm(get("stand", "root")[:, -1] - get("stand", "root")[:, round(2 * fps)], axis=1).max() * 100
        ),
    }
    if "wave-right" in by:
        hand_h = get("wave-right", "positions")[:, :, hands, 1]
        rise = (hand_h.max(1) - hand_h[:, :round(fps)].mean(1)) * 100  # (seeds, 2): left, right
        out["gesture wave-right"] = {"left_rise_cm": float(np.median(rise[:, 0])),
                                     "right_rise_cm": float(np.median(rise[:, 1]))}
    out["path"] = _path_clip(model, cfg)
    return out


def _cadence(contacts: np.ndarray, fps: float) -> float:
    from .evaluation import touch_downs
    from .motion_report import steps_per_minute
    return steps_per_minute(touch_downs(contacts > 0.5), fps)


def _hand_swing(pos: np.ndarray, heading: np.ndarray, hands: list[int]) -> float:
    """cm: the hands' fore-aft swing about the hips, as motion_report measures it."""
    from .motion_report import hand_swing
    return 100 * hand_swing(pos[:, hands][..., [0, 2]], pos[:, 0, [0, 2]], heading)


def _path_clip(model: TrainedModel, cfg: ControllerConfig | None) -> dict:
    """The README's path clip: its length against the path's walking time, and its end."""
    from ..runtime.synthesis import ClipSpec, generate
    path = [(0.0, 3.0), (3.0, 6.0), (3.0, 0.0)]
    lengths, ends, walk = [], [], model.natural_speed(model.features.default_style, "walk")
    for clip in generate(model, [ClipSpec(frames=None, path=path, seed=s) for s in range(4)], cfg=cfg):
        lengths.append(len(clip.arrays["root_position"]) / model.features.fps)
        ends.append(float(np.linalg.norm(clip.arrays["positions"][-1, 0, [0, 2]] - np.array(path[-1]))))
    metres = float(np.linalg.norm(np.diff(np.array([(0.0, 0.0)] + path), axis=0), axis=1).sum())
    return {"walking_time_s": metres / walk, "longest_clip_s": max(lengths), "hips_end_distance": max(ends)}


# ------------------------------------------------------------------ the capture


def _capture_clip(args: tuple[str, dict]) -> dict | None:
    from ..config import feature_config_from_dict
    from ..data.features import global_pose, parse_name, resample, root_frame
    from ..motion.bvh import read_bvh
    path, cfg_dict = args
    cfg = feature_config_from_dict(cfg_dict)
    try:
        content, style = parse_name(Path(path).stem, cfg)
    except ValueError:
        return None
    if content in cfg.skip_contents:
        return None
    motion = resample(read_bvh(path), cfg.fps)
    skel, _, gpos = global_pose(motion, cfg.root_joint)
    root, heading = root_frame(gpos, skel, cfg)
    root = root.numpy()[:, [0, 2]] / cfg.units_per_metre
    out = {"clip": Path(path).name, "content": content, "style": style,
           "gait": cfg.content_gait.get(content or "", "walk"),
           "turn_deg": float(np.degrees(largest_turn(motion.rotations[:, 1:].float())))}
    w = _window_speeds(root[None], cfg.fps, 1.0)[0]
    if len(w) >= 3:
        out["speed"], out["window_sd"] = float(w.mean()), float(w.std())
    d = root[-1] - root[0]
    if np.linalg.norm(d) > 0.5:  # travel off the facing
        out["offset_deg"] = float(_wrap_deg(np.degrees(np.arctan2(d[0], d[1]) - np.median(heading.numpy()))))
    if out["gait"] == "stand":
        ank = gpos[:, [skel.index(n) for n in cfg.foot_joints[::2]], 1].numpy() / cfg.units_per_metre
        out["ankle_bob_cm"] = float((ank.max(0) - ank.min(0)).max() * 100)
    if out["gait"] == "run":
        hips = gpos[:, 0].numpy()[None][..., [0, 2]] / cfg.units_per_metre
        out["decel"] = float(_hips_decel(hips, cfg.fps).max()) if len(hips[0]) > 30 else None
    return out


def capture_figures(folders: list[str | Path], cfg: FeatureConfig, progress: bool = True) -> dict:
    """The same figures of the capture: turns per frame, slow walks' steadiness, standing
    ankles, the offsets of travel from facing, the hips' speed changes within runs."""
    from ..config import to_dict
    from ..data.dataset import bvh_files, clip_map
    rows = [r for r in clip_map(_capture_clip, [(str(f), to_dict(cfg)) for f in bvh_files(folders)], 2,
                                "capture", progress) if r is not None]
    loco = [r for r in rows if r["gait"] != "stand"]
    slow = [r for r in rows if r["gait"] == "walk" and "speed" in r and 0.2 < r["speed"] < 0.7]
    offsets: dict = {}
    for r in rows:
        if "offset_deg" in r and r["content"] in ("walk-back", "walk-left", "walk-right"):
            offsets.setdefault(r["content"], []).append(abs(r["offset_deg"]))
    return {
        "clips": len(rows),
        "largest_turn_deg": {
            "locomotion": max(r["turn_deg"] for r in loco),
            "p99 of clips": float(np.percentile([r["turn_deg"] for r in loco], 99)),
        },
        "slow_walks": {
            "clips": len(slow),
            "window_sd": float(np.median([r["window_sd"] for r in slow])) if slow else None,
            "window_sd_p90": float(np.percentile([r["window_sd"] for r in slow], 90)) if slow else None,
        },
        "stand_ankle_bob_cm": float(np.median([r["ankle_bob_cm"] for r in rows if "ankle_bob_cm" in r])),
        "offsets_deg": {k: [float(np.min(v)), float(np.max(v))] for k, v in offsets.items()},
        "run_hips_decel": float(np.median([r["decel"] for r in rows if r.get("decel") is not None])),
    }


# ------------------------------------------------------------------ the report


def markdown(figures: dict) -> str:
    """The tables docs/evaluation.md shows, a model a column."""
    names = [n for n in figures if n != "capture"]
    cap = figures.get("capture", {})
    lines = []

    def table(title: str, section: str, keys: list[str], fmt="{:.2f}"):
        rows = sorted({r for n in names for r in figures[n].get(section, {})}, key=_order)
        nonlocal lines
        lines += [f"**{title}**", "", "| | " + " | ".join(f"{n} {k}" for n in names for k in keys) + " |",
                  "| --- |" + " --- |" * (len(names) * len(keys))]
        for r in rows:
            cells = []
            for n in names:
                v = figures[n].get(section, {}).get(r, {})
                cells += [("" if v.get(k) is None else fmt.format(v[k])) if isinstance(v, dict) else "" for k in keys]
            lines.append(f"| {r} | " + " | ".join(cells) + " |")
        lines.append("")

    table("Velocity with the facing held at 0 (last 3 s of 6; 1 m/s asked)", "directions",
          ["direction_error_deg", "speed", "facing_deg"], "{:.1f}")
    table("Commanded speed (last 4 s of 8)", "speeds", ["speed", "error", "flight"])
    table("Each style told `walk` or `run` (last 4 s of 8; worst_along: the slowest seed's progress the way it "
          "was sent, over the style's capture speed)", "styles", ["speed", "natural", "worst_along", "cadence",
                                                                 "hand_swing"])
    table("Goals (from standing at the origin, 15 s)", "goals", ["hips_distance", "facing_error_deg", "creep_last_3s"])
    table("Slow walks (1 s windows, seconds 4-10)", "slow", ["mean", "window_sd"], "{:.3f}")
    for n in names:
        fg = figures[n]
        run_sd, walk_sd = fg["style_spread"].get("run", {}), fg["style_spread"].get("walk", {})
        lines += [
            f"**{n}**: stop from a run {fg['stop']['from_speed']:.2f} m/s: hips' largest deceleration "
            f"{fg['stop']['max_decel']:.2f} m/s^2 (0.2 s windows), {fg['stop']['distance']:.2f} m in "
            f"{fg['stop']['seconds']:.1f} s, fastest foot in contact {fg['stop']['contact_foot_speed']:.2f} m/s; "
            f"starts: largest turn per frame walk {fg['starts']['walk']:.1f} deg, run {fg['starts']['run']:.1f} deg; "
            f"standing: ankle bob {fg['stand']['ankle_bob_cm']:.2f} cm, "
            f"lowest foot {fg['stand']['lowest_foot_cm']:.2f} cm; "
            f"style spread (SD) walk cadence {walk_sd.get('cadence', 0):.1f} steps/min, hand swing "
            f"{walk_sd.get('hand_swing', 0):.1f} cm, run {run_sd.get('cadence', 0):.1f} / "
            f"{run_sd.get('hand_swing', 0):.1f}; told a gait, seeds going the wrong way "
            f"{fg['wrong_way']['seeds']} of {fg['wrong_way']['of']}, the slowest seed's progress "
            f"{fg['wrong_way']['worst_along']:.2f} of its style's capture speed; "
            f"path clip {fg['path']['longest_clip_s']:.1f} s for "
            f"{fg['path']['walking_time_s']:.1f} s of walking, "
            f"hips {fg['path']['hips_end_distance']:.2f} m from its end"
            + (
                f"; wave-right: left hand rises {fg['gesture wave-right']['left_rise_cm']:.1f} cm, right "
                f"{fg['gesture wave-right']['right_rise_cm']:.1f} cm"
                if "gesture wave-right" in fg
                else ""
            ),
            "",
        ]
    if cap:
        lines += [
            f"**capture** ({cap['clips']} clips): largest turn per frame {cap['largest_turn_deg']['locomotion']:.1f} "
            f"deg; slow walks' 1 s window SD {cap['slow_walks']['window_sd']:.3f} m/s (p90 "
            f"{cap['slow_walks']['window_sd_p90']:.3f}, {cap['slow_walks']['clips']} clips); standing ankle bob "
            f"{cap['stand_ankle_bob_cm']:.2f} cm; travel off facing {cap['offsets_deg']}; "
            f"runs' hips deceleration within a steady run {cap['run_hips_decel']:.2f} m/s^2",
            "",
        ]
    return "\n".join(lines)


def _order(key: str):
    try:
        return (0, float(key.split()[0].split(",")[0]))
    except ValueError:
        return (1, key)


def plot(figures: dict, path: Path) -> Path:
    """Commanded against achieved speed, and each direction's travel against the asked."""
    from ..motion.render import pyplot
    plt = pyplot()
    names = [n for n in figures if n != "capture"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    for n in names:
        sp = figures[n]["speeds"]
        x = [float(k) for k in sp]
        axes[0].plot(x, [sp[k]["speed"] for k in sp], "o-", label=n)
        st = [r for k, r in figures[n]["styles"].items() if k.startswith("run ")]
        axes[1].scatter([r["natural"] for r in st], [r["speed"] for r in st], label=n)
        dirs = figures[n]["directions"]
        axes[2].bar([f"{k}" for k in dirs], [d["direction_error_deg"] for d in dirs.values()], alpha=0.6, label=n)
    lim = max(SPEEDS)
    axes[0].plot([0, lim], [0, lim], "k:", lw=1)
    axes[0].set(xlabel="commanded speed (m/s)", ylabel="achieved (m/s)", title="speed")
    axes[1].plot([0, 4], [0, 4], "k:", lw=1)
    axes[1].set(xlabel="the style's capture run (m/s)", ylabel="told `run` (m/s)", title="each style's run")
    axes[2].set(ylabel="largest direction error (deg)", title="velocity with facing held at 0")
    axes[2].tick_params(axis="x", rotation=70, labelsize=7)
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def report(models: list[TrainedModel], data: list[str | Path] | None, out: str | Path,
           cfg: ControllerConfig | None = None, progress: bool = True) -> dict:
    """Measure the models (and the capture, once: cached), write JSON, markdown and a plot."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict = {}
    if data:
        cache = out / "steering_capture.json"
        key = [str(d) for d in data]
        if cache.exists() and json.loads(cache.read_text()).get("data") == key:
            figures["capture"] = json.loads(cache.read_text())["figures"]
        else:
            figures["capture"] = capture_figures(data, models[0].features, progress)
            cache.write_text(json.dumps({"data": key, "figures": figures["capture"]}))
    for m in models:
        figures[m.name] = model_figures(m, cfg, progress)
    (out / "steering.json").write_text(json.dumps(figures, indent=1, default=float))
    (out / "steering.md").write_text(markdown(figures))
    plot(figures, out / "steering.png")
    return figures
