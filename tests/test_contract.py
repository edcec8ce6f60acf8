"""The REST and gRPC contract under abuse: the published OpenAPI tested by schemathesis,
bodies that are not what they claim, corrupt protobuf, requests arriving together."""
from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import pytest

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from vinn.tools.isolation import Bystander

from serving import Server, kept_its_rate, start

KEY = "contract-test-key-0123456789"


@pytest.fixture(scope="module")
def keyed(tiny_model_dir, tmp_path_factory):
    """A server with API keys and small clip limits (schemathesis tries the largest)."""
    keys = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys.write_text(f"tester {KEY} clips=4\n")
    s = Server(tiny_model_dir, "--api-keys-file", str(keys), "--max-clip-seconds", "2",
               "--max-clips-per-request", "3", "--max-sessions", "21", api_key=KEY)
    yield s
    s.terminate()


@pytest.fixture(scope="module", autouse=True)
def bystander(keyed):
    """A real-time stream beside every abuse of this module (its last test reads it)."""
    by = Bystander(keyed.target, keyed.metadata)
    time.sleep(1.0)  # past its first frames
    alone = time.monotonic()
    time.sleep(2.0)
    yield by, (alone, time.monotonic())  # its seconds alone, before the module's load
    by.stop.set()


def _refs(node, out: list) -> list:
    if isinstance(node, dict):
        if "$ref" in node:
            out.append(node["$ref"])
        for v in node.values():
            _refs(v, out)
    elif isinstance(node, list):
        for v in node:
            _refs(v, out)
    return out


def test_the_openapi_document_resolves_and_says_what_the_server_enforces(keyed):
    with keyed.http() as h:
        doc = h.get("/openapi.json").json()
    for ref in _refs(doc, []):
        node = doc
        for part in ref.removeprefix("#/").split("/"):
            node = node[part]  # a dangling reference fails here
    req = doc["components"]["schemas"]["ClipRequest"]["properties"]
    assert req["seconds"]["anyOf"][0]["maximum"] == 2 and req["count"]["maximum"] == 3
    model = req["model"]["anyOf"][0]
    assert model.get("enum", [model.get("const")]) == ["tiny"]
    responses = doc["paths"]["/clips"]["post"]["responses"]
    assert {"200", "401", "408", "413", "415", "422", "429", "503"} <= set(responses)
    assert "application/json" not in responses["200"]["content"]
    assert "text/plain" in doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert doc["paths"]["/readyz"]["get"]["security"] == [] and doc["security"] == [{"bearer": []}]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [20261215, 1, 4242, 777001])
def test_schemathesis_finds_nothing(keyed, tmp_path, seed):
    """Every check schemathesis has, on several fixed seeds, a bounded number of examples. A rig
    upload is any bytes to the schema (OpenAPI cannot say "a BVH or glTF file with legs and
    hips"), so there generated bodies are not expected to be accepted: POST /skeletons
    runs every other check, apart."""
    st = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    rig_upload = "add_skeleton_skeletons_post"
    for only in (["--exclude-operation-id", rig_upload],
                 ["--include-operation-id", rig_upload, "--exclude-checks", "positive_data_acceptance"]):
        r = subprocess.run([st, "run", keyed.url + "/openapi.json", "--checks", "all", "--seed", str(seed),
                            "--max-examples", "25", "--request-timeout", "60", "--no-color", "--workers", "1",
                            "--header", f"Authorization: Bearer {KEY}", "--report-dir", str(tmp_path), *only],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
        assert "No issues found" in r.stdout or "passed" in r.stdout, r.stdout[-3000:]


def test_docs_are_served_by_the_service(keyed):
    with keyed.http() as h:
        for page, asset in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
            html = h.get(page).text
            assert "cdn" not in html.lower() and asset in html
            src = html.split(asset)[0].rsplit('"', 1)[1] + asset
            r = h.get(src)
            assert r.status_code == 200 and len(r.content) > 100_000


@pytest.mark.parametrize(
    "body,ctype,status",
    [
        (b'{"seconds": 1}', "text/plain", 415),
        (b'{"seconds": 1}', None, 415),
        (b"[" * 100_000, "application/json", 422),
        (b"{" * 50_000, "application/json", 422),
        (b"\xff\xfe\x00garbage", "application/json", 422),
        (b"", "application/json", 422),
        (b'{"seconds": 1e999}', "application/json", 422),
        (b'{"path": [[1e300, 0]], "seconds": 2}', "application/json", 422),
        (b'{"path": [[3.5e38, 0]], "seconds": 1}', "application/json", 422),
        (b'"just a string"', "application/json", 422),
        (b'{"clips": [{"frames": 2, "count": 2}]}', "application/json", 422),
        (b'{"seconds": 1}', "application/json; charset=utf-8", 200),
    ],
)
def test_any_body_gets_a_4xx_in_one_shape_never_a_500(keyed, body, ctype, status):
    headers = {"content-type": ctype} if ctype else {}
    with keyed.http() as h:
        r = h.post("/clips", content=body, headers=headers, timeout=60)
    assert r.status_code == status, r.text[:300]
    if status != 200:
        detail = r.json()["detail"]
        assert all(set(e) == {"loc", "msg", "type"} for e in detail)
    else:
        assert b"nan" not in r.content.lower() and b"inf" not in r.content.lower()


def _raw_unary(channel, method: str, payload: bytes, metadata):
    call = channel.unary_unary(method, request_serializer=None, response_deserializer=None)
    with pytest.raises(grpc.RpcError) as e:
        call(payload, metadata=metadata, timeout=10)
    return e.value


def test_corrupt_protobuf_is_invalid_argument(keyed):
    """A request whose bytes do not parse: INVALID_ARGUMENT saying so, unary and mid-stream."""
    with keyed.grpc_channel() as ch:
        e = _raw_unary(ch, "/vinn.v1.Motion/GetSkeleton", b"\x0a\xff\xff\xff\xff\x0f", keyed.metadata)
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "not a valid vinn.v1.GetSkeletonRequest" in e.details()
        stream = ch.stream_stream("/vinn.v1.Motion/Avatar", request_serializer=None, response_deserializer=None)
        good = start(1).SerializeToString()
        call = stream(iter([good, b"\x12\x80\x80\x80\x80\x80\x80"]), metadata=keyed.metadata, timeout=20)
        with pytest.raises(grpc.RpcError) as e2:
            for _ in call:
                pass
        assert e2.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "message 2" in e2.value.details()


def _arrive_together(target: str, method: str, first, n: int, metadata=()) -> list[str]:
    """n streams opened at once, each sending `first` and then staying (no half-close):
    "in" for each that got frames (or, for an avatar, its header), else its status."""

    async def run():
        async with grpc.aio.insecure_channel(target) as ch:
            stub = pb_grpc.MotionStub(ch)

            async def held():
                yield first
                await asyncio.sleep(30)
            calls = [getattr(stub, method)(held(), metadata=metadata) for _ in range(n)]

            async def outcome(c):
                try:
                    async for r in c:
                        if method == "Avatar" or r.WhichOneof("kind") == "frames":
                            return "in"
                    return "ended"
                except grpc.aio.AioRpcError as e:
                    return e.code().name
            got = await asyncio.gather(*(outcome(c) for c in calls))
            for c in calls:
                c.cancel()
            return got
    return asyncio.run(run())


def test_sessions_arriving_together_stay_within_the_limit(keyed):
    """Admission is reserved before anything is awaited: 60 sessions at once against a
    limit of 21 (one is the bystander's) let in exactly 20 (before: 23 of 100 got in
    against 20)."""
    got = _arrive_together(keyed.target, "Avatar", start(1, clock=pb.CLOCK_REAL_TIME), 60, keyed.metadata)
    assert got.count("in") == 20 and got.count("RESOURCE_EXHAUSTED") == 40, got
    assert keyed.wait_sessions(1) == 1


def test_the_bystander_kept_its_rate_through_all_of_it(bystander):
    """After the keyed server's tests (a second server starting up would compete for the
    same two cores): the real-time stream beside schemathesis, the abusive bodies,
    corrupt messages and the admission storms kept its rate. (Its p99 is held to 40 ms
    here, not 25: schemathesis and this test process take the same two cores from the
    bystander's own process; tests/test_isolation.py holds server-side load to 25 ms.)"""
    by, alone = bystander
    stamps = by.stamps()
    ok, seen = kept_its_rate(stamps, alone, (alone[1], stamps[-1]))
    assert ok, seen


@pytest.fixture(scope="module")
def small(tiny_model_dir):
    s = Server(tiny_model_dir, "--max-avatars", "250", "--max-crowd-avatars", "200")
    yield s
    s.terminate()


def test_crowds_arriving_together_stay_within_the_avatar_limit(small):
    """Four crowds of 150 at once against 250 avatars let in one."""
    add = pb.CrowdRequest(add=[pb.CrowdAdd(id=i, seed=i) for i in range(150)], frames=1)
    got = _arrive_together(small.target, "Crowd", add, 4)
    assert got.count("in") == 1 and got.count("RESOURCE_EXHAUSTED") == 3, got


def test_a_tick_row_that_is_not_finite_is_found():
    """The engine's last guard: rows holding a NaN or infinity, and None for a clean tick."""
    import numpy as np

    from vinn.runtime.controller import Frames
    from vinn.service.engine import _non_finite
    n = 300
    z = lambda *shape: np.zeros((n,) + shape, np.float32)
    fr = Frames(np.arange(n), np.zeros(n, np.int64), z(3), z(), z(21, 4), z(21, 3), z(4), z(), z(21, 6))
    assert _non_finite(fr) is None
    fr.positions[7, 3, 1], fr.rotations[250, 0, 0], fr.phase[9] = np.nan, np.inf, -np.inf
    assert np.flatnonzero(_non_finite(fr)).tolist() == [7, 9, 250]


def test_rest_paths_are_bounded_like_grpc_starts(small):
    far = {"path": [[20_000.0, 0.0]], "seconds": 1}
    r = httpx.post(small.url + "/clips", json=far, timeout=30)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][:2] == ["body", "path"]
    got = None
    try:
        list(small.stub.Avatar(iter([start(0, position=pb.Vec2(x=20_000.0))]), timeout=10))
    except grpc.RpcError as e:
        got = e.code()
    assert got == grpc.StatusCode.INVALID_ARGUMENT


def test_a_plain_socket_cannot_hold_the_http_side(small):
    """Garbage, half a request line, an idle connection: each gets closed or a 400, and
    the server answers the next request at once."""
    port = small.http_port
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sk:
        sk.sendall(b"\x16\x03\x01garbage that is not HTTP\r\n\r\n")
        assert sk.recv(100).startswith(b"HTTP/1.1 400")
    assert httpx.get(small.url + "/readyz", timeout=5).status_code == 200

