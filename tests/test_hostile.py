"""Random hostile input against a live server, from a fixed seed: every request gets a
status that says what is wrong (never UNKNOWN or INTERNAL, never HTTP 500), the server
keeps its memory and its other clients. Cases found this way are in test_service.py by
name; this test keeps looking for more (run against the code before those fixes, it
failed on NaN frames from a start near float32's limit, and timed out on a clip count of
10**30 that ran the server out of memory)."""
from __future__ import annotations

import json
import random
import time

import grpc
import httpx
import numpy as np
import pytest

from vinn.gen.vinn.v1 import vinn_pb2 as pb

from serving import Listener, control

EXPECTED = {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION,
            grpc.StatusCode.RESOURCE_EXHAUSTED}
# a lockstep client that asks for nothing more waits for nothing: the deadline ends it
WAITING = grpc.StatusCode.DEADLINE_EXCEEDED
ODD = [0.0, -0.0, 1e-45, 1e30, -3.4e38, 3.4e38, float("nan"), float("inf"), -float("inf"), 2.0**31, 20.0]
NAMES = ["", "normal", "robot", "\x00", "é" * 200, "x" * 5000, "walk", "RUN", "nope"]


class Hostile:
    """Messages that are sane most of the time and odd the rest, so that sequences get past
    their first message often enough to reach the deeper checks."""

    def __init__(self, seed: int, odd: float = 0.25):
        self.r, self.odd = random.Random(seed), odd

    def weird(self) -> bool:
        return self.r.random() < self.odd

    def num(self) -> float:
        return self.r.choice(ODD) if self.weird() else self.r.uniform(-3, 3)

    def name(self, sane: str = "") -> str:
        return self.r.choice(NAMES) if self.weird() else sane

    def count(self, sane, odd):
        return self.r.choice(odd if self.weird() else sane)

    def vec(self) -> pb.Vec2:
        return pb.Vec2(x=self.num(), z=self.num())

    def control(self) -> pb.Control:
        c, r = pb.Control(style=self.name()), self.r
        if r.random() < 0.7:
            c.velocity.CopyFrom(self.vec())
        if r.random() < 0.3:
            c.facing = self.num()
        if r.random() < 0.3:
            c.gait = self.name("walk")
        elif r.random() < 0.4:
            c.speed = self.num()
        if r.random() < 0.2:
            c.trajectory.extend(self.vec() for _ in range(self.count([5], [0, 1, 4, 6, 50])))
        return c

    def start(self) -> pb.Start:
        return pb.Start(model=self.name(), seed=self.r.choice([0, 2**63, 2**64 - 1, 7]), style=self.name(),
                        position=self.vec(), heading=self.num(), clock=self.count([1, 2, 2], [0, 7, -1]),
                        sampling=self.count([0, 1, 2, 3], [9, -2]))

    def avatar(self, first: bool) -> pb.AvatarRequest:
        r = self.r.random()
        if (first and not self.weird()) or r < 0.05:
            return pb.AvatarRequest(start=self.start())
        if r < 0.5:
            return pb.AvatarRequest(control=self.control())
        if r < 0.95:
            return pb.AvatarRequest(advance=pb.Advance(frames=self.count([1, 5, 60], [0, 601, 2**32 - 1])))
        return pb.AvatarRequest()

    def crowd(self, first: bool, ids: set) -> pb.CrowdRequest:
        r, q = self.r, pb.CrowdRequest(model=self.name() if first else "")
        for _ in range(r.choice([0, 1, 3, 20])):
            i = r.choice(sorted(ids)) if ids and self.weird() else r.randrange(10**6)
            q.add.append(pb.CrowdAdd(id=i, seed=r.randrange(2**64), style=self.name(), position=self.vec(),
                                     heading=self.num(), sampling=self.count([0, 1, 2, 3], [8])))
            ids.add(i)
        if ids and self.weird():
            q.remove.extend(r.sample(sorted(ids), 1) + ([2**64 - 1] if self.weird() else []))
        for _ in range(r.choice([0, 1, 5])):
            q.control.append(pb.CrowdControl(id=r.choice(sorted(ids)) if ids and not self.weird() else 2**64 - 1,
                                             control=self.control()))
        if r.random() < 0.3:
            k = r.choice([0, 1, 3])
            q.velocity_ids.extend(r.choice(sorted(ids)) if ids else 0 for _ in range(k))
            size = self.count([8 * k], [8 * k + 3, 0, 4])
            q.velocities = np.float32([self.num() for _ in range(size // 4 + 1)]).tobytes()[:size]
        q.frames = self.count([0, 1, 5], [601, 2**32 - 1])
        return q

    CLIP_ODD = {  # each field's odd values, mostly of the right type: they pass the parser
        "seconds": [1e308, 1e-300, 0, 1e9], "frames": [0, 2**64, 10**30, 36001],
        "count": [0, 65, 10**30, 2**64], "seed": [-1, 2**64 - 1, 2**64], "speed": [1e308, -1, 6.0001],
        "turn": [1e308, 181, -1e-300], "path": [[[1e308, -1e308]], [[3.4e38, 0]], [[0, 0]] * 1001, [], [[0, 0, 0]]],
        "style": NAMES, "gait": ["fly", "", None], "sampling": ["NaN", ""], "model": ["nope", "", 1],
        "foot_ik": [1e308, "x"], "bogus": [1],
        "clips": [[], [{"count": 40}] * 2, [{"frames": 2}] * 70, [{"frames": 1, "model": "nope"}]]}

    def clip_body(self) -> str:
        """A sane clip spec with one or two fields odd, or a body that is not a spec."""
        if self.r.random() < 0.1:
            return self.r.choice(["", "null", "[]", "{", '"x"', "{}" * 1000])
        body = {"frames": self.r.choice([1, 5, 60])} if self.r.random() < 0.5 else {"seconds": 0.5}
        for key in self.r.sample(sorted(self.CLIP_ODD), self.r.choice([1, 1, 2])):
            body[key] = self.r.choice(self.CLIP_ODD[key])
        if "clips" in body:
            body = {"clips": body["clips"]}
        if ("seconds" in body) + ("frames" in body) == 2 and self.r.random() < 0.8:
            body.pop(self.r.choice(["seconds", "frames"]))
        return json.dumps(body)


def _finite(r) -> bool:
    """A response's numbers are finite (a header has none to check)."""
    if isinstance(r, pb.AvatarResponse):
        f = r.frame
        return r.WhichOneof("kind") == "header" or bool(np.isfinite([*f.positions, *f.rotations, f.heading]).all())
    if r.WhichOneof("kind") == "header":
        return True
    return all(np.isfinite(np.frombuffer(b, "<f4")).all() for b in (r.frames.positions, r.frames.rotations,
                                                                   r.frames.root_positions))


def _status(call, seen: dict) -> grpc.StatusCode:
    try:
        for r in call:
            assert _finite(r), f"non-finite numbers in {str(r)[:300]}"
            seen["responses"] = seen.get("responses", 0) + 1
    except grpc.RpcError as e:
        return e.code()
    return grpc.StatusCode.OK


@pytest.mark.slow
def test_hostile_sequences_get_statuses_and_leave_the_server_well(server):
    healthy = Listener(server, 3, control(speed=1.3))
    time.sleep(0.5)
    base0 = time.monotonic()
    time.sleep(1.0)
    alone = healthy.frames_between(base0, base0 + 1.0)  # its rate on this machine now
    h, seen = Hostile(seed=20261215, odd=0.06), {}
    t0 = time.monotonic()
    for i in range(200):
        if i % 2:
            ids: set = set()
            reqs = [h.crowd(k == 0, ids) for k in range(h.r.choice([1, 2, 5]))]
            code = _status(server.stub.Crowd(iter(reqs), timeout=5), seen)
        else:
            reqs = [h.avatar(k == 0) for k in range(h.r.choice([1, 2, 3, 5, 10]))]
            code = _status(server.stub.Avatar(iter(reqs), timeout=5), seen)
        seen[code] = seen.get(code, 0) + 1
        assert code in EXPECTED or code == WAITING, (code, [str(r)[:300] for r in reqs])
    t1 = time.monotonic()
    healthy.stop()
    rate = healthy.frames_between(t0, t1) / (t1 - t0)
    assert rate > 0.5 * alone, f"the healthy stream went from {alone} to {rate:.1f} frames/s"
    # deep enough: many sequences get past their first message, and frames come back
    assert seen.get(grpc.StatusCode.OK, 0) > 20 and seen.get(grpc.StatusCode.INVALID_ARGUMENT, 0) > 50, seen
    assert seen["responses"] > 300, seen
    h = Hostile(seed=20261216)
    with httpx.Client(base_url=server.url, timeout=60) as http:
        for _ in range(150):
            body = h.clip_body()
            r = http.post("/clips", content=body, headers={"content-type": "application/json"})
            assert r.status_code in (200, 413, 422), (r.status_code, body[:300], r.text[:300])
            assert r.status_code == 200 or "detail" in r.json()
        assert http.post("/clips", json={"frames": 60, "seed": 7}).status_code == 200
    assert server.proc.poll() is None and server.wait_sessions(0) == 0
    with open(f"/proc/{server.proc.pid}/status") as f:
        rss_mb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024
    assert rss_mb < 1500, f"the server holds {rss_mb:.0f} MB after the hostile input"
