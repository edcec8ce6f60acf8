"""Benchmarks that print figures (not tests): training throughput, the engine tick, and the
network's run-time pass in parts."""
from __future__ import annotations

import itertools
import statistics
import time
from contextlib import contextmanager

import numpy as np
import torch
from tqdm import tqdm

from ..config import ControllerConfig, NetworkConfig
from ..nets.checkpoint import TrainedModel
from ..nets.network import PhaseFunctionedNetwork
from ..runtime import rows
from ..runtime.controller import Controller
from ..runtime.phase_table import run_dtype, stacked


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _cases(desc: str, *axes) -> tqdm:
    """Every combination of the axes, with a progress bar on stderr (stdout keeps the figures)."""
    return tqdm(list(itertools.product(*axes)), desc=desc, leave=False)


def train_throughput(
    n_in: int = 217,
    n_out: int = 284,
    batches=(32, 256),
    dtypes=("fp32", "bf16"),
    seconds: float = 5.0,
    pairs_per_epoch: int = 498_500,
    cfg: NetworkConfig | None = None,
) -> list[dict]:
    """Samples per second of a full training step (forward, backward, fused Adam)."""
    out = []
    for dt, bs in _cases("bench train", dtypes, batches):
        net = PhaseFunctionedNetwork(n_in, n_out, cfg or NetworkConfig())
        opt = torch.optim.Adam(net.parameters(), lr=1e-4, fused=True)
        x, y = torch.randn(bs, n_in), torch.randn(bs, n_out)
        ph = torch.rand(bs) * 6.28

        def step():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dt == "bf16"):
                o = net(x, ph, net.sample_eps(bs))
            loss = (o.float() - y).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        for _ in range(3):
            step()
        times = []
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            t = time.perf_counter()
            step()
            times.append(time.perf_counter() - t)
        sps = bs / statistics.median(times)
        out.append({"dtype": dt, "batch": bs, "samples_per_s": round(sps, 1),
                    "epoch_s": round(pairs_per_epoch / sps, 1)})
    return out


def _seconds(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _timed(fn, min_calls: int, seconds: float) -> list[float]:
    out = []
    t_end = time.perf_counter() + seconds
    while len(out) < min_calls or time.perf_counter() < t_end:
        out.append(_seconds(fn))
    return out


def _interleaved(fns: dict, min_calls: int, seconds: float, gap_s: float = 0.0,
                 block: int = 1) -> dict[str, list[float]]:
    """Each function in turn, round after round, so that every figure (and their ratios)
    sees the same machine; with `gap_s`, the machine idle that long before each call (as a
    real-time server is between its ticks). With `block`, each function runs that many
    calls in a row and the first of them is left out: the calls after it no longer pay for
    the previous runner's threads, which spin on after its call."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    t_end = time.perf_counter() + seconds
    while len(next(iter(out.values()))) < min_calls or time.perf_counter() < t_end:
        for k, fn in fns.items():
            for call in range(block):
                if gap_s:
                    time.sleep(gap_s)
                t = _seconds(fn)
                if call or block == 1:
                    out[k].append(t)
    return out


def engine(model: TrainedModel, avatars=(1, 10, 100, 1000, 5000), dtypes=("fp32", "bf16"),
           phase_function: str = "exact", seconds: float = 2.0, loop_max: int = 50) -> list[dict]:
    """Whole controller ticks, the bare network in the same run, and one-at-a-time stepping."""
    results = []
    for dt, n in _cases(f"bench engine ({phase_function})", dtypes, avatars):
        cfg = ControllerConfig(phase_function=phase_function, dtype=dt)
        ctl = _crowd(model, cfg, n)
        x, ph, eps = ctl._inputs().copy(), ctl.state["phase"].copy(), ctl.current_eps()
        ticks, net = _interleaved({"tick": ctl.tick, "net": lambda: ctl.network(x, ph, eps)}, 10, seconds).values()
        k = min(n, loop_max)
        singles = [Controller(model, cfg) for _ in range(k)]
        for c in singles:
            c.set_controls(c.add(seeds=[0]), velocity=[0.0, 1.3])
            c.tick()
        loop = _timed(lambda: [c.tick() for c in singles], 3, seconds / 2)
        med = statistics.median(ticks)
        results.append({
            "avatars": n, "dtype": run_dtype(dt), "phase_function": phase_function,
            "frames_per_s": round(n / med, 1),
            "network_frames_per_s": round(n / statistics.median(net), 1),
            "ratio": round(statistics.median(net) / med, 3),
            "loop_frames_per_s": round(k / statistics.median(loop), 1),
            "p50_ms": round(1000 * med, 3), "p99_ms": round(1000 * float(np.percentile(ticks, 99)), 3),
            "rss_mb": round(_rss_mb(), 1)})
    return results


def peers(model: TrainedModel, onnx_path, avatars=(1, 100, 1000, 5000), seconds: float = 2.0,
          threads: int = 2, runners: tuple[str, ...] | None = None, gap_s: float = 0.0,
          block: int = 1) -> list[dict]:
    """The engine's tick and its bare network beside the same network exported to ONNX and
    run by ONNX Runtime and by OpenVINO, and PyTorch eager, interleaved in one process at
    each crowd size; and a large GEMM in fp32 and bf16 as the machine's practical peak.
    The peers get `threads` threads; the engine runs as it serves (its two halves).
    `runners`: only those whose names start so (the company a call keeps changes it);
    `block`: each runner that many calls in a row (_interleaved)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    names = {i.name for i in sess.get_inputs()}
    vino, precision = None, ""
    try:
        import openvino as ov
        vino = ov.Core().compile_model(str(onnx_path), "CPU", {"INFERENCE_NUM_THREADS": threads})
        hint = vino.get_property("INFERENCE_PRECISION_HINT")
        precision = getattr(hint, "get_type_name", lambda: str(hint))()
    except ImportError:
        pass
    flops, net, out = model.net.flops_per_frame(), model.net.eval(), []

    def eager(x, ph, eps):
        with _torch_threads(threads), torch.no_grad():
            net(torch.from_numpy(x), torch.from_numpy(ph), torch.from_numpy(eps) if net.stochastic else None)

    for (n,) in _cases("bench peers", avatars):
        ctl = _crowd(model, ControllerConfig(), n)
        x, ph, eps_all = ctl._inputs().copy(), ctl.state["phase"].astype(np.float32), ctl.current_eps()
        eps = np.ascontiguousarray(eps_all[:, :max(net.eps_dim, 1)], np.float32)
        feed = {k: v for k, v in (("x", x), ("phase", ph), ("eps", eps)) if k in names}
        runs = {"engine tick": ctl.tick, "engine network": lambda: ctl.network(x, ph, eps_all),
                "onnxruntime": lambda: sess.run(None, feed), "pytorch eager": lambda: eager(x, ph, eps)}
        if vino is not None:
            request = vino.create_infer_request()
            runs[f"openvino ({precision})"] = lambda: request.infer(feed)
        if runners:
            runs = {k: f for k, f in runs.items() if k.startswith(runners)}
        times = {k: statistics.median(v) for k, v in _interleaved(runs, 5, seconds, gap_s, block).items()}
        best = max(n / t for t in times.values())
        out += [{"avatars": n, "runner": k, "ms": round(1000 * t, 3), "avatar_frames_per_s": round(n / t, 1),
                 "gflop_per_s": round(flops * n / t / 1e9, 1), "of_best": round(n / t / best, 3)}
                for k, t in times.items()]
    for dtype in (torch.float32, torch.bfloat16):
        a = torch.randn(2048, 2048).to(dtype)
        with _torch_threads(threads):
            t = statistics.median(_timed(lambda: a @ a, 5, seconds / 2))
        out.append({"avatars": "", "runner": f"GEMM 2048^3 {str(dtype).split('.')[1]} (peak)", "ms": round(1000 * t, 3),
                    "avatar_frames_per_s": "", "gflop_per_s": round(2 * 2048 ** 3 / t / 1e9, 1), "of_best": ""})
    return out


def tiers(models: list[TrainedModel], avatars=(1, 100, 1000, 5000), seconds: float = 2.0) -> list[dict]:
    """The levels of detail side by side: whole ticks of a walking crowd on each model,
    interleaved at each size (so their ratios see the same machine), as served (dtype auto)."""
    out = []
    for (n,) in _cases("bench tiers", avatars):
        ctls = {m.name: _crowd(m, ControllerConfig(), n) for m in models}
        times = {
            k: statistics.median(v) for k, v in _interleaved({k: c.tick for k, c in ctls.items()}, 5, seconds).items()
        }
        first = times[models[0].name]
        out += [{"avatars": n, "model": m.name, "mflop_per_frame": round(m.flops_per_frame() / 1e6, 2),
                 "ms": round(1000 * times[m.name], 3), "avatar_frames_per_s": round(n / times[m.name], 1),
                 "x_first": round(first / times[m.name], 2)} for m in models]
    return out


@contextmanager
def _torch_threads(n: int):
    """PyTorch on n threads inside (a peer's share of the cores), as before after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _crowd(model: TrainedModel, cfg: ControllerConfig, n: int) -> Controller:
    """n avatars walking, out of step as a real crowd is (the phase tables see every bin),
    after a few ticks."""
    ctl = Controller(model, cfg)
    ctl.set_controls(ctl.add(seeds=np.arange(n)), velocity=[0.0, 1.3])
    ctl.state["phase"][:] = np.random.default_rng(0).uniform(0, 2 * np.pi, n)
    for _ in range(3):
        ctl.tick()
    return ctl


def _crowd_pass_inputs(model: TrainedModel, n: int) -> tuple[list[torch.Tensor], Controller, tuple]:
    """A crowd of n: the input of each of the exact bf16 pass's three products, its
    controller, and the pass's arguments."""
    ctl = _crowd(model, ControllerConfig(phase_function="exact"), n)
    args = (torch.from_numpy(ctl._inputs().copy()), torch.from_numpy(ctl.state["phase"].copy()),
            torch.from_numpy(ctl.current_eps()))
    inputs: list[torch.Tensor] = []
    ctl.table.forward(*args, inputs=inputs)
    return inputs, ctl, args


def _int8_rows(a: torch.Tensor) -> torch.Tensor:
    """Rows quantised one by one (symmetric, to 127), so that a row's codes are its own."""
    scale = a.float().abs().amax(1, keepdim=True).clamp_min(1e-12) / 127
    return torch.round(a.float() / scale).to(torch.int8)


def _same_bits(f, a: torch.Tensor, sizes=(1, 31, 100, 500)) -> bool:
    """Whether each row's result is the same computed in batches of `sizes` as in the whole one."""
    full = f(a)
    for size in sizes:
        for lo in range(0, min(len(a), 4 * size), size):
            if not torch.equal(f(a[lo:lo + size].contiguous()), full[lo:lo + size]):
                return False
    return True


def products(model: TrainedModel, avatars: int = 2000, seconds: float = 1.0) -> list[dict]:
    """The exact bf16 pass for a crowd out of step, in parts: the whole pass, and each
    layer's product as shipped and its alternatives, each with whether it keeps a row's bits
    whatever its batch. Shipped: oneDNN, weights packed once for a batch of one, on one
    PyTorch thread per half of the rows (vinn/runtime/rows.py); the alternatives run their halves
    the same way, but for oneDNN's own threads (the code before). int8 (rows and weight
    columns quantised one by one, torch._int_mm) is timed for its product alone."""
    inputs, ctl, args = _crowd_pass_inputs(model, avatars)
    mk, half = torch.ops.mkldnn, max(avatars // 2, 1)
    with rows.cores(True):
        whole = _timed(lambda: ctl.table.forward(*args), 5, seconds)
    out, total = [], 0.0
    for i, (layer, a) in enumerate(zip(model.net.layers, inputs)):
        w = stacked(layer.weight.detach(), layer.bias.detach())
        wb, packed = w.to(torch.bfloat16), mk._reorder_linear_weight(w.t().contiguous().to(torch.bfloat16), half)
        wq = torch.round(w / (w.abs().amax(0).clamp_min(1e-12) / 127)).to(torch.int8)
        shipped = ctl.table.tables[i][0]
        variants = {  # name: (row-wise product, its input, whether rows.py cuts the rows)
            "bf16 packed for 1 row (shipped)": (shipped, a, True),
            "the same on oneDNN's threads (before)": (shipped, a, False),
            f"bf16 packed for {half} rows": (lambda x: mk._linear_pointwise(x, packed, None, "none", [], ""), a, True),
            "bf16 plain": (lambda x: x @ wb, a, True),
            "fp32": (lambda x: x @ w, a.float(), True),
            "int8 rows x columns": (lambda x: torch._int_mm(x, wq), _int8_rows(a).contiguous(), True),
        }
        for name, (fn, x, cut) in variants.items():
            run = (lambda x, fn=fn: _on_cores(fn, x)) if cut else fn
            ms = 1000 * statistics.median(_timed(lambda: run(x), 5, seconds))
            total += ms if name.endswith("(shipped)") else 0.0
            out.append({"layer": i, "product": name, "shape": f"{a.shape[0]}x{w.shape[0]}x{w.shape[1]}",
                        "ms": round(ms, 3), "gflop_per_s": round(2 * x.shape[0] * w.numel() / ms / 1e6),
                        "same_bits": _same_bits(run, x)})
    pass_ms = 1000 * statistics.median(whole)
    out.append({"layer": "all", "product": "whole pass (shipped)", "shape": f"{avatars} rows",
                "ms": round(pass_ms, 3), "gflop_per_s": "", "same_bits": ""})
    out.append({"layer": "all", "product": "between the products (pass - products)", "shape": "",
                "ms": round(pass_ms - total, 3), "gflop_per_s": "", "same_bits": ""})
    return out


def _on_cores(fn, x: torch.Tensor) -> torch.Tensor:
    """fn over x's rows as the controller runs a big batch: halves at once, one thread each."""
    with rows.cores(len(x) >= ControllerConfig().parallel_rows):
        return rows.split(lambda lo, hi: fn(x[lo:hi]), len(x))


def pose_error(model: TrainedModel, dtype: str, phase_function: str, avatars: int = 50, ticks: int = 120) -> float:
    """Mean joint position difference (cm) against exact fp32 after `ticks` frames."""
    def run(dt, pf):
        ctl = Controller(model, ControllerConfig(phase_function=pf, dtype=dt))
        ctl.set_controls(ctl.add(seeds=np.arange(avatars)), velocity=[0.0, 1.3])
        return np.stack([ctl.tick().positions for _ in range(ticks)])
    return float(np.abs(run(dtype, phase_function) - run("fp32", "exact")).mean() * 100)


def switch_jumps(main: TrainedModel, lod: TrainedModel, avatars: int = 14, frames: int = 240,
                 at: int = 120, speed: float = 1.2, to_lod: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A walk that switches network at frame `at` (main -> lod, or back) beside the same
    walk unswitched. Returns (frames - 1, avatars) the largest joint move (m, joints
    relative to the hips) from each frame to the next, and (frames, avatars) the largest
    distance of a joint from where the unswitched walk has it: the pop."""
    def walk(switch: bool) -> np.ndarray:
        ctl = Controller(main, ControllerConfig(), (lod,))
        styles = list(main.features.styles) * (avatars // len(main.features.styles) + 1)
        ids = ctl.add(np.arange(avatars), styles=styles[:avatars], models=None if to_lod else lod.name)
        ctl.set_controls(ids, speed=speed)
        local = []
        for t in range(frames):
            if switch and t == at:
                ctl.set_model(ids, lod.name if to_lod else main.name)
            f = ctl.tick()
            local.append(f.positions - f.positions[:, :1])
        return np.stack(local)
    a, b = walk(True), walk(False)
    return np.linalg.norm(np.diff(a, axis=0), axis=-1).max(-1), np.linalg.norm(a - b, axis=-1).max(-1)


def lod_switch(main: TrainedModel, lod: TrainedModel) -> list[dict]:
    """The joint jump at a switch, both ways and at walk and run, against the same walk's
    ordinary frames (after it has settled), and the pop: how far the switched walk's joints
    are from the unswitched one's at the switch, and 10 frames on (the two networks' walks
    part slowly, as two seeds' would)."""
    rows = []
    for speed in (1.2, 3.0):
        for to_lod in (True, False):
            j, pop = switch_jumps(main, lod, speed=speed, to_lod=to_lod)
            j, pop = j * 100, pop * 100
            rows.append({"switch": f"{main.name} -> {lod.name}" if to_lod else f"{lod.name} -> {main.name}",
                         "speed_m_s": speed, "jump_at_switch_cm_max": round(float(j[119].max()), 2),
                         "ordinary_cm_p50": round(float(np.percentile(j[60:], 50)), 2),
                         "ordinary_cm_p99": round(float(np.percentile(j[60:], 99)), 2),
                         "pop_at_switch_cm_max": round(float(pop[120].max()), 3),
                         "apart_10_frames_on_cm_max": round(float(pop[130].max()), 3)})
    return rows


def format_rows(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = [" ".join(f"{k:>20s}" for k in keys)]
    lines += [" ".join(f"{str(r[k]):>20s}" for k in keys) for r in rows]
    return "\n".join(lines)


def plot_engine(rows: list[dict], out) -> None:
    """`engine`'s rows as a picture: the p50 tick and the avatar-frames per second against
    the crowd's size, one line per dtype and phase function, with the 60 ticks/s line."""
    from ..motion.render import pyplot
    plt = pyplot()
    fig, (tick, rate) = plt.subplots(1, 2, figsize=(10, 4))
    for (dt, pf), group in itertools.groupby(
        sorted(rows, key=lambda r: (r["dtype"], r["phase_function"], r["avatars"])),
        key=lambda r: (r["dtype"], r["phase_function"]),
    ):
        g = list(group)
        n = [r["avatars"] for r in g]
        tick.plot(n, [r["p50_ms"] for r in g], marker="o", label=f"{dt}, {pf}")
        rate.plot(n, [r["frames_per_s"] for r in g], marker="o", label=f"{dt}, {pf}")
    tick.axhline(1000 / 60, color="0.5", linestyle="--", linewidth=1)
    tick.text(1, 1000 / 60 * 1.1, "60 ticks/s", color="0.4", fontsize=8)
    tick.set(xscale="log", yscale="log", xlabel="avatars in the batch", ylabel="tick, p50 (ms)")
    rate.set(xscale="log", xlabel="avatars in the batch", ylabel="avatar-frames per second")
    rate.legend(fontsize=8)
    for ax in (tick, rate):
        ax.grid(True, which="both", linewidth=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


SEEDS = (11, 3, 5, 8)  # bench retarget's clips


def retarget(model: TrainedModel, rig_files: list, seconds: float = 6.0, plot=None) -> list[dict]:
    """Each rig (a mapping beside it as NAME.mapping.json is used), walking and running:
    feet on the ground and skate per leg length against the source's (the first seed's
    clip; the ratio for each of SEEDS), no flip, and the cost per frame for a clip's frames
    and for a tick of 1, 100 and 1,000 avatars."""
    import json
    from pathlib import Path

    from ..motion.rotations import largest_turn
    from ..runtime.export import Output, on_rig, retargeter, source_pose
    from ..runtime.retarget import new_locks, read_rig
    from ..runtime.synthesis import ClipSpec, clip_motion, generate
    from ..training.motion_report import SKATE_H, foot_skate

    pose = source_pose(model)
    src_feet = [model.skeleton.index(n) for n in model.features.foot_joints]
    rows, shown = [], {}
    for f in rig_files:
        f = Path(f)
        side = f.with_name(f.name.rsplit(".", 1)[0] + ".mapping.json")
        mapping = json.loads(side.read_text()) if side.exists() else None
        rig = read_rig(f.read_bytes(), f.stem)
        out = Output("bvh", rig, f.stem, mapping or {})
        rt = retargeter(model, out)
        inv = {s: t for t, s in rt.mapping.items()}
        feet = [rig.skeleton.index(inv[model.skeleton.names[j]]) for j in src_feet]
        skate = lambda tp, sp: (
            foot_skate(tp[:, feet], SKATE_H * rt.scale)[0] / rt.scale,
            foot_skate(sp[:, src_feet])[0],
        )
        for gait in ("walk", "run"):
            clips = [clip_motion(model, generate(model, [ClipSpec(frames=round(seconds * 60), gait=gait, seed=s)])[0])
                     for s in SEEDS]
            src = clips[0]
            on_rig(model, src, out)  # the kernel compiled or loaded
            t = time.perf_counter()
            m, _ = on_rig(model, src, out)
            per_clip_frame = (time.perf_counter() - t) / src.frames
            tp, sp = m.global_positions().numpy(), src.global_positions().numpy()
            t_sk, s_sk = skate(tp, sp)
            ratios = [round(a / b, 3) for a, b in (skate(rt.frames(c.rotations.numpy(), c.positions[:, 0].numpy(),
                                                                   c.contacts)[2],
                                                         c.global_positions().numpy()) for c in clips)]
            leg = float(pose[1][1])  # the standing hips' height: both stand on y = 0
            low = lambda p, k, scale: p[:, k, 1].min() / scale
            turn = largest_turn(m.rotations)
            rows.append({"rig": f.stem, "joints": len(rig.skeleton), "gait": gait,
                         "skate_per_leg": round(t_sk / leg, 5), "source_skate_per_leg": round(s_sk / leg, 5),
                         "skate_ratio_per_seed": dict(zip(map(str, SEEDS), ratios)),
                         "foot_low_per_leg": round(max(abs(low(tp, k, rt.scale) - low(sp, j, 1.0))
                                                       for k, j in zip(feet, src_feet)) / leg, 5),
                         "max_turn_deg_per_frame": round(float(np.degrees(turn)), 1),
                         "ms_per_clip_frame": round(1000 * per_clip_frame, 4)})
            if gait == "walk":
                shown[f.stem] = m
                shown.setdefault("source", src)
        for n in (1, 100, 1000):  # a tick: n avatars on this rig, one batched call, every toe held
            rot = np.repeat(src.rotations[:1].numpy(), n, 0)
            hips = np.repeat(src.positions[:1, 0].numpy(), n, 0)
            held = (np.ones((n, src.contacts.shape[1]), np.float32), new_locks(n), np.arange(n))
            ms = round(1000 * statistics.median(_timed(lambda: rt.frames(rot, hips, *held), 2, 1.0)), 3)
            for r in rows[-2:]:
                r[f"ms_per_tick_of_{n}"] = ms
    if plot:
        from ..motion.render import render_poses
        order = {"source": shown.pop("source"), **shown}
        render_poses(order, plot, frames=[200, 210, 220, 230, 240], views=("side",))
    return rows
