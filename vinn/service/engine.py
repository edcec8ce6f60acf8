"""Session engine and tick scheduler.

Every live avatar of one model advances in one batched forward pass per tick: one
controller for the real-time clock, ticked 60 times a second, and one for lockstep,
ticked whenever streams ask for frames (asks that arrive within `batch_window_ms` share
the ticks). Each clock's controller is worked on by a compute thread of its own, in
order, so that its adds, controls, removals and ticks never interleave, and so that a
crowd's long lockstep tick or add never holds the real-time tick back: the two run at
once, on one PyTorch thread each (the process runs PyTorch single-threaded: OpenMP
threads serving two callers at once slowed every product two- to threefold).
"""
from __future__ import annotations

import asyncio
import enum
import logging
import math
import time
import uuid
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from vinn.nets.checkpoint import TrainedModel
from vinn.runtime.controller import Controller, Frames
from vinn.runtime.export import frames_on_rig

from .config import ServiceConfig
from .metrics import Metrics

log = logging.getLogger("vinn.engine")


class Clock(enum.StrEnum):
    """Which clock ticks a session: 60 times a second, or when its client asks (Advance)."""

    REALTIME = "realtime"
    LOCKSTEP = "lockstep"


CLOCKS = tuple(Clock)


class End(enum.Enum):
    """Why the engine ends a session; the gRPC layer maps each to a status."""

    CLOSED = "closed"  # closed by the server (its client gone, the stream over)
    FAILED = "failed"  # the engine failed for it (an error, motion that is not finite)
    DRAINED = "drained"  # the server is shutting down


def _clock_stopped(task: asyncio.Task) -> None:
    """A clock's loop ends only when the engine stops; anything else is logged loudly."""
    if not task.cancelled() and task.exception() is not None:
        log.critical("a clock stopped", exc_info=task.exception())


def _non_finite(fr: Frames) -> np.ndarray | None:
    """Rows of a tick with a NaN or infinity, or None (the usual case, found by one sum
    per array: a sum is NaN or infinite if any of its terms is, and these are bounded)."""
    if not len(fr.ids):
        return None
    rot = fr.rotations if fr.rotations is not None else fr.sixd
    arrays = (rot, fr.positions, fr.root_position, fr.heading, fr.phase, fr.contacts)
    if math.isfinite(sum(float(a.sum()) for a in arrays)):
        return None
    return ~np.isfinite(np.stack([a.reshape(len(fr.ids), -1).sum(1) for a in arrays], 1)).all(1)


@dataclass(eq=False)
class Session:
    """One stream: its avatars (controller ids, in delivery order) and its outbox."""

    clock: Clock
    engine: "Engine"
    maxlen: int | None = None
    crowd: bool = False  # takes its rows of a tick as Frames; otherwise its one avatar's row, encoded
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    avatar_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    client_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))
    pending: int = 0  # lockstep ticks asked for and not yet computed
    dropped: int = 0
    half_closed: bool = False  # the client sends no more; end once what it asked for is sent
    taken_at: float = field(default_factory=lambda: asyncio.get_running_loop().time())  # last frame sent
    sending_since: float | None = None  # a message handed to the transport and not yet taken by it
    ended: tuple[object, str] | None = None  # the server ends the stream with this: an End or the
    # transport's own status, and a message
    sent: int = 0  # frames (crowd: ticks) sent
    ticket: object = None  # a crowd's admission.Ticket: its avatars are reserved as they come
    model: str = ""  # a crowd's model: that of adds which name none
    rig: object = None  # vinn.runtime.export.Output with a rig: its frames come on that rig

    def __post_init__(self) -> None:
        self.rigs: list = [self.rig]  # a crowd's skeletons by number: 0 the stream's, then its adds' own
        self.rig_of = np.zeros(0, np.int16)  # each avatar's skeleton number, as avatar_ids
        self.announce: deque[int] = deque()  # skeleton numbers whose header is yet to be sent
        self.outbox: deque[Frames] = deque()
        self.event = asyncio.Event()
        self.computed = asyncio.Event()  # set while no lockstep ticks are owed
        self.computed.set()

    def deliver(self, fr: Frames) -> None:
        if self.maxlen is not None and len(self.outbox) >= self.maxlen:
            self.outbox.popleft()
            self.dropped += 1
            self.engine.metrics.dropped.inc()
        self.outbox.append(fr)
        self.event.set()

    def add_rigs(self, rigs: list) -> None:
        """More skeletons for a crowd's avatars (vinn.runtime.export.Output), announced before its next frames."""
        for r in rigs:
            self.announce.append(len(self.rigs))
            self.rigs.append(r)

    def ask(self, frames: int) -> None:
        """Lockstep: this many more ticks are owed."""
        self.pending += frames
        self.computed.clear()

    def ticked(self) -> None:
        """Lockstep: one owed tick is computed."""
        self.pending -= 1
        if self.pending == 0:
            self.computed.set()

    def avatars_of(self, client_ids) -> np.ndarray:
        """The controller ids of these client ids (all in the stream), in one vectorised lookup."""
        order = np.argsort(self.client_ids)
        return self.avatar_ids[order[np.searchsorted(self.client_ids[order], np.asarray(client_ids, np.uint64))]]

    def take(self) -> Frames:
        """The oldest frame, on its way to the client: a lockstep stream owed more has room
        for the next tick again."""
        fr = self.outbox.popleft()
        if self.pending:
            self.engine.wake[self.clock].set()
        return fr

    @property
    def waiting(self) -> bool:
        """Owed lockstep frames that the engine has yet to compute (the client waits on us)."""
        return self.pending > 0 and not self.outbox

    def finish(self) -> None:
        self.half_closed = True
        self.event.set()

    def end(self, why: object, message: str = "") -> None:
        """End the stream (the first reason given stands): an End, or the transport's own status."""
        if self.ended is None:
            self.ended = (why, message)
        self.event.set()
        self.computed.set()

    @property
    def backlog(self) -> int:
        return self.pending + len(self.outbox)


class Engine:
    """All sessions of one model and of the models that can share its avatars (levels of
    detail, see Controller)."""

    def __init__(self, model: TrainedModel, cfg: ServiceConfig, metrics: Metrics,
                 compute: dict[str, ThreadPoolExecutor], encode: Callable[[Frames], list],
                 companions: tuple[TrainedModel, ...] = ()):
        """compute: each clock's thread (shared by the engines of a process); encode: a
        tick's rows, one payload each, for single-avatar sessions (the gRPC layer's wire
        bytes, made for all rows at once)."""
        self.model, self.cfg, self.metrics, self.compute, self.encode = model, cfg, metrics, compute, encode
        self.ctl = {c: Controller(model, cfg.controller(), companions) for c in CLOCKS}
        self.model_names = tuple(m.name for m in (model, *companions))
        self.sessions: dict[str, dict[str, Session]] = {c: {} for c in CLOCKS}
        self.owner: dict[int, Session] = {}  # real-time avatar id -> its session
        self.wake = {c: asyncio.Event() for c in CLOCKS}
        self.tasks: list[asyncio.Task] = []
        self.rt_tick_s = 0.0  # the real-time tick's duration, averaged over the last few dozen
        self.lates: deque[float] = deque()  # loop times of recent late real-time ticks
        self.admits: deque[float] = deque()  # loop times of recent real-time admissions

    # ------------------------------------------------------------ plumbing

    async def call(self, clock: Clock, fn, *args, **kw):
        """fn on that clock's compute thread."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.compute[clock], lambda: fn(*args, **kw))

    def start(self) -> None:
        self.tasks = [asyncio.create_task(self._realtime_loop()), asyncio.create_task(self._lockstep_loop())]
        for t in self.tasks:
            t.add_done_callback(_clock_stopped)

    async def stop(self) -> None:
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)

    def live(self) -> list[Session]:
        return [s for c in CLOCKS for s in self.sessions[c].values()]

    def _gauges(self) -> None:
        for c in CLOCKS:
            self.metrics.sessions.labels(c).set(len(self.sessions[c]))
            self.metrics.avatars.labels(c).set(sum(len(s.avatar_ids) for s in self.sessions[c].values()))

    # ------------------------------------------------------------ sessions

    async def open(self, clock: Clock, crowd: bool = False, rig=None, **avatars) -> Session:
        s = Session(clock, self, maxlen=self.cfg.realtime_queue if clock == Clock.REALTIME else None, crowd=crowd,
                    rig=rig)
        if avatars:
            await self.add(s, **avatars)
        self.sessions[clock][s.id] = s
        self._gauges()
        self.wake[clock].set()
        return s

    async def add(self, s: Session, seeds, styles, positions, headings, sampling, client_ids=None,
                  models=None, rig_of=None) -> None:
        """Add avatars a chunk per compute job: the clock's ticks for other sessions run
        between the chunks, however many come in one request. rig_of: each one's skeleton
        number in the session (None: the session's own)."""
        ctl, step = self.ctl[s.clock], self.cfg.crowd_add_chunk

        def work(lo: int, hi: int):
            ids = ctl.add(seeds[lo:hi], styles[lo:hi], positions[lo:hi], headings[lo:hi], sampling[lo:hi],
                          models=None if models is None else models[lo:hi])
            s.avatar_ids = np.concatenate([s.avatar_ids, ids])
            s.rig_of = np.concatenate([s.rig_of, np.zeros(len(ids), np.int16) if rig_of is None else rig_of[lo:hi]])
            if client_ids is not None:
                s.client_ids = np.concatenate([s.client_ids, np.asarray(client_ids[lo:hi], np.uint64)])
            if s.clock == Clock.REALTIME:
                for i in ids:
                    self.owner[int(i)] = s
        if len(seeds) > step:
            await self.call(s.clock, ctl.reserve, len(seeds))
            await self.call(s.clock, ctl.prefault)  # on the clock's thread: the real-time one goes on beside it
        for lo in range(0, len(seeds), step):
            await self.call(s.clock, work, lo, lo + step)
        self._gauges()

    async def remove(self, s: Session, client_ids) -> None:
        def work():
            drop = np.isin(s.client_ids, np.asarray(client_ids, np.uint64))
            self.ctl[s.clock].remove(s.avatar_ids[drop])
            s.avatar_ids, s.client_ids, s.rig_of = s.avatar_ids[~drop], s.client_ids[~drop], s.rig_of[~drop]
        await self.call(s.clock, work)
        self._gauges()

    async def control(self, s: Session, ids, **controls) -> None:
        await self.call(s.clock, self.ctl[s.clock].set_controls, ids, **controls)

    async def close(self, s: Session) -> None:
        """Free a session's avatars at once (disconnect, idle timeout, end of stream). The
        session is gone from the counts at once, and its avatars go on the engine thread
        even when the caller is cancelled (a client gone while a frame was being sent)."""
        if self.sessions[s.clock].pop(s.id, None) is None:
            return
        s.end(End.CLOSED, "session closed")
        self._gauges()

        def work():
            self.ctl[s.clock].remove(s.avatar_ids)
            for i in s.avatar_ids.tolist():  # the two clocks' controllers number avatars alike:
                if self.owner.get(i) is s:  # only a real-time session's own ids are its own
                    del self.owner[i]
        await asyncio.shield(self.call(s.clock, work))

    def advance(self, s: Session, frames: int) -> None:
        s.ask(frames)
        self.wake[Clock.LOCKSTEP].set()

    # ------------------------------------------------------------ the clocks

    def realtime_room(self) -> str | None:
        """Why a new real-time session would make the running ones miss 60 a second (None:
        it would not). The clock is at capacity where `admit_late_ticks` ticks were late in
        the last `admit_window_s`, or its ticks take more than `realtime_admit_share` of a frame; and
        at most `admit_burst` sessions come in per window, so that a burst is judged by ticks
        that hold those before it."""
        cfg, now = self.cfg, asyncio.get_running_loop().time()
        period = 1.0 / self.model.features.fps
        for times in (self.admits, self.lates):
            while times and times[0] < now - cfg.admit_window_s:
                times.popleft()
        if len(self.lates) >= cfg.admit_late_ticks:
            return f"the real-time clock is at capacity ({len(self.lates)} ticks late in {cfg.admit_window_s:g} s)"
        if self.sessions[Clock.REALTIME] and self.rt_tick_s > cfg.realtime_admit_share * period:
            return (f"the real-time clock is at capacity (a tick takes {1000 * self.rt_tick_s:.1f} ms of its "
                    f"{1000 * period:.1f})")
        if len(self.admits) >= cfg.admit_burst:
            return f"{cfg.admit_burst} real-time sessions came in within {cfg.admit_window_s:g} s"
        return None

    def admitted(self) -> None:
        """A real-time session let in: counted against admit_burst."""
        self.admits.append(asyncio.get_running_loop().time())

    def _tick(self, clock: Clock, ids=None) -> Frames:
        t = time.perf_counter()
        fr = self.ctl[clock].tick(ids)
        took = time.perf_counter() - t
        if clock == Clock.REALTIME:
            self.rt_tick_s = took if not self.rt_tick_s else 0.9 * self.rt_tick_s + 0.1 * took
        self.metrics.tick.labels(clock).observe(took)
        self.metrics.batch.labels(clock).observe(len(fr.ids))
        self.metrics.frames.labels(clock).inc(len(fr.ids))
        return fr

    async def _realtime_loop(self) -> None:
        """60 ticks a second. With `realtime_ahead`, each tick is computed a slot ahead and
        sent at its slot: the hops between the event loop and the compute thread, and a tick
        slowed by other threads holding the GIL, then vary the send time by nothing as long
        as they take under a frame (at the cost of a frame of latency for a control)."""
        period = 1.0 / self.model.features.fps
        loop = asyncio.get_running_loop()
        next_t, ahead = loop.time(), None
        try:
            while True:
                if not self.sessions[Clock.REALTIME]:
                    if ahead is not None:  # computed for sessions that have gone
                        await asyncio.gather(ahead, return_exceptions=True)
                        ahead = None
                    self.wake[Clock.REALTIME].clear()
                    self.rt_tick_s = 0.0
                    await self.wake[Clock.REALTIME].wait()
                    next_t = loop.time()
                try:
                    fr, parts, rigged = await (ahead or self._realtime_tick())
                except Exception:  # noqa: BLE001 - a bad tick must not stop the clock for all
                    log.exception("real-time tick failed")
                    ahead = None
                    await asyncio.sleep(period)
                    continue
                if self.cfg.realtime_ahead:
                    await asyncio.sleep(max(next_t - loop.time(), 0))  # the frame's slot
                self._deliver(fr, parts, rigged)
                ahead = asyncio.ensure_future(self._realtime_tick()) if self.cfg.realtime_ahead else None
                next_t = await self._realtime_pace(next_t, period)
        finally:
            if ahead is not None:
                ahead.cancel()

    async def _realtime_pace(self, next_t: float, period: float) -> float:
        """The next slot after one sent at next_t, counting a late tick (and waiting for the
        slot where ticks are not computed ahead)."""
        loop = asyncio.get_running_loop()
        next_t += period
        delay = next_t - loop.time()
        if delay < -period:  # this tick came more than a slot late; the next ones follow at
            # once, to keep 60 a second, unless the clock is more than realtime_catch_up ticks
            # behind: then the ticks it is behind are missed, and it starts over from now
            self.metrics.late.inc()
            self.lates.append(loop.time())
            if delay < -self.cfg.realtime_catch_up * period:
                self.metrics.late.inc(int(-delay / period))
                next_t = loop.time()
        if not self.cfg.realtime_ahead:
            await asyncio.sleep(max(delay, 0))
        return next_t

    async def _realtime_tick(self):
        return await self.call(Clock.REALTIME, self._realtime_step)

    def _realtime_step(self):
        """On the real-time thread: the tick, each session's row, the rows on rigs."""
        fr = self._tick(Clock.REALTIME)
        parts = [(s, row, row + 1) for row, i in enumerate(fr.ids.tolist()) if (s := self.owner.get(i)) is not None]
        return fr, parts, self._on_rigs(Clock.REALTIME, fr, parts)

    async def _lockstep_loop(self) -> None:
        window, loop = self.cfg.batch_window_ms / 1000.0, asyncio.get_running_loop()
        while True:
            self.wake[Clock.LOCKSTEP].clear()
            await self.wake[Clock.LOCKSTEP].wait()
            if window and len(self.sessions[Clock.LOCKSTEP]) > 1:  # alone: no one to wait for
                await asyncio.sleep(window)
            while True:
                if self.lates and loop.time() - self.lates[-1] < 2 / self.model.features.fps:
                    # the real-time clock is behind: a frame of the CPU goes to it before the next
                    # lockstep tick (crowds are lockstep, their clients wait for them; real time's cannot)
                    await asyncio.sleep(1 / self.model.features.fps)
                # a stream whose client does not read stops being computed for, a few ticks
                # ahead of what it has sent on: memory stays bounded whatever it asks for
                active = [s for s in self.sessions[Clock.LOCKSTEP].values()
                          if s.pending > 0 and s.ended is None and len(s.outbox) < self.cfg.lockstep_lookahead]
                if not active:
                    break
                try:
                    parts, (fr, rigged) = await self.call(Clock.LOCKSTEP, self._lockstep_step, active)
                except Exception as e:  # noqa: BLE001
                    log.exception("lockstep tick failed")
                    for s in active:
                        s.end(End.FAILED, f"engine error: {e}")
                    continue
                for s, _, _ in parts:
                    s.ticked()
                self._deliver(fr, parts, rigged)

    def _deliver(self, fr: Frames, parts: list[tuple[Session, int, int]], rigged: dict[str, Frames]) -> None:
        """Each session its rows (lo, hi) of a tick: a crowd as Frames, an avatar its one row
        encoded, all such rows of the tick in one call of `encode`. A session whose rows hold
        a number that is not finite ends with INTERNAL instead: no NaN leaves the service. It
        never raises: a failure ends this tick's sessions with INTERNAL, and the clock goes on."""
        try:
            bad = _non_finite(fr)
            if bad is not None:
                ok = []
                for p in parts:
                    if bad[p[1]:p[2]].any():
                        log.error("non-finite motion", extra={"fields": {"session": p[0].id}})
                        p[0].end(End.FAILED, "the motion came out with non-finite numbers; "
                                                          "the session was ended rather than send them")
                    else:
                        ok.append(p)
                parts = ok
            for s, _, _ in parts:
                if isinstance(rigged.get(s.id), str):
                    s.end(End.FAILED, rigged[s.id])
            parts = [p for p in parts if not isinstance(rigged.get(p[0].id), str)]
            single = [(s, lo) for s, lo, _ in parts if not s.crowd and s.id not in rigged]
            if single:
                payloads = self.encode(fr.take(np.array([lo for _, lo in single])))
                for (s, _), payload in zip(single, payloads):
                    s.deliver(payload)
            for s, lo, hi in parts:
                on_rig = rigged.get(s.id)
                if s.crowd:
                    s.deliver(fr.rows(lo, hi) if on_rig is None else on_rig)
                elif on_rig is not None:
                    s.deliver(self.encode(on_rig)[0])
        except Exception as e:  # noqa: BLE001 - one bad delivery must not stop a clock
            log.exception("delivering a tick failed")
            for s, _, _ in parts:
                s.end(End.FAILED, f"engine error: {e}")

    def _lockstep_step(self, active: list[Session]):
        """On the lockstep thread: the avatars as they are now (after queued changes), and
        the frames of sessions on rigs retargeted."""
        parts, ids, lo = [], [], 0
        for s in active:
            ids.append(s.avatar_ids)
            parts.append((s, lo, lo + len(s.avatar_ids)))
            lo += len(s.avatar_ids)
        fr = self._tick(Clock.LOCKSTEP, np.concatenate(ids) if ids else np.zeros(0, np.int64))
        return parts, (fr, self._on_rigs(Clock.LOCKSTEP, fr, parts))

    def _on_rigs(self, clock: Clock, fr: Frames, parts) -> dict[str, Frames | list | str]:
        """Session id -> its rows on its rig, one retargeting per rig for all rows on it
        (with the avatars' toe locks, kept by the clock's controller). A
        crowd whose avatars have skeletons of their own gets [(skeleton number, Frames,
        client ids)], a part per skeleton; a failed retargeting, its message."""
        groups: dict[str, list] = {}  # rig id -> [(Output, session, skeleton number, rows, client ids)]
        mixed: dict[str, list] = {}
        for s, lo, hi in parts:
            if len(s.rigs) > 1:
                mixed[s.id] = []
                for k, rig in enumerate(s.rigs):
                    own = np.flatnonzero(s.rig_of == k)
                    if rig is None:
                        mixed[s.id].append((k, fr.take(lo + own), s.client_ids[own]))
                    elif len(own):
                        groups.setdefault(rig.rig_id, []).append((rig, s, k, lo + own, s.client_ids[own]))
            elif s.rig is not None:
                groups.setdefault(s.rig.rig_id, []).append((s.rig, s, 0, np.arange(lo, hi), None))
        out: dict[str, Frames | list | str] = {}
        for group in groups.values():
            t = time.perf_counter()
            try:  # the networks share a skeleton: the family's model retargets for all
                rows = fr.take(np.concatenate([g[3] for g in group]))
                on = frames_on_rig(self.model, group[0][0], rows, self.ctl[clock].rig_locks(rows.ids))
            except Exception as e:  # noqa: BLE001 - ends these sessions (on the loop), not the clock
                log.exception("retargeting failed")
                out.update({g[1].id: f"retargeting failed: {e}" for g in group})
                continue
            self.metrics.retarget.observe(time.perf_counter() - t)
            at = 0
            for _, s, k, rows, ids in group:
                part, at = on.rows(at, at + len(rows)), at + len(rows)
                if s.id in mixed:
                    mixed[s.id].append((k, part, ids))
                else:
                    out[s.id] = part
        for sid, ps in mixed.items():
            out.setdefault(sid, sorted(ps, key=lambda p: p[0]))
        return out
