"""`vinn bench isolation`: what heavy work does to a real-time bystander.

A real-time stream, read in a process of its own, records when each frame arrives while
the server does the heavy things clients may ask for: one and eight concurrent requests
of 64 clips of 10 s, an add of 10,000 crowd avatars in one request, and one client's
burst of clip requests beside another client's short clip (fair queueing).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np

from ..gen.vinn.v1 import vinn_pb2 as pb
from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from ..service.metrics import read

BIG_CLIPS = {"seconds": 10, "count": 64}


def _listen(target: str, headers: list, conn, stop) -> None:
    """In its own process: one real-time avatar, frame arrival times until `stop` is set."""
    stamps: list[float] = []
    with grpc.insecure_channel(target) as ch:
        reqs = iter([pb.AvatarRequest(start=pb.Start(seed=1, clock=pb.CLOCK_REAL_TIME)),
                     pb.AvatarRequest(control=pb.Control(speed=1.3))])

        def forever():
            yield from reqs
            stop.wait()

        call = pb_grpc.MotionStub(ch).Avatar(forever(), metadata=headers)
        next(call)
        done = threading.Thread(target=lambda: (stop.wait(), call.cancel()), daemon=True)
        done.start()
        try:
            for _ in call:
                stamps.append(time.monotonic())
        except grpc.RpcError:
            pass
    conn.send(stamps)
    # a stream that ended early must not end the process while its threads wait on `stop`:
    # a process gone while waiting on a multiprocessing Event leaves set() blocked for good
    stop.wait()


class Bystander:
    def __init__(self, target: str, headers: list):
        ctx = mp.get_context("spawn")
        self.stop, (self._recv, send) = ctx.Event(), ctx.Pipe(False)
        self.proc = ctx.Process(target=_listen, args=(target, headers, send, self.stop), daemon=True)
        self.proc.start()

    def stamps(self) -> np.ndarray:
        self.stop.set()
        out = np.array(self._recv.recv())
        self.proc.join(10)
        return out


def window(stamps: np.ndarray, t0: float, t1: float) -> dict:
    """The bystander's rate, p99 interval and longest gap between t0 and t1 (monotonic)."""
    s = stamps[(stamps >= t0) & (stamps <= t1)]
    gaps = np.diff(s) * 1000 if len(s) > 1 else np.zeros(1)
    return {"seconds": round(t1 - t0, 2), "fps": round(len(s) / (t1 - t0), 1),
            "p99_interval_ms": round(float(np.percentile(gaps, 99)), 1), "max_gap_ms": round(float(gaps.max()), 1)}


def _post(url: str, body: dict, key: str | None, out: list, i: int) -> None:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    t = time.monotonic()
    r = httpx.post(url + "/clips", json=body, headers=headers, timeout=600)
    out[i] = (r.status_code, time.monotonic() - t)


def _concurrent(url: str, bodies: list[tuple[dict, str | None]], stagger: float = 0.0) -> list:
    out: list = [None] * len(bodies)
    threads = []
    for i, (b, k) in enumerate(bodies):
        threads.append(threading.Thread(target=_post, args=(url, b, k, out, i)))
        threads[-1].start()
        time.sleep(stagger)
    for t in threads:
        t.join()
    return out


def _crowd_add(target: str, n: int, headers: list) -> float:
    """One request adding n avatars, then one tick read: seconds until that tick came."""
    with grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 256 << 20)]) as ch:
        q = [pb.CrowdRequest(add=[pb.CrowdAdd(id=i, seed=i, position=pb.Vec2(x=float(i % 100), z=float(i // 100)))
                                  for i in range(n)], frames=1)]
        t = time.monotonic()
        call = pb_grpc.MotionStub(ch).Crowd(iter(q), metadata=headers)
        statuses = [r.WhichOneof("kind") for r in call]
        assert "frames" in statuses, statuses
        return time.monotonic() - t


def run(target: str, url: str, keys: tuple[str | None, str | None] = (None, None)) -> dict:
    a, b = keys
    meta = [("authorization", f"Bearer {a}")] if a else []
    late0 = read(httpx.get(url + "/metrics", headers={"Authorization": f"Bearer {a}"} if a else {}).text,
                 "vinn_late_ticks_total")
    by = Bystander(target, meta)
    time.sleep(3.0)
    marks = {}
    t = time.monotonic()
    time.sleep(4.0)
    marks["alone"] = (t, time.monotonic())
    t = time.monotonic()
    r1 = _concurrent(url, [(BIG_CLIPS, a)])
    marks["one request of 64 x 10 s clips"] = (t, time.monotonic())
    t = time.monotonic()
    r8 = _concurrent(url, [(BIG_CLIPS, a)] * 8)
    marks["eight concurrent requests of 64 x 10 s clips"] = (t, time.monotonic())
    time.sleep(1.0)
    t = time.monotonic()
    add_s = _crowd_add(target, 10000, meta)
    time.sleep(0.5)
    marks["an add of 10,000 crowd avatars"] = (t, time.monotonic())
    time.sleep(1.0)
    # fairness: client A's burst of 8, then client B's one short clip
    t = time.monotonic()
    fair: list = [None] * 2
    burst = threading.Thread(target=lambda: fair.__setitem__(0, _concurrent(url, [(BIG_CLIPS, a)] * 8, 0.05)))
    burst.start()
    time.sleep(1.0)
    short: list = [None]
    _post(url, {"seconds": 1}, b, short, 0)
    burst.join()
    marks["a burst of 8 from one client, 1 s clip from another"] = (t, time.monotonic())
    stamps = by.stamps()
    late1 = read(httpx.get(url + "/metrics", headers={"Authorization": f"Bearer {a}"} if a else {}).text,
                 "vinn_late_ticks_total")
    return {"bystander": {k: window(stamps, *v) for k, v in marks.items()},
            "statuses": {"one": [s for s, _ in r1], "eight": [s for s, _ in r8], "burst": [s for s, _ in fair[0]]},
            "eight_requests_s": round(max(d for _, d in r8), 1), "crowd_add_10000_first_tick_s": round(add_s, 2),
            "other_clients_1s_clip_latency_s": round(short[0][1], 2), "other_clients_status": short[0][0],
            "late_ticks_counted": late1 - late0}


def isolation_bench(a) -> None:
    from .process import ServerProcess

    keys = (None, None)
    # BIG_CLIPS is past the default max_request_seconds: allowed, so that the figures
    # compare with the records made before there was one (a variable older servers ignore)
    extra, env = ["--max-sessions", "5000"], {"VINN_MAX_REQUEST_SECONDS": "640"}
    root = Path(a.server_root) if getattr(a, "server_root", None) else None
    if a.keys_file:
        lines = [[w for w in ln.split() if "=" not in w] for ln in Path(a.keys_file).read_text().splitlines()
                 if ln.strip()]
        keys = (lines[0][-1], lines[1][-1])
        env["VINN_API_KEYS_FILE"] = a.keys_file
    server = ServerProcess(a.model, *extra, env=env, cwd=root)
    try:
        out = run(server.target, server.url, keys)
    finally:
        server.terminate()
    print(json.dumps(out, indent=None if a.json else 1))
