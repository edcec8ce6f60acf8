"""The `vinn` command."""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from vinn.config import DEFAULT_MODEL, GESTURES, PHASE_FUNCTIONS, ControllerConfig, Sampling
from vinn.service.children import kill_all  # for a stop while starting: imported before it can come


def _preprocess(a: argparse.Namespace) -> None:
    from vinn.config import FeatureConfig
    from vinn.data.dataset import format_summary, preprocess

    t = time.time()
    data = preprocess(a.data_dir, FeatureConfig(), workers=a.workers)
    data.save(a.output)
    print(format_summary(data.meta))
    print(f"wrote {a.output} in {time.time() - t:.1f} s")


def _train(a: argparse.Namespace) -> None:
    from vinn.config import load_model_config
    from vinn.data.dataset import Dataset
    from vinn.training.train import train

    cfg = load_model_config(a.config)
    if a.epochs:
        cfg.train.epochs = a.epochs
    if a.name:
        cfg.name = a.name
    if a.threads:
        cfg.train.threads = a.threads
    if cfg.train.teacher:  # a distilled network learns that model's outputs
        if a.max_minutes:
            raise SystemExit("vinn train: --max-minutes is for training on the capture; a distillation stops "
                             "after whole epochs (--stop-after N, then --resume)")
        from vinn.nets.checkpoint import load_checkpoint
        from vinn.training.distill import distill
        distill(cfg, Dataset.load(a.data), load_checkpoint(cfg.train.teacher), a.out, resume=a.resume,
                max_epochs=a.stop_after)
        return
    train(cfg, Dataset.load(a.data), a.out, resume=a.resume, max_epochs=a.stop_after,
          max_seconds=a.max_minutes * 60 if a.max_minutes else None)


def _pairs(items: list[str] | None, flag: str) -> dict[str, str]:
    """NAME=OTHER arguments as a dict."""
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"{flag} takes NAME=KNOWN_NAME, got {it!r}")
        k, v = it.split("=", 1)
        out[k] = v
    return out


def _fit_report(a: argparse.Namespace) -> None:
    from vinn.nets.checkpoint import load_checkpoint
    from vinn.training.fit_report import fit_report, format_report, model_dataset

    model = load_checkpoint(a.model)
    try:
        data = model_dataset(model, a.data, progress=not a.json, style_map=_pairs(a.map_style, "--map-style"),
                             content_map=_pairs(a.map_content, "--map-content"))
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"vinn fit-report: {e}") from None
    clips = None
    if a.split != "all":
        val = set(model.meta.get("split", {}).get("val_clips", []))
        clips = val if a.split == "val" else set(data.meta["clips"]) - val
    r = fit_report(model, data, clips)
    print(json.dumps(r) if a.json else format_report(r))


def _clip(a: argparse.Namespace) -> None:

    from vinn.motion.usd import USDUnavailable
    from vinn.nets.checkpoint import load_checkpoint
    from vinn.runtime.export import FORMATS, Output, clip_file
    from vinn.runtime.retarget import read_rig
    from vinn.runtime.synthesis import ClipSpec, clip_frames, clip_motion, generate, validate

    path = [tuple(float(v) for v in p.split(",")) for p in a.path.split()] if a.path else None
    if a.goal:
        path = (path or []) + [tuple(float(v) for v in a.goal.split(","))]
    model = load_checkpoint(a.model)
    fps = model.features.fps
    open_ended = path is not None and a.seconds is None and a.frames is None
    frames = None if open_ended else clip_frames(a.seconds, a.frames, fps)
    spec = ClipSpec(frames=frames, gait=a.gait, speed=a.speed, turn=a.turn, path=path, style=a.style,
                    seed=a.seed, sampling=a.sampling, foot_ik=not a.no_foot_ik, gesture=a.gesture,
                    gesture_start=a.gesture_start, gesture_seconds=a.gesture_seconds, heading=a.heading,
                    facing=a.facing, goal_facing=a.goal_facing)
    fmt = Path(a.output).suffix.lower().lstrip(".")
    fmt = fmt if fmt in FORMATS else "bvh"
    try:  # the spec and the rig are checked before the clip is made (a ValueError each)
        validate(spec, model)
        out = Output(fmt) if not a.rig else Output(fmt, read_rig(Path(a.rig).read_bytes(), Path(a.rig).stem), a.rig,
                                                   json.loads(Path(a.mapping).read_text()) if a.mapping else {})
        clip = generate(model, [spec], progress=True)[0]
        data = clip_file(model, clip_motion(model, clip, name=a.output), out)
    except (ValueError, USDUnavailable) as e:  # RetargetError is one
        raise SystemExit(f"vinn clip: {e}") from None
    Path(a.output).write_bytes(data)
    rp = clip.stacked("root_position")
    frames = len(rp)
    dist = float(((rp[1:] - rp[:-1]) ** 2).sum(1).__pow__(0.5).sum())
    print(f"wrote {a.output}: {frames} frames at {fps:g} fps, {dist:.2f} m travelled "
          f"({dist / (frames / fps):.2f} m/s)")


def _render(a: argparse.Namespace) -> None:
    from vinn.motion.bvh import read_bvh
    from vinn.motion.render import render

    frames = [int(f) for f in a.frames.split(",")] if a.frames else None
    if a.poses or len(a.input) > 1:

        from vinn.motion.render import render_poses
        motions = {Path(p).stem: read_bvh(p) for p in a.input} if len(a.input) > 1 else read_bvh(a.input[0])
        out = render_poses(motions, a.output, frames=frames, views=(a.view,) if len(a.input) > 1 else ("side", "front"))
    else:
        out = render(read_bvh(a.input[0]), a.output, view=a.view, frames=frames, step=a.step)
    print(f"wrote {out}")


def _evaluate(a: argparse.Namespace) -> None:

    from vinn.training.evaluation import evaluate, markdown_table, train_compared

    if a.threads:
        import torch
        torch.set_num_threads(a.threads)
    only = a.only.split(",") if a.only else None
    if not a.shipped_only:
        train_compared(Path(a.models), Path(a.features), a.train_epochs, only)
    if a.train_only:
        return
    results = evaluate(Path(a.models), Path(a.out), a.data, a.walkers, a.seconds, a.noise_std,
                       compared=not a.shipped_only)
    print(markdown_table(results))
    print(f"wrote {a.out}/metrics.json, metrics.md, scatter_*.png, figure3.png")


def _motion_report(a: argparse.Namespace) -> None:
    from vinn.nets.checkpoint import load_checkpoint
    from vinn.training import steering_report
    from vinn.training.motion_report import markdown, report

    models = [load_checkpoint(m) for m in a.models.split(",")]
    if a.only in (None, "motion"):
        summary = report(models, a.data, a.out, seeds=a.seeds)
        print(markdown(summary))
        print(f"wrote {a.out}/motion.json, motion.md, motion.png")
    if a.only in (None, "steering"):
        figures = steering_report.report(models, a.data, a.out)
        print(steering_report.markdown(figures))
        print(f"wrote {a.out}/steering.json, steering.md, steering.png")
    if a.only is None:  # a distilled tier beside its teacher: the tier's checks
        from vinn.training import tier_report
        names = [m.name for m in models]
        for m in models:
            teacher = m.meta.get("distilled_from")
            if teacher in names:
                rows = tier_report.gate(summary, figures, teacher, m.name)
                Path(a.out, f"tier_{m.name}.json").write_text(json.dumps(rows, indent=1))
                Path(a.out, f"tier_{m.name}.md").write_text(tier_report.markdown(rows, teacher, m.name))
                print(tier_report.markdown(rows, teacher, m.name))


def _export_onnx(a: argparse.Namespace) -> None:
    from vinn.nets.checkpoint import load_checkpoint
    from vinn.nets.onnx_export import example_inputs, export_onnx, reference

    model = load_checkpoint(a.model)
    path = export_onnx(model, a.out)
    mflop = model.net.flops_per_frame() / 1e6
    msg = f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {mflop:.1f} MFLOP per avatar-frame)"
    try:
        import onnxruntime as ort
    except ImportError:
        print(msg)
        return
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inputs = example_inputs(model, 64)
    got = sess.run(None, {i.name: inputs[i.name] for i in sess.get_inputs()})[0]
    print(f"{msg}; ONNX Runtime's output within {abs(got - reference(model, inputs)).max():.1e} of the network's")


def _bench(a: argparse.Namespace) -> None:
    from . import bench_model as bench

    if a.what == "train":
        rows = bench.train_throughput(seconds=a.seconds)
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "products":
        from vinn.nets.checkpoint import load_checkpoint

        model = load_checkpoint(a.model)
        rows = [r for n in a.avatars.split(",") for r in bench.products(model, int(n), a.seconds)]
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "engine":
        from vinn.nets.checkpoint import load_checkpoint

        model = load_checkpoint(a.model)
        avatars = [int(v) for v in a.avatars.split(",")]
        dtypes = a.dtype.split(",")
        rows = []
        for pf in a.phase_function.split(","):
            rows += bench.engine(model, avatars, dtypes, pf, seconds=a.seconds)
        errors = {f"{dt}/{pf}": round(bench.pose_error(model, dt, pf), 4)
                  for dt in dtypes for pf in a.phase_function.split(",")}
        if a.plot:
            bench.plot_engine(rows, a.plot)
        if a.json:
            print(json.dumps({"results": rows, "pose_error_cm_vs_fp32_exact": errors}))
        else:
            print(bench.format_rows(rows))
            print("pose error vs fp32 exact (cm, mean over joints, 120 frames):", errors)
        return
    if a.what == "tiers":
        from vinn.nets.checkpoint import load_checkpoint

        rows = bench.tiers([load_checkpoint(m) for m in a.models.split(",")], [int(v) for v in a.avatars.split(",")],
                           seconds=a.seconds)
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "peers":
        import tempfile

        from vinn.nets.checkpoint import load_checkpoint
        from vinn.nets.onnx_export import export_onnx

        model = load_checkpoint(a.model)
        with tempfile.TemporaryDirectory() as tmp:
            rows = bench.peers(model, export_onnx(model, f"{tmp}/{model.name}.onnx"),
                               [int(v) for v in a.avatars.split(",")], a.seconds,
                               runners=tuple(a.runners.split(",")) if a.runners else None, gap_s=a.gap_ms / 1000,
                               block=a.block)
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "retarget":
        from vinn.nets.checkpoint import load_checkpoint

        rows = bench.retarget(load_checkpoint(a.model), a.rig or [], plot=a.plot)
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "lod":
        from vinn.nets.checkpoint import load_checkpoint

        rows = bench.lod_switch(load_checkpoint(a.model), load_checkpoint(a.lod))
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "abuse":
        from vinn.tools.attacks import abuse_bench

        abuse_bench(a)
        return
    if a.what == "isolation":
        from vinn.tools.isolation import isolation_bench

        isolation_bench(a)
        return
    if a.what == "sumo":
        from vinn.tools.sumo_bridge import sumo_bench

        rows = sumo_bench([int(v) for v in a.avatars.split(",")], a.seconds, a.model)
        print(json.dumps({"results": rows}) if a.json else bench.format_rows(rows))
        return
    if a.what == "soak":
        from vinn.tools.soak import soak_bench

        soak_bench(a)
        return
    from vinn.tools.bench_service import serve_bench

    serve_bench(a)


def _sumo(a: argparse.Namespace) -> None:

    from ..service.config import SumoConfig
    from .sumo_bridge import Bridge, BvhOut, EngineCrowd, RemoteCrowd, figures, plot_paths, sumo_connection

    try:
        import traci  # noqa: F401
    except ImportError:
        raise SystemExit("vinn sumo needs SUMO: pip install 'vinn[sumo]' (eclipse-sumo, libsumo, traci)") from None
    styles = {}
    for item in a.styles.split(","):
        name, _, w = item.partition("=")
        styles[name.strip()] = float(w or 1)
    by_type = dict(line.split()[:2] for line in Path(a.type_styles).read_text().splitlines()
                   if line.strip() and not line.startswith("#")) if a.type_styles else {}
    if not Path(a.scenario).is_file():
        raise SystemExit(f"vinn sumo: no SUMO configuration at {a.scenario}")
    crowd = RemoteCrowd(a.target, a.model or "", os.environ.get("VINN_API_KEY")) if a.target \
        else EngineCrowd(a.model or DEFAULT_MODEL)
    try:
        traci = sumo_connection(a.scenario, use_traci=a.traci)
    except Exception as e:  # SUMO's own message says what is wrong with the scenario
        crowd.close()
        raise SystemExit(f"vinn sumo: SUMO could not run {a.scenario}: {e}") from None
    if a.glb and not a.out:
        raise SystemExit("vinn sumo: --glb needs --out (the scene is made of the persons' BVH motions)")
    out = BvhOut(a.out, crowd.skeleton_m, crowd.fps, scene=bool(a.glb)) if a.out else None
    b = Bridge(traci, crowd, SumoConfig(), styles, by_type, a.seed, keep=not a.no_figures, out=out)
    t0, last = time.perf_counter(), [0.0]

    def progress(br: Bridge) -> None:
        if br.t_anim - last[0] >= 10.0:
            last[0] = br.t_anim
            wall = time.perf_counter() - t0
            print(f"SUMO t {br.t_anim:7.1f} s  avatars {br.active:5d}  done {len(br.done):5d}  "
                  f"real-time x{(br.t_anim - b.t_start) / max(wall, 1e-9):.2f}", file=sys.stderr, flush=True)

    try:
        b.run(until=a.until, progress=progress, realtime=a.realtime)
        b.close()
    finally:
        traci.close()
        crowd.close()
        if out is not None:
            out.close()
    wall = time.perf_counter() - t0
    report = {"scenario": str(a.scenario), "model": crowd.model_name, "styles": styles, "sumo_begin": b.t_start,
              "sumo_seconds": round(b.t_anim - b.t_start, 2),
              "wall_seconds": round(wall, 2), "realtime_factor": round((b.t_anim - b.t_start) / wall, 2),
              "persons": len(b.done), "avatar_frames": int(sum(max(p.frames, 0) for p in b.done))}
    if not a.no_figures:
        from vinn.nets.checkpoint import CheckpointError, load_checkpoint

        try:
            model = crowd.model if hasattr(crowd, "model") else load_checkpoint(crowd.model_name)
        except (CheckpointError, FileNotFoundError):  # a server's own model: no feet figures
            model = None
        report["tracking"] = figures(b.done, model, b.fps)
    if a.plot:
        report["plot"] = str(plot_paths(b.done, a.plot))
    if out is not None:
        report["bvh"] = len(out.written)
        if a.glb:
            glb = out.scene_glb(a.glb, b.t_start)
            report["glb"] = str(glb) if glb else None
    text = json.dumps(report, indent=1)
    if a.report:
        Path(a.report).write_text(text)
    summary = {k: v for k, v in report.items() if k != "tracking"}
    if "tracking" in report:
        summary.update({k: round(v, 3) if isinstance(v, float) else v for k, v in report["tracking"].items()
                        if k != "persons"})
    print(json.dumps(summary))


def _stop_starting(signum, frame) -> None:
    """SIGTERM or SIGINT before the server serves: nothing is served yet that a drain
    could save, so the start ends at once, its worker processes with it."""
    os.write(2, (json.dumps({"ts": round(time.time(), 3), "level": "info", "logger": "vinn.server",
                             "msg": "stopped while starting", "signal": signum}) + "\n").encode())
    kill_all()
    os._exit(0)


def _serve(a: argparse.Namespace) -> None:
    # first of all, before the imports: until serve() installs its drain (vinn/service/server.py)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _stop_starting)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # a key reload asked for before there are keys
    os.environ.setdefault("GRPC_VERBOSITY", "NONE")  # stderr carries JSON lines only (vinn/service/server.py)
    from vinn.service.config import ServiceConfig
    from vinn.service.server import main

    overrides = {k: v for k, v in vars(a).items() if k in ServiceConfig.model_fields and v is not None}
    main(ServiceConfig(**overrides))


def _setting_flags(p: argparse.ArgumentParser) -> None:
    """A flag for every setting of vinn/service/config.py (where each is explained), so that
    the two never drift apart: --max-sessions N is VINN_MAX_SESSIONS=N."""
    import typing

    from vinn.service.config import ServiceConfig

    for name, f in ServiceConfig.model_fields.items():
        kind, args = f.annotation, typing.get_args(f.annotation)
        default = f.get_default(call_default_factory=True)  # a factory's value, not PydanticUndefined
        opts: dict = {"help": f"default {' '.join(map(str, default)) if isinstance(default, list) else repr(default)}"
                      if default is not None else None}
        if typing.get_origin(kind) is typing.Literal:
            opts["choices"] = args
        elif typing.get_origin(kind) is list:
            opts["nargs"] = "*"
        elif kind in (int, float):
            opts["type"] = kind
        p.add_argument("--" + name.replace("_", "-"), **opts)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vinn", description="VINN locomotion synthesis")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("preprocess", help="BVH folders -> training pairs (.npz)")
    s.add_argument("data_dir", nargs="+", help="one or more folders of BVH files of one rig")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--workers", type=int, default=2)
    s.set_defaults(func=_preprocess)

    s = sub.add_parser("train", help="train a network from preprocessed pairs")
    s.add_argument("--config", required=True, help="TOML file (see vinn/configs/)")
    s.add_argument("--data", required=True, help="features .npz from `vinn preprocess`")
    s.add_argument("--out", required=True, help="checkpoint folder")
    s.add_argument("--resume", action="store_true", help="continue from the last epoch in --out")
    s.add_argument("--epochs", type=int, help="override the config's epoch count")
    s.add_argument("--stop-after", type=int, help="stop after this epoch (resume later)")
    s.add_argument("--max-minutes", type=float, help="stop (mid-epoch) after this much wall time")
    s.add_argument("--name", help="override the model name")
    s.add_argument("--threads", type=int, default=0)
    s.set_defaults(func=_train)

    s = sub.add_parser("fit-report", help="one-step prediction error on BVH clips")
    s.add_argument("--model", default=DEFAULT_MODEL, help="shipped name or checkpoint folder")
    s.add_argument("--data", required=True, help="folder of BVH files")
    s.add_argument("--split", choices=("all", "train", "val"), default="all",
                   help="only the model's validation (or training) clips found in --data")
    s.add_argument("--map-style", action="append", metavar="NAME=STYLE",
                   help="read a style the model does not know as one it knows (repeatable)")
    s.add_argument("--map-content", action="append", metavar="NAME=CONTENT",
                   help="read a content (walk, run, ...) as one the model knows (repeatable)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_fit_report)

    s = sub.add_parser("clip", help="generate a clip as a BVH file (or GLB, USD: -o NAME.glb|usda|usd|usdz)")
    s.add_argument("--model", default=DEFAULT_MODEL)
    s.add_argument("--rig", help="retarget onto this rig (BVH, glTF or GLB)")
    s.add_argument("--mapping", help='JSON file {"rig joint": "model joint"} for --rig')
    s.add_argument("--seconds", type=float)
    s.add_argument("--frames", type=int)
    s.add_argument("--gait", help="stand, walk or run (the model's gaits); default: from the speed")
    s.add_argument("--speed", type=float, help="m/s")
    s.add_argument("--turn", type=float, default=0.0, help="degrees per second")
    s.add_argument("--path", help='waypoints in metres: "x,z x,z ..."; it stops at the last')
    s.add_argument("--goal", help='"x,z" in metres: walk there (after --path, if given) and stop')
    s.add_argument("--goal-facing", type=float, help="degrees: the heading to end in at the goal")
    s.add_argument("--heading", type=float, default=0.0, help="degrees, 0 is +z: the direction of travel")
    s.add_argument("--facing", type=float, help="degrees: the body's facing while it moves (heading + 180: "
                                                "backwards); default: where it goes")
    s.add_argument("--style", help="one of the model's styles; default: its first")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--sampling", choices=tuple(v.value for v in Sampling),
                   help=f"when the noise is drawn; default: {ControllerConfig.sampling.value}")
    s.add_argument("--no-foot-ik", action="store_true")
    s.add_argument("--gesture", choices=tuple(GESTURES), help="raise or wave a hand, bow, show the way (standing)")
    s.add_argument("--gesture-start", type=float, default=1.0, help="seconds into the clip")
    s.add_argument("--gesture-seconds", type=float, default=3.0, help="then back to idle")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=_clip)

    s = sub.add_parser("render", help="draw a BVH file: .gif/.mp4 animation or .png still; several "
                                      "files: their poses side by side (.png, one row each)")
    s.add_argument("input", nargs="+")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--view", default="three-quarter", choices=("side", "front", "top", "three-quarter"))
    s.add_argument("--frames", help="for .png: comma-separated frame numbers")
    s.add_argument("--poses", action="store_true", help="for .png: each frame close up, side and front")
    s.add_argument("--step", type=int, default=2, help="for animations: draw every n-th frame")
    s.set_defaults(func=_render)

    s = sub.add_parser("evaluate", help="the paper's variation vs error evaluation")
    s.add_argument("--out", required=True)
    s.add_argument("--models", default="runs/compare", help="folder of the compared models")
    s.add_argument("--features", default="runs/features.npz", help="to train missing models")
    s.add_argument("--train-epochs", type=int, default=10, help="equal budget for every model")
    s.add_argument("--train-only", action="store_true")
    s.add_argument("--shipped-only", action="store_true",
                   help="the shipped models and the noise baselines on the shipped PFNN; trains nothing")
    s.add_argument("--only", help="comma-separated model names to train (to split the work)")
    s.add_argument("--data", default="../shared/data/bandai-namco-2/bvh", help="BVH folder (real walks)")
    s.add_argument("--walkers", type=int, default=100)
    s.add_argument("--seconds", type=float, default=4.0)
    s.add_argument("--noise-std", type=float, default=0.05,
                   help="noise baselines: std of the added noise (0.1 already makes some walkers diverge)")
    s.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    s.set_defaults(func=_evaluate)

    s = sub.add_parser("export-onnx", help="a model's network as an ONNX graph (x, phase, eps -> y, normalised)")
    s.add_argument("--model", default=DEFAULT_MODEL)
    s.add_argument("-o", "--out", required=True, help="the .onnx file")
    s.set_defaults(func=_export_onnx)

    s = sub.add_parser("motion-report", help="plain motion figures of models beside the real capture")
    s.add_argument("--models", default=f"{DEFAULT_MODEL},pfnn", help="comma-separated names or folders")
    s.add_argument("--data", nargs="+", default=["../shared/data/bandai-namco-2", "../shared/data/bandai-namco-1"],
                   help="the capture (BVH folders)")
    s.add_argument("--out", default="results/motion")
    s.add_argument("--seeds", type=int, default=10, help="seeds per gait and style")
    s.add_argument("--only", choices=("motion", "steering"), help="one of the two reports: plain figures per gait "
                                                                   "and style, or how avatars obey steering")
    s.set_defaults(func=_motion_report)

    s = sub.add_parser(
        "bench",
        help="benchmarks: train | engine | tiers | products | peers | serve | soak | isolation | abuse | "
        "lod | retarget | sumo",
    )
    s.add_argument(
        "what",
        choices=(
            "train",
            "engine",
            "tiers",
            "products",
            "peers",
            "serve",
            "soak",
            "isolation",
            "abuse",
            "lod",
            "retarget",
            "sumo",
        ),
    )
    s.add_argument("--models", default=f"{DEFAULT_MODEL},vinn-crowd,vinn-distilled",
                   help="tiers: the models side by side, the first the reference")
    s.add_argument("--rig", action="append", help="retarget: a rig file (BVH, glTF, GLB); NAME.mapping.json beside "
                                                  "it gives its mapping")
    s.add_argument("--model", default=DEFAULT_MODEL)
    s.add_argument("--lod", default="vinn-crowd", help="lod: the level of detail switched to and from")
    s.add_argument("--avatars", default="1,10,100,1000,5000")
    s.add_argument(
        "--dtype", default="fp32,bf16", help="comma-separated: auto (bf16 where the CPU has bf16 units), bf16, fp32"
    )
    s.add_argument("--phase-function", default="exact,nearest50",
                   help=f"comma-separated: {', '.join(PHASE_FUNCTIONS)}")
    s.add_argument("--seconds", type=float, default=2.0, help="measuring time per figure; soak: the whole run; "
                                                                  "sumo: SUMO seconds per crowd")
    s.add_argument("--json", action="store_true")
    s.add_argument("--record", help="with --json: also write the figures, and which run made them (command, commit, "
                                    "date, machine), to this file (results/bench_NAME.json; `vinn figures` reads them)")
    s.add_argument("--plot", help="engine, soak: also draw the figures into this PNG")
    s.add_argument("--runners", help="peers: only these, comma-separated name prefixes (engine, onnxruntime, "
                                     "pytorch, openvino)")
    s.add_argument("--gap-ms", type=float, default=0.0, help="peers: the machine idle this long before each call")
    s.add_argument("--block", type=int, default=1,
                   help="peers: each runner this many calls in a row, the first of each run left out (each on its own, "
                        "as it would serve)")
    s.add_argument("--streams", type=int, help="soak: real-time streams at once (default 12)")
    s.add_argument("--crowd", type=int, help="soak: avatars of the churning crowd (default 200)")
    s.add_argument("--keys-file", help="isolation: serve with these API keys (the first two are the clients)")
    s.add_argument("--server-root", help="serve, isolation, abuse: run the server from this checkout (before/after)")
    s.set_defaults(func=_bench)

    s = sub.add_parser(
        "sumo", help="a SUMO scenario's pedestrians as one crowd, in lockstep (pip install 'vinn[sumo]')"
    )
    s.add_argument("scenario", help="a SUMO configuration (.sumocfg)")
    s.add_argument("--target", help="a running server's gRPC address (host:port); none: the engine in this process "
                                    "(VINN_API_KEY: its key)")
    s.add_argument("--model", help="the model (default: the server's default; in process: the default model)")
    s.add_argument(
        "--styles", default="normal", help="the persons' styles, NAME[=WEIGHT],... (each person one, by its seed)"
    )
    s.add_argument("--type-styles", help="file of lines 'SUMO_TYPE STYLE': those types' persons take that style")
    s.add_argument("--seed", type=int, default=0, help="with each person's id, its avatar's seed")
    s.add_argument("--out", help="folder: one BVH per person (<id>.bvh, metres)")
    s.add_argument("--glb", help="with --out: also one GLB of the whole scene (every person, shown while it lives)")
    s.add_argument("--plot", help="a top view (.png) of the persons' paths and their avatars' roots")
    s.add_argument("--report", help="write the figures (tracking, standing, real-time factor) as JSON here")
    s.add_argument("--until", type=float, help="stop at this SUMO time (s)")
    s.add_argument("--realtime", action="store_true", help="pace the frames at the model's fps, for a viewer")
    s.add_argument("--traci", action="store_true", help="TraCI (a SUMO process) even where libsumo is installed")
    s.add_argument("--no-figures", action="store_true", help="keep no per-frame figures (large crowds: memory)")
    s.set_defaults(func=_sumo)

    s = sub.add_parser("figures", help="write the table of today's figures (results/bench_*.json) into "
                                       "docs/performance.md; --check: fail where they disagree")
    s.add_argument("--results", default="results")
    s.add_argument("--doc", default="docs/performance.md")
    s.add_argument("--check", action="store_true")
    s.set_defaults(func=_figures)

    s = sub.add_parser("serve", help="serve gRPC and REST (settings also from VINN_* variables)")
    _setting_flags(s)
    s.set_defaults(func=_serve)
    return p


def _recorded(a: argparse.Namespace, argv: list[str]) -> None:
    """A benchmark run whose JSON is also written to a.record, with the run that made it."""
    import contextlib
    import io

    from .figures import run_record

    if not a.json:
        raise ValueError("--record needs --json")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        a.func(a)
    print(out.getvalue(), end="")
    figures = json.loads(out.getvalue())
    Path(a.record).parent.mkdir(parents=True, exist_ok=True)
    Path(a.record).write_text(json.dumps({"run": run_record(argv), **figures}, indent=1) + "\n")


def _figures(a: argparse.Namespace) -> None:
    from .figures import main as figures

    sys.exit(figures(["--results", a.results, "--doc", a.doc, *(["--check"] if a.check else [])]))


def main(argv: list[str] | None = None) -> None:
    # before PyTorch loads OpenMP: its idle workers spin only briefly after each product,
    # leaving the cores to the event loop between ticks and to the second thread of the
    # run-time kernels (vinn/runtime/rows.py; docs/history/performance.md, "The service")
    os.environ.setdefault("GOMP_SPINCOUNT", "10000")
    a = parser().parse_args(argv)
    try:
        if getattr(a, "record", None):
            _recorded(a, sys.argv[1:] if argv is None else argv)
        else:
            a.func(a)
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"vinn {a.command}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
