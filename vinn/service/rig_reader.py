"""Clients' rig files read in a process of their own, with a memory and a time limit.

A rig file is whatever a client sends: a BVH of 100,000 joints took 5.8 s of the serving
process, and one of 60,000 frames asked it for gigabytes. The readers bound what they
read (vinn/motion), and this process bounds what is left: it reads one file at a time at
a lower priority, its data segment capped (`rig_memory_mb` above what its imports use),
and a file that takes longer than `rig_read_timeout_s` has its reader killed and started
again. The serving process's event loop and compute threads only wait for the answer.
"""
from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import resource


class RigReadError(Exception):
    """The file could not be read within the limits, or is not a rig; the message says which.
    status and kind: the HTTP refusal's (422 bad_rig, 413 too_large, 429 too_many)."""

    KINDS = {422: "bad_rig", 413: "too_large", 429: "too_many"}

    def __init__(self, message: str, status: int = 422):
        super().__init__(message)
        self.status, self.message, self.kind = status, message, self.KINDS[status]


def _serve(conn, memory_mb: int, nice: int, server: int) -> None:
    """The reader process: rigs read from the pipe's requests, answered on it."""
    from vinn.runtime.retarget import RetargetError, read_rig

    from .children import exit_with

    exit_with(server)

    if nice:
        os.nice(nice)
    with open("/proc/self/status") as f:  # what the imports hold, plus the budget
        held = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmData"))
    limit = held + memory_mb * 2**20
    resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))
    while True:
        try:
            name, pieces = conn.recv()
            data = b"".join(conn.recv_bytes() for _ in range(pieces))
        except EOFError:
            return
        try:
            rig = read_rig(data, name)
            rig.name = name  # a glTF's own is its generator's
            conn.send(("ok", rig))
        except RetargetError as e:
            conn.send(("bad", str(e)))
        except (MemoryError, RuntimeError) as e:  # torch's allocator says so with a RuntimeError
            if isinstance(e, MemoryError) or "allocate" in str(e):
                conn.send(("memory", ""))
            else:
                conn.send(("bad", f"not a rig this service can read: {type(e).__name__}"))


class RigReader:
    """One reader process; files wait their turn for it (at most `queue` of them)."""

    def __init__(self, memory_mb: int, timeout_s: float, nice: int, queue: int):
        self.memory_mb, self.timeout_s, self.nice, self.queue = memory_mb, timeout_s, nice, queue
        self.lock = asyncio.Lock()
        self.waiting = 0
        self.proc = self.conn = None
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, self.memory_mb, self.nice, os.getpid()), daemon=True,
                                name="vinn-rig-reader")
        self.proc.start()
        child.close()

    def _restart(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=2.0)
        self.conn.close()
        self._start()

    def _exchange(self, data: list[bytes], name: str):
        """On a thread: the file to the reader, piece by piece as it came (no copy of it
        all in the serving process), and its answer back, or None past the deadline."""
        self.conn.send((name, len(data)))
        for piece in data:
            self.conn.send_bytes(piece)
        return self.conn.recv() if self.conn.poll(self.timeout_s) else None

    async def read(self, data: list[bytes], name: str):
        """The Rig of a file's bytes (in the pieces they came in); RigReadError if it is not
        one or is past the limits."""
        if self.waiting >= self.queue:
            raise RigReadError(f"{self.queue} rig files are waiting to be read; send it again in a moment", 429)
        self.waiting += 1
        try:
            async with self.lock:
                try:
                    answer = await asyncio.to_thread(self._exchange, data, name)
                except (EOFError, OSError):  # the reader died (killed past its memory, or crashed)
                    answer = ("died", "")
                if answer is None or answer[0] == "died":
                    await asyncio.to_thread(self._restart)  # a join and a spawn: off the event loop
        finally:
            self.waiting -= 1
        if answer is None:
            raise RigReadError(f"the file took longer than {self.timeout_s:g} s to read; "
                               "a rig file is read in well under a second")
        kind, value = answer
        if kind == "ok":
            return value
        if kind == "memory" or kind == "died":
            raise RigReadError(f"reading the file needs more than {self.memory_mb} MB; a rig needs a few", 413)
        raise RigReadError(value)

    def close(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=2.0)
