"""A real `vinn serve` process on loopback ports: for tests and benchmarks."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import httpx

from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from ..service.metrics import read


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    def __init__(self, model_dir: Path, *extra: str, env: dict[str, str] | None = None, cwd: Path | None = None,
                 api_key: str | None = None, tls: dict[str, str] | None = None):
        """extra: `vinn serve` flags; env: settings given as VINN_* variables; cwd: the
        checkout whose code serves (a benchmark's before and after); api_key: what this
        client sends; tls: this client's {"ca", and for mTLS "cert", "key"} PEM files."""
        self.grpc_port, self.http_port = free_port(), free_port()
        self.url = f"{'https' if tls else 'http'}://127.0.0.1:{self.http_port}"
        self.target = f"127.0.0.1:{self.grpc_port}"
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.metadata = [("authorization", f"Bearer {api_key}")] if api_key else []
        self.tls = tls
        # a checkout from before the one `vinn` package serves as service.cli
        module = "service.cli" if cwd is not None and (Path(cwd) / "service" / "cli.py").exists() else "vinn"
        cmd = [sys.executable, "-m", module, "serve", "--host", "127.0.0.1", "--model", str(model_dir),
               "--models", "--grpc-port", str(self.grpc_port), "--http-port", str(self.http_port), *extra]
        # the logs go to files: an unread pipe fills up and then blocks the server
        self.log = tempfile.NamedTemporaryFile("w+", prefix="vinn-serve-", suffix=".log", delete=False)
        self.out = tempfile.NamedTemporaryFile("w+", prefix="vinn-serve-", suffix=".out", delete=False)
        self.proc = subprocess.Popen(cmd, stdout=self.out, stderr=self.log, text=True, cwd=cwd,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        deadline = time.time() + 90
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {Path(self.log.name).read_text()}")
            try:
                if self.http().get("/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        else:
            raise RuntimeError("server did not become ready")
        self.channel = self.grpc_channel()
        self.stub = pb_grpc.MotionStub(self.channel)

    def http(self, **kw) -> httpx.Client:
        """An HTTP client of this server: its key, its CA and client certificate."""
        tls = {}
        if self.tls:
            import ssl
            ctx = ssl.create_default_context(cafile=self.tls["ca"])
            if "cert" in self.tls:
                ctx.load_cert_chain(self.tls["cert"], self.tls["key"])
            tls = {"verify": ctx}
        return httpx.Client(base_url=self.url, headers=self.headers, **tls, **kw)

    def grpc_channel(self, options=()) -> grpc.Channel:
        """A channel to this server: TLS where it serves TLS; the key goes per call."""
        if not self.tls:
            return grpc.insecure_channel(self.target, options=list(options))
        read = lambda k: Path(self.tls[k]).read_bytes() if k in self.tls else None
        creds = grpc.ssl_channel_credentials(read("ca"), read("key"), read("cert"))
        return grpc.secure_channel(self.target, creds, options=list(options))

    def live_sessions(self) -> float:
        with self.http() as h:
            return read(h.get("/metrics").text, "vinn_live_sessions")

    def rss_mb(self) -> float:
        """The server process's resident memory, as its /metrics reports it."""
        with self.http() as h:
            return read(h.get("/metrics").text, "process_resident_memory_bytes") / 2**20

    def wait_sessions(self, n: int, timeout: float = 10.0) -> float:
        deadline = time.time() + timeout
        while time.time() < deadline and self.live_sessions() != n:
            time.sleep(0.05)
        return self.live_sessions()

    def terminate(self, timeout: float = 30.0) -> int:
        self.channel.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return -9
