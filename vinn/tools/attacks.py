"""What a hostile client sends, as functions: for the abuse suite (tests/test_abuse.py) and
for trying a deployed server. Each makes the attack for real, on the wire; none knows the
server's code."""
from __future__ import annotations

import base64
import json
import socket
import struct
import threading
import time

from ..gen.vinn.v1 import vinn_pb2 as pb

# ---------------------------------------------------------------- rig files

def bvh_wide(joints: int = 512, frames: int = 60_000) -> bytes:
    """A flat BVH of many joints and frames of one value each: small on the wire, joints ×
    frames to a reader that expands every frame (gigabytes from a file of kilobytes)."""
    head = ["HIERARCHY", "ROOT Hips", "{", "OFFSET 0 0 0", "CHANNELS 1 Xposition"]
    for j in range(joints - 1):
        head += [f"JOINT j{j}", "{", "OFFSET 0 1 0", "CHANNELS 0", "End Site", "{", "OFFSET 0 1 0", "}", "}"]
    head += ["}", "MOTION", f"Frames: {frames}", "Frame Time: 0.0166667"]
    return ("\n".join(head) + "\n" + "0\n" * frames).encode()


def bvh_deep(joints: int = 100_000) -> bytes:
    """A chain of joints far past any rig's, nested as deep as it is long."""
    body = "".join(f"JOINT j{j}\n{{\nOFFSET 0 1 0\nCHANNELS 0\n" for j in range(joints))
    return (f"HIERARCHY\nROOT Hips\n{{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n{body}"
            + "}\n" * (joints + 1) + "MOTION\nFrames: 1\nFrame Time: 0.0166667\n0 0 0\n").encode()


def gltf_chain(nodes: int = 60_000, joints: int = 512) -> bytes:
    """A glTF whose skin's joints hang at the bottom of a long chain of plain nodes: every
    joint's parent is a walk up the whole chain to a naive reader."""
    n = [{"children": [i + 1]} for i in range(nodes)]
    n += [{"name": f"j{k}", "children": [nodes + k + 1]} for k in range(joints - 1)] + [{"name": f"j{joints - 1}"}]
    doc = {"asset": {"version": "2.0"}, "nodes": n, "skins": [{"joints": list(range(nodes, nodes + joints))}]}
    return json.dumps(doc, separators=(",", ":")).encode()


def gltf_nested(depth: int = 100_000) -> bytes:
    """JSON nested past any parser's recursion."""
    return b'{"asset":{"version":"2.0"},"x":' + b"[" * depth + b"]" * depth + b"}"


def worst_rigs(limit: int) -> dict[str, bytes]:
    """The worst rig files within a body limit of `limit` bytes."""
    frames = (limit - len(bvh_wide(64, 0))) // len(b"0\n") - 16  # as many frames as the limit holds
    files = {"bvh 512 joints x 60,000 frames": bvh_wide(), "bvh 100,000 joints deep": bvh_deep(),
             "bvh 64 joints, the limit in frames": bvh_wide(64, frames), "gltf 60,000-node chain": gltf_chain(),
             "gltf nested 100,000 deep": gltf_nested()}
    return {k: v for k, v in files.items() if len(v) <= limit}


# ---------------------------------------------------------------- streams nobody reads

def worst_clips(cfg) -> dict[str, dict]:
    """The costliest clip requests a server of these settings (vinn.service.config.ServiceConfig)
    accepts: the longest clip, walked or open-ended on a path, and its request budget
    spent on the longest clips or on the most clips; the last one past the budget."""
    longest, budget, most = cfg.max_clip_seconds, cfg.max_request_seconds, cfg.max_clips_per_request
    many = max(1, int(budget // longest))
    far = [[0.0, 2.0 * k] for k in range(1, 1000)]  # a path longer than any clip walks
    return {f"1 clip of {longest:g} s": {"seconds": longest},
            f"1 path clip, open-ended ({len(far)} points)": {"path": far},
            f"{many} clips of {longest:g} s": {"seconds": longest, "count": many},
            f"{many} clips of {longest:g} s, GLB": {"seconds": longest, "count": many, "format": "glb"},
            f"{most} clips of {budget / most:g} s": {"seconds": budget / most, "count": most},
            f"past the budget: {many + 1} clips of {longest:g} s": {"seconds": longest, "count": min(many + 1, most)}}


class StalledStreams:
    """n gRPC streams on one HTTP/2 connection whose flow control is held shut: the client
    answers PINGs and SETTINGS (it is alive) but never sends WINDOW_UPDATE, so every frame
    the server wants to send waits in its transport."""

    def __init__(self, target: str, n: int, method: str = "/vinn.v1.Motion/Avatar",
                 message: bytes | None = None, metadata: list[tuple[str, str]] = ()):
        import h2.config
        import h2.connection
        import h2.settings

        host, port = target.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)))
        self.conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True))
        self.conn.initiate_connection()
        self.conn.update_settings({h2.settings.SettingCodes.INITIAL_WINDOW_SIZE: 1024})
        msg = message or pb.AvatarRequest(start=pb.Start(clock=pb.CLOCK_REAL_TIME)).SerializeToString()
        for _ in range(n):
            sid = self.conn.get_next_available_stream_id()
            self.conn.send_headers(sid, [(":method", "POST"), (":scheme", "http"), (":path", method),
                                         (":authority", target), ("content-type", "application/grpc"),
                                         ("te", "trailers"), *metadata])
            self.conn.send_data(sid, b"\0" + struct.pack(">I", len(msg)) + msg)
        self.sock.sendall(self.conn.data_to_send())
        self.resets = 0
        self.closed = threading.Event()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        import h2.events
        import h2.exceptions

        try:
            while data := self.sock.recv(65536):
                for ev in self.conn.receive_data(data):
                    self.resets += isinstance(ev, h2.events.StreamReset)
                self.sock.sendall(self.conn.data_to_send())  # PING and SETTINGS acks only
        except (OSError, h2.exceptions.ProtocolError):
            pass
        self.closed.set()

    def close(self) -> None:
        self.sock.close()


# ---------------------------------------------------------------- raw HTTP

def crowd_memory(server, sizes: tuple[int, ...] = (1000, 5000, 9000)) -> dict:
    """The server's resident memory as one crowd grows to each size (added 500 at a time,
    then 25 ticks read one by one), and what each step costs per avatar: the memory one
    client's crowd takes (max_crowd_avatars bounds it)."""
    import queue

    from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc

    asks: queue.Queue = queue.Queue()
    out = {"before_mb": round(server.rss_mb())}
    with server.grpc_channel([("grpc.max_receive_message_length", 256 << 20)]) as ch:
        replies = pb_grpc.MotionStub(ch).Crowd(iter(asks.get, None), metadata=server.metadata, timeout=600)

        def step(add=(), frames=1) -> None:
            asks.put(pb.CrowdRequest(add=list(add), frames=frames))
            for _ in range(frames):
                next(replies)
        n, last = 0, (0, out["before_mb"])
        for size in sizes:
            while n < size:
                k = min(500, size - n)
                step([pb.CrowdAdd(id=n + i, seed=n + i) for i in range(k)])
                n += k
            for _ in range(25):
                step()
            mb = server.rss_mb()
            out[f"{size}_avatars_mb"] = round(mb)
            out[f"kb_per_avatar_{last[0]}_to_{size}"] = round((mb - last[1]) * 1024 / (size - last[0]), 1)
            last = (size, mb)
        asks.put(None)
        replies.cancel()
    return out


def raw_http(url: str, request: bytes, timeout: float = 40.0) -> tuple[int, dict, bytes, float]:
    """Send request bytes as they are; the status, headers, body and seconds to the answer."""
    host, port = url.split("//", 1)[1].rsplit(":", 1)
    t0 = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        s.sendall(request)
        got = b""
        while b"\r\n\r\n" not in got:
            chunk = s.recv(65536)
            if not chunk:
                break
            got += chunk
        head, _, body = got.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers = dict(line.split(": ", 1) for line in lines[1:] if ": " in line)
        want = int(headers.get("content-length", 0))
        while len(body) < want:
            chunk = s.recv(65536)
            if not chunk:
                break
            body += chunk
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body, time.monotonic() - t0


def base64_key(n: int = 24) -> str:
    """A key as a secrets manager makes one: base64 with its `=` padding."""
    return base64.b64encode(bytes(range(7, 7 + n))).decode()


# ---------------------------------------------------------------- the figures

def run(server) -> dict:
    """Each attack against a running server (vinn.tools.process.ServerProcess, with its key)
    beside a real-time bystander: statuses, the bystander's rate and intervals, memory,
    reap times."""
    import concurrent.futures

    import grpc
    import httpx

    from .isolation import Bystander, window

    headers, meta = server.headers, server.metadata
    out: dict = {}
    by = Bystander(server.target, meta)
    time.sleep(2.0)
    marks = {}
    t = time.monotonic()
    time.sleep(3.0)
    marks["alone"] = (t, time.monotonic())

    files = list(worst_rigs(4 * 1024 * 1024).items())
    rss0, t = server.rss_mb(), time.monotonic()

    def upload(k: int) -> list:
        with httpx.Client(base_url=server.url, headers=headers, timeout=120) as h:
            return [(name, h.post("/skeletons", content=data).status_code) for name, data in files * 2]
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        got = [r for rs in pool.map(upload, range(8)) for r in rs]
    marks["8 clients uploading the worst rig files"] = (t, time.monotonic())
    out["rig_uploads"] = {"seconds": round(time.monotonic() - t, 1), "rss_before_mb": round(rss0),
                          "rss_after_mb": round(server.rss_mb()),
                          "statuses": {name: sorted({s for n, s in got if n == name}) for name, _ in files}}

    from ..service.config import ServiceConfig

    t, answers = time.monotonic(), {}
    with httpx.Client(base_url=server.url, headers=headers, timeout=600) as h:
        for name, body in worst_clips(ServiceConfig()).items():
            t1 = time.monotonic()
            r = h.post("/clips", json=body)
            answers[name] = {"status": r.status_code, "seconds": round(time.monotonic() - t1, 1),
                             "mb": round(len(r.content) / 1e6, 1)}
    marks["the costliest clip requests, one at a time"] = (t, time.monotonic())
    out["clip_requests"] = answers

    t = time.monotonic()
    stalled = StalledStreams(server.target, 50, metadata=meta)
    time.sleep(1.0)
    held = server.live_sessions()
    left = server.wait_sessions(1, timeout=60.0)  # the bystander's
    out["stalled_streams"] = {"opened": 50, "live_after_1_s": held, "freed_after_s": round(time.monotonic() - t, 1),
                              "live_now": left}
    stalled.close()
    marks["50 streams with flow control held shut"] = (t, time.monotonic())

    big = f"GET /models HTTP/1.1\r\nHost: x\r\nX-Big: {'a' * 2**20}\r\n\r\n".encode()
    auth = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    smuggle = (f"POST /clips HTTP/1.1\r\nHost: x\r\n{auth}Content-Type: application/json\r\nTransfer-Encoding: "
               "chunked\r\nContent-Length: 14\r\n\r\n").encode() + b'{"seconds": 1}'
    http = {}
    for name, req in (("1 MB header", big), ("Transfer-Encoding with Content-Length", smuggle),
                      ("two Authorization headers", f"GET /models HTTP/1.1\r\nHost: x\r\n{auth}{auth}\r\n".encode())):
        status, hdrs, _, took = raw_http(server.url, req)
        http[name] = {"status": status, "json": hdrs.get("content-type") == "application/json",
                      "seconds": round(took, 2)}
    try:
        server.stub.GetSkeleton(pb.GetSkeletonRequest(model="x" * 10000), metadata=meta, timeout=5)
        http["GetSkeleton(model='x' * 10000)"] = "OK"
    except grpc.RpcError as e:
        http["GetSkeleton(model='x' * 10000)"] = e.code().name
    out["http_and_grpc"] = http

    t = time.monotonic()
    out["crowd_memory"] = crowd_memory(server)
    marks["one client's crowd growing to 9,000"] = (t, time.monotonic())
    stamps = by.stamps()
    out["bystander"] = {k: window(stamps, *v) for k, v in marks.items()}
    return out


def abuse_bench(a) -> None:
    """`vinn bench abuse`: the attacks against a fresh server of a.model (from a.server_root
    where given: a before/after), as JSON."""
    import tempfile
    from pathlib import Path

    from .process import ServerProcess

    root = Path(a.server_root) if getattr(a, "server_root", None) else None
    key = base64_key()
    with tempfile.NamedTemporaryFile("w", suffix=".keys") as keys:
        keys.write(f"bench {key}\n")
        keys.flush()
        server = ServerProcess(a.model, "--idle-timeout-s", "5", "--admit-burst", "100", "--api-keys-file", keys.name,
                               cwd=root, api_key=key)
        try:
            print(json.dumps(run(server), indent=None if a.json else 1))
        finally:
            server.terminate()
