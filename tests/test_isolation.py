"""Heavy work beside a real-time bystander: it keeps its rate; clients are served fairly;
drain has a deadline; HTTP connections cannot hold the server."""
from __future__ import annotations

import signal
import socket
import threading
import time

import httpx
import pytest

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.tools.isolation import BIG_CLIPS, Bystander, _concurrent, _crowd_add

from serving import Server, kept_its_rate

pytestmark = pytest.mark.slow

KEYS = {"alice": "alice-key-0123456789abcdef", "bob": "bob-key-0123456789abcdef"}


@pytest.fixture(scope="module")
def two_clients(tiny_model_dir, tmp_path_factory):
    keys = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys.write_text("".join(f"{n} {k} avatars=20000 clips=16\n" for n, k in KEYS.items()))
    s = Server(tiny_model_dir, "--api-keys-file", str(keys), "--max-request-seconds", "640", api_key=KEYS["alice"])
    yield s
    s.terminate()


def test_a_real_time_bystander_keeps_its_rate_through_clips_and_a_big_add(two_clients):
    """Eight concurrent requests of 64 clips of 10 s: the bystander keeps >= 58 frames a
    second and no interval near the seconds that held it before the clip workers (p99 and
    gap bounds at three and fifteen frame periods: the shared CI machines' scheduling noise
    alone reaches two, so the p99 figures are `vinn bench isolation`'s to report). Then one
    request adding 10,000 crowd avatars: its
    adds and first tick break for the real-time tick, but first touches of fresh memory
    inside that tick still cost it frames (docs/history/performance.md), so here the bound is what
    is met: no gap near the 1.4 s that stopped every stream before, >= 40 frames a second."""
    s, meta = two_clients, [("authorization", f"Bearer {KEYS['alice']}")]
    by = Bystander(s.target, meta)
    time.sleep(3.0)
    t0 = time.monotonic()
    alone = (t0 - 2.0, t0)
    got = _concurrent(s.url, [(BIG_CLIPS, KEYS["alice"])] * 8)
    t1 = time.monotonic()
    add_s = _crowd_add(s.target, 10000, meta)
    time.sleep(0.5)
    t2 = time.monotonic()
    stamps = by.stamps()
    clips_ok, clips = kept_its_rate(stamps, alone, (t0, t1), gap_frames=15)
    add_ok, add = kept_its_rate(stamps, alone, (t1, t2), share=0.67, p99_times=float("inf"), gap_frames=24)
    assert [c for c, _ in got] == [200] * 8
    assert clips_ok, clips
    assert add_ok, (add, add_s)


def test_one_clients_burst_does_not_hold_back_another(two_clients):
    """Clip requests are served in turn across clients (the API key's name), the one served
    least recently first: bob's one clip, sent while alice's first runs, comes before
    alice's second (it came after it while a client whose queue ran dry and sent again
    kept its place ahead)."""
    s = two_clients
    burst: list = []
    t = threading.Thread(target=lambda: burst.extend(_concurrent(s.url, [(BIG_CLIPS, KEYS["alice"])] * 6, 0.02)),
                         daemon=True)
    t0 = time.monotonic()
    t.start()
    time.sleep(0.3)  # alice's six have arrived, her first is running
    r = httpx.post(s.url + "/clips", json={"seconds": 1}, headers={"Authorization": f"Bearer {KEYS['bob']}"},
                   timeout=120)
    bob = time.monotonic() - t0
    t.join()
    alice = sorted(0.02 * i + d for i, (_, d) in enumerate(burst))  # when each of hers came back
    assert r.status_code == 200 and [c for c, _ in burst] == [200] * 6
    assert alice[0] > 0.3, "alice's first clip was done before bob asked: nothing to overtake"
    assert bob < alice[1], (bob, alice)


def test_drain_cuts_what_is_left_at_its_deadline_with_a_clear_error(tiny_model_dir):
    """SIGTERM with a clip request generating, one waiting and an upload dripping at a byte
    a second: new clips get 503 at once, what is left at the deadline is cut with 503
    saying why, and the process is gone within the grace period and a bounded margin."""
    s = Server(tiny_model_dir, "--drain-grace-s", "1", "--clip-workers", "1", "--max-clip-seconds", "100",
               "--max-request-seconds", "4000")
    out: dict = {}
    big = {"seconds": 100, "count": 40}
    for k in ("running", "waiting"):
        threading.Thread(target=lambda k=k: out.setdefault(k, httpx.post(s.url + "/clips", json=big, timeout=60)),
                         daemon=True).start()
        time.sleep(0.2)
    drip = socket.create_connection(("127.0.0.1", s.http_port))
    drip.sendall(b"POST /clips HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{")
    time.sleep(0.3)
    t = time.monotonic()
    s.proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    late = httpx.post(s.url + "/clips", json={"frames": 5}, timeout=10)
    assert late.status_code == 503 and "shutting down" in late.json()["detail"][0]["msg"]
    for _ in range(3):
        drip.sendall(b" ")
        time.sleep(0.5)
    assert s.proc.wait(15) == 0
    took = time.monotonic() - t
    assert took < 1 + 6, took
    time.sleep(0.5)
    for k in ("running", "waiting"):
        r = out[k]
        assert r.status_code == 503, (k, r.status_code, r.text[:200])
        assert "send it again" in r.json()["detail"][0]["msg"]
    drip.close()


@pytest.fixture(scope="module")
def guarded(tiny_model_dir):
    s = Server(tiny_model_dir, "--http-header-timeout-s", "1", "--http-keepalive-s", "1",
               "--http-body-timeout-s", "2", "--http-max-connections", "64")
    yield s
    s.terminate()


def _closed_within(sk: socket.socket, seconds: float) -> bool:
    sk.settimeout(seconds)
    try:
        while sk.recv(4096):
            pass
        return True
    except TimeoutError:
        return False


def test_half_sent_headers_idle_connections_and_slow_bodies_time_out(guarded):
    half = socket.create_connection(("127.0.0.1", guarded.http_port))
    half.sendall(b"GET /readyz HTTP/1.1\r\nHost: x\r\n")  # and never the blank line
    idle = socket.create_connection(("127.0.0.1", guarded.http_port))
    idle.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    assert idle.recv(4096).startswith(b"HTTP/1.1 200")
    assert _closed_within(half, 3) and _closed_within(idle, 3)
    slow = socket.create_connection(("127.0.0.1", guarded.http_port))
    slow.sendall(b"POST /clips HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{")
    slow.settimeout(5)
    assert b" 408 " in slow.recv(4096).split(b"\r\n")[0]
    for sk in (half, idle, slow):
        sk.close()


def test_a_flood_of_connections_does_not_keep_the_probes_out(guarded):
    """Ten times the connection cap, idle or sending half a header: the oldest idle ones
    are closed to make room, and /readyz and /metrics answer at once."""
    flood = []
    for i in range(640):
        sk = socket.create_connection(("127.0.0.1", guarded.http_port))
        if i % 2:
            sk.sendall(b"GET / HTTP/1.1\r\n")
        flood.append(sk)
    t = time.monotonic()
    with httpx.Client(base_url=guarded.url, timeout=5) as h:
        assert h.get("/readyz").status_code == 200 and h.get("/metrics").status_code == 200
    assert time.monotonic() - t < 2
    assert guarded.stub.ListModels(pb.ListModelsRequest(), timeout=5).models
    for sk in flood:
        sk.close()
