"""`vinn train`: the paper's section 4.2 (Adam, cosine decay with warm restarts, dropout)."""
from __future__ import annotations

import csv
import json
import math
import re
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import ModelConfig
from ..data.dataset import Dataset
from ..nets.checkpoint import save_checkpoint
from ..nets.network import PhaseFunctionedNetwork
from . import distributed
from .distributed import Ranks

CURVE_FIELDS = ("epoch", "train_loss", "val_loss", "lr", "seconds", "samples_per_s", "sigma")


def split_by_clip(clip: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation indices: whole clips (with their mirrored copies) go to one side."""
    clips = np.unique(clip)
    rng = np.random.default_rng(seed)
    val_clips = rng.choice(clips, size=max(1, int(round(len(clips) * fraction))), replace=False)
    is_val = np.isin(clip, val_clips)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def oversampled(tr: np.ndarray, data: Dataset, repeats: dict[str, int]) -> np.ndarray:
    """The training pairs with those of clips whose name matches a pattern repeated."""
    if not repeats:
        return tr
    names = np.asarray(data.meta["clips"], dtype=object)[data.clip[tr]]
    extra = []
    for pattern, times in repeats.items():
        hit = np.array([re.search(pattern, n) is not None for n in names], bool)
        extra += [tr[hit]] * max(0, int(times) - 1)
    return np.concatenate([tr, *extra])


def normalised(data: Dataset) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    s = data.meta["stats"]
    x = (data.x - np.asarray(s["x_mean"], np.float32)) / np.asarray(s["x_std"], np.float32)
    y = (data.y - np.asarray(s["y_mean"], np.float32)) / np.asarray(s["y_std"], np.float32)
    return torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(data.phase)


class TakeCodes(torch.nn.Module):
    """One latent per take, q(z | take) = N(mu, sigma^2): the take's own way of moving
    (cadence, step length, arm swing, posture) that x does not explain. Regularised by a
    KL to N(0, I); a controller draws an avatar's code from the learned codes' spread."""

    def __init__(self, takes: int, dim: int, coded: torch.Tensor | None = None):
        super().__init__()
        self.mu = torch.nn.Parameter(torch.zeros(takes, dim))
        self.log_sigma = torch.nn.Parameter(torch.full((takes, dim), -1.0))
        # takes without a code of their own (the standing gestures): theirs is drawn from
        # N(0, I) afresh for every pair, so that a code can never stand for a gesture (the
        # condition must), and standing is seen with every code an avatar may draw
        self.register_buffer("coded", torch.ones(takes, dtype=torch.bool) if coded is None else coded)

    def sample(self, take: torch.Tensor, gen: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Codes for these pairs' takes, and their KL to N(0, I) (summed over the code)."""
        mu, ls = self.mu[take], self.log_sigma[take]
        free = ~self.coded[take]
        mu, ls = torch.where(free[:, None], 0.0, mu), torch.where(free[:, None], 0.0, ls)
        z = mu + ls.exp() * torch.randn(mu.shape, generator=gen)
        kl = 0.5 * (mu.square() + (2 * ls).exp() - 2 * ls - 1).sum(-1)
        return z, kl

    def spread(self, takes: np.ndarray) -> dict:
        """Mean and Cholesky factor of the codes of these (training) takes, mixture moments:
        a run-time avatar's code is mean + L n, n ~ N(0, I)."""
        takes = takes[self.coded[takes].numpy()]
        mu, var = self.mu.detach()[takes].double(), (2 * self.log_sigma.detach()[takes]).exp().double()
        cov = torch.cov(mu.T) + torch.diag(var.mean(0)) if len(mu) > 1 else torch.diag(var.mean(0))
        return {"mean": mu.mean(0).tolist(), "chol": torch.linalg.cholesky(cov).tolist()}


def style_spreads(module: TakeCodes, data: Dataset, pairs: np.ndarray, skip: str = "", per_style: bool = True) -> dict:
    """All codes' spread, and each style's: the mean of its own codes, and about it their
    spread pooled over the styles (a thin style's few codes estimate a spread poorly) plus
    its codes' own variance. A run-time avatar draws from its style's (code_spreads): the
    codes its network has seen that style with. Clips matching `skip`
    (TrainConfig.code_spread_skip) are left out."""
    from ..config import feature_config_from_dict
    names = feature_config_from_dict(data.meta["features"]).styles
    if skip:
        drawn = np.array([re.search(skip, Path(n).stem) is None for n in data.meta["clips"]])
        pairs = pairs[drawn[data.clip[pairs]]]
    if not per_style:
        return module.spread(np.unique(data.take[pairs]))
    style = np.argmax(data.x[:, data.x_layout.slice("style")][pairs], 1)
    coded = module.coded.numpy()
    takes = {n: [int(i) for i in np.unique(data.take[pairs[style == k]]) if coded[i]] for k, n in enumerate(names)}
    groups = {n: t for n, t in takes.items() if t}
    mu, var = module.mu.detach().double(), (2 * module.log_sigma.detach()).exp().double()
    dev = torch.cat([mu[t] - mu[t].mean(0) for t in groups.values()])
    within = dev.T @ dev / max(len(dev) - len(groups), 1)
    return {**module.spread(np.unique(data.take[pairs])),
            "styles": {n: {"mean": mu[t].mean(0).tolist(),
                           "chol": torch.linalg.cholesky(within + torch.diag(var[t].mean(0))).tolist()}
                       for n, t in groups.items()}}


def coded_takes(data: Dataset) -> torch.Tensor:
    """Which takes learn a code: those of contents without a gesture."""
    from ..config import feature_config_from_dict
    from ..data.features import parse_name
    cfg = feature_config_from_dict(data.meta["features"])
    gesture = [bool(cfg.content_gestures.get(parse_name(Path(c).stem, cfg)[0] or "", ())) for c in data.meta["clips"]]
    coded = torch.ones(int(data.take.max()) + 1, dtype=torch.bool)
    for clip, g in enumerate(gesture):
        if g:
            coded[2 * clip: 2 * clip + 2] = False
    return coded


def kl_term(stats: list) -> torch.Tensor:
    """KL(N(mu, sigma) || N(0, 1)) per unit, averaged: the optional extra objective (TrainConfig.kl_weight)."""
    total = 0.0
    for mu, sigma in stats:
        var = sigma.float().square().clamp_min(1e-8)
        total = total + 0.5 * (mu.float().square() + var - var.log() - 1).mean()
    return total / max(1, len(stats))


def loss_fn(net: PhaseFunctionedNetwork, x, y, phase, cfg: ModelConfig, gen=None, codes=None):
    """MSE on normalised outputs (the paper), plus the optional KL term; and mean |sigma|.
    `codes` (column slice, take codes, takes of the pairs) fills x's take code."""
    code_kl = None
    if codes is not None:
        cols, module, take = codes
        z, code_kl = module.sample(take, gen)
        x = torch.cat([x[:, :cols.start], z, x[:, cols.stop:]], 1)
    eps = net.sample_eps(len(x), gen)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.train.bf16):
        out, stats = net(x, phase, eps, return_stats=True)
    loss = (out.float() - y).square().mean()
    if cfg.train.kl_weight and stats:
        loss = loss + cfg.train.kl_weight * kl_term(stats)
    if code_kl is not None and cfg.train.code_kl_weight:
        loss = loss + cfg.train.code_kl_weight * code_kl.mean()
    return loss, [float(s.detach().float().abs().mean()) for _, s in stats]


@torch.no_grad()
def evaluate(net: PhaseFunctionedNetwork, x, y, phase, cfg: ModelConfig, batch: int = 4096) -> float:
    """Validation MSE with eps drawn as in training (fixed seed) and dropout off."""
    net.eval()
    gen = torch.Generator().manual_seed(1234)
    tot = 0.0
    for i in range(0, len(x), batch):
        loss, _ = loss_fn(net, x[i:i + batch], y[i:i + batch], phase[i:i + batch],
                       _mse_only(cfg), gen)
        tot += float(loss) * len(x[i:i + batch])
    net.train()
    return tot / max(1, len(x))


def _mse_only(cfg: ModelConfig) -> ModelConfig:
    return replace(cfg, train=replace(cfg.train, kl_weight=0.0))


def lr_at(epoch_float: float, cfg: ModelConfig) -> float:
    """Cosine decay with warm restarts at cfg.train.restart_epochs (T_0 = 10, T_mult = 2)."""
    starts = (0.0,) + tuple(float(e) for e in cfg.train.restart_epochs)
    start = max(s for s in starts if s <= epoch_float)
    nxt = [s for s in starts if s > start]
    length = (nxt[0] if nxt else start + 2 * (start - max([s for s in starts if s < start] or [0.0]))) - start
    length = length or float(cfg.train.epochs)
    return cfg.train.lr * 0.5 * (1 + math.cos(math.pi * (epoch_float - start) / length))


def _load_state(path: Path, net, opt, gen: torch.Generator, codes=None) -> tuple[int, list[dict]]:
    """Resume: the network, optimiser and sampler as after the last finished epoch."""
    st = torch.load(path, weights_only=False)
    net.load_state_dict(st["net"])
    if codes is not None:
        codes.load_state_dict(st["codes"])
    opt.load_state_dict(st["opt"])
    gen.set_state(st["gen"])
    return st["epoch"], st["rows"]


def _save_state(path: Path, net, opt, gen: torch.Generator, rows: list[dict], codes=None) -> None:
    """Written aside and renamed, so that a stop mid-write leaves the previous state."""
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "gen": gen.get_state(),
                "epoch": len(rows), "rows": rows, "codes": None if codes is None else codes.state_dict()},
               path.with_suffix(".tmp"))
    path.with_suffix(".tmp").replace(path)


def _epoch(net, opt, gen: torch.Generator, x, y, phase, tr: np.ndarray, epoch: int, cfg: ModelConfig,
           progress: bool, deadline: float | None, codes=None, ranks: Ranks = Ranks(),
           noise: torch.Generator | None = None) -> tuple[float, int, list]:
    """One pass over the training pairs in a fresh order (or up to the deadline): the summed
    loss, the batches taken and mean |sigma| every 50 batches. Under torchrun every process
    draws the same order (`gen`) and takes its share of each batch, its noise its own."""
    bs = cfg.train.batch_size
    steps = len(tr) // bs
    perm = torch.from_numpy(tr)[torch.randperm(len(tr), generator=gen)]
    noise = gen if noise is None else noise
    params = [p for g in opt.param_groups for p in g["params"]]
    tot, sig = 0.0, []
    bar = tqdm(range(steps), desc=f"{cfg.name} epoch {epoch + 1}/{cfg.train.epochs}",
               disable=not progress or not ranks.main, unit="batch", mininterval=2.0)
    for b in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(epoch + b / steps, cfg) * g.get("lr_scale", 1.0)
        idx = perm[b * bs:(b + 1) * bs][ranks.rank::ranks.size]
        take = None if codes is None else (codes[0], codes[1], codes[2][idx])
        loss, s = loss_fn(net, x[idx], y[idx], phase[idx], cfg, noise, take)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        distributed.average_gradients(params, ranks)
        opt.step()
        tot += float(loss.detach())
        if b % 50 == 0:
            if s:
                sig.append(s)
            bar.set_postfix(loss=f"{tot / (b + 1):.4f}")
        if deadline is not None and _past(deadline, ranks):
            return tot, b + 1, sig
    return tot, steps, sig


def _past(deadline: float, ranks: Ranks) -> bool:
    """Whether the wall-time budget is spent, as rank 0's clock says."""
    return distributed.rank0_says(time.time() > deadline, ranks)


def train(cfg: ModelConfig, data: Dataset, out: str | Path, resume: bool = False,
          progress: bool = True, max_epochs: int | None = None, max_seconds: float | None = None,
          log=print) -> dict:
    """Train, checkpointing every epoch to `out` (resumable); returns the last curve row.

    `max_seconds` ends training mid-epoch once that much time has passed (for
    comparisons at equal wall time). Under `torchrun` the processes share each global batch
    (training.distributed) and rank 0 validates, logs and writes."""
    ranks = distributed.setup()
    if cfg.train.batch_size % ranks.size:
        raise ValueError(f"batch_size {cfg.train.batch_size} does not split over {ranks.size} processes")
    log = log if ranks.main else (lambda *_: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.train.seed)
    x, y, phase = normalised(data)
    tr, va = split_by_clip(data.clip, cfg.train.validation_fraction, cfg.train.seed)
    seen = tr
    tr = oversampled(tr, data, cfg.train.oversample)
    net = PhaseFunctionedNetwork(x.shape[1], y.shape[1], cfg.network)
    groups = [{"params": list(net.parameters())}]
    code_cols = dict(data.x_layout.groups).get("code", 0) and data.x_layout.slice("code")
    codes = None
    if code_cols:
        module = TakeCodes(int(data.take.max()) + 1, code_cols.stop - code_cols.start, coded_takes(data))
        groups.append({"params": list(module.parameters()), "lr_scale": cfg.train.code_lr_scale})
        codes = (code_cols, module, torch.from_numpy(data.take))
    opt = torch.optim.Adam(groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, fused=True)
    gen = torch.Generator().manual_seed(cfg.train.seed)
    start_epoch, rows = 0, []
    state_path = out / "train_state.pt"
    if resume and state_path.exists():
        start_epoch, rows = _load_state(state_path, net, opt, gen, codes and codes[1])
        log(f"resuming {cfg.name} after epoch {start_epoch}")
    meta_extra = {"split": {"train_pairs": int(len(seen)), "pairs_per_epoch": int(len(tr)), "val_pairs": int(len(va)),
                            "val_clips": sorted({data.meta["clips"][c] for c in np.unique(data.clip[va])})}}
    last_epoch = min(cfg.train.epochs, max_epochs or cfg.train.epochs)
    xv, yv, pv = x[va], y[va], phase[va]
    deadline = None if max_seconds is None else time.time() + max_seconds
    for epoch in range(start_epoch, last_epoch):
        net.train()
        t0 = time.time()
        noise = (
            None if ranks.size == 1 else torch.Generator().manual_seed(cfg.train.seed + 1 + ranks.rank + 1000 * epoch)
        )
        tot, steps, sig = _epoch(net, opt, gen, x, y, phase, tr, epoch, cfg, progress, deadline, codes, ranks, noise)
        secs = time.time() - t0
        train_loss = distributed.mean(tot / max(1, steps), ranks)
        if not ranks.main:
            distributed.barrier(ranks)  # rank 0 validates and writes
            if deadline is not None and _past(deadline, ranks):
                break
            continue
        row = {"epoch": epoch + 1, "train_loss": train_loss,
               "val_loss": evaluate(net, xv, yv, pv, cfg), "lr": opt.param_groups[0]["lr"],
               "seconds": round(secs, 2), "samples_per_s": round(steps * cfg.train.batch_size / secs, 1),
               "sigma": [round(float(v), 5) for v in np.mean(sig, 0)] if sig else []}
        rows.append(row)
        log(f"{cfg.name} epoch {epoch + 1}: train {row['train_loss']:.4f} val {row['val_loss']:.4f} "
            f"{row['samples_per_s']:.0f} samples/s" + (f" sigma {row['sigma']}" if sig else ""))
        spread = {} if codes is None else {
            "take_code": style_spreads(codes[1], data, seen, cfg.train.code_spread_skip,
                                       cfg.train.style_code_spreads)}
        save_checkpoint(out, cfg.name, cfg, net, data.meta, {**meta_extra, "epochs_trained": epoch + 1,
                                                             "curve": rows, **spread})
        _save_state(state_path, net, opt, gen, rows, codes and codes[1])
        write_curve(out, rows)
        distributed.barrier(ranks)
        if deadline is not None and _past(deadline, ranks):
            log(f"{cfg.name}: stopped after {max_seconds + time.time() - deadline:.0f} s, in epoch {epoch + 1}")
            break
    if ranks.size > 1:
        params = [p for g in groups for p in g["params"]]
        log(f"{cfg.name}: {ranks.size} processes, parameters at most "
            f"{distributed.largest_difference(params, ranks):.3g} from rank 0's")
        distributed.teardown(ranks)
    return rows[-1] if rows else {}


def write_curve(out: Path, rows: list[dict], fields: tuple[str, ...] = CURVE_FIELDS) -> None:
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({**r, **({"sigma": json.dumps(r["sigma"])} if "sigma" in r else {})})
    plot_curve(out / "curve.png", rows)


def plot_curve(path: Path, rows: list[dict]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 2 if rows and rows[0].get("sigma") else 1, figsize=(10, 4), squeeze=False)
    ax = axes[0, 0]
    ax.plot(ep, [r["train_loss"] for r in rows], label="train")
    ax.plot(ep, [r["val_loss"] for r in rows], label="validation")
    ax.set_xlabel("epoch"), ax.set_ylabel("normalised MSE"), ax.set_yscale("log"), ax.legend()
    if axes.shape[1] > 1:
        ax = axes[0, 1]
        sig = np.array([r["sigma"] for r in rows])
        for k in range(sig.shape[1]):
            ax.plot(ep, sig[:, k], label=f"variational layer {k + 1}")
        ax.set_xlabel("epoch"), ax.set_ylabel("mean |sigma|"), ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
