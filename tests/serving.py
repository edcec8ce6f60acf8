"""Request helpers for the service tests."""
from __future__ import annotations

import queue
import threading
import time

import grpc

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.tools.process import ServerProcess as Server  # noqa: F401


def start(seed: int = 0, clock=pb.CLOCK_LOCKSTEP, **kw) -> pb.AvatarRequest:
    return pb.AvatarRequest(start=pb.Start(seed=seed, clock=clock, **kw))


def control(**kw) -> pb.AvatarRequest:
    return pb.AvatarRequest(control=pb.Control(**kw))


def advance(n: int) -> pb.AvatarRequest:
    return pb.AvatarRequest(advance=pb.Advance(frames=n))


class Stream:
    """A bidirectional stream driven from the test: send() requests, read responses. Its
    deadline bounds every read: a stream the server neither feeds nor ends fails the test
    with DEADLINE_EXCEEDED instead of hanging the run."""

    def __init__(self, call, first, deadline_s: float = 240.0):
        self.q: queue.Queue = queue.Queue()
        self.q.put(first)
        self.responses = call(iter(self.q.get, None), timeout=deadline_s)

    def send(self, req) -> None:
        self.q.put(req)

    def close(self) -> None:
        self.q.put(None)


def read_until_cancelled(responses, each=lambda r: None) -> None:
    """Read a stream until the test cancels it (a lockstep stream's asks are computed as
    its client reads), `each` response handed on."""
    try:
        for r in responses:
            each(r)
    except grpc.RpcError as e:
        assert e.code() == grpc.StatusCode.CANCELLED, e


class Listener:
    """A real-time stream read on a thread, as a healthy client beside the case under test:
    `stamps` holds (arrival, frame index) of each frame."""

    def __init__(self, server, seed: int, *first):
        self.stream = Stream(server.stub.Avatar, start(seed, clock=pb.CLOCK_REAL_TIME))
        next(self.stream.responses)
        for req in first:
            self.stream.send(req)
        self.stamps: list[tuple[float, int]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        read_until_cancelled(self.stream.responses, lambda r: self.stamps.append((time.monotonic(), r.frame.index)))

    def frames_between(self, t0: float, t1: float) -> int:
        return sum(1 for t, _ in self.stamps if t0 <= t <= t1)

    def stop(self) -> None:
        self.stream.responses.cancel()
        self._thread.join(5)


FRAME_MS = 1000 / 60  # the real-time clock's period: gaps are held in frames of it, not in wall-clock bounds


def kept_its_rate(stamps, alone: tuple[float, float], load: tuple[float, float], share: float = 0.97,
                  p99_times: float = 2.5, gap_frames: float | None = None) -> tuple[bool, dict]:
    """A real-time stream under load against the same stream alone just before, on the same
    (shared, noisy) machine: at least `share` of its frames per second, a p99 interval at
    most `p99_times` its own alone, and no gap past `gap_frames` frame periods."""
    from vinn.tools.isolation import window
    a, b = window(stamps, *alone), window(stamps, *load)
    ok = b["fps"] >= share * a["fps"] and b["p99_interval_ms"] <= p99_times * a["p99_interval_ms"]
    if gap_frames is not None:
        ok = ok and b["max_gap_ms"] <= gap_frames * FRAME_MS
    return ok, {"alone": a, "load": b}
