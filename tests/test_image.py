"""The image, built and run for real (opt-in: VINN_IMAGE_TEST=1, where buildah is; as root,
for debootstrap and chroot isolation). It builds a Debian base with debootstrap (the
host's CA bundle inside, so that pip there trusts what pip here trusts), builds the
Dockerfile on it with only BASE_IMAGE and TORCH_PIP_ARGS set, then runs the image's own
CMD: ready, a clip, the uid, no kernel compiled at start, SIGTERM while starting and while
serving. Start-up to ready is printed with the image's cache and without it.

    VINN_IMAGE_TEST=1 .venv/bin/python -m pytest -s tests/test_image.py
    # VINN_TORCH_WHEELS: a directory holding torch 2.13.0's CPU wheel (default /opt/wheels)
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from vinn.tools.process import free_port

ROOT = Path(__file__).resolve().parents[1]
BASE, IMAGE = "localhost/vinn-test-base:bookworm", "localhost/vinn-test:latest"
pytestmark = [
    pytest.mark.external,
    pytest.mark.skipif(
        os.environ.get("VINN_IMAGE_TEST") != "1" or not shutil.which("buildah"),
        reason="opt-in: VINN_IMAGE_TEST=1 and buildah",
    ),
    pytest.mark.timeout(3600),
]  # the image is built in the first


def sh(*cmd: str, timeout: float = 3600, **kw) -> str:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    assert r.returncode == 0, f"{' '.join(cmd)}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def _exists(image: str) -> bool:
    return subprocess.run(["buildah", "inspect", "--type", "image", image], capture_output=True).returncode == 0


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    if not _exists(BASE):
        rootfs = tmp_path_factory.mktemp("rootfs")
        sh("debootstrap", "--variant=minbase", "--include=python3,python3-venv,ca-certificates", "bookworm",
           str(rootfs), "http://deb.debian.org/debian")
        shutil.copy("/etc/ssl/certs/ca-certificates.crt", rootfs / "etc/ssl/certs/ca-certificates.crt")
        ctr = sh("buildah", "from", "scratch").strip()
        sh("buildah", "copy", ctr, str(rootfs), "/")
        sh("buildah", "commit", "--rm", ctr, BASE)
    wheels = os.environ.get("VINN_TORCH_WHEELS", "/opt/wheels")
    t = time.monotonic()
    sh("buildah", "bud", "--isolation", "chroot", "--layers", "--volume", f"{wheels}:/wheels:ro",
       "--build-arg", f"BASE_IMAGE={BASE}", "--build-arg", "TORCH_PIP_ARGS=--find-links /wheels",
       "-t", IMAGE, str(ROOT))
    size = sh("buildah", "images", "--format", "{{.Size}}", IMAGE).strip()
    print(f"\nimage built in {time.monotonic() - t:.0f} s, size {size}")
    return IMAGE


class Running:
    """The image's own CMD in a working container (chroot isolation: the host's network)."""

    def __init__(self, image: str, **env: str):
        self.ctr = sh("buildah", "from", image).strip()
        self.grpc, self.http = free_port(), free_port()
        envs = {"VINN_GRPC_PORT": str(self.grpc), "VINN_HTTP_PORT": str(self.http), **env}
        cmd = ["buildah", "run", "--isolation", "chroot", "--user", "10001"]
        for k, v in envs.items():
            cmd += ["--env", f"{k}={v}"]
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(cmd + [self.ctr, "--", "vinn", "serve"], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)

    def server_pid(self) -> int:
        """The python serving inside (chroot isolation shares the host's PID namespace)."""
        out = sh("pgrep", "-n", "-f", "vinn serve")
        return int(out.split()[0])

    def ready(self, timeout: float = 180) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.proc.stderr.read()[-3000:]
            try:
                if httpx.get(f"http://127.0.0.1:{self.http}/readyz", timeout=1).status_code == 200:
                    return time.monotonic() - self.t0
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError("not ready")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        subprocess.run(["buildah", "rm", self.ctr], capture_output=True)


def test_the_image_serves_as_its_user_from_its_cache_and_stops_on_sigterm(image):
    run = Running(image)
    try:
        up = run.ready()
        pid = run.server_pid()
        uid = [ln.split()[1] for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("Uid:")]
        assert uid == ["10001"], uid
        r = httpx.post(f"http://127.0.0.1:{run.http}/clips", json={"seconds": 2, "gait": "walk"}, timeout=60)
        assert r.status_code == 200 and r.text.startswith("HIERARCHY")
        # the image's cache is root's and read-only to 10001: a scratch copy, into which
        # nothing new was compiled (numba writes a kernel's files only when it compiles)
        image_cache = sh("buildah", "run", "--isolation", "chroot", run.ctr, "--", "sh", "-c",
                         "find /opt/vinn/numba-cache -type f | wc -l").strip()
        scratch = sh("buildah", "run", "--isolation", "chroot", run.ctr, "--", "sh", "-c",
                     "find /tmp/vinn-numba-10001 -type f | wc -l").strip()
        assert int(image_cache) > 10 and scratch == image_cache, (image_cache, scratch)
        t = time.monotonic()
        os.kill(pid, signal.SIGTERM)
        assert run.proc.wait(60) == 0
        print(f"ready in {up:.1f} s with the image's cache; SIGTERM while serving: exit 0 in "
              f"{time.monotonic() - t:.1f} s")
    finally:
        run.close()
    cold = Running(image, NUMBA_CACHE_DIR="/tmp/empty-numba-cache")
    try:
        print(f"ready in {cold.ready():.1f} s without a cache")
    finally:
        cold.close()


def test_sigterm_while_starting_ends_the_container(image):
    run = Running(image)
    try:
        time.sleep(3)
        t = time.monotonic()
        os.kill(run.server_pid(), signal.SIGTERM)
        assert run.proc.wait(30) == 0
        took = time.monotonic() - t
        assert took < 3, took
        print(f"SIGTERM 3 s into the start: gone in {took:.1f} s")
    finally:
        run.close()
