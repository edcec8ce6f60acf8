"""The paper's evaluation (sections 4.3-4.4): variation against error.

Choices where the paper is vague, applied the same way to every model and to real data:
- units: skeleton units (cm) and frames at 60 fps; velocities in cm per frame;
- a pose's deviation is the mean over joints of the distance of each local (root-frame)
  joint position from the reference pose;
- steps run from one touch-down (either foot, rising edge of the contact) to the next;
  step velocity is the root's ground distance over the step divided by its duration;
- intra-individual values are computed per walker and averaged over walkers;
- e_smooth uses the speeds of all joints in the root frame; e_drift is the mean ground
  speed of a foot joint over consecutive frames in which it is in contact.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..config import ControllerConfig, FeatureConfig, Sampling
from ..nets.checkpoint import TrainedModel
from ..runtime.controller import Controller

PHASE_BINS = 100  # the paper's 0.01 increments of the walk cycle


@dataclass
class Walks:
    """Time-aligned walkers, (A, T, ...) arrays in skeleton units."""

    local: np.ndarray  # (A, T, J, 3) joint positions in the root frame
    world: np.ndarray  # (A, T, J, 3)
    root: np.ndarray  # (A, T, 2) ground position
    phase: np.ndarray  # (A, T) radians
    contacts: np.ndarray  # (A, T, C) bool, heel and toe per foot, left first


# ------------------------------------------------------------------ metrics (eq. 6-8)


def _deviation(p: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p - ref, axis=-1).mean(-1)


def touch_downs(contacts: np.ndarray) -> np.ndarray:
    half = contacts.shape[-1] // 2
    events = []
    for side in (contacts[:, :half].any(1), contacts[:, half:].any(1)):
        events += list(np.flatnonzero(~side[:-1] & side[1:]) + 1)
    return np.array(sorted(events), dtype=np.int64)


def steps(w: Walks, a: int) -> tuple[np.ndarray, np.ndarray]:
    """Step distances and durations (frames) of walker a."""
    t = touch_downs(w.contacts[a])
    if len(t) < 2:
        return np.zeros(0), np.zeros(0)
    dist = np.linalg.norm(w.root[a, t[1:]] - w.root[a, t[:-1]], axis=-1)
    return dist, np.diff(t).astype(np.float64)


def inter_pose(w: Walks) -> float:
    mean = w.local.mean(0, keepdims=True)
    return float(np.median(_deviation(w.local, mean), axis=0).mean())


def inter_step(w: Walks) -> float:
    vel = [d / t for d, t in (steps(w, a) for a in range(len(w.local)))]
    k = min((len(v) for v in vel), default=0)
    if k == 0:
        return float("nan")
    return float(np.stack([v[:k] for v in vel]).std(0).mean())


def intra_pose(w: Walks) -> float:
    out = []
    for a in range(len(w.local)):
        bins = (np.mod(w.phase[a], 2 * math.pi) / (2 * math.pi) * PHASE_BINS).astype(int) % PHASE_BINS
        devs = []
        for b in np.unique(bins):
            p = w.local[a, bins == b]
            if len(p) > 1:
                devs.append(np.median(_deviation(p, p.mean(0, keepdims=True))))
        if devs:
            out.append(np.mean(devs))
    return float(np.mean(out)) if out else float("nan")


def intra_step(w: Walks) -> float:
    vals = [np.std(d / t) for d, t in (steps(w, a) for a in range(len(w.local))) if len(d) > 1]
    return float(np.mean(vals)) if vals else float("nan")


def e_smooth(w: Walks) -> float:
    speed = np.linalg.norm(np.diff(w.local, axis=1), axis=-1)  # (A, T-1, J)
    return float(np.percentile(speed.reshape(len(speed), -1), 95, axis=1).mean())


def e_drift(w: Walks, feet: list[int]) -> float:
    out = []
    for a in range(len(w.local)):
        for k, j in enumerate(feet):
            c = w.contacts[a, :, k]
            both = c[:-1] & c[1:]
            if both.any():
                move = np.linalg.norm(np.diff(w.world[a, :, j][:, [0, 2]], axis=0), axis=-1)
                out.append(move[both].mean())
    return float(np.mean(out)) if out else float("nan")


def consistency(w: Walks) -> tuple[float, float]:
    """e_distance and e_duration: std of the differences between consecutive steps."""
    dd, dt = [], []
    for a in range(len(w.local)):
        d, t = steps(w, a)
        dd += list(np.diff(d))
        dt += list(np.diff(t))
    return (float(np.std(dd)) if dd else float("nan"), float(np.std(dt)) if dt else float("nan"))


def metrics(w: Walks, feet: list[int]) -> dict[str, float]:
    e_dist, e_dur = consistency(w)
    m = {"inter_pose": inter_pose(w), "inter_step": inter_step(w), "intra_pose": intra_pose(w),
         "intra_step": intra_step(w), "e_smooth": e_smooth(w), "e_drift": e_drift(w, feet),
         "e_distance": e_dist, "e_duration": e_dur}
    m["V_inter"] = m["inter_pose"] + m["inter_step"]  # eq. 6
    m["V_intra"] = m["intra_pose"] + m["intra_step"]  # eq. 7
    m["error"] = m["e_smooth"] + m["e_drift"] + m["e_distance"] + m["e_duration"]  # eq. 8
    return m


# ------------------------------------------------------------------ generated and real walks


def initial_state(pfnn: TrainedModel, seconds: float = 10.0, speed: float = 1.3) -> dict:
    """The paper's setup: a vanilla PFNN walks straight for 10 s; its state seeds all walkers."""
    ctl = Controller(pfnn)
    ids = ctl.add(seeds=[0])
    ctl.set_controls(ids, velocity=[0.0, speed])
    for _ in range(round(seconds * pfnn.features.fps)):
        ctl.tick()
    return ctl.snapshot(ids)


def generate_walks(model: TrainedModel, state: dict, walkers: int = 100, seconds: float = 4.0,
                   sampling: Sampling = Sampling.STEP, speed: float = 1.3) -> Walks:
    ctl = Controller(model, ControllerConfig(sampling=sampling))
    ids = ctl.add(seeds=np.arange(walkers), state=state)
    ctl.set_controls(ids, velocity=[0.0, speed])
    frames = [ctl.tick() for _ in range(round(seconds * model.features.fps))]
    scale = model.features.units_per_metre
    world = np.stack([f.positions for f in frames], 1) * scale
    root = np.stack([f.root_position for f in frames], 1)[..., [0, 2]] * scale
    head = np.stack([f.heading for f in frames], 1)
    rel = world - np.concatenate([root[..., :1], np.zeros_like(root[..., :1]), root[..., 1:]], -1)[:, :, None]
    c, s = np.cos(-head)[..., None], np.sin(-head)[..., None]
    local = np.stack([c * rel[..., 0] + s * rel[..., 2], rel[..., 1], -s * rel[..., 0] + c * rel[..., 2]], -1)
    return Walks(local, world, root, np.stack([f.phase for f in frames], 1),
                 np.stack([f.contacts for f in frames], 1) > 0.5)


def real_walks(folder: str | Path, cfg: FeatureConfig, seconds: float = 4.0, content: str = "walk") -> Walks:
    """Straight walking clips of the capture, each cut to `seconds` from its first left
    touch-down after the first second, so that walkers are aligned in phase."""
    import torch

    from ..data.dataset import bvh_files
    from ..data.features import clip_features, global_pose, parse_name, resample, to_root
    from ..motion.bvh import read_bvh

    n = round(seconds * cfg.fps)
    out = {k: [] for k in ("local", "world", "root", "phase", "contacts")}
    for f in bvh_files(folder):
        c, style = parse_name(f.stem, cfg)
        if c != content:
            continue
        skel, grot, gpos = global_pose(resample(read_bvh(f), cfg.fps), cfg.root_joint)
        feats = clip_features(grot, gpos, skel, cfg.content_gait[c], style, cfg)
        left = feats.contacts[:, : len(cfg.foot_joints) // 2].any(1)
        starts = [t for t in np.flatnonzero(~left[:-1] & left[1:]) + 1 if t >= cfg.fps]
        if not starts or starts[0] + n > len(left):
            continue
        s = slice(starts[0], starts[0] + n)
        rel = torch.from_numpy(feats.gpos[s] - feats.root_pos[s][:, None])
        out["local"].append(to_root(rel, torch.from_numpy(feats.heading[s])[:, None]).numpy())
        out["world"].append(feats.gpos[s])
        out["root"].append(feats.root_pos[s][:, [0, 2]])
        out["phase"].append(feats.unwrapped_phase[s])
        out["contacts"].append(feats.contacts[s])
    if not out["local"]:
        raise ValueError(f"no {content!r} clips of at least {seconds + 1} s in {folder}")
    return Walks(*(np.stack(out[k]) for k in ("local", "world", "root", "phase", "contacts")))


def with_noise(pfnn: TrainedModel, placement: tuple[int, ...], std: float) -> TrainedModel:
    """A noise baseline: the trained PFNN with N(0, std^2) added where VINN would sample."""
    from ..nets.network import PhaseFunctionedNetwork

    cfg = replace(pfnn.config.network, kind="noise", variational=placement, noise_std=std)
    net = PhaseFunctionedNetwork(pfnn.net.n_in, pfnn.net.n_out, cfg)
    net.load_state_dict(pfnn.net.state_dict())
    net.eval()
    name = "noise" + "".join(("" if i == 0 else "n") + str(p) for i, p in enumerate(placement))
    return replace(pfnn, name=name, net=net, config=replace(pfnn.config, network=cfg))


# ------------------------------------------------------------------ output


def markdown_table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    cols = ["V_inter", "V_intra", "error", "inter_pose", "inter_step", "intra_pose", "intra_step",
            "e_smooth", "e_drift", "e_distance", "e_duration"]
    lines = ["| model | sampling | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 2)]
    for name, by_mode in results.items():
        for mode, m in by_mode.items():
            lines.append(f"| {name} | {mode} | " + " | ".join(f"{m[c]:.3f}" for c in cols) + " |")
    return "\n".join(lines)


def scatter_plots(results: dict, out: Path) -> list[Path]:
    """Figure 2 of the paper: variation against error, VINN and random models apart."""
    from ..motion.render import pyplot
    plt = pyplot()

    paths = []
    marks = {Sampling.FRAME: "o", Sampling.STEP: "s", Sampling.SMOOTH: "^", "data": "*"}
    for axis in ("V_inter", "V_intra"):
        for family, pick in (("variational", lambda n: n.startswith("var")),
                             ("random", lambda n: n.startswith("noise"))):
            fig, ax = plt.subplots(figsize=(6, 4.5))
            shown = [m for n, bm in results.items() if pick(n) or n == "pfnn" for m in bm.values()]
            top = max([m[axis] for m in shown if np.isfinite(m[axis])] or [1.0])
            real = results.get("real data", {}).get("data")
            if real and real[axis] > 2 * top:  # far off the chart: say it, keep the models readable
                ax.text(0.98, 0.02, f"real walks (off the chart): {axis} {real[axis]:.2f}, error {real['error']:.2f}",
                        transform=ax.transAxes, ha="right", va="bottom", fontsize=8)
            for name, by_mode in results.items():
                if not (pick(name) or name == "pfnn" or (name == "real data" and real[axis] <= 2 * top)):
                    continue
                for mode, m in by_mode.items():
                    ax.scatter(m["error"], m[axis], marker=marks.get(mode, "o"),
                               s=120 if name in ("pfnn", "real data") else 40,
                               facecolors="none" if name == "pfnn" else None,
                               edgecolors="k" if name == "pfnn" else None)
                    ax.annotate(f"{name}/{mode}" if name != "real data" else name,
                                (m["error"], m[axis]), fontsize=6, xytext=(3, 3), textcoords="offset points")
            ax.set_xlabel("error (eq. 8)"), ax.set_ylabel(f"{axis} (eq. {6 if axis == 'V_inter' else 7})")
            ax.set_title(f"{axis} vs error, {family} models")
            fig.tight_layout()
            p = out / f"scatter_{axis.lower()}_{family}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)
    return paths


def save(results: dict, out: Path, extra: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps({"results": results, **extra}, indent=1))
    (out / "metrics.md").write_text(markdown_table(results) + "\n")


# ------------------------------------------------------------------ the whole run

PLACED = tuple(f"var{p}" for p in ("1", "2", "3", "1n2", "1n3", "2n3", "1n2n3"))
KL_WEIGHT = 0.01  # the optional extra objective, side by side with MSE alone
COMPARED = ("pfnn",) + PLACED + ("var1n2n3-kl",)
MODES = tuple(Sampling)


def budget_config(name: str, epochs: int):
    """The shipped training setup with a shorter, equal budget for every compared model."""
    from ..config import PLACEMENTS, load_model_config

    base = load_model_config(Path(__file__).parents[1] / "configs" / "vinn-var1n2n3.toml")
    placement = name.removesuffix("-kl")
    kind, variational = ("pfnn", ()) if name == "pfnn" else ("vinn", PLACEMENTS[placement])
    return replace(base, name=name, network=replace(base.network, kind=kind, variational=variational),
                   train=replace(base.train, epochs=epochs, kl_weight=KL_WEIGHT if name.endswith("-kl") else 0.0,
                                 restart_epochs=tuple(e for e in base.train.restart_epochs if e < epochs)))


def train_compared(models_dir: Path, features: Path, epochs: int, only: list[str] | None = None) -> None:
    """Train (or resume) every compared model under the same budget."""
    from ..data.dataset import Dataset
    from ..nets.checkpoint import load_checkpoint
    from .train import train

    data = None
    for name in only or COMPARED:
        out = models_dir / name
        if (out / "model.json").exists() and load_checkpoint(out).meta.get("epochs_trained", 0) >= epochs:
            continue
        data = data or Dataset.load(features)
        train(budget_config(name, epochs), data, out, resume=True)


def evaluate(models_dir: Path, out: Path, bvh_dir: str | Path, walkers: int = 100, seconds: float = 4.0,
             noise_std: float = 0.05, shipped: tuple[str, ...] = ("vinn-var1n2n3", "pfnn"),
             progress: bool = True, compared: bool = True) -> dict:
    """The figures of every compared model (trained to one budget in models_dir), the noise
    baselines on its PFNN, the shipped models and the real walks; without `compared`, the
    shipped models alone, with the noise baselines on the shipped PFNN."""
    from tqdm import tqdm

    from ..config import PLACEMENTS
    from ..motion.render import overlay_figure
    from ..nets.checkpoint import load_checkpoint, shipped_models

    models = {n: load_checkpoint(models_dir / n) for n in COMPARED} if compared else {}
    pfnn = models["pfnn"] if compared else load_checkpoint("pfnn")
    runs = [(n, m) for n, m in models.items()]
    runs += [(f"noise{p[3:]}", with_noise(pfnn, PLACEMENTS[p], noise_std)) for p in PLACED]
    runs += [(f"shipped {n}", load_checkpoint(n)) for n in shipped if n in shipped_models()]
    feet = [pfnn.skeleton.index(j) for j in pfnn.features.foot_joints]
    state = initial_state(pfnn)
    results: dict[str, dict] = {}
    bar = tqdm(total=len(runs) * len(MODES) + 1, desc="evaluate", unit="run", disable=not progress)
    for name, m in runs:
        modes = (Sampling.STEP,) if not m.net.stochastic else MODES
        results[name] = {}
        for mode in modes:
            results[name][mode] = metrics(generate_walks(m, state, walkers, seconds, mode), feet)
            bar.update(len(MODES) if not m.net.stochastic else 1)
    results["real data"] = {"data": metrics(real_walks(bvh_dir, pfnn.features, seconds), feet)}
    bar.update(1)
    bar.close()
    out.mkdir(parents=True, exist_ok=True)
    figure = models.get("var1n2n3")
    if "vinn-var1n2n3" in shipped and "vinn-var1n2n3" in shipped_models():
        figure = load_checkpoint("vinn-var1n2n3")
    w = generate_walks(figure, state, 5, 72 / figure.features.fps, Sampling.STEP)
    overlay_figure(w.world, figure.skeleton.parents, out / "figure3.png",
                   f"{figure.name}, step sampling, 5 walkers, first 72 frames")
    scatter_plots(results, out)
    jumps = sampling_jumps(figure, state)
    extra = {"sampling_jumps": jumps, "setup": {"walkers": walkers, "seconds": seconds, "noise_std": noise_std,
                       "epochs": {n: m.meta.get("epochs_trained") for n, m in models.items()},
                       "init": "10 s of straight walking at 1.3 m/s by the budget PFNN"}}
    save(results, out, extra)
    return results


def sampling_jumps(model: TrainedModel, state: dict, walkers: int = 20, seconds: float = 4.0) -> dict:
    """What `smooth` sampling removes: the jump of eps, and of the pose's acceleration,
    at the frames where `step` sampling draws a new sample (mean over those frames)."""
    out = {}
    for mode in (Sampling.STEP, Sampling.SMOOTH):
        ctl = Controller(model, ControllerConfig(sampling=mode))
        ctl.set_controls(ctl.add(seeds=np.arange(walkers), state=state), velocity=[0.0, 1.3])
        eps, pos = [], []
        for _ in range(round(seconds * model.features.fps)):
            eps.append(ctl.current_eps().copy())
            pos.append(ctl.tick(rotations=False).positions)
        eps, pos = np.stack(eps), np.stack(pos) * model.features.units_per_metre  # (T, N, ...)
        d_eps = np.linalg.norm(np.diff(eps, axis=0), axis=-1)  # (T-1, N)
        acc = np.linalg.norm(pos[2:] - 2 * pos[1:-1] + pos[:-2], axis=-1).mean(-1)  # (T-2, N)
        out[mode] = (d_eps, acc)
    boundary = out[Sampling.STEP][0] > 1e-6  # where step sampling changed eps
    b_acc = boundary[:-1]
    return {mode: {"eps_jump_at_step": float(d[boundary].mean()), "eps_change_elsewhere": float(d[~boundary].mean()),
                   "pose_accel_at_step_cm": float(a[b_acc].mean()), "pose_accel_elsewhere_cm": float(a[~b_acc].mean())}
            for mode, (d, a) in out.items()}
