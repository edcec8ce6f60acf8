"""`vinn bench soak`: a long run of session churn against a real server, and its memory.

A pod serves for days, so every session must give back what it took. This keeps opening
and ending sessions the ways clients do (real-time streams that disconnect, fail on a bad
control or half-close; lockstep streams; a crowd whose avatars come and go, reopened now
and then; clip requests, single, zipped and invalid) and samples the server's /metrics
meanwhile: resident memory, open files, live sessions and avatars. Every stream's ending
is checked against the status it should get.
"""
from __future__ import annotations

import asyncio
import collections
import json
import math
import random
import time
from dataclasses import dataclass, field

import grpc
import httpx
import numpy as np
from tqdm import tqdm

from ..client import pack_velocities
from ..gen.vinn.v1 import vinn_pb2 as pb
from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from ..service.metrics import read

SAMPLED = {"rss_mb": ("process_resident_memory_bytes", 1 / 2**20), "open_fds": ("process_open_fds", 1),
           "sessions": ("vinn_live_sessions", 1), "avatars": ("vinn_live_avatars", 1)}


@dataclass
class Load:
    """How many clients of each kind run at once."""

    realtime: int = 12
    lockstep: int = 3
    crowd_avatars: int = 200
    clip_gap_s: float = 0.5  # between one clip request's answer and the next request


@dataclass
class Tally:
    """What the clients saw: sessions opened and how each ended, by kind."""

    opened: collections.Counter = field(default_factory=collections.Counter)
    endings: collections.Counter = field(default_factory=collections.Counter)
    frames: int = 0
    unexpected: list[str] = field(default_factory=list)

    def ended(self, kind: str, got: str, want: str, detail: str = "") -> None:
        self.endings[f"{kind} {got}"] += 1
        if got != want:
            self.note(f"{kind}: {got}, expected {want} {detail}".strip())

    def note(self, what: str) -> None:
        if len(self.unexpected) < 20:
            self.unexpected.append(what)


async def _status(call) -> str:
    """How a stream ended, as a status name."""
    try:
        return (await call.code()).name
    except asyncio.CancelledError:
        return "CANCELLED"


async def _realtime(stub, rng: random.Random, stop: asyncio.Event, tally: Tally) -> None:
    """Real-time avatars one after another: each reads a second or few of frames, then
    disconnects, sends a NaN speed (INVALID_ARGUMENT) or half-closes (OK). One the server
    refuses for capacity (RESOURCE_EXHAUSTED before its header: the real-time clock was
    late) is counted as refused and tried again after a moment, as the refusal asks."""
    while not stop.is_set():
        how = rng.choices(("disconnect", "bad control", "half-close"), (6, 2, 2))[0]
        call = stub.Avatar()
        tally.opened["realtime"] += 1
        try:
            await call.write(pb.AvatarRequest(start=pb.Start(seed=rng.getrandbits(63), clock=pb.CLOCK_REAL_TIME)))
            await call.write(pb.AvatarRequest(control=pb.Control(
                velocity=pb.Vec2(x=rng.uniform(-1.5, 1.5), z=rng.uniform(-1.5, 1.5)))))
            try:
                await call.read()  # header
            except grpc.aio.AioRpcError as e:
                if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
                    raise
                tally.endings["realtime refused for capacity"] += 1
                await asyncio.sleep(0.5)
                continue
            for _ in range(rng.randint(30, 240)):
                await call.read()
                tally.frames += 1
            if how == "disconnect":
                call.cancel()
                tally.ended("realtime", "CANCELLED", "CANCELLED")
                continue
            if how == "bad control":
                await call.write(pb.AvatarRequest(control=pb.Control(speed=math.nan)))
            else:
                await call.done_writing()
            while (await call.read()) is not grpc.aio.EOF:
                tally.frames += 1
        except grpc.aio.AioRpcError:
            pass
        tally.ended("realtime", await _status(call), "INVALID_ARGUMENT" if how == "bad control" else "OK", how)


async def _lockstep(stub, rng: random.Random, stop: asyncio.Event, tally: Tally) -> None:
    """Lockstep avatars: a few Advance requests, every frame read, then a half-close
    (OK, with exactly the frames asked for)."""
    while not stop.is_set():
        asks = [rng.randint(1, 120) for _ in range(rng.randint(1, 5))]
        call = stub.Avatar()
        tally.opened["lockstep"] += 1
        got = 0
        try:
            await call.write(pb.AvatarRequest(start=pb.Start(seed=rng.getrandbits(63), clock=pb.CLOCK_LOCKSTEP)))
            await call.write(pb.AvatarRequest(control=pb.Control(speed=rng.uniform(0.5, 2.5))))
            for n in asks:
                await call.write(pb.AvatarRequest(advance=pb.Advance(frames=n)))
            await call.done_writing()
            await call.read()  # header
            while (await call.read()) is not grpc.aio.EOF:
                got += 1
        except grpc.aio.AioRpcError:
            pass
        tally.frames += got
        status = await _status(call)
        if status == "OK" and got != sum(asks):
            status = f"OK with {got} of {sum(asks)} frames"
        tally.ended("lockstep", status, "OK")


async def _crowd(stub, rng: random.Random, stop: asyncio.Event, tally: Tally, size: int) -> None:
    """A crowd stream whose avatars come and go: each tick removes the oldest few, adds as
    many new ones and steers all by packed velocities. After 200 to 600 ticks it either
    half-closes (OK) or removes an id it does not have (INVALID_ARGUMENT), and reopens."""
    next_id, steer = 0, np.random.default_rng(rng.getrandbits(32))
    while not stop.is_set():
        live: collections.deque = collections.deque()
        ticks, bad = rng.randint(200, 600), rng.random() < 0.3

        def add(k: int) -> list:
            nonlocal next_id
            ids = list(range(next_id, next_id + k))
            next_id += k
            live.extend(ids)
            return [pb.CrowdAdd(id=i, seed=i, position=pb.Vec2(x=float(i % 100), z=float(i // 100 % 100))) for i in ids]

        call = stub.Crowd()
        tally.opened["crowd"] += 1
        try:
            await call.write(pb.CrowdRequest(add=add(size), frames=1))
            await call.read()  # header
            await call.read()
            for _ in range(ticks):
                if stop.is_set():
                    break
                k = rng.randint(0, 10)
                gone = [live.popleft() for _ in range(k)]
                new = add(k)
                v = steer.uniform(-1.5, 1.5, (len(live), 2)).astype(np.float32)
                await call.write(pb.CrowdRequest(remove=gone, add=new, frames=1, **pack_velocities(live, v)))
                r = await call.read()
                tally.frames += len(r.frames.ids)
                if sorted(r.frames.ids) != sorted(live):
                    tally.note(f"crowd: a tick of {len(r.frames.ids)} avatars, expected {len(live)}")
            if bad:
                await call.write(pb.CrowdRequest(remove=[next_id + 10**9]))
            else:
                await call.done_writing()
            while (await call.read()) is not grpc.aio.EOF:
                pass
        except grpc.aio.AioRpcError:
            pass
        tally.ended("crowd", await _status(call), "INVALID_ARGUMENT" if bad else "OK")


async def _clips(url: str, rng: random.Random, stop: asyncio.Event, tally: Tally, gap: float) -> None:
    """Clip requests: mostly one clip of 2 to 5 s, some a zip of three, some invalid (422)."""
    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        while not stop.is_set():
            how = rng.choices(("one", "zip", "invalid"), (6, 2, 1))[0]
            body = {"seconds": rng.uniform(2, 5), "seed": rng.getrandbits(31), "speed": rng.uniform(0.5, 2.5)}
            if how == "zip":
                body["count"] = 3
            elif how == "invalid":
                body["seconds"] = -1
            tally.opened["clip"] += 1
            r = await http.post("/clips", json=body)
            kind = {"one": "application/octet-stream", "zip": "application/zip"}.get(how)
            typed = kind is None or r.headers["content-type"].startswith(kind)
            ok = r.status_code == (422 if how == "invalid" else 200) and typed
            tally.ended("clip", str(r.status_code) if ok else f"{r.status_code} {r.headers.get('content-type')}",
                        str(r.status_code), how)
            await asyncio.sleep(gap)


async def _sample(url: str, http: httpx.AsyncClient, t0: float) -> dict:
    text = (await http.get(url + "/metrics")).text
    return {
        "t_s": round(time.perf_counter() - t0, 1),
        **{k: round(read(text, name) * scale, 2) for k, (name, scale) in SAMPLED.items()},
    }


async def soak(target: str, url: str, seconds: float, load: Load, every: float = 5.0, seed: int = 0) -> dict:
    """Churn for `seconds`, sampling every `every` s; then wait for the sessions to end and
    take a last sample."""
    rng, tally, stop = random.Random(seed), Tally(), asyncio.Event()
    t0 = time.perf_counter()
    async with grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 256 << 20)]) as ch, \
            httpx.AsyncClient(timeout=10) as http:
        stub = pb_grpc.MotionStub(ch)
        workers = [_realtime(stub, random.Random(rng.random()), stop, tally) for _ in range(load.realtime)]
        workers += [_lockstep(stub, random.Random(rng.random()), stop, tally) for _ in range(load.lockstep)]
        workers += (
            [_crowd(stub, random.Random(rng.random()), stop, tally, load.crowd_avatars)] if load.crowd_avatars else []
        )
        workers += [_clips(url, random.Random(rng.random()), stop, tally, load.clip_gap_s)]
        running = [asyncio.create_task(w) for w in workers]
        samples = [await _sample(url, http, t0)]
        with tqdm(total=round(seconds), desc="bench soak", unit="s", leave=False) as bar:
            while (left := seconds - (time.perf_counter() - t0)) > 0:
                await asyncio.sleep(min(every, left))
                samples.append(await _sample(url, http, t0))
                bar.update(round(samples[-1]["t_s"]) - bar.n)
                bar.set_postfix(rss_mb=samples[-1]["rss_mb"], avatars=samples[-1]["avatars"])
                for task in running:
                    if task.done() and task.exception():
                        raise task.exception()
        stop.set()
        await asyncio.gather(*running)
        deadline = time.perf_counter() + 15
        while (after := await _sample(url, http, t0))["sessions"] and time.perf_counter() < deadline:
            await asyncio.sleep(0.2)
    return {"seconds": seconds, "load": load.__dict__, **summary(samples, after), "opened": dict(tally.opened),
            "endings": dict(sorted(tally.endings.items())), "frames_received": tally.frames,
            "unexpected": tally.unexpected, "samples": samples + [after]}


def summary(samples: list[dict], after: dict) -> dict:
    """Memory after the first tenth of the churn (allocators and caches warm) against its
    end, its trend over the second half (least squares) per hour, and what is left once
    every session has ended."""
    t = np.array([s["t_s"] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    warm = samples[int(np.searchsorted(t, t[-1] * 0.1))]
    late = t >= t[-1] / 2
    slope = float(np.polyfit(t[late], rss[late], 1)[0]) * 3600 if late.sum() >= 3 else float("nan")
    return {"rss_mb_warm": warm["rss_mb"], "rss_mb_end": samples[-1]["rss_mb"], "rss_mb_max": float(rss.max()),
            "rss_trend_mb_per_hour_second_half": round(slope, 1), "rss_mb_after": after["rss_mb"],
            "open_fds_warm": warm["open_fds"], "open_fds_after": after["open_fds"],
            "live_sessions_after": after["sessions"], "live_avatars_after": after["avatars"]}


def plot(result: dict, out) -> None:
    """Resident memory and live avatars over the run."""
    from vinn.motion.render import pyplot
    plt = pyplot()
    s = result["samples"]
    t = [x["t_s"] / 60 for x in s]
    fig, mem = plt.subplots(figsize=(8, 3.5))
    mem.plot(t, [x["rss_mb"] for x in s], color="C0")
    mem.set(xlabel="minutes", ylabel="server resident memory (MB)", ylim=(0, max(x["rss_mb"] for x in s) * 1.15))
    live = mem.twinx()
    live.plot(t, [x["avatars"] for x in s], color="C1", linewidth=0.8)
    live.set_ylabel("live avatars", color="C1")
    mem.grid(True, linewidth=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def soak_bench(a) -> None:
    from .process import ServerProcess

    given = {"realtime": a.streams, "crowd_avatars": a.crowd}
    load = Load(**{k: v for k, v in given.items() if v is not None})
    server = ServerProcess(a.model)
    try:
        r = asyncio.run(soak(server.target, server.url, a.seconds, load))
    finally:
        server.terminate()
    if a.plot:
        plot(r, a.plot)
    if a.json:
        print(json.dumps(r))
        return
    for k, v in r.items():
        if k != "samples":
            print(f"{k}: {v}")
