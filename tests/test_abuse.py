"""The fault and abuse suite: each attack of a hostile client, replayed on the wire against
a real server with a real-time bystander beside it. Every attack gets a status that says
what is wrong; the bystander keeps its frames; the server keeps its memory and its other
clients. (Clip-time bounds as test_isolation's: three frame periods at p99 on shared CI
machines; `vinn bench abuse` reports the figures, docs/contract.md keeps them.)"""
from __future__ import annotations

import json
import signal
import socket
import threading
import time

import grpc
import httpx
import pytest

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from vinn.service.metrics import read
from vinn.tools.attacks import StalledStreams, base64_key, raw_http, worst_rigs
from vinn.tools.isolation import Bystander

from conftest import WALK
from serving import Server, kept_its_rate

pytestmark = [pytest.mark.abuse, pytest.mark.slow]
ALICE, BOB = base64_key(24), "bob#key-0123456789abcdef"  # "=" padding; a "#" inside
LIMIT = 4 * 1024 * 1024


def _keys(path, bob: bool = True) -> None:
    path.write_text(f"alice {ALICE} skeletons=3  # a comment\n" + (f"bob {BOB}\n" if bob else ""))


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("keys") / "keys.txt"
    _keys(f)
    return f


@pytest.fixture(scope="module")
def hostile(tiny_model_dir, keys_file):
    s = Server(
        tiny_model_dir,
        "--api-keys-file",
        str(keys_file),
        "--idle-timeout-s",
        "3",
        "--max-request-seconds",
        "3840",
        "--max-avatars",
        "400",
        "--realtime-reserve-avatars",
        "100",
        "--admit-burst",
        "100",
        api_key=ALICE,
    )
    s.by = Bystander(s.target, s.metadata)
    time.sleep(1.5)
    yield s
    s.by.stop.set()
    s.terminate()


def _rss(s) -> float:
    with s.http() as h:
        return read(h.get("/metrics").text, "process_resident_memory_bytes") / 2**20


def _post_rigs(s, files: list[bytes], out: list) -> None:
    with httpx.Client(base_url=s.url, headers={"Authorization": f"Bearer {BOB}"}, timeout=60) as h:
        for data in files:
            out.append(h.post("/skeletons", content=data).status_code)


def test_keys_of_any_printable_text_are_read_whole(hostile):
    """A base64 key ending in "=" and a key holding "#" both get in (they stopped start-up
    and were cut short before)."""
    for key in (ALICE, BOB):
        assert httpx.get(hostile.url + "/models", headers={"Authorization": f"Bearer {key}"}).status_code == 200
    assert (
        httpx.get(hostile.url + "/models", headers={"Authorization": f"Bearer {BOB.split('#')[0]}"}).status_code == 401
    )


def test_eight_clients_uploading_the_worst_rig_files_cost_the_bystander_nothing(hostile):
    """Each worst file within the body limit, sent by eight clients at once for a few
    seconds: each is read or refused with a 4xx that says why, the server's memory stays
    near where it was (a 136 KB file took 1.6 GB before), and the real-time stream keeps 60."""
    worst = worst_rigs(LIMIT)
    rss0 = _rss(hostile)
    alone = _alone()
    t0 = time.monotonic()
    got: list[int] = []
    threads = [threading.Thread(target=_post_rigs, args=(hostile, list(worst.values()) * 2, got)) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    t1 = time.monotonic()
    by = _peek(hostile)
    assert len(got) == 8 * 2 * len(worst) and set(got) <= {201, 413, 422, 429}, sorted(set(got))
    assert _rss(hostile) - rss0 < 200, (rss0, _rss(hostile))
    ok, seen = kept_its_rate(by, alone, (t0, t1))
    assert ok, seen


def _alone(seconds: float = 2.0) -> tuple[float, float]:
    """A window of the bystander alone, past its first second (a new one is made by _peek)."""
    time.sleep(1.0)
    t = time.monotonic()
    time.sleep(seconds)
    return t, time.monotonic()


def _peek(s):
    """The bystander's stamps so far; a new bystander takes its place for the later tests."""
    stamps = s.by.stamps()
    s.by = Bystander(s.target, s.metadata)
    time.sleep(1.0)
    return stamps


def test_a_rig_file_past_the_readers_bounds_is_refused_and_the_next_one_is_read(hostile):
    with httpx.Client(base_url=hostile.url, headers={"Authorization": f"Bearer {BOB}"}, timeout=60) as h:
        r = h.post("/skeletons", content=worst_rigs(LIMIT)["bvh 100,000 joints deep"])
        assert r.status_code == 422 and "more than 512 joints" in r.json()["detail"][0]["msg"]
        ok = h.post("/skeletons", content=_small_rig())  # the reader is still there for the next file
        assert ok.status_code == 201, ok.text
        assert h.delete(f"/skeletons/{ok.json()['id']}").status_code == 204


def _small_rig() -> bytes:
    return WALK.read_bytes()


def test_rig_quotas_are_per_key(hostile):
    """alice may hold 3 rigs (her key's line says so): the 4th is 429, and bob still gets his."""
    rig = _small_rig()
    ids = []
    with httpx.Client(base_url=hostile.url, headers={"Authorization": f"Bearer {ALICE}"}, timeout=60) as h:
        for _ in range(3):
            r = h.post("/skeletons", content=rig)
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        r = h.post("/skeletons", content=rig)
        assert r.status_code == 429 and "alice" in r.json()["detail"][0]["msg"], r.text
    with httpx.Client(base_url=hostile.url, headers={"Authorization": f"Bearer {BOB}"}, timeout=60) as h:
        r = h.post("/skeletons", content=rig)
        assert r.status_code == 201
        h.delete(f"/skeletons/{r.json()['id']}")
    with httpx.Client(base_url=hostile.url, headers={"Authorization": f"Bearer {ALICE}"}, timeout=60) as h:
        for i in ids:
            assert h.delete(f"/skeletons/{i}").status_code == 204


def test_streams_whose_flow_control_is_held_shut_are_reaped(hostile):
    """30 streams on one connection that never opens its window: freed once a frame has
    waited the idle timeout (3 s here), not held forever (50 still lived after 38 s)."""
    stalled = StalledStreams(hostile.target, 30, metadata=[("authorization", f"Bearer {ALICE}")])
    try:
        time.sleep(1.5)
        assert hostile.live_sessions() >= 30
        t0 = time.monotonic()
        left = hostile.wait_sessions(1, timeout=10.0)  # the bystander's
        assert left == 1, left
        assert time.monotonic() - t0 < 6.0
    finally:
        stalled.close()
    st = hostile.stub.Avatar(iter([pb.AvatarRequest(start=pb.Start(clock=pb.CLOCK_REAL_TIME))]),
                             metadata=hostile.metadata, timeout=5)
    assert next(st).HasField("header")
    st.cancel()


def test_a_clip_request_stops_when_its_client_goes(hostile):
    """A big clip request whose client disconnects stops in its worker: another key's one
    clip right after it does not wait the minutes the first would have taken."""
    body = json.dumps({"seconds": 60, "count": 64}).encode()
    with socket.create_connection(("127.0.0.1", hostile.http_port)) as s:
        s.sendall(b"POST /clips HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  + f"Authorization: Bearer {ALICE}\r\nContent-Length: {len(body)}\r\n\r\n".encode() + body)
        time.sleep(1.0)
    t0 = time.monotonic()
    r = httpx.post(hostile.url + "/clips", json={"seconds": 1}, headers={"Authorization": f"Bearer {BOB}"},
                   timeout=120)
    took = time.monotonic() - t0
    assert r.status_code == 200 and took < 8.0, took
    with hostile.http() as h:
        assert read(h.get("/metrics").text, "vinn_clip_requests_total", status="499") >= 1


def test_crowds_cannot_take_a_real_time_sessions_place(hostile):
    """The last 100 of the 400 avatars are real time's: a crowd gets no more than 300 (those
    and the real-time ones), and a real-time stream still opens."""
    stub = pb_grpc.MotionStub(hostile.channel)
    reqs = [pb.CrowdRequest(add=[pb.CrowdAdd(id=i, seed=i) for i in range(290)], frames=1),
            pb.CrowdRequest(add=[pb.CrowdAdd(id=1000 + i) for i in range(20)], frames=1)]
    done = threading.Event()

    def ask():
        yield reqs[0]
        time.sleep(1.0)
        yield reqs[1]
        done.wait(20)
    call = stub.Crowd(ask(), metadata=hostile.metadata, timeout=30)
    with pytest.raises(grpc.RpcError) as e:
        for _ in call:
            pass
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "real-time" in e.value.details()
    done.set()
    st = stub.Avatar(iter([pb.AvatarRequest(start=pb.Start(clock=pb.CLOCK_REAL_TIME))]), metadata=hostile.metadata,
                     timeout=5)
    assert next(st).HasField("header")
    st.cancel()


def test_http_refusals_are_prompt_and_in_the_one_shape(hostile):
    url, auth = hostile.url, f"Authorization: Bearer {ALICE}\r\n"
    status, headers, body, _ = raw_http(url, b"GET /models HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 2**20 + b"\r\n\r\n")
    assert status == 431 and headers["content-type"] == "application/json" and json.loads(body)["detail"]
    status, _, body, took = raw_http(url, (f"POST /clips HTTP/1.1\r\nHost: x\r\n{auth}Content-Type: application/json"
                                           "\r\nTransfer-Encoding: chunked\r\nContent-Length: 20\r\n\r\n").encode()
                                     + b'{"seconds": 1}')
    assert status == 400 and took < 2.0 and "Transfer-Encoding" in json.loads(body)["detail"][0]["msg"]
    status, _, body, _ = raw_http(url, f"GET /models HTTP/1.1\r\nHost: x\r\n{auth}{auth}\r\n".encode())
    assert status == 401 and "more than one" in json.loads(body)["detail"][0]["msg"]
    with pytest.raises(grpc.RpcError) as e:
        hostile.stub.ListModels(pb.ListModelsRequest(), metadata=hostile.metadata * 2, timeout=5)
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and "more than one" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        hostile.stub.GetSkeleton(pb.GetSkeletonRequest(model="x" * 10000), metadata=hostile.metadata, timeout=5)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and len(e.value.details()) < 1100


def test_a_revoked_key_ends_its_live_streams(hostile, keys_file):
    """bob's key taken out of the file and SIGHUP: his live stream ends UNAUTHENTICATED
    within about a second; alice's goes on; no key's text reaches the log."""
    over = threading.Event()

    def reqs():
        yield pb.AvatarRequest(start=pb.Start(clock=pb.CLOCK_REAL_TIME))
        over.wait(30)  # the client stays (a half-closed real-time stream ends)

    def stream(key):
        return hostile.stub.Avatar(reqs(), metadata=[("authorization", f"Bearer {key}")], timeout=30)
    bob, alice = stream(BOB), stream(ALICE)
    next(bob), next(alice)
    try:
        _keys(keys_file, bob=False)
        t0 = time.monotonic()
        hostile.proc.send_signal(signal.SIGHUP)
        with pytest.raises(grpc.RpcError) as e:
            for _ in bob:
                pass
        took = time.monotonic() - t0
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and took < 2.0, (e.value.code(), took)
        assert next(alice).HasField("frame")
    finally:
        over.set()
        alice.cancel()
        _keys(keys_file)
        hostile.proc.send_signal(signal.SIGHUP)
    log = open(hostile.log.name).read()
    assert ALICE not in log and BOB not in log and "bob#" not in log
    assert all(json.loads(line) for line in log.splitlines() if line.strip())  # stderr: JSON lines only


def test_a_memory_mark_refuses_new_work_instead_of_the_kernel_killing_everything(tiny_model_dir):
    """Above --max-rss-mb (here below what the server holds at rest) a stream is
    RESOURCE_EXHAUSTED and a clip 503 with Retry-After; the probes still answer."""
    s = Server(tiny_model_dir, "--max-rss-mb", "64")
    try:
        with pytest.raises(grpc.RpcError) as e:
            next(s.stub.Avatar(iter([pb.AvatarRequest(start=pb.Start())]), timeout=5))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "mark" in e.value.details()
        r = httpx.post(s.url + "/clips", json={"seconds": 1}, timeout=30)
        assert r.status_code == 503 and r.headers["retry-after"] and "MB" in r.json()["detail"][0]["msg"]
        assert httpx.get(s.url + "/readyz").status_code == 200
    finally:
        s.terminate()
