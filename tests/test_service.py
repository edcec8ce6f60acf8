"""The service end to end: a real server process, real gRPC and HTTP clients."""
from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from vinn.client import pack_velocities, unpack_crowd
from vinn.config import DEFAULT_MODEL
from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from vinn.service.metrics import read

from serving import Listener, Server, Stream, advance, control, read_until_cancelled, start

ROOT = Path(__file__).resolve().parents[1]


def lockstep_frames(server, seed: int, n: int) -> list:
    st = Stream(server.stub.Avatar, start(seed))
    header = next(st.responses)
    assert header.WhichOneof("kind") == "header" and len(header.header.skeleton.joint_names) == 21
    st.send(control(velocity=pb.Vec2(x=0.0, z=1.3)))
    st.send(advance(n))
    frames = [next(st.responses).frame for _ in range(n)]
    st.close()
    assert list(st.responses) == []  # the stream ends cleanly after what was asked for
    return frames


def test_lockstep_exact_frames_and_same_seed_same_motion(server):
    assert len(lockstep_frames(server, 2**64 - 1, 3)) == 3  # any uint64 seed
    results = {}

    def run(key, seed):
        results[key] = lockstep_frames(server, seed, 600)

    # daemons: a stream that never ends fails the test (its deadline, the test timeout)
    # without holding the run's exit
    threads = [threading.Thread(target=run, args=(k, s), daemon=True) for k, s in (("a", 7), ("b", 7), ("c", 8))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    a, b, c = results["a"], results["b"], results["c"]
    assert len(a) == len(b) == 600
    # the three sessions shared ticks: some lockstep ticks carried more than one avatar
    metrics = httpx.get(server.url + "/metrics").text
    one = read(metrics, "vinn_batch_avatars_bucket", clock="lockstep", le="1.0")
    total = read(metrics, "vinn_batch_avatars_count", clock="lockstep")
    assert one < total
    assert [f.index for f in a] == list(range(1, 601))
    assert all(fa.positions == fb.positions and fa.rotations == fb.rotations for fa, fb in zip(a, b))
    assert any(fa.positions != fc.positions for fa, fc in zip(a, c))  # another seed, another walk
    assert a[-1].root_position.z > 1.0  # it walked forward
    assert all(math.isfinite(v) for f in a for v in f.positions)


def test_lockstep_requests_take_effect_in_order_however_fast_they_come(server):
    """A client that sends advance(60), a new speed and advance(60) at once gets the frames
    of one that waits for the first 60 before it sends the rest: changes apply after the
    frames asked for before them, so a simulator's run does not depend on its timing."""
    def frames(pipelined: bool) -> list:
        st = Stream(server.stub.Avatar, start(21))
        next(st.responses)
        st.send(control(speed=1.0))
        st.send(advance(60))
        got = [] if pipelined else [next(st.responses).frame for _ in range(60)]
        st.send(control(speed=2.5, style="elderly"))
        st.send(advance(60))
        got += [next(st.responses).frame for _ in range(120 - len(got))]
        st.close()
        assert list(st.responses) == []
        return [list(f.positions) for f in got]
    assert frames(pipelined=True) == frames(pipelined=False)

    def crowd(pipelined: bool) -> list:
        st = Stream(server.stub.Crowd, pb.CrowdRequest(add=[pb.CrowdAdd(id=1, seed=3)], frames=30))
        next(st.responses)
        got = [] if pipelined else [next(st.responses).frames for _ in range(30)]
        st.send(pb.CrowdRequest(remove=[1], add=[pb.CrowdAdd(id=2, seed=4)], frames=30))
        got += [next(st.responses).frames for _ in range(60 - len(got))]
        st.close()
        return [(list(f.ids), f.positions) for f in got]
    got = crowd(pipelined=True)
    assert got == crowd(pipelined=False)
    assert [ids for ids, _ in got] == [[1]] * 30 + [[2]] * 30


def test_realtime_emits_about_sixty_frames_a_second(server):
    st = Stream(server.stub.Avatar, start(1, clock=pb.CLOCK_REAL_TIME))
    next(st.responses)
    st.send(control(speed=1.2))
    t0, n = time.monotonic(), 0
    for _ in st.responses:
        n += 1
        if time.monotonic() - t0 >= 2.0:
            break
    st.close()
    st.responses.cancel()
    assert 100 <= n <= 135, n


def test_crowd_of_100_for_300_ticks(server):
    adds = [pb.CrowdAdd(id=1000 + i, seed=i, style="elderly" if i % 2 else "normal",
                        position=pb.Vec2(x=float(i), z=0.0)) for i in range(100)]
    ctl = [pb.CrowdControl(id=1000 + i, control=pb.Control(speed=1.0 + 0.005 * i)) for i in range(100)]
    st = Stream(server.stub.Crowd, pb.CrowdRequest(add=adds, control=ctl, frames=1))
    header = next(st.responses).header
    J, C = len(header.skeleton.joint_names), len(header.skeleton.foot_contacts)
    got = []
    for tick in range(300):
        r = next(st.responses)
        f = unpack_crowd(r.frames, J, C)
        got.append(f)
        if tick == 149:  # change the crowd between ticks
            st.send(pb.CrowdRequest(remove=[1000, 1001], add=[pb.CrowdAdd(id=5, seed=5)], frames=1))
        elif tick < 299:
            st.send(pb.CrowdRequest(frames=1))
    st.close()
    assert len(got) == 300
    assert len(got[0]["ids"]) == 100 and len(got[-1]["ids"]) == 99
    assert 5 in got[-1]["ids"] and 1000 not in got[-1]["ids"]
    assert got[149]["frame"][0] == 150 and got[-1]["frame"][0] == 300
    moved = np.linalg.norm(got[-1]["root_position"][:, [0, 2]] - got[0]["root_position"][-99:, [0, 2]], axis=1)
    assert np.isfinite(got[-1]["positions"]).all() and got[-1]["positions"].shape == (99, J, 3)
    assert (moved[:-1] > 0.5).mean() > 0.9


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


@pytest.mark.slow
def test_a_crowd_that_asks_far_ahead_and_does_not_read_holds_little(server):
    """A crowd of 100 asks for 3,000 ticks and reads nothing for 2 s: the engine computes
    only a few ticks ahead of what the stream has sent (the server's memory stays), and
    then every tick arrives, in order."""
    adds = [pb.CrowdAdd(id=i, seed=i) for i in range(100)]
    st = Stream(server.stub.Crowd, pb.CrowdRequest(add=adds, frames=600))
    for _ in range(4):
        st.send(pb.CrowdRequest(frames=600))
    header = next(st.responses).header
    before = _rss_mb(server.proc.pid)
    time.sleep(2.0)
    grown = _rss_mb(server.proc.pid) - before
    J, C = len(header.skeleton.joint_names), len(header.skeleton.foot_contacts)
    index = [unpack_crowd(next(st.responses).frames, J, C)["frame"][0] for _ in range(3000)]
    st.close()
    assert list(st.responses) == []
    assert grown < 30, f"the server grew by {grown:.0f} MB while the crowd did not read"
    assert index == list(range(1, 3001))


def test_packed_velocities_steer_a_crowd_as_controls_do(server):
    """The same crowd steered each tick by CrowdControl messages and by packed velocities
    walks the same, bit for bit; bad packed arrays are refused by name."""
    v = np.random.default_rng(1).uniform(-1.5, 1.5, (20, 10, 2)).astype(np.float32)

    def walk(packed: bool) -> list:
        st = Stream(server.stub.Crowd, pb.CrowdRequest(add=[pb.CrowdAdd(id=100 + i, seed=i) for i in range(10)]))
        next(st.responses)
        out = []
        for t in range(20):
            if packed:
                st.send(pb.CrowdRequest(frames=1, **pack_velocities(range(100, 110), v[t])))
            else:
                st.send(pb.CrowdRequest(frames=1, control=[pb.CrowdControl(id=100 + i, control=pb.Control(
                    velocity=pb.Vec2(x=float(v[t, i, 0]), z=float(v[t, i, 1])))) for i in range(10)]))
            out.append(next(st.responses).frames.positions)
        st.close()
        return out
    assert walk(packed=True) == walk(packed=False)
    for fields, words in (
        ({"velocity_ids": [1], "velocities": b"\0" * 4}, "2 float32"),
        ({"velocity_ids": [], "velocities": b"\0" * 3}, "got 3 bytes"),
        ({"velocity_ids": [7], "velocities": np.float32([0, 1]).tobytes()}, "no avatars with ids [7]"),
        ({"velocity_ids": [1], "velocities": np.float32([np.nan, 1]).tobytes()}, "finite"),
        ({"velocity_ids": [1], "velocities": np.float32([9, 0]).tobytes()}, "above the limit"),
    ):
        got, details = _status(lambda: list(server.stub.Crowd(iter([pb.CrowdRequest(add=[pb.CrowdAdd(id=1)]),
                                                                    pb.CrowdRequest(frames=1, **fields)]))))
        assert got == grpc.StatusCode.INVALID_ARGUMENT and words in details, (words, details)


def _status(fn) -> tuple:
    try:
        fn()
    except grpc.RpcError as e:
        return e.code(), e.details()
    return grpc.StatusCode.OK, ""


def _avatar_status(server, *reqs, wait_frames: int = 0):
    """Open an avatar stream with these requests and read until it ends; its status."""
    def go():
        for _ in server.stub.Avatar(iter(reqs), timeout=20):
            pass
    return _status(go)


BAD = [
    (
        "NaN velocity",
        (start(), control(velocity=pb.Vec2(x=float("nan"), z=0))),
        grpc.StatusCode.INVALID_ARGUMENT,
        "finite",
    ),
    ("infinite facing", (start(), control(facing=float("inf"))), grpc.StatusCode.INVALID_ARGUMENT, "finite"),
    ("speed too high", (start(), control(speed=50.0)), grpc.StatusCode.INVALID_ARGUMENT, "speed"),
    ("unknown model", (start(model="nope"),), grpc.StatusCode.INVALID_ARGUMENT, "unknown model"),
    ("unknown style", (start(style="robot"),), grpc.StatusCode.INVALID_ARGUMENT, "unknown style"),
    ("start too far", (start(position=pb.Vec2(x=3.3e38, z=0)),), grpc.StatusCode.INVALID_ARGUMENT, "from the origin"),
    ("unknown gait", (start(), control(gait="moonwalk")), grpc.StatusCode.INVALID_ARGUMENT, "unknown gait"),
    ("control before start", (control(speed=1.0),), grpc.StatusCode.FAILED_PRECONDITION, "first message"),
    ("second start", (start(), start()), grpc.StatusCode.FAILED_PRECONDITION, "already started"),
    (
        "advance in real time",
        (start(clock=pb.CLOCK_REAL_TIME), advance(5)),
        grpc.StatusCode.FAILED_PRECONDITION,
        "lockstep",
    ),
    ("advance too far", (start(), advance(100000)), grpc.StatusCode.INVALID_ARGUMENT, "frames"),
    (
        "short trajectory",
        (start(), control(trajectory=[pb.Vec2(x=0, z=1)])),
        grpc.StatusCode.INVALID_ARGUMENT,
        "trajectory",
    ),
    ("empty request", (start(), pb.AvatarRequest()), grpc.StatusCode.INVALID_ARGUMENT, "empty"),
    ("unknown gesture", (start(), control(gesture="juggle")), grpc.StatusCode.INVALID_ARGUMENT, "unknown gesture"),
    (
        "endless gesture",
        (start(), control(gesture="wave-left", gesture_seconds=1e9)),
        grpc.StatusCode.INVALID_ARGUMENT,
        "gesture_seconds",
    ),
    (
        "speed past the capture's fastest run",
        (start(), control(speed=5.0)),
        grpc.StatusCode.INVALID_ARGUMENT,
        "fastest run",
    ),
]


@pytest.mark.slow
def test_bad_input_gets_a_status_and_no_other_session_notices(server):
    healthy = Listener(server, 3, control(speed=1.3))
    time.sleep(0.5)
    base0 = time.monotonic()
    time.sleep(1.5)
    t0 = time.monotonic()
    before = healthy.frames_between(base0, t0) / (t0 - base0)
    for name, reqs, code, words in BAD:
        got, details = _avatar_status(server, *reqs)
        assert got == code, (name, got, details)
        assert words in details, (name, details)
    # an oversize message and a crowd with a bad control
    big = control(trajectory=[pb.Vec2(x=1.0, z=1.0)] * 400000)
    got, details = _avatar_status(server, start(), big)
    assert got == grpc.StatusCode.RESOURCE_EXHAUSTED, details
    got, details = _status(lambda: list(server.stub.Crowd(iter([pb.CrowdRequest(
        add=[pb.CrowdAdd(id=1)], control=[pb.CrowdControl(id=2, control=pb.Control(speed=1))])]))))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "no avatars with ids [2]" in details
    got, details = _status(lambda: list(server.stub.Crowd(iter([pb.CrowdRequest(
        add=[pb.CrowdAdd(id=1)], frames=100000)]))))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "frames must be" in details
    # past the session limit
    extra = [Stream(server.stub.Avatar, start(i)) for i in range(11)]
    for s in extra:  # each has its header: the sessions are live
        next(s.responses)
    got, details = _avatar_status(server, start())
    assert got == grpc.StatusCode.RESOURCE_EXHAUSTED and "limit" in details
    for s in extra:
        s.close()
    t1 = time.monotonic()
    time.sleep(0.3)
    healthy.stop()
    rate = healthy.frames_between(t0, t1) / (t1 - t0)
    # the same rate as before the bad inputs (60 per second on an idle machine)
    assert rate > 0.8 * before, f"the healthy session went from {before:.1f} to {rate:.1f} frames/s"
    idx = [i for _, i in healthy.stamps]
    assert idx == sorted(idx)
    assert server.wait_sessions(0) == 0


def test_avatars_past_the_servers_limit_are_refused(server):
    """The test server holds at most 250 avatars in all sessions together."""
    crowd = Stream(server.stub.Crowd, pb.CrowdRequest(add=[pb.CrowdAdd(id=i) for i in range(200)], frames=1))
    next(crowd.responses)
    next(crowd.responses)  # the 200 are live
    got, details = _status(lambda: list(server.stub.Crowd(iter([pb.CrowdRequest(
        add=[pb.CrowdAdd(id=i) for i in range(100)])]))))
    assert got == grpc.StatusCode.RESOURCE_EXHAUSTED and "limit of 250 avatars" in details
    crowd.send(pb.CrowdRequest(add=[pb.CrowdAdd(id=1000 + i) for i in range(50)], frames=1))
    assert len(next(crowd.responses).frames.ids) == 250
    got, details = _avatar_status(server, start())
    assert got == grpc.StatusCode.RESOURCE_EXHAUSTED and "limit of 250 avatars" in details
    crowd.close()
    assert list(crowd.responses) == []
    assert server.wait_sessions(0) == 0
    assert _avatar_status(server, start(), advance(1))[0] == grpc.StatusCode.OK  # room again


@pytest.fixture(scope="module")
def brief(tiny_model_dir):
    """A server with an idle timeout of 3 s, for the tests of it."""
    s = Server(tiny_model_dir, "--idle-timeout-s", "3")
    yield s
    s.terminate()


@pytest.mark.slow
def test_disconnect_and_idle_timeout_free_sessions(brief):
    server = brief
    streams = [Stream(server.stub.Avatar, start(i, clock=pb.CLOCK_REAL_TIME)) for i in range(3)]
    for s in streams:
        next(s.responses)
    assert server.wait_sessions(3) == 3
    for s in streams:
        s.responses.cancel()  # the client goes away
    assert server.wait_sessions(0) == 0
    t0 = time.monotonic()  # before the stream opens: its idle clock cannot start earlier
    idle = Stream(server.stub.Avatar, start(9))
    next(idle.responses)
    assert server.wait_sessions(1) == 1
    with pytest.raises(grpc.RpcError) as e:
        list(idle.responses)
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED and "idle" in e.value.details()
    assert 2.5 < time.monotonic() - t0 < 10
    assert server.wait_sessions(0) == 0


@pytest.mark.slow
def test_a_real_time_listener_is_not_idle(brief):
    """Reading frames is activity: a client that only listens outlives the idle timeout (3 s)."""
    server = brief
    listener = Stream(server.stub.Avatar, start(4, clock=pb.CLOCK_REAL_TIME))
    next(listener.responses)
    t0, count, open_past = time.monotonic(), 0, False
    for r in listener.responses:
        count += 1
        if time.monotonic() - t0 > 4.5:
            open_past = True  # still streaming past the idle timeout (the loop ends if the stream does)
            break
    assert open_past and count > 1 and r.frame.index > 0
    listener.responses.cancel()
    assert server.wait_sessions(0) == 0


def _dropped_total(server) -> float:
    return read(httpx.get(server.url + "/metrics").text, "vinn_dropped_frames_total")


@pytest.mark.slow
def test_a_slow_reader_loses_its_oldest_frames_and_no_other_session_waits(server):
    """A client that stops reading for 2 s: its bounded queue (30 frames) keeps the newest,
    the frames in between are dropped and counted, and a healthy stream keeps 60 a second."""
    dropped_before = _dropped_total(server)
    healthy = Listener(server, 6)
    time.sleep(0.5)
    base0 = time.monotonic()
    time.sleep(1.0)
    alone = healthy.frames_between(base0, base0 + 1.0)  # its rate on this machine now
    # a small receive window, so that the transport's buffers fill within the stall
    with grpc.insecure_channel(server.target, options=[("grpc.http2.bdp_probe", 0),
                                                       ("grpc.http2.lookahead_bytes", 8192)]) as ch:
        slow = Stream(pb_grpc.MotionStub(ch).Avatar, start(7, clock=pb.CLOCK_REAL_TIME))
        next(slow.responses)
        time.sleep(2.0)
        got, t0 = [], time.monotonic()
        for r in slow.responses:
            got.append((r.frame.index, r.dropped_frames))
            if time.monotonic() - t0 > 0.5:
                break
        slow.responses.cancel()
    healthy.stop()
    index = [i for i, _ in got]
    assert index == sorted(index)
    missing = sum(b - a - 1 for a, b in zip(index, index[1:]))
    assert missing > 30, index  # 2 s of frames, far more than the queue holds
    assert got[-1][1] == missing  # each dropped frame counted, none lost otherwise
    assert _dropped_total(server) - dropped_before >= missing
    during = healthy.frames_between(t0 - 2.0, t0) / 2.0
    assert during > 0.8 * alone, f"the healthy stream went from {alone} to {during:.1f} frames/s"
    assert server.wait_sessions(0) == 0


def test_health_reflection_and_unary_calls(server):
    health = health_pb2_grpc.HealthStub(server.channel)
    assert health.Check(health_pb2.HealthCheckRequest(service="")).status == health_pb2.HealthCheckResponse.SERVING
    assert health.Check(health_pb2.HealthCheckRequest(service="vinn.v1.Motion")).status == \
        health_pb2.HealthCheckResponse.SERVING
    refl = reflection_pb2_grpc.ServerReflectionStub(server.channel)
    resp = next(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert {"vinn.v1.Motion", "grpc.health.v1.Health"} <= names
    # v1, as grpcurl and current tools ask first: the same messages on the wire as v1alpha's
    v1 = server.channel.stream_stream("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
                                      request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                                      response_deserializer=reflection_pb2.ServerReflectionResponse.FromString)
    got = list(v1(iter([reflection_pb2.ServerReflectionRequest(list_services=""),
                        reflection_pb2.ServerReflectionRequest(file_containing_symbol="vinn.v1.Motion")])))
    assert {"vinn.v1.Motion", "grpc.reflection.v1.ServerReflection"} <= {
        x.name for x in got[0].list_services_response.service
    }
    from google.protobuf import descriptor_pb2

    files = [
        descriptor_pb2.FileDescriptorProto.FromString(b) for b in got[1].file_descriptor_response.file_descriptor_proto
    ]
    assert any(f.package == "vinn.v1" and "Motion" in [x.name for x in f.service] for f in files)
    skel = server.stub.GetSkeleton(pb.GetSkeletonRequest())
    assert skel.joint_names[0] == "Hips" and len(skel.offsets) == 3 * len(skel.joint_names) and skel.fps == 60
    models = server.stub.ListModels(pb.ListModelsRequest()).models
    assert [m.name for m in models] == ["tiny"] and models[0].is_default and "CC BY-NC" in models[0].licence
    with pytest.raises(grpc.RpcError) as e:
        server.stub.GetSkeleton(pb.GetSkeletonRequest(model="nope"))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_post_clips_returns_bvh_an_independent_parser_reads(server, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    r = httpx.post(server.url + "/clips", json={"frames": 90, "gait": "walk", "seed": 7}, timeout=60)
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    p = tmp_path / "walk.bvh"
    p.write_bytes(r.content)
    root = bvhio.readAsHierarchy(str(p))
    assert len(root.Keyframes) == 90 and root.Name == "Hips"
    again = httpx.post(server.url + "/clips", json={"frames": 90, "gait": "walk", "seed": 7}, timeout=60)
    assert again.content == r.content  # seeds reproduce
    z = httpx.post(server.url + "/clips", json={"seconds": 0.5, "count": 3, "path": [[0, 2], [1, 3]]}, timeout=60)
    assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
    assert len(names) == 3
    lst = httpx.post(server.url + "/clips", json={"clips": [{"frames": 10}, {"frames": 20, "gait": "run"}]}, timeout=60)
    assert len(zipfile.ZipFile(io.BytesIO(lst.content)).namelist()) == 2


def test_a_batch_of_clips_does_not_stall_the_real_time_streams(server):
    """64 clips of 10 s (25 MB of BVH, zipped) while a real-time stream runs: the stream's
    longest wait stays short (zipping on the event loop had stopped every stream for 1.4 s)."""
    live = Listener(server, 8)
    time.sleep(0.3)
    r = httpx.post(server.url + "/clips", json={"seconds": 10, "count": 64}, timeout=120)
    t_done = time.monotonic()
    time.sleep(0.3)
    live.stop()
    assert r.status_code == 200 and len(zipfile.ZipFile(io.BytesIO(r.content)).namelist()) == 64
    times = [t for t, _ in live.stamps if t <= t_done + 0.3]
    gap = max(b - a for a, b in zip(times, times[1:]))
    assert gap < 0.4, f"the real-time stream waited {gap * 1000:.0f} ms for a frame"


@pytest.mark.parametrize("body,field", [
    ({"seconds": -1}, "seconds"), ({"seconds": 1, "frames": 10}, "seconds or frames"),
    ({"gait": "fly"}, "gait"), ({"speed": 99}, "speed"), ({"style": "robot"}, "style"),
    ({"seconds": 100000}, "seconds"), ({"path": [[0, 1, 2]]}, "path"), ({"bogus": 1}, "bogus"),
    ({"gait": "stand", "speed": 2}, "speed"), ({"model": "nope"}, "model"),
    ({"turn": 10, "path": [[1, 1]]}, "turn"), ({"count": 1000}, "count"),
    ({"count": 10**30}, "count"), ({"clips": [{"count": 40}, {"count": 40}]}, "count"),
    ({"clips": [{"frames": 1}] * 70}, "clips"), ({"seconds": 1e308}, "seconds"),
    ({"gesture": "juggle"}, "gesture"), ({"gesture": "wave-left", "gesture_seconds": 1e9}, "gesture_seconds"),
    ({"speed": 5.0}, "speed"), ({"path": [[1e300, 0]], "seconds": 2}, "path"), ({"path": [[3.5e38, 0]]}, "path"),
])
def test_clip_validation_errors_are_422_and_name_the_field(server, body, field):
    """One error shape for every refusal, its loc naming the field."""
    r = httpx.post(server.url + "/clips", json=body, timeout=30)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert any(field in e["loc"] or field in e["msg"] for e in detail), detail
    assert all(set(e) == {"loc", "msg", "type"} and e["loc"][0] == "body" for e in detail)


@pytest.mark.slow
@pytest.mark.parametrize("body", [{"seconds": 11, "count": 64}, {"clips": [{"seconds": 60}] * 11},
                                  {"clips": [{"path": [[0, 2.0 * k] for k in range(1, 200)]}] * 11}])
def test_a_request_past_its_motion_budget_is_refused_before_any_work(server, body):
    """The server's max_request_seconds (640 here) bounds a request's clips together, an
    open-ended path clip at the most it may take: past it, a 422 that names the setting
    and says what to do; at the budget, the clips."""
    r = httpx.post(server.url + "/clips", json=body, timeout=30)
    assert r.status_code == 422
    (e,) = r.json()["detail"]
    assert (
        e["type"] == "too_much_motion" and "max_request_seconds (640 s)" in e["msg"] and "several requests" in e["msg"]
    )
    assert httpx.post(server.url + "/clips", json={"seconds": 10, "count": 64}, timeout=120).status_code == 200


@pytest.mark.parametrize("text,field", [('{"seconds": NaN}', "seconds"), ('{"frames": 1e400}', "frames"),
                                        ('{"path": [[0, Infinity]]}', "path")])
def test_non_finite_numbers_are_422_not_500(server, text, field):
    """Python's JSON reader takes NaN and Infinity; they are refused, naming the field."""
    r = httpx.post(server.url + "/clips", content=text, headers={"content-type": "application/json"}, timeout=30)
    assert r.status_code == 422 and field in r.json()["detail"][0]["loc"]


def test_a_body_past_the_limit_is_413_before_it_is_read(server):
    """A REST body is held to max_message_bytes as a gRPC message is (uvicorn would read any
    size into memory), whether it declares its length or streams in chunks."""
    big = b'{"path": [' + b"[0, 0], " * 600_000 + b'[0, 0]]}'
    r = httpx.post(server.url + "/clips", content=big, headers={"content-type": "application/json"}, timeout=30)
    assert r.status_code == 413 and "limit" in r.json()["detail"][0]["msg"]
    chunks = (big[i:i + 65536] for i in range(0, len(big), 65536))
    r = httpx.post(server.url + "/clips", content=chunks, headers={"content-type": "application/json"}, timeout=30)
    assert r.status_code == 413
    assert httpx.post(server.url + "/clips", json={"frames": 5}, timeout=30).status_code == 200


def test_rest_info_endpoints(server):
    assert httpx.get(server.url + "/healthz").json()["status"] == "alive"
    assert httpx.get(server.url + "/readyz").status_code == 200
    m = httpx.get(server.url + "/models").json()
    assert m["default"] == "tiny" and m["models"][0]["gaits"] == ["stand", "walk", "run"]
    s = httpx.get(server.url + "/skeleton").json()
    assert len(s["joint_names"]) == 21 and s["units"] == "metres"
    # the same description as gRPC's, in JSON
    g = server.stub.GetSkeleton(pb.GetSkeletonRequest())
    assert s["joint_names"] == list(g.joint_names) and s["parents"] == list(g.parents)
    assert np.allclose(np.ravel(s["offsets"]), g.offsets, atol=1e-6)
    info = {i.name: i for i in server.stub.ListModels(pb.ListModelsRequest()).models}
    assert all(r["is_default"] == info[r["name"]].is_default and r["styles"] == list(info[r["name"]].styles)
               for r in m["models"])
    text = httpx.get(server.url + "/metrics").text
    for name in ("vinn_live_sessions", "vinn_frames_total", "vinn_tick_seconds", "vinn_batch_avatars",
                 "vinn_dropped_frames_total", "vinn_clip_requests_total", "vinn_clip_request_seconds"):
        assert name in text
    assert "openapi" in httpx.get(server.url + "/openapi.json").json()
    one = info["tiny"]
    assert 0 < one.max_speed < 6 and "wave-both" in one.gestures and set(one.natural_walk) == set(one.styles)
    assert m["models"][0]["max_speed"] == pytest.approx(one.max_speed)


def test_gestures_and_open_ended_paths_over_grpc_and_rest(server):
    """A gesture is a control like any other; a path clip without a length ends by itself."""
    st = Stream(server.stub.Avatar, start(seed=4))
    next(st.responses)
    st.send(control(gait="stand"))
    st.send(control(gesture="wave-both", gesture_seconds=0.5))
    st.send(advance(60))
    st.send(control(gesture="none"))
    st.send(advance(10))
    st.close()
    frames = [r.frame for r in st.responses]
    assert len(frames) == 70 and all(np.isfinite(f.rotations).all() for f in frames)
    r = httpx.post(server.url + "/clips", json={"gesture": "raise-right", "seconds": 2}, timeout=60)
    assert r.status_code == 200 and "Frames: 120" in r.text
    r = httpx.post(server.url + "/clips", json={"path": [[0.0, 1.0], [0.5, 1.5]]}, timeout=60)
    assert r.status_code == 200
    frames = int(r.text.split("Frames:")[1].split()[0])
    assert 60 < frames <= 120 * 60  # until the avatar has stopped, or the clip limit


@pytest.mark.slow
def test_a_lockstep_session_ending_leaves_real_time_avatars_alone(tiny_model_dir):
    """The two clocks number their avatars alike: on a fresh server the first lockstep avatar
    and the first real-time one are both 0, and the lockstep session's end must not take
    the real-time avatar's frames with it (it did, until the engine checked whose id it was)."""
    s = Server(tiny_model_dir, "--idle-timeout-s", "5")  # a starved stream ends soon
    live = Stream(s.stub.Avatar, start(1, clock=pb.CLOCK_REAL_TIME))
    try:
        next(live.responses)
        assert len(lockstep_frames(s, 2, 10)) == 10  # opens, advances and ends a lockstep session
        # a stream whose avatar was taken gets no frames and ends at the idle timeout (5 s):
        # its next 90 frames come, whatever the machine's speed
        frames = [next(live.responses).frame.index for _ in range(90)]
        assert frames == sorted(frames) and len(set(frames)) == 90
    finally:
        live.responses.cancel()
        s.terminate()


@pytest.mark.slow
def test_a_big_lockstep_crowd_does_not_hold_back_the_real_time_clock():
    """Beside a crowd of 2,000 in lockstep (long ticks with the shipped model), a real-time
    stream keeps its rate alone, within a fifth: the two clocks tick on threads of their own."""
    from vinn.nets.checkpoint import resolve, shipped_models
    if DEFAULT_MODEL not in shipped_models():
        pytest.skip("the default model is not shipped in this checkout")
    s = Server(resolve(DEFAULT_MODEL))
    try:
        crowd = Stream(s.stub.Crowd, pb.CrowdRequest(add=[pb.CrowdAdd(id=i, seed=i) for i in range(2000)],
                                                     frames=600))
        next(crowd.responses)
        threading.Thread(target=read_until_cancelled, args=(crowd.responses,), daemon=True).start()
        live = Listener(s, 1)
        time.sleep(1.0)
        t0 = time.monotonic()
        time.sleep(3.0)
        rate = live.frames_between(t0, t0 + 3.0) / 3.0
        crowd.responses.cancel()
        time.sleep(1.0)
        t1 = time.monotonic()
        time.sleep(2.0)
        alone = live.frames_between(t1, t1 + 2.0) / 2.0  # the same stream without the crowd
        live.stop()
        assert rate > 0.8 * alone, f"{rate:.1f} real-time frames/s beside the crowd, {alone:.1f} alone"
    finally:
        s.terminate()


@pytest.mark.slow
def test_sigterm_drains(tiny_model_dir):
    s = Server(tiny_model_dir, "--drain-grace-s", "1.5")
    live = Stream(s.stub.Avatar, start(1, clock=pb.CLOCK_REAL_TIME))
    next(live.responses)
    clip = {}
    t = threading.Thread(target=lambda: clip.setdefault("r", httpx.post(
        s.url + "/clips", json={"seconds": 20, "count": 4}, timeout=120)), daemon=True)
    t.start()
    time.sleep(0.3)
    s.proc.send_signal(__import__("signal").SIGTERM)
    time.sleep(0.3)
    assert httpx.get(s.url + "/readyz").status_code == 503
    health = health_pb2_grpc.HealthStub(s.channel)
    assert health.Check(health_pb2.HealthCheckRequest(service="")).status == health_pb2.HealthCheckResponse.NOT_SERVING
    got, details = _avatar_status(s, start())
    assert got == grpc.StatusCode.UNAVAILABLE
    with pytest.raises(grpc.RpcError) as e:
        for _ in live.responses:
            pass
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE and "shutting down" in e.value.details()
    t.join(120)
    assert clip["r"].status_code == 200  # the in-flight clip request completed
    assert s.proc.wait(30) == 0
    # the log is JSON lines: it served on uvloop, drained and stopped
    events = [json.loads(rec["msg"]) for line in Path(s.log.name).read_text().splitlines()
              if line.startswith("{") and (rec := json.loads(line))["msg"].startswith("{")]
    assert events[0]["event"] == "serving" and events[0]["event_loop"] == "uvloop"
    assert events[-1] == {"event": "stopped"}


def test_same_seed_same_motion_over_grpc_and_rest(server):
    from vinn.motion.bvh import parse_bvh
    st = Stream(server.stub.Avatar, start(11))
    next(st.responses)
    st.send(control(velocity=pb.Vec2(x=0.0, z=1.3), gait="walk"))
    st.send(advance(120))
    frames = [next(st.responses).frame for _ in range(120)]
    st.close()
    r = httpx.post(
        server.url + "/clips",
        json={"frames": 120, "gait": "walk", "speed": 1.3, "seed": 11, "foot_ik": False},
        timeout=60,
    )
    bvh = parse_bvh(r.text)
    hips = bvh.positions[:, 0].numpy() / 100.0
    grpc_hips = np.array([f.positions[:3] for f in frames])
    assert np.abs(hips - grpc_hips).max() < 1e-5


def _example(name: str, *args: str) -> str:
    """Run examples/<name> as a user does, from the repository root; its output."""
    done = subprocess.run([sys.executable, str(ROOT / "examples" / name), *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.slow
def test_the_examples_run_against_the_server(server):
    out = _example("stream_avatar.py", "--target", server.target, "--seconds", "2.5")
    rates = [float(line.split()[0]) for line in out.splitlines() if "frames/s" in line]
    assert out.startswith("session ") and rates and rates[-1] > 40, out
    out = _example("crowd_lockstep.py", "--target", server.target, "--avatars", "20", "--ticks", "60")
    assert out.startswith("20 avatars x 60 ticks") and "mean distance walked" in out, out
    assert server.wait_sessions(0) == 0


@pytest.mark.slow
def test_a_crowd_sharded_over_three_servers_is_the_crowd_of_one(server, tiny_model_dir, tmp_path):
    """examples/crowd_lockstep.py spreads 30 avatars over three servers (CrowdShards) and
    joins their frames in the caller's order: the same roots as one server's stream, and
    each server carried a third of the crowd."""
    from vinn.client import CrowdShards, shard_targets

    from conftest import same_motion
    others = [Server(tiny_model_dir) for _ in range(2)]
    try:
        targets = [server.target] + [o.target for o in others]
        _example("crowd_lockstep.py", "--targets", ",".join(targets), "--avatars", "30", "--ticks", "40",
                 "--dump", str(tmp_path / "three.npz"))
        out = _example("crowd_lockstep.py", "--targets", server.target, "--avatars", "30", "--ticks", "40",
                       "--dump", str(tmp_path / "one.npz"))
        three, one = np.load(tmp_path / "three.npz"), np.load(tmp_path / "one.npz")
        assert three["root_positions"].shape == (40, 30, 3) and "over 1 server" in out
        assert same_motion(three["root_positions"], one["root_positions"])
        assert np.abs(np.diff(one["root_positions"], axis=0)).max() > 0  # they walk
        with CrowdShards(shard_targets(",".join(targets))) as crowd:
            adds = [pb.CrowdAdd(id=100 + i, seed=i) for i in range(7)]
            f = crowd.step(add=adds, frames=2)
            assert len(f) == 2 and f[1]["ids"].tolist() == [100 + i for i in range(7)]
            assert sorted(crowd._count) == [2, 2, 3]
            f = crowd.step(remove=[101, 104], add=[pb.CrowdAdd(id=5, seed=5)])[0]
            assert f["ids"].tolist() == [100, 102, 103, 105, 106, 5]
            with pytest.raises(ValueError, match=r"not in this crowd: \[999\]"):
                crowd.step(control=[pb.CrowdControl(id=999)])
            with pytest.raises(ValueError, match=r"already in the crowd: \[5\]"):
                crowd.step(add=[pb.CrowdAdd(id=5, seed=1)])
            with pytest.raises(ValueError, match=r"not in this crowd: \[7\]"):
                crowd.step(add=[pb.CrowdAdd(id=7, seed=7)], remove=[7])  # removes come first
            assert crowd.step()[0]["ids"].tolist() == [100, 102, 103, 105, 106, 5]  # refused steps sent nothing
    finally:
        for o in others:
            o.terminate()
    assert server.wait_sessions(0) == 0


def test_a_headless_service_name_gives_every_address_behind_it():
    from vinn.client import shard_targets
    assert shard_targets("a:1, b:2") == ["a:1", "b:2"]
    assert shard_targets("dns:///localhost:50051")[0] in ("127.0.0.1:50051", "[::1]:50051")
    with pytest.raises(ValueError, match="dns:///NAME:PORT"):
        shard_targets("dns:///localhost")


@pytest.mark.slow
def test_clip_requests_beyond_the_workers_wait_their_turn(tiny_model_dir):
    """With two clip workers, four requests sent at once all complete, each with its own
    clips (two wait for a worker)."""
    s = Server(tiny_model_dir, env={"VINN_CLIP_WORKERS": "2"})
    try:
        results = {}

        def post(seed: int) -> None:
            results[seed] = httpx.post(s.url + "/clips", json={"seconds": 2, "count": 4, "seed": seed}, timeout=120)
        threads = [threading.Thread(target=post, args=(seed,), daemon=True) for seed in (10, 20, 30, 40)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert all(r.status_code == 200 for r in results.values())
        names = {seed: zipfile.ZipFile(io.BytesIO(r.content)).namelist() for seed, r in results.items()}
        assert all(n[0].endswith(f"seed{seed}.bvh") and len(n) == 4 for seed, n in names.items())
    finally:
        s.terminate()


def test_a_bad_setting_stops_the_start_with_a_message():
    """Settings are checked on start (a real-time queue of 0 had silently stopped every stream)."""
    done = subprocess.run([sys.executable, "-m", "vinn", "serve", "--realtime-queue", "0"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and "realtime_queue" in done.stderr and "greater than or equal to 1" in done.stderr


def _starting_server(model_dir: Path) -> subprocess.Popen:
    from vinn.tools.process import free_port
    return subprocess.Popen([sys.executable, "-m", "vinn", "serve", "--model", str(model_dir), "--models",
                             "--grpc-port", str(free_port()), "--http-port", str(free_port())],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stderr_until_closed(proc: subprocess.Popen, timeout: float) -> str | None:
    """The process's stderr once every process holding it has ended; None past timeout
    (a worker process left behind keeps it open)."""
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(proc.stderr.read()), daemon=True)
    reader.start()
    reader.join(timeout)
    return out[0] if out else None


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def test_sigterm_while_starting_ends_the_start_at_once(tiny_model_dir):
    """A SIGTERM before the server serves (a pod deleted while it loads) ends the process
    within a second, instead of being lost until it serves, and its workers with it."""
    import signal

    proc = _starting_server(tiny_model_dir)
    time.sleep(1.5)  # importing: long before it serves
    t = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 0
    assert time.monotonic() - t < 1.5
    assert "stopped while starting" in (_stderr_until_closed(proc, 10) or "")


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads a process's children from /proc")
def test_a_server_killed_while_its_workers_start_leaves_none_behind(tiny_model_dir):
    """SIGKILL (the OOM killer) while the clip workers and rig reader are still importing:
    each ends on its own within seconds, instead of holding memory and the stderr forever."""
    import signal

    proc = _starting_server(tiny_model_dir)
    deadline = time.monotonic() + 60
    while len(workers := _children(proc.pid)) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(workers) >= 2, "the server started no worker processes"
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert _stderr_until_closed(proc, 15) is not None, "a worker process outlived its server"
    def alive(pid: int) -> bool:  # a zombie is gone but for its entry
        stat = Path(f"/proc/{pid}/stat")
        return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    deadline = time.monotonic() + 10  # the resource tracker ends once the last worker has
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [Path(f"/proc/{w}/cmdline").read_text() for w in workers if alive(w)]


def test_an_unwritable_numba_cache_falls_back_instead_of_crashing(tiny_model_dir, tmp_path):
    """NUMBA_CACHE_DIR where this uid cannot write (a read-only root filesystem, another
    uid than the image's): the kernels compile or load from a scratch copy, no crash."""
    import subprocess
    import sys

    code = (
        "import os, vinn; from vinn.nets.checkpoint import load_checkpoint; "
        "from vinn.runtime.controller import warm_up; "
        f"warm_up(load_checkpoint({str(tiny_model_dir)!r})); print(os.environ['NUMBA_CACHE_DIR'])"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={**__import__("os").environ, "NUMBA_CACHE_DIR": "/proc/vinn-no-cache"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "vinn-numba-" in r.stdout


@pytest.mark.slow
def test_a_killed_server_leaves_no_clip_worker_behind(tiny_model_dir):
    """SIGKILL (or a start cut short) gives the clip workers no goodbye; they notice their
    server is gone and end, instead of holding their memory for good."""
    import signal
    from pathlib import Path

    s = Server(tiny_model_dir)
    children = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and
                _ppid(p) == s.proc.pid]
    assert children
    s.proc.send_signal(signal.SIGKILL)
    s.proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(c) for c in children):
        time.sleep(0.2)
    assert not any(_alive(c) for c in children)
    s.channel.close()


def _ppid(proc_dir) -> int:
    try:
        return int(proc_dir.joinpath("stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def _alive(pid: int) -> bool:
    from pathlib import Path
    try:
        return "\nState:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


def test_one_boundary_refuses_alike_over_grpc_rest_and_the_library(server, tiny_model_dir):
    """The model's checks (vinn/runtime/requests.py) are the only ones: the controller, a
    gRPC stream and a REST clip refuse the same bad style and speed with the same words,
    fed the same running limits."""
    from vinn.nets.checkpoint import load_checkpoint
    from vinn.runtime.controller import Controller
    from vinn.runtime.requests import RequestError

    ctl = Controller(load_checkpoint(tiny_model_dir))
    bad_style = lambda: ctl.add(seeds=[1], styles=["robot"])
    bad_speed = lambda: ctl.set_controls(ctl.add(seeds=[1]), speed=50.0)
    for refuse, grpc_reqs in ((bad_style, (start(style="robot"),)), (bad_speed, (start(), control(speed=50.0)))):
        with pytest.raises(RequestError) as e:
            refuse()
        got, details = _avatar_status(server, *grpc_reqs)
        assert got == grpc.StatusCode.INVALID_ARGUMENT and details == str(e.value), (details, str(e.value))
    # a clip's speed past the limit: REST's schema (built from the same limits) and the library agree
    limit = ctl.limits.max_speed
    r = httpx.post(server.url + "/clips", json={"speed": limit * 1.5, "seconds": 1}, timeout=30)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "speed"
    r = httpx.post(server.url + "/clips", json={"speed": limit, "seconds": 1}, timeout=60)
    assert r.status_code == 200


# every control field, as an Avatar stream, a Crowd and (where a clip has it) POST /clips give it
CONTROLS = {
    "gait run": [pb.Control(gait="run")],
    "speed": [pb.Control(speed=1.7)],
    "velocity and facing": [pb.Control(velocity=pb.Vec2(x=0.0, z=-0.8), facing=0.0)],
    "style": [pb.Control(style="elderly", gait="walk")],
    "goal and its facing": [pb.Control(goal=pb.Vec2(x=1.0, z=2.0), goal_facing=1.5)],
    "trajectory": [pb.Control(trajectory=[pb.Vec2(x=0.1 * k, z=0.3 * k) for k in range(1, 6)])],
    "gesture standing": [pb.Control(gait="stand"), pb.Control(gesture="wave-right", gesture_seconds=0.5)],
    "stop": [pb.Control(speed=2.5), None, pb.Control(speed=0.0)],
}


def _steered(server, controls: list, crowd: bool, seed: int = 21, frames: int = 90) -> np.ndarray:
    """Joint positions of one avatar under these controls, one a third of the way each
    (None: none then), as an Avatar stream or as one avatar of a Crowd of three."""
    step = frames // len(controls)
    out = []
    if crowd:
        st = Stream(server.stub.Crowd, pb.CrowdRequest(add=[pb.CrowdAdd(id=i, seed=seed + i - 7) for i in (6, 7, 8)]))
        header = next(st.responses).header
        J, C = len(header.skeleton.joint_names), len(header.skeleton.foot_contacts)
        for c in controls:
            st.send(pb.CrowdRequest(frames=step, control=[] if c is None else [pb.CrowdControl(id=7, control=c)]))
            for _ in range(step):
                f = unpack_crowd(next(st.responses).frames, J, C)
                out.append(f["positions"][list(f["ids"]).index(7)])
    else:
        st = Stream(server.stub.Avatar, start(seed))
        next(st.responses)
        for c in controls:
            if c is not None:
                st.send(pb.AvatarRequest(control=c))
            st.send(advance(step))
            out += [np.array(next(st.responses).frame.positions).reshape(-1, 3) for _ in range(step)]
    st.close()
    return np.array(out)


@pytest.mark.parametrize("name", list(CONTROLS))
def test_a_crowd_obeys_every_control_as_an_avatar_stream_does(server, name):
    from conftest import same_motion
    alone, crowd = _steered(server, CONTROLS[name], False), _steered(server, CONTROLS[name], True)
    assert np.isfinite(alone).all() and same_motion(alone, crowd.astype(alone.dtype)), name


def test_a_clip_obeys_a_goal_and_a_gait_as_a_stream_does(server):
    """POST /clips with a goal (and a gait) is the stream under Control{goal} (and {gait})."""
    from vinn.motion.bvh import parse_bvh
    for body, ctl in (({"frames": 90, "gait": "run", "seed": 21, "foot_ik": False}, pb.Control(gait="run")),
                      ({"frames": 90, "goal": [1.0, 2.0], "goal_facing": 40.0, "seed": 21, "foot_ik": False},
                       pb.Control(goal=pb.Vec2(x=1.0, z=2.0), goal_facing=math.radians(40.0)))):
        st = Stream(server.stub.Avatar, start(21))
        next(st.responses)
        st.send(pb.AvatarRequest(control=ctl))
        st.send(advance(90))
        hips = np.array([next(st.responses).frame.positions[:3] for _ in range(90)])
        st.close()
        r = httpx.post(server.url + "/clips", json=body, timeout=60)
        assert r.status_code == 200, r.text
        clip = parse_bvh(r.text).positions[:, 0].numpy() / 100.0
        assert np.abs(clip - hips).max() < 1e-4, body


def test_gestures_are_refused_for_a_moving_avatar_and_goals_checked(server):
    """A gesture is made standing: asked with motion, or of an avatar asked to move, it is
    refused by name, over gRPC (an Avatar and a Crowd) and REST."""
    got, details = _avatar_status(server, start(), control(gesture="wave-right", speed=1.0))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "made standing" in details
    got, details = _avatar_status(server, start(), control(speed=1.0), control(gesture="wave-right"), advance(5))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "made standing" in details
    got, details = _status(lambda: list(server.stub.Crowd(iter([
        pb.CrowdRequest(add=[pb.CrowdAdd(id=1)], control=[pb.CrowdControl(id=1, control=pb.Control(speed=1.0))]),
        pb.CrowdRequest(frames=1, control=[pb.CrowdControl(id=1, control=pb.Control(gesture="wave-left"))])]))))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "made standing" in details
    r = httpx.post(server.url + "/clips", json={"gesture": "wave-right", "gait": "walk", "seconds": 2}, timeout=30)
    assert r.status_code == 422 and "standing" in r.text
    got, details = _avatar_status(server, start(), control(goal=pb.Vec2(x=float("nan"), z=1.0)))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "goal" in details
    got, details = _avatar_status(server, start(), control(goal_facing=1.0))
    assert got == grpc.StatusCode.INVALID_ARGUMENT and "goal_facing needs a goal" in details
    for body, field in (({"goal": [1, 2], "path": [[0, 1]]}, "goal"), ({"goal_facing": 10}, "goal_facing"),
                        ({"goal": [1e9, 0]}, "goal")):
        r = httpx.post(server.url + "/clips", json=body, timeout=30)
        assert r.status_code == 422 and field in r.text, (body, r.text)
