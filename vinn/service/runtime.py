"""What one `vinn serve` process holds: the loaded models, their engines, the drain state."""
from __future__ import annotations

import asyncio
import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import torch

from vinn.nets.checkpoint import TrainedModel, load_checkpoint
from vinn.runtime.controller import Frames, lod_mismatch, warm_up

from .admission import Ledger
from .auth import Keys
from .clip_worker import ClipWorkers
from .config import ServiceConfig
from .engine import Clock, End, Engine
from .metrics import Metrics
from .rig_reader import RigReader
from .skeletons import Skeletons
from .wire import warm_up as warm_up_wire

log = logging.getLogger("vinn.runtime")


def _lower(nice: int) -> None:
    """This thread (and those it starts: vinn/runtime/rows.py's helper) below the real-time clock
    and the event loop, where the CPU is short (Linux: nice is per thread)."""
    if not nice:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + nice)
    except (OSError, AttributeError):  # not Linux, or not allowed: the same priority
        pass


class Runtime:
    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        self.metrics = Metrics()
        self.keys = Keys(cfg.api_keys_file, {"sessions": cfg.key_max_sessions, "avatars": cfg.key_max_avatars,
                                             "clips": cfg.key_max_clip_requests,
                                             "skeletons": cfg.key_max_skeletons})
        self.ledger = Ledger(cfg.max_sessions, cfg.max_avatars, cfg.clip_queue, cfg.realtime_reserve_sessions,
                             cfg.realtime_reserve_avatars)
        # each clock's ticks, adds and controls run on its own thread, in order, with PyTorch
        # on one thread per caller (see vinn/service/engine.py; vinn/runtime/rows.py cuts big batches)
        torch.set_num_threads(1)
        self.compute = {Clock.REALTIME: ThreadPoolExecutor(1, thread_name_prefix="vinn-realtime"),
                        Clock.LOCKSTEP: ThreadPoolExecutor(1, thread_name_prefix="vinn-lockstep",
                                                           initializer=_lower, initargs=(cfg.lockstep_nice,))}
        names = [cfg.model] + [m for m in cfg.models if m != cfg.model]
        # the clip workers load the models beside this process, from the start
        self.clips = ClipWorkers(names, cfg.controller(), cfg.clip_workers, cfg.clip_worker_nice,
                                 cfg.clip_chunk_seconds, cfg.log_level)
        self.models: dict[str, TrainedModel] = {}
        for n in names:
            m = self.compute[Clock.LOCKSTEP].submit(load_checkpoint, n).result()
            self.compute[Clock.LOCKSTEP].submit(warm_up, m, cfg.controller()).result()
            self.models[m.name] = m
            if n == cfg.model:
                self.default = m.name
        warm_up_wire()
        self.engines: dict[str, Engine] = {}
        self.skeletons = Skeletons(self.models[self.default], cfg.max_skeletons, cfg.key_max_skeleton_bytes,
                                   cfg.skeleton_ttl_s)
        self.rigs = RigReader(cfg.rig_memory_mb, cfg.rig_read_timeout_s, cfg.clip_worker_nice, cfg.rig_queue)
        self.draining = False
        self.ready = False

    def families(self) -> dict[str, list[str]]:
        """The models grouped by what they can share: one engine drives each group, every
        avatar on one of its networks and free to move to another (levels of detail)."""
        groups: dict[str, list[str]] = {}
        for name, m in self.models.items():
            main = next((g for g in groups if not lod_mismatch(self.models[g], m)), name)
            groups.setdefault(main, []).append(name)
        return groups

    def start(self, encode: Callable[[Frames], list]) -> None:
        """Start an engine per family of models; `encode` makes single avatars' frames (see Engine)."""
        for main, names in self.families().items():
            e = Engine(self.models[main], self.cfg, self.metrics, self.compute, encode,
                       tuple(self.models[n] for n in names[1:]))
            for n in names:
                self.engines[n] = e
            e.start()
        for f in self.clips.started:  # a worker that cannot load the models stops the start here
            f.result()
        self.ready = True

    def model(self, name: str) -> TrainedModel:
        name = name or self.default
        if name not in self.models:
            raise KeyError(f"unknown model {name[:64]!r}{'...' if len(name) > 64 else ''}; models: "
                           f"{', '.join(self.models)}")
        return self.models[name]

    def engine(self, name: str) -> Engine:
        """The engine that drives this model's avatars (that of its family)."""
        return self.engines[self.model(name).name]

    def unique_engines(self) -> list[Engine]:
        return list({id(e): e for e in self.engines.values()}.values())

    def over_memory(self) -> str | None:
        """Why new work is refused for memory (None: it is not): the process's resident
        memory above `max_rss_mb`. Refusing is the shedder's answer; being killed is the
        kernel's, and takes every stream with it."""
        if self.cfg.max_rss_mb is None:
            return None
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        if rss <= self.cfg.max_rss_mb:
            return None
        self.metrics.rejected.labels("MEMORY").inc()
        return f"the server holds {rss:.0f} MB, above its mark of {self.cfg.max_rss_mb} MB; try again later"

    def live_sessions(self) -> int:
        return sum(len(e.live()) for e in self.unique_engines())

    async def drain(self, on_not_serving=None) -> None:
        """SIGTERM: refuse new sessions and clips, let live streams and clip requests go on
        for the grace period, then end the streams with UNAVAILABLE (clients reconnect
        elsewhere) and cut the clips that are left with 503: nothing ends silently."""
        if self.draining:
            return
        self.draining = True
        log.info("draining: %d live sessions, %d clip requests, grace %.1f s", self.live_sessions(),
                 self.clips.busy(), self.cfg.drain_grace_s)
        if on_not_serving:
            await on_not_serving()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.cfg.drain_grace_s
        busy = lambda: self.live_sessions() or self.clips.busy()
        while busy() and loop.time() < deadline:
            await asyncio.sleep(0.05)
        for e in self.unique_engines():
            for s in e.live():
                s.end(End.DRAINED, "server is shutting down; reconnect to another instance")
        self.clips.close()
        while self.live_sessions() and loop.time() < deadline + 2.0:
            await asyncio.sleep(0.02)

    async def stop(self) -> None:
        for e in self.unique_engines():
            await e.stop()
        self.clips.close()
        self.clips.remove_spool()
        self.rigs.close()
