"""Clip generation in worker processes, below the real-time clock's priority, queued fairly.

A request of 64 clips of 10 s is seconds of batched forward passes: on the compute
thread it held the real-time clock back (a bystander stream fell to 34 fps through eight
of them). Workers are processes of their own at a lower scheduling priority (nice 19 by
default): the kernel gives the cores to the ticks first and to clips whatever is left.
Waiting requests are served round-robin across clients, so that one client's burst does
not make another's short clip wait for all of it.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import multiprocessing as mp
import os
import shutil
import tempfile
import zipfile
from collections import deque
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("vinn.clips")
_MODELS: dict = {}  # in a worker: the served models by name
CANCEL = ".cancel"  # beside a job's file: its client is gone, the worker stops at its next check
_CFG = None


class ClipFailed(Exception):
    """A clip request that could not be finished: the status and why."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message


# ---------------------------------------------------------------- in a worker process

def _init(names: list[str], cfg, nice: int, log_level: str, server: int) -> None:
    from vinn.nets.checkpoint import load_checkpoint
    from vinn.runtime.controller import warm_up

    from .children import exit_with
    from .logs import json_logging

    exit_with(server)
    json_logging(log_level)  # a worker's warnings too are JSON lines on the shared stderr
    global _CFG
    if nice:
        os.nice(nice)
    _CFG = cfg
    for n in names:
        m = load_checkpoint(n)
        warm_up(m, cfg)
        _MODELS[m.name] = m


def _ping() -> int:
    return os.getpid()


def _chunks(specs: list, model, frames: int) -> list[list[int]]:
    """Indices of specs in groups of at most `frames` frames of motion: a worker's memory
    stays bounded however long the request's clips are together."""
    from vinn.runtime.synthesis import max_frames_of

    groups: list[list[int]] = [[]]
    held = 0
    for i, s in enumerate(specs):
        n = s.frames if s.frames is not None else max_frames_of(s, model)
        if groups[-1] and held + n > frames:
            groups.append([])
            held = 0
        groups[-1].append(i)
        held += n
    return groups


def _files(model, specs: list, chunk_frames: int, out, cancel: str):
    """Each clip's file bytes (vinn.runtime.export), in order, generated a chunk at a time;
    refused if any number in it is not finite (none may leave the service). Stopped as
    soon as a file named `cancel` exists (the server's word that the client is gone)."""
    from vinn.runtime.export import clip_file
    from vinn.runtime.synthesis import clip_motion, generate

    stop = lambda: os.path.exists(cancel)
    for group in _chunks(specs, model, chunk_frames):
        for i, clip in zip(group, generate(model, [specs[i] for i in group], cfg=_CFG, stop=stop)):
            if not all(np.isfinite(a).all() for a in clip.arrays.values() if a.dtype.kind == "f"):
                raise FloatingPointError(f"clip {i} (seed {specs[i].seed}) came out with non-finite numbers")
            yield i, clip_file(model, clip_motion(model, clip, name=f"clip_{i}"), out)


def render(model_name: str, specs: list, path: str, chunk_seconds: float, out=None) -> str:
    """The request's clips into `path`: one clip as its file (BVH or GLB), several as a
    zip; its media type. `out`: a vinn.runtime.export.Output (None: BVH on the model's skeleton)."""
    from vinn.runtime.export import FORMATS, Output

    out = out or Output()
    model = _MODELS[model_name]
    chunk_frames = round(chunk_seconds * model.features.fps)
    ext, media = FORMATS[out.format]
    cancel = path + CANCEL
    if len(specs) == 1:
        (_, data), = _files(model, specs, chunk_frames, out, cancel)
        Path(path).write_bytes(data)
        return media
    # the fastest deflate level: BVH text compresses well at any level, and the worker's time is the clips'
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for i, data in _files(model, specs, chunk_frames, out, cancel):
            z.writestr(f"clip_{i:03d}_seed{specs[i].seed}.{ext}", data)
    return "application/zip"


# ---------------------------------------------------------------- in the server

SPOOL = "vinn-clips-"  # + the server's pid: a spool whose server is gone (SIGKILL) is removed at start


def _remove_stale_spools() -> None:
    for d in Path(tempfile.gettempdir()).glob(f"{SPOOL}*-*"):
        pid = d.name[len(SPOOL):].split("-", 1)[0]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        shutil.rmtree(d, ignore_errors=True)
        log.info("removed the spool of a server that is gone", extra={"fields": {"spool": d.name}})


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # a PermissionError: alive, another user's
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


@dataclass(eq=False)
class _Job:
    client: str
    model: str
    specs: list
    path: str
    out: object = None  # vinn.runtime.export.Output
    done: asyncio.Future = field(default_factory=lambda: asyncio.get_running_loop().create_future())
    running: concurrent.futures.Future | None = None


class ClipWorkers:
    """The worker processes and the fair queue in front of them."""

    def __init__(self, model_names: list[str], cfg, workers: int, nice: int, chunk_seconds: float,
                 log_level: str = "info"):
        self.args = (model_names, cfg, nice, log_level, os.getpid())
        self.workers, self.chunk_seconds = workers, chunk_seconds
        _remove_stale_spools()
        self.spool = tempfile.mkdtemp(prefix=f"{SPOOL}{os.getpid()}-")
        self.waiting: dict[str, deque[_Job]] = {}  # per client
        # the turn each client was last served in, while it has work waiting or running: a
        # client whose queue ran dry and that sends again goes behind those that waited
        self.served: dict[str, int] = {}
        self.turn = 0
        self.running: set[_Job] = set()
        self.closed = False
        self.pool = self._pool()

    def _pool(self) -> concurrent.futures.ProcessPoolExecutor:
        pool = concurrent.futures.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                                      initializer=_init, initargs=self.args)
        # start (and load) the workers now, not at the first request
        self.started = [pool.submit(_ping) for _ in range(self.workers)]
        return pool

    def queued(self) -> int:
        return sum(len(q) for q in self.waiting.values())

    async def run(self, client: str, model: str, specs: list, out=None) -> tuple[str, str]:
        """The clips' file (the caller deletes it) and media type, once the client's turn
        has come and a worker has made it. ClipFailed if it cannot be made."""
        if self.closed:
            raise ClipFailed(503, "server is shutting down; not taking new clip requests")
        fd, path = tempfile.mkstemp(dir=self.spool, suffix=".clip")
        os.close(fd)
        job = _Job(client, model, specs, path, out)
        self.waiting.setdefault(client, deque()).append(job)
        self._dispatch()
        try:
            return path, await job.done
        except BaseException:
            self._forget(job)
            raise

    def _forget(self, job: _Job) -> None:
        """A request gone (client away, failure): off the queue, its file deleted."""
        q = self.waiting.get(job.client)
        if q is not None and job in q:
            q.remove(job)
            if not q:
                del self.waiting[job.client]
        if job.running is None or job.running.done():
            Path(job.path).unlink(missing_ok=True)
        else:  # the worker is told to stop; once it has, the files go
            flag = Path(job.path + CANCEL)
            flag.touch()
            job.running.add_done_callback(lambda _: (Path(job.path).unlink(missing_ok=True),
                                                     flag.unlink(missing_ok=True)))

    def _dispatch(self) -> None:
        """Start the next clients' jobs while a worker is free, one job per client in turn."""
        while self.waiting and len(self.running) < self.workers and not self.closed:
            client = min(self.waiting, key=lambda c: self.served.get(c, -1))  # least recently served
            q = self.waiting[client]
            job = q.popleft()
            if not q:
                del self.waiting[client]
            self.turn += 1
            self.served[client] = self.turn
            self.running.add(job)
            job.running = self.pool.submit(render, job.model, job.specs, job.path, self.chunk_seconds, job.out)
            loop = asyncio.get_running_loop()
            job.running.add_done_callback(lambda f, j=job: loop.call_soon_threadsafe(self._finished, j, f))

    def _finished(self, job: _Job, f: concurrent.futures.Future) -> None:
        self.running.discard(job)
        live = set(self.waiting) | {j.client for j in self.running}
        self.served = {c: t for c, t in self.served.items() if c in live}
        if not job.done.done():
            e = f.exception()
            if e is None:
                job.done.set_result(f.result())
            elif isinstance(e, BrokenProcessPool):
                why = "the server is shutting down" if self.closed else "its worker process stopped"
                job.done.set_exception(ClipFailed(503, f"the clip request was cut short ({why}); nothing was "
                                                       "sent, send it again"))
            elif isinstance(e, FloatingPointError):
                job.done.set_exception(ClipFailed(500, f"{e}; nothing was sent"))
            else:
                log.error("clip generation failed: %r", e)
                job.done.set_exception(ClipFailed(500, f"clip generation failed: {e}"))
        if isinstance(f.exception(), BrokenProcessPool) and not self.closed:
            self.pool = self._pool()
        self._dispatch()

    def busy(self) -> int:
        return len(self.running) + self.queued()

    def close(self) -> None:
        """Refuse what waits and stop the workers (what runs is cut, with a clear error)."""
        if self.closed:
            return
        self.closed = True
        for q in self.waiting.values():
            for job in q:
                if not job.done.done():
                    job.done.set_exception(ClipFailed(503, "server is shutting down; the clip request "
                                                           "was not started, send it again"))
        self.waiting.clear()
        procs = list((getattr(self.pool, "_processes", None) or {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        if not self.running:  # idle workers leave on the pool's word, cleanly (a terminated one
            for p in procs:   # leaks the queue's semaphore: a warning on stderr at exit)
                p.join(timeout=2.0)
        for p in procs:
            if p.is_alive():
                p.terminate()

    def remove_spool(self) -> None:
        for p in Path(self.spool).glob("*"):
            p.unlink(missing_ok=True)
        os.rmdir(self.spool)
