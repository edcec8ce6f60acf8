"""Who gets in: API keys on REST and gRPC (reloaded on SIGHUP, with quotas), TLS and mTLS,
with grpcio, grpc-js and curl; and logs that are JSON, name the client, never the key."""
from __future__ import annotations

import json
import shutil
import signal
import socket
import ssl
import subprocess
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from vinn.tools.isolation import Bystander

from serving import Server, kept_its_rate, start

ROOT = Path(__file__).resolve().parents[1]
ALICE, BOB = "alice-secret-key-0123456789", "bob-secret-key-9876543210"


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("keys") / "keys.txt"
    f.write_text(f"# name key quotas\nalice {ALICE} sessions=2 clips=1\nbob {BOB}\n")
    return f


@pytest.fixture(scope="module")
def keyed(tiny_model_dir, keys_file):
    s = Server(tiny_model_dir, "--api-keys-file", str(keys_file), "--max-request-seconds", "640", api_key=ALICE)
    yield s
    s.terminate()


@pytest.fixture(scope="module")
def bystander(keyed):
    """A real-time stream (bob's: alice's sessions are counted) beside the key tests."""
    by = Bystander(keyed.target, [("authorization", f"Bearer {BOB}")])
    time.sleep(1.0)  # past its first frames
    alone = time.monotonic()
    time.sleep(2.0)
    yield by, (alone, time.monotonic())  # its seconds alone, before the module's load
    by.stop.set()


def _grpc_code(fn) -> grpc.StatusCode:
    try:
        fn()
    except grpc.RpcError as e:
        return e.code()
    return grpc.StatusCode.OK


def test_rest_needs_a_key_and_the_probes_do_not(keyed, bystander):
    with httpx.Client(base_url=keyed.url, timeout=30) as anon:
        for path in ("/models", "/skeleton", "/metrics", "/docs", "/openapi.json"):
            r = anon.get(path)
            assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer"), path
            assert r.json()["detail"][0]["loc"] == ["header", "authorization"]
        assert anon.post("/clips", json={"frames": 5}).status_code == 401
        assert anon.get("/models", headers={"Authorization": "Bearer wrong-key-0123456789"}).status_code == 401
        assert anon.get("/models", headers={"Authorization": f"Basic {ALICE}"}).status_code == 401
        assert anon.get("/healthz").status_code == 200 and anon.get("/readyz").status_code == 200
    with keyed.http(timeout=30) as h:
        assert h.get("/models").status_code == 200 and h.post("/clips", json={"frames": 5}).status_code == 200


def test_grpc_needs_a_key_and_health_does_not(keyed):
    stub = keyed.stub
    assert _grpc_code(lambda: stub.ListModels(pb.ListModelsRequest())) == grpc.StatusCode.UNAUTHENTICATED
    assert _grpc_code(lambda: list(stub.Avatar(iter([start(1)])))) == grpc.StatusCode.UNAUTHENTICATED
    wrong = [("authorization", "Bearer not-a-key-0123456789")]
    assert (
        _grpc_code(lambda: stub.GetSkeleton(pb.GetSkeletonRequest(), metadata=wrong)) == grpc.StatusCode.UNAUTHENTICATED
    )
    assert stub.ListModels(pb.ListModelsRequest(), metadata=keyed.metadata).models
    health = health_pb2_grpc.HealthStub(keyed.channel)
    assert health.Check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
    refl = reflection_pb2_grpc.ServerReflectionStub(keyed.channel)
    ask = lambda md: list(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                                    metadata=md))
    assert _grpc_code(lambda: ask(())) == grpc.StatusCode.UNAUTHENTICATED
    assert ask(keyed.metadata)[0].list_services_response.service


def test_per_key_quotas(keyed):
    """alice may hold 2 sessions and 1 clip request at once; bob is not held by hers."""
    held = []
    for i in range(2):
        s = stub_stream(keyed, ALICE, i)
        next(s)
        held.append(s)
    third = stub_stream(keyed, ALICE, 3)
    with pytest.raises(grpc.RpcError) as e:
        next(third)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "key 'alice'" in e.value.details()
    bobs = stub_stream(keyed, BOB, 4)
    assert next(bobs).WhichOneof("kind") == "header"
    for s in held + [bobs]:
        s.cancel()
    out = {}
    long = threading.Thread(target=lambda: out.setdefault("first", httpx.post(
        keyed.url + "/clips", json={"seconds": 10, "count": 64}, headers=keyed.headers, timeout=120)), daemon=True)
    long.start()
    time.sleep(0.5)
    second = httpx.post(keyed.url + "/clips", json={"frames": 5}, headers=keyed.headers, timeout=30)
    assert second.status_code == 429 and "key 'alice'" in second.json()["detail"][0]["msg"]
    assert httpx.post(keyed.url + "/clips", json={"frames": 5}, headers={"Authorization": f"Bearer {BOB}"},
                      timeout=60).status_code == 200
    long.join()
    assert out["first"].status_code == 200


def stub_stream(server, key: str, seed: int):
    def reqs():
        yield start(seed, clock=pb.CLOCK_REAL_TIME)
        time.sleep(30)
    return server.stub.Avatar(reqs(), metadata=[("authorization", f"Bearer {key}")])


def test_logs_are_json_name_the_client_and_never_the_key(keyed):
    with keyed.http() as h:
        h.get("/models")
        h.post("/clips", content=b"{", headers={"content-type": "application/json"})
        metrics = h.get("/metrics").text
    s = stub_stream(keyed, BOB, 9)
    next(s)
    s.cancel()
    time.sleep(0.5)
    text = Path(keyed.log.name).read_text()
    lines = [json.loads(line) for line in text.splitlines()]  # every line JSON
    assert ALICE not in text and BOB not in text
    req = [r for r in lines if r["msg"] == "request" and r["path"] == "/models"]
    assert req and {"client", "method", "status", "duration_ms"} <= set(req[-1]) and req[-1]["client"] == "alice"
    ends = [r for r in lines if r["msg"] == "stream end" and r["client"] == "bob"]
    assert ends and {"method", "status", "duration_s", "frames"} <= set(ends[-1])
    assert 'vinn_client_requests_total{api="rest",client="alice",status="200"}' in metrics


def test_the_bystander_kept_its_rate_through_the_key_tests(bystander):
    """After the keyed server's tests (later ones start servers of their own, which would
    compete for the same two cores): the real-time stream beside the refusals, the quota
    storms and the clip requests kept its rate (p99 held to 40 ms: the test process and
    its clients share the cores; tests/test_isolation.py holds server-side load to 25 ms)."""
    by, alone = bystander
    stamps = by.stamps()
    ok, seen = kept_its_rate(stamps, alone, (alone[1], stamps[-1]))
    assert ok, seen


@pytest.mark.slow
def test_keys_reload_on_sighup_and_a_bad_file_keeps_the_old_ones(tiny_model_dir, tmp_path):
    f = tmp_path / "keys.txt"
    f.write_text(f"alice {ALICE}\n")
    s = Server(tiny_model_dir, "--api-keys-file", str(f), api_key=ALICE)
    try:
        ok = lambda key: httpx.get(s.url + "/models", headers={"Authorization": f"Bearer {key}"}).status_code
        assert ok(ALICE) == 200 and ok(BOB) == 401
        f.write_text(f"bob {BOB}\n")
        s.proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        assert ok(ALICE) == 401 and ok(BOB) == 200
        f.write_text("short\n")  # not a key: refused, the keys in force stay
        s.proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        assert ok(BOB) == 200
        assert "not reloaded" in Path(s.log.name).read_text()
    finally:
        s.terminate()


# ---------------------------------------------------------------- TLS

@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    trustme = pytest.importorskip("trustme")
    d = tmp_path_factory.mktemp("pki")
    ca = trustme.CA()
    server = ca.issue_cert("127.0.0.1", "localhost")
    client = ca.issue_cert("client@vinn.test")
    paths = {"ca": d / "ca.pem", "cert": d / "server.pem", "key": d / "server.key",
             "client_cert": d / "client.pem", "client_key": d / "client.key"}
    ca.cert_pem.write_to_path(paths["ca"])
    server.private_key_pem.write_to_path(paths["key"])
    server.cert_chain_pems[0].write_to_path(paths["cert"])
    client.private_key_pem.write_to_path(paths["client_key"])
    client.cert_chain_pems[0].write_to_path(paths["client_cert"])
    return {k: str(v) for k, v in paths.items()}


def _plain_gets_nothing(port: int) -> bool:
    """A plaintext HTTP request to a TLS port: no HTTP answer comes back."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sk:
        sk.sendall(b"GET /models HTTP/1.1\r\nHost: x\r\n\r\n")
        try:
            data = sk.recv(4096)
        except (ConnectionResetError, TimeoutError):
            return True
    return b"models" not in data and not data.startswith(b"HTTP/1.1 200")


@pytest.mark.slow
@pytest.mark.timeout(900)  # grpc-js is installed with npm on first use
def test_tls_serves_https_and_grpc_and_plaintext_gets_nothing(tiny_model_dir, keys_file, pki):
    s = Server(tiny_model_dir, "--api-keys-file", str(keys_file), "--tls-cert", pki["cert"], "--tls-key", pki["key"],
               api_key=BOB, tls={"ca": pki["ca"]})
    try:
        with s.http() as h:
            assert s.url.startswith("https://") and h.get("/models").status_code == 200
        assert s.stub.ListModels(pb.ListModelsRequest(), metadata=s.metadata).models
        assert _plain_gets_nothing(s.http_port)
        with grpc.insecure_channel(s.target) as plain:
            code = _grpc_code(lambda: pb_grpc.MotionStub(plain).ListModels(pb.ListModelsRequest(), metadata=s.metadata,
                                                                           timeout=5))
            assert code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
        curl = shutil.which("curl")
        if curl:
            out = subprocess.run([curl, "-sS", "--cacert", pki["ca"], "-H", f"Authorization: Bearer {BOB}",
                                  s.url + "/models"], capture_output=True, text=True, timeout=30)
            assert json.loads(out.stdout)["default"] == "tiny"
        _grpc_js(s, pki, BOB)
    finally:
        s.terminate()


@pytest.mark.slow
@pytest.mark.timeout(900)  # grpc-js is installed with npm on first use
def test_mtls_requires_a_client_certificate(tiny_model_dir, pki):
    s = Server(tiny_model_dir, "--tls-cert", pki["cert"], "--tls-key", pki["key"], "--tls-client-ca", pki["ca"],
               tls={"ca": pki["ca"], "cert": pki["client_cert"], "key": pki["client_key"]})
    try:
        with s.http() as h:
            assert h.get("/models").status_code == 200
        assert s.stub.ListModels(pb.ListModelsRequest(), timeout=10).models
        with pytest.raises((httpx.HTTPError, ssl.SSLError)):
            httpx.get(s.url + "/models", verify=ssl.create_default_context(cafile=pki["ca"]), timeout=5)
        no_cert = grpc.secure_channel(s.target, grpc.ssl_channel_credentials(Path(pki["ca"]).read_bytes()))
        assert _grpc_code(lambda: pb_grpc.MotionStub(no_cert).ListModels(pb.ListModelsRequest(), timeout=5)) in (
            grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
        no_cert.close()
        curl = shutil.which("curl")
        if curl:
            base = [curl, "-sS", "--cacert", pki["ca"], s.url + "/models"]
            assert subprocess.run(base, capture_output=True, timeout=30).returncode != 0
            out = subprocess.run(base + ["--cert", pki["client_cert"], "--key", pki["client_key"]],
                                 capture_output=True, text=True, timeout=30)
            assert json.loads(out.stdout)["default"] == "tiny"
        _grpc_js(s, pki, "no-key-needed-0123456", client_cert=True)
    finally:
        s.terminate()


def _grpc_js(s: Server, pki: dict, key: str, client_cert: bool = False) -> None:
    """ListModels from grpc-js (installed with npm on first use; skipped where node or the
    registry is missing): with the key it gets the models, without it UNAUTHENTICATED (16)
    where keys are on."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not (node and npm):
        return
    mods = Path.home() / ".cache" / "vinn-test-grpc-js"
    if not (mods / "node_modules" / "@grpc" / "grpc-js").exists():
        mods.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([npm, "install", "--silent", "--no-audit", "--no-fund", "--prefix", str(mods),
                            "@grpc/grpc-js@1", "@grpc/proto-loader@0"], capture_output=True, timeout=300)
        if r.returncode != 0:
            return
    args = [node, str(ROOT / "tests" / "grpc_js_client.js"), s.target, str(ROOT / "protos"), pki["ca"], key]
    if client_cert:
        args += [pki["client_cert"], pki["client_key"]]
    out = subprocess.run(args, capture_output=True, text=True, timeout=60,
                         env={"NODE_PATH": str(mods / "node_modules"), "PATH": str(Path(node).parent)})
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["with_key"]["code"] == 0 and got["with_key"]["models"] == ["tiny"], got
    if not client_cert:
        assert got["without_key"]["code"] == 16, got


@pytest.mark.slow
def test_stderr_is_json_to_the_end(tiny_model_dir):
    """After clips and a SIGTERM, every line the server wrote to stderr is JSON: the clip
    workers leave cleanly (a terminated idle worker leaked a semaphore, and Python's
    resource tracker warned of it in plain text at exit)."""
    s = Server(tiny_model_dir)
    try:
        assert httpx.post(s.url + "/clips", json={"seconds": 1}, timeout=60).status_code == 200
    finally:
        assert s.terminate() == 0
    lines = Path(s.log.name).read_text().splitlines()
    plain = [line for line in lines if not line.startswith("{")]
    assert lines and not plain, plain[:3]
    assert all(json.loads(line) for line in lines)
