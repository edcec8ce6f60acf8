"""Distillation (`vinn train` with a config's `train.teacher`): a crowd network that learns a
VINN's run-time outputs (vinn/nets/distilled.py).

A pair is a state, its phase, a take code drawn from the teacher's spread and a fresh eps;
its target is the teacher's run-time pass on the same (the default layout and dtype, as
an avatar on it would get). The states are the capture's and, from the second epoch on,
those the student itself visits when the controller drives it through the steering plans
and random commands (DAgger, Ross et al. 2011): a student's small errors carry it where
the capture never goes, and there the teacher says what to do. Loss: the MSE on
normalised outputs, as training's.
"""
from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import ControllerConfig, ModelConfig
from ..data.dataset import Dataset
from ..motion.rotations import sixd_to_matrix
from ..nets.checkpoint import TrainedModel, save_checkpoint
from ..nets.distilled import DistilledNetwork
from ..runtime.controller import DTYPES, Controller, code_spreads, codes_at, phase_table
from ..runtime.phase_table import run_dtype
from . import steering_report
from .steering_report import Scenario
from .train import _load_state, _save_state, lr_at, split_by_clip, write_curve

CURVE = ("epoch", "train_loss", "val_loss", "val_capture_loss", "rollout_states", "lr", "seconds")


class Teacher:
    """The teacher's outputs (normalised) as an avatar on it gets them."""

    def __init__(self, model: TrainedModel):
        self.model = model
        self.table = phase_table(model, "exact", DTYPES[run_dtype("auto")])
        self.code_means, self.code_chols = code_spreads(model)
        self.code_cols, self.style_cols = model.x_layout.slice("code"), model.x_layout.slice("style")

    def codes(self, x: torch.Tensor, rng: np.random.Generator) -> np.ndarray:
        """Take codes for these (normalised) inputs as the controller draws them: mean + L n
        about each pair's style's codes."""
        style = x[:, self.style_cols].argmax(1).numpy()  # a one-hot stays largest once normalised
        n = rng.standard_normal((len(x), self.code_means.shape[1]), np.float32)
        return codes_at(n, self.code_means, self.code_chols, style)

    def __call__(self, x: torch.Tensor, phase: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.table.forward(x, phase, eps)


class FkGap:
    """The student's own consistency: its normalised outputs' joint positions against the
    forward kinematics (in the root's frame, from its predicted hips) of its 6-D rotations,
    in units of the positions' spread."""

    def __init__(self, model: TrainedModel):
        s, yl = model.stats, model.y_layout
        self.parents = model.skeleton.parents
        self.offsets = model.skeleton.offsets_tensor(torch.float32)
        self.pos, self.rot = yl.slice("joint_pos"), yl.slice("joint_rot")
        self.mean, self.std = s["y_mean"], s["y_std"]

    def __call__(self, out: torch.Tensor) -> torch.Tensor:
        J = len(self.parents)
        y = out * self.std + self.mean
        pos = y[:, self.pos].reshape(-1, J, 3)
        r = sixd_to_matrix(y[:, self.rot].reshape(-1, J, 6))
        grot, fk = [r[:, 0]], [pos[:, 0]]
        for j in range(1, J):
            p = self.parents[j]
            fk.append(fk[p] + (grot[p] @ self.offsets[j][:, None])[..., 0])
            grot.append(grot[p] @ r[:, j])
        spread = self.std[self.pos].reshape(J, 3)
        return ((torch.stack(fk, 1) - pos) / spread).square().mean()


def _data_meta(m: TrainedModel) -> dict:
    """What save_checkpoint takes from a preprocess, as the teacher saved it: the student
    reads and writes the teacher's features, normalised alike (one lod_group)."""
    keys = ("features", "x_layout", "y_layout", "stats", "skeleton", "mirror_reflections")
    return {**{k: m.meta[k] for k in keys}, "summary": m.meta["data_summary"]}


def _wander(teacher: TrainedModel, groups: int, seconds: float, rng: np.random.Generator,
            first_seed: int) -> list[Scenario]:
    """Random commands, a new one every 1 to 3 s, four avatars a group: speeds, velocities
    off the facing, stands, stops, goals, gestures and style changes."""
    f, fps = teacher.features, teacher.features.fps
    top = teacher.speed_limit()
    out = []
    for g in range(groups):
        events, t = [], 0.0
        while t < seconds:
            k = rng.integers(8)
            a = rng.uniform(-math.pi, math.pi)
            if k < 2:
                kw = {"speed": float(rng.uniform(0.3, top)) if rng.random() < 0.85 else 0.0}
            elif k < 4:
                v = rng.uniform(0.3, 2.4)
                kw = {"velocity": [v * math.sin(a), v * math.cos(a)],
                      "facing": float(a + rng.choice([0.0, rng.uniform(-math.pi, math.pi)]))}
            elif k == 4:
                kw = {"gait": str(rng.choice(["stand", "walk", "run"]))}
            elif k == 5:
                kw = {"goal": [float(v) for v in rng.uniform(-5, 5, 2)]}
            elif k == 6 and f.gestures:
                kw = {"gesture": str(rng.choice(f.gestures)), "gesture_seconds": 2.0, "gait": "stand"}
            else:
                kw = {"style": str(rng.choice(f.styles))}
            events.append((round(t * fps), kw))
            t += rng.uniform(1.0, 3.0)
        out.append(Scenario(f"wander {g}", list(range(first_seed + 4 * g, first_seed + 4 * g + 4)),
                            round(seconds * fps), events, styles=[str(s) for s in rng.choice(f.styles, 4)]))
    return out


def rollout_states(student: TrainedModel, teacher: TrainedModel, round_: int, every: int = 3,
                   progress: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The normalised x, phase and eps (float16) of every `every`-th frame of the student
    driven through the steering plans (other seeds each round) and random commands."""
    rng = np.random.default_rng(1000 + round_)
    plans = steering_report.scenarios(teacher, teacher.features.fps)
    for sc in plans:
        sc.seeds = [s + 10_000 * (round_ + 1) for s in sc.seeds]
    plans += _wander(teacher, 128, 20.0, rng, 1_000_000 * (round_ + 1))
    ctl = Controller(student, ControllerConfig())
    for sc in plans:
        sc.rows = ctl.add(seeds=sc.seeds, styles=sc.styles)
    seen, frame = [], [0]

    def recording(x, phase, eps):
        if frame[0] % every == 0:
            seen.append((x.copy(), phase.copy(), eps.astype(np.float16)))

    ctl.tap = recording  # the controller's own pass, its inputs kept on the way
    total = max(sc.frames for sc in plans)
    for t in tqdm(range(total), desc=f"rollouts {round_ + 1}", unit="frame", disable=not progress, mininterval=2.0):
        frame[0] = t
        for sc in plans:
            for at, kw in sc.events:
                if at == t:
                    ctl.set_controls(sc.rows, **kw)
        ctl.tick(rotations=False)
    return tuple(np.concatenate(v) for v in zip(*seen))


def _pairs(teacher: Teacher, x: torch.Tensor, phase: torch.Tensor, eps: torch.Tensor | None,
           rng: np.random.Generator, gen: torch.Generator) -> tuple:
    """A batch's inputs and the teacher's targets: capture states (eps None) get take codes
    drawn as the controller draws them; eps is fresh where none came with the state (or
    the student draws none: it learns the teacher's mean over eps)."""
    if eps is None:
        x = x.clone()
        x[:, teacher.code_cols] = torch.from_numpy(teacher.codes(x, rng).astype(np.float32))
    width = teacher.model.net.eps_dim
    eps = eps.float() if eps is not None and eps.shape[1] == width else torch.randn(len(x), width, generator=gen)
    return x, phase, eps, teacher(x, phase, eps)


def _validate(net: DistilledNetwork, teacher: Teacher, x, y, phase, batch: int = 4096) -> tuple[float, float]:
    """MSE against the teacher and against the capture, on held-out clips (fixed draws)."""
    rng, gen = np.random.default_rng(1234), torch.Generator().manual_seed(1234)
    net.eval()
    to_t, to_y, n = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb, pb, eb, tb = _pairs(teacher, x[i:i + batch], phase[i:i + batch], None, rng, gen)
            out = net(xb, pb, eb)
            to_t += float((out - tb).square().sum())
            to_y += float((out - y[i:i + batch]).square().sum())
            n += out.numel()
    return to_t / n, to_y / n


def distill(cfg: ModelConfig, data: Dataset, teacher_model: TrainedModel, out: str | Path, resume: bool = False,
            progress: bool = True, max_epochs: int | None = None, log=print) -> dict:
    """Train cfg's distilled network on teacher_model's outputs, checkpointing every epoch
    to `out` (resumable); returns the last curve row."""
    if cfg.network.eps_rank and cfg.network.eps_width != teacher_model.net.eps_dim:
        raise ValueError(f"network.eps_width is {cfg.network.eps_width}, but {teacher_model.name} draws eps of "
                         f"{teacher_model.net.eps_dim}: an avatar gets the same eps on both only at that width")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.train.seed)
    teacher = Teacher(teacher_model)
    s = teacher_model.stats
    x = (torch.from_numpy(data.x) - s["x_mean"]) / s["x_std"]
    y = (torch.from_numpy(data.y) - s["y_mean"]) / s["y_std"]
    phase = torch.from_numpy(data.phase)
    tr, va = split_by_clip(data.clip, cfg.train.validation_fraction, cfg.train.seed)
    net = DistilledNetwork(x.shape[1], y.shape[1], cfg.network)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    gen = torch.Generator().manual_seed(cfg.train.seed)
    start, rows = 0, []
    state_path = out / "train_state.pt"
    if resume and state_path.exists():
        start, rows = _load_state(state_path, net, opt, gen)
        log(f"resuming {cfg.name} after epoch {start}")
    meta = _data_meta(teacher_model)
    extra = {"take_code": teacher_model.meta["take_code"], "distilled_from": teacher_model.name,
             "about": f"The default's outputs learnt by a plain network ({net.flops_per_frame() / 1e6:.2f} MFLOP "
                      f"per avatar-frame against {teacher_model.flops_per_frame() / 1e6:.1f}; docs/crowd.md)"}
    weights = torch.ones(y.shape[1])
    for group, w in cfg.train.output_weights.items():
        weights[teacher_model.y_layout.slice(group)] = w
    fk = FkGap(teacher_model) if cfg.train.fk_weight else None
    pool = None
    for epoch in range(start, min(cfg.train.epochs, max_epochs or cfg.train.epochs)):
        t0 = time.time()
        if epoch > 0 and cfg.train.rollout_share > 0:  # the student as it stands now drives
            student = TrainedModel(
                cfg.name,
                cfg,
                teacher_model.features,
                teacher_model.skeleton,
                copy.deepcopy(net).eval(),
                teacher_model.x_layout,
                teacher_model.y_layout,
                teacher_model.stats,
                {**teacher_model.meta, "name": cfg.name},
            )
            pool = rollout_states(student, teacher_model, epoch, progress=progress)
        loss = _epoch(net, opt, teacher, x, phase, tr, pool, epoch, cfg, gen, progress, weights, fk)
        val_t, val_y = _validate(net, teacher, x[va], y[va], phase[va])
        rows.append({"epoch": epoch + 1, "train_loss": loss, "val_loss": val_t, "val_capture_loss": val_y,
                     "rollout_states": 0 if pool is None else len(pool[0]), "lr": opt.param_groups[0]["lr"],
                     "seconds": round(time.time() - t0, 1)})
        log(f"{cfg.name} epoch {epoch + 1}: train {loss:.5f} val (teacher) {val_t:.5f} val (capture) {val_y:.4f}")
        save_checkpoint(out, cfg.name, cfg, net, meta, {**extra, "epochs_trained": epoch + 1, "curve": rows})
        _save_state(state_path, net, opt, gen, rows)
        write_curve(out, rows, CURVE)
    return rows[-1] if rows else {}


def _epoch(net: DistilledNetwork, opt, teacher: Teacher, x, phase, tr: np.ndarray, pool, epoch: int,
           cfg: ModelConfig, gen: torch.Generator, progress: bool, weights: torch.Tensor,
           fk: FkGap | None) -> float:
    """One pass over the capture's training states, with rollout states mixed in at
    cfg.train.rollout_share of each batch: the mean loss (outputs weighted, and the
    student's FK gap where fk is given)."""
    bs = cfg.train.batch_size
    rng = np.random.default_rng(cfg.train.seed + epoch)
    n_roll = 0 if pool is None else round(bs * cfg.train.rollout_share)
    steps = len(tr) // (bs - n_roll)
    perm = torch.from_numpy(tr)[torch.randperm(len(tr), generator=gen)]
    net.train()
    tot = 0.0
    bar = tqdm(range(steps), desc=f"{cfg.name} epoch {epoch + 1}/{cfg.train.epochs}", disable=not progress,
               unit="batch", mininterval=2.0)
    for b in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(epoch + b / steps, cfg)
        idx = perm[b * (bs - n_roll):(b + 1) * (bs - n_roll)]
        xb, pb, eb, tb = _pairs(teacher, x[idx], phase[idx], None, rng, gen)
        if n_roll:
            r = rng.integers(len(pool[0]), size=n_roll)
            rx, rp, re_ = (torch.from_numpy(v[r]) for v in pool)
            rx, rp, re_, rt = _pairs(teacher, rx, rp, re_, rng, gen)
            xb, pb, eb, tb = torch.cat([xb, rx]), torch.cat([pb, rp]), torch.cat([eb, re_]), torch.cat([tb, rt])
        out = net(xb, pb, eb)
        loss = ((out - tb).square() * weights).mean()
        if fk is not None:
            loss = loss + cfg.train.fk_weight * fk(out)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        tot += float(loss.detach())
        if b % 50 == 0:
            bar.set_postfix(loss=f"{tot / (b + 1):.5f}")
    return tot / max(1, steps)
