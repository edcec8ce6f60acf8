"""`vinn bench serve`: a real server process, loaded from this (separate) process."""
from __future__ import annotations

import asyncio
import json
import os
import statistics
import sys
import time

import grpc
import httpx
import numpy as np
from tqdm import tqdm

from ..client import pack_velocities
from ..gen.vinn.v1 import vinn_pb2 as pb
from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from ..service.metrics import read


def cpu_seconds(pid: int | None) -> float:
    """User + system CPU seconds of a process so far, all its threads (Linux /proc): the
    server's own cost, apart from the benchmark's client that shares the cores."""
    if pid is None:
        return float("nan")
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pct(values, q) -> float:
    return round(float(np.percentile(values, q)), 3) if len(values) else float("nan")


async def _server_rate(url: str, seconds: float) -> dict:
    """Real-time ticks the server computed, and those that missed their slot, per second
    over the streams' measuring window: whether a shortfall is the server's or delivery's."""
    names = {"server_ticks_per_s": ("vinn_tick_seconds_count", {"clock": "realtime"}),
             "late_ticks_per_s": ("vinn_late_ticks_total", {})}
    async with httpx.AsyncClient(base_url=url, timeout=10) as http:
        await asyncio.sleep(1.0)
        a, t0 = (await http.get("/metrics")).text, time.perf_counter()
        await asyncio.sleep(seconds - 1.0)
        b, t1 = (await http.get("/metrics")).text, time.perf_counter()
    return {k: round((read(b, name, **lab) - read(a, name, **lab)) / (t1 - t0), 2) for k, (name, lab) in names.items()}


RAMP_S = 10.0  # how long a refused real-time stream of the benchmark keeps asking


async def realtime_streams(target: str, n: int, seconds: float, url: str, pid: int | None = None) -> dict:
    """n single-avatar real-time streams: the interval between frames as each client sees it,
    and the server's own tick rate and CPU time per frame sent meanwhile. A stream the
    server refuses for capacity (RESOURCE_EXHAUSTED) tries again for up to RAMP_S; those
    never let in are counted, not measured."""
    server = asyncio.create_task(_server_rate(url, seconds))
    cpu0 = cpu_seconds(pid)
    async with grpc.aio.insecure_channel(target) as ch:
        stub = pb_grpc.MotionStub(ch)
        intervals, dropped, frames, refused = [], [], [], []

        async def one(i: int) -> None:
            give_up = time.perf_counter() + RAMP_S
            while True:  # the control is written once the header came: a refused call is refused cleanly
                call = stub.Avatar()
                try:
                    await call.write(pb.AvatarRequest(start=pb.Start(seed=i, clock=pb.CLOCK_REAL_TIME)))
                    await call.read()  # header
                    await call.write(pb.AvatarRequest(control=pb.Control(speed=1.3)))
                    break
                except grpc.aio.AioRpcError as e:
                    if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.perf_counter() > give_up:
                        refused.append(f"{e.code().name}: {(e.details() or '')[:80]}")
                        return
                    await asyncio.sleep(0.25)
            last, t_end, count, d = None, time.perf_counter() + seconds, 0, 0
            warm = time.perf_counter() + 1.0  # skip the first second (all streams starting)
            while time.perf_counter() < t_end:
                r = await call.read()
                now = time.perf_counter()
                if now > warm:
                    if last is not None:
                        intervals.append(1000 * (now - last))
                    count += 1
                last, d = now, r.dropped_frames
            frames.append(count)
            dropped.append(d)
            call.cancel()

        t0 = time.perf_counter()
        await asyncio.gather(*(one(i) for i in range(n)))
        wall = time.perf_counter() - t0
    cpu = cpu_seconds(pid) - cpu0
    if refused:
        print("refused for good:", sorted(set(refused))[:5], file=sys.stderr)
    return {"streams": n, "admitted": n - len(refused),
            "p50_interval_ms": _pct(intervals, 50), "p99_interval_ms": _pct(intervals, 99),
            "frames_per_s_per_stream": round(statistics.mean(frames or [0]) / (seconds - 1.0), 1),
            "dropped_frames": int(sum(dropped)), **await server,
            "server_cpu_us_per_frame": round(1e6 * cpu / max(1.0, sum(frames) * wall / (seconds - 1.0)), 1)}


def _steering(n: int, ticks: int, steer: str) -> list:
    """Each tick's request: frames only, or a new velocity for every avatar, as CrowdControl
    messages or as packed velocities (built before the timing)."""
    v = np.random.default_rng(0).uniform(-1, 1, (ticks, n, 2)).astype(np.float32)
    if steer == "controls":
        return [pb.CrowdRequest(frames=1, control=[pb.CrowdControl(id=i, control=pb.Control(
            velocity=pb.Vec2(x=float(x), z=float(z)))) for i, (x, z) in enumerate(v[t])]) for t in range(ticks)]
    if steer == "packed":
        return [pb.CrowdRequest(frames=1, **pack_velocities(range(n), v[t])) for t in range(ticks)]
    return [pb.CrowdRequest(frames=1)] * ticks


async def lockstep_crowd(target: str, n: int, ticks: int, steer: str = "", pid: int | None = None,
                         model: str = "") -> dict:
    """One crowd stream of n avatars of `model` (empty: the default), one request per tick,
    each sent after the last reply; `steer` ("controls" or "packed") gives every avatar a
    new velocity each tick. With the server's `pid`, its CPU time per avatar-frame and per
    message (request and reply)."""
    requests = _steering(n, ticks, steer)
    async with grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 256 << 20)]) as ch:
        call = pb_grpc.MotionStub(ch).Crowd()
        await call.write(
            pb.CrowdRequest(
                model=model,
                add=[pb.CrowdAdd(id=i, seed=i, position=pb.Vec2(x=float(i % 50), z=float(i // 50))) for i in range(n)],
                control=[pb.CrowdControl(id=i, control=pb.Control(speed=1.3)) for i in range(n)],
            )
        )
        await call.read()  # header
        for _ in range(5):  # warm up
            await call.write(pb.CrowdRequest(frames=1))
            await call.read()
        times = []
        t0, cpu0 = time.perf_counter(), cpu_seconds(pid)
        for req in requests:
            t = time.perf_counter()
            await call.write(req)
            r = await call.read()
            times.append(1000 * (time.perf_counter() - t))
            assert len(r.frames.ids) == n
        total, cpu = time.perf_counter() - t0, cpu_seconds(pid) - cpu0
        await call.done_writing()
        call.cancel()
    return {"avatars": n, **({"model": model} if model else {}), **({"steered_by": steer} if steer else {}),
            "ticks": ticks, "avatar_frames_per_s": round(n * ticks / total, 1),
            "ticks_per_s": round(ticks / total, 1), "p50_tick_ms": _pct(times, 50), "p99_tick_ms": _pct(times, 99),
            "server_cpu_us_per_avatar_frame": round(1e6 * cpu / (n * ticks), 2),
            "server_cpu_ms_per_message": round(1e3 * cpu / ticks, 3)}


async def beside_crowd(target: str, url: str, streams: int, avatars: int, seconds: float) -> dict:
    """Real-time streams while a lockstep crowd runs flat out on the same server: a
    simulator's hero characters beside its crowd."""
    crowd = asyncio.create_task(lockstep_crowd(target, avatars, ticks=int(40 * (seconds + 3))))
    await asyncio.sleep(1.0)
    rt = await realtime_streams(target, streams, seconds, url)
    c = await crowd
    return {**rt, "beside_crowd_of": avatars, "crowd_ticks_per_s": c["ticks_per_s"]}


def clips(url: str, count: int, seconds: float) -> dict:
    lat = []
    with httpx.Client(timeout=120) as c:
        c.post(url + "/clips", json={"seconds": seconds, "seed": 0})  # warm up
        for i in range(count):
            t = time.perf_counter()
            r = c.post(url + "/clips", json={"seconds": seconds, "gait": "walk", "seed": i})
            lat.append(1000 * (time.perf_counter() - t))
            r.raise_for_status()
    return {"clip_seconds": seconds, "requests": count, "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99)}


def serve_bench(a) -> None:
    from pathlib import Path

    from .process import ServerProcess
    root = Path(a.server_root) if getattr(a, "server_root", None) else None
    server = ServerProcess(a.model, "--max-sessions", "5000", cwd=root)
    pid = server.proc.pid
    loads = [("realtime", f"{n} real-time streams",
              lambda n=n: asyncio.run(realtime_streams(server.target, n, 6.0, server.url, pid))) for n in (1, 50, 200)]
    loads += [("crowd", f"a crowd of {n}", lambda n=n: asyncio.run(lockstep_crowd(server.target, n, 120, pid=pid)))
              for n in (100, 1000, 2000)]
    loads += [("crowd", f"a crowd of 1000 steered by {steer}",
               lambda steer=steer: asyncio.run(lockstep_crowd(server.target, 1000, 120, steer, pid)))
              for steer in ("controls", "packed")]
    loads += [("mixed", "5 real-time streams beside a crowd of 2000",
               lambda: asyncio.run(beside_crowd(server.target, server.url, 5, 2000, 6.0)))]
    loads += [("clips", "10 s clips", lambda: clips(server.url, 10, 10.0))]
    out: dict = {"realtime": [], "crowd": [], "mixed": []}
    try:
        with tqdm(loads, desc="bench serve", leave=False) as bar:  # on stderr; stdout keeps the figures
            for key, what, run in bar:
                bar.set_postfix_str(what)
                r = run()
                out[key] = r if key == "clips" else out[key] + [r]
    finally:
        server.terminate()
    if a.json:
        print(json.dumps(out))
        return
    for k, rows in out.items():
        for r in (rows if isinstance(rows, list) else [rows]):
            print(k, " ".join(f"{kk}={vv}" for kk, vv in r.items()))
