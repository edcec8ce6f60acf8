"""The shared core of the gRPC streams: a request stream parsed message by message, the
refusals as statuses, and StreamCore, the life of a session that both streams live."""
from __future__ import annotations

import asyncio
import logging
import time
from typing import NamedTuple

import grpc

from ...gen.vinn.v1 import vinn_pb2 as pb
from ..admission import LimitReached, Ticket, open_session
from ..auth import ANONYMOUS, Client
from ..engine import Clock, End, Engine, Session
from ..messages import CLOCK_ENUM, CLOCK_OF, BadMessage, parse, skeleton_message
from ..runtime import Runtime
from .keys import bearer

log = logging.getLogger("vinn.grpc")
MAX_DETAILS = 1000  # characters of a status message
STUCK_GRACE_S = 1.0  # an ended stream whose frames' sender has not returned by then is cancelled


def bounded(message: str) -> str:
    """A status message within what every client reads (it travels as trailing metadata,
    whose default limit is 8 KB; it may quote what the client sent)."""
    return message if len(message) <= MAX_DETAILS else message[:MAX_DETAILS] + " ..."


class Parsed:
    """A request stream's messages, parsed from their bytes here (see messages.parse);
    with `wire`, each as Wire(message, its bytes)."""

    def __init__(self, it, cls, wire: bool = False):
        self.it, self.cls, self.n, self.wire = it.__aiter__(), cls, 0, wire

    def __aiter__(self):
        return self

    async def __anext__(self):
        raw = await self.it.__anext__()
        self.n += 1
        try:
            msg = parse(self.cls, raw)
        except BadMessage as e:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, f"message {self.n}: {e}") from None
        return Wire(msg, raw) if self.wire else msg


class Wire(NamedTuple):
    msg: object
    raw: bytes


ENDS = {End.CLOSED: grpc.StatusCode.CANCELLED, End.FAILED: grpc.StatusCode.INTERNAL,
        End.DRAINED: grpc.StatusCode.UNAVAILABLE}  # the engine's reasons as statuses


class Refused(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code, self.message = code, message


class StreamCore:
    """What both streams share: admission, the session's life from its first request to its
    last frame, idle and stuck streams reaped, and each stream's end logged once."""

    def __init__(self, rt: Runtime):
        self.rt = rt
        self.live: dict[Session, tuple[asyncio.Task, float, dict]] = {}  # stream -> its handler, start, end record
        self.reaper: asyncio.Task | None = None

    # ------------------------------------------------------------ streams nobody takes

    async def _reap(self) -> None:
        """End the streams that have stopped being useful, and cut those whose sender is stuck.

        A client that holds HTTP/2 flow control shut (it never sends WINDOW_UPDATE) leaves
        a frame's send waiting in the transport forever: the stream's own loop never sees
        its end. Here a send that waits `idle_timeout_s`, or a stream past `max_stream_age_s`,
        is ended; a stream ended (by this or anything else) whose loop has not returned
        within a second is cancelled, which frees its session (the HTTP/2 stream itself stays
        in gRPC's transport until the connection goes: no status passes a shut window)."""
        cfg, loop = self.rt.cfg, asyncio.get_running_loop()
        ended_at: dict[Session, float] = {}
        while True:
            await asyncio.sleep(min(0.5, cfg.idle_timeout_s / 4))
            now = loop.time()
            for s, (task, opened, end) in list(self.live.items()):
                if task.done():
                    self.live.pop(s, None)
                    ended_at.pop(s, None)
                    continue
                if s.ended is None and s.sending_since is not None and now - s.sending_since >= cfg.idle_timeout_s:
                    s.end(grpc.StatusCode.DEADLINE_EXCEEDED, f"no frame taken for {cfg.idle_timeout_s:g} s "
                                                              "(flow control held shut): session closed as stalled")
                elif s.ended is None and cfg.max_stream_age_s and now - opened >= cfg.max_stream_age_s:
                    s.end(grpc.StatusCode.DEADLINE_EXCEEDED, f"the stream reached the server's maximum age of "
                                                              f"{cfg.max_stream_age_s:g} s; open a new one")
                if s.ended is not None:
                    since = ended_at.setdefault(s, now)
                    if now - since >= STUCK_GRACE_S:
                        end["reaped"] = s.ended[0] if isinstance(s.ended[0], grpc.StatusCode) else ENDS[s.ended[0]]
                        task.cancel()

    # ------------------------------------------------------------ helpers

    async def _unless_idle(self, fut: asyncio.Future, what: str, s: Session | None):
        """fut's result, unless the stream goes idle first: for the idle timeout it sends
        nothing (since this wait began) and takes no frame, while it does not wait for
        lockstep frames the engine has yet to compute. Then it is closed as idle (a
        real-time client that only listens stays; one whose frames pile up unread goes)."""
        timeout, loop = self.rt.cfg.idle_timeout_s, asyncio.get_running_loop()
        since = loop.time()
        quiet = lambda: since if s is None else max(since, s.taken_at)
        try:
            while True:
                done, _ = await asyncio.wait({fut}, timeout=max(quiet() + timeout - loop.time(), 0.01))
                if done:
                    return fut.result()
                if loop.time() - quiet() >= timeout and (s is None or not s.waiting):
                    raise Refused(grpc.StatusCode.DEADLINE_EXCEEDED,
                                  f"no {what} for {timeout:g} s: session closed as idle")
        finally:
            if not fut.done():
                fut.cancel()

    async def _next(self, it, what: str = "message", s: Session | None = None):
        """The next request, or None when the client half-closed (see _unless_idle)."""
        nxt = asyncio.ensure_future(it.__anext__())
        nxt.add_done_callback(lambda f: f.cancelled() or f.exception())  # a stream may end unread
        try:
            return await self._unless_idle(nxt, what, s)
        except StopAsyncIteration:
            return None

    async def _in_order(self, s: Session) -> None:
        """Lockstep: a change waits until the frames asked for before it are computed, so
        that it applies where the client put it, however fast its requests come."""
        if s.clock == Clock.LOCKSTEP and not s.computed.is_set():
            await self._unless_idle(asyncio.ensure_future(s.computed.wait()), "frame taken", s)

    def _admit(self, client: Client, first) -> Ticket:
        """A session reserved for this client, before anything is awaited (see admission):
        refused while memory is above its mark, and a real-time one while its clock is at
        capacity (engine.realtime_room)."""
        if self.rt.draining or not self.rt.ready:
            raise Refused(grpc.StatusCode.UNAVAILABLE, "server is shutting down; not taking new sessions")
        if (why := self.rt.over_memory()) is not None:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED, why)
        start = first.start if isinstance(first, pb.AvatarRequest) and first.WhichOneof("kind") == "start" else None
        realtime = start is not None and CLOCK_OF.get(start.clock) == Clock.REALTIME
        engine = None
        if realtime:
            try:
                engine = self._engine(start.model)
            except Refused:  # an unknown model: refused as such when the session opens
                pass
        if engine is not None and (why := engine.realtime_room()) is not None:
            self.rt.metrics.rejected.labels("CAPACITY").inc()
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{why}; try again in a moment or another instance")
        try:
            ticket = open_session(self.rt.ledger, client, realtime)
        except LimitReached as e:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e)) from None
        if engine is not None:
            engine.admitted()
        return ticket

    def _room(self, ticket: Ticket, avatars: int) -> None:
        """Reserve avatars (negative: give back) for a stream: each holds memory, and all
        share the ticks. Taken at once, so that adds arriving together are counted together."""
        if avatars > 0 and (why := self.rt.over_memory()) is not None:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED, why)
        try:
            ticket.grow(avatars)
        except LimitReached as e:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e)) from None

    def _rig(self, skeleton_id: str):
        """The Output of a rig by id (REST POST /skeletons), or None for the model's own skeleton."""
        if not skeleton_id:
            return None
        try:
            return self.rt.skeletons.get(skeleton_id).output("bvh")
        except KeyError as e:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e.args[0])) from None

    def _engine(self, name: str) -> Engine:
        try:
            return self.rt.engine(name)
        except KeyError as e:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e.args[0])) from None

    async def _abort(self, context, e: Refused):
        self.rt.metrics.rejected.labels(e.code.name).inc()
        await context.abort(e.code, bounded(e.message))

    def _check_advance(self, s: Session, frames: int) -> None:
        """A lockstep ask for frames (ticks, for a crowd): within one request's limit and the
        stream's limit of frames asked for and not yet sent."""
        cfg = self.rt.cfg
        if s.clock != Clock.LOCKSTEP:
            raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "Advance is only for lockstep sessions")
        if not 1 <= frames <= cfg.max_advance:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, f"frames must be 1..{cfg.max_advance}, got {frames}")
        if s.backlog + frames > cfg.max_pending_frames:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"more than {cfg.max_pending_frames} frames asked for and not yet read")

    async def _serve(self, context, it, method: str, first_what: str, open_session, read, header, frame):
        """The shape of both streams: a session opened from the first request, a header,
        the rest of the requests read in a task, frames until the session ends."""
        s = engine = reader = ticket = None
        end = {"code": grpc.StatusCode.OK, "t0": time.perf_counter(), "method": method,
               "client": self.rt.keys.client(bearer(context.invocation_metadata())) or ANONYMOUS}
        try:
            first = await self._next(it, first_what)
            if first is None:
                return
            ticket = self._admit(end["client"], first.msg if isinstance(first, Wire) else first)
            engine, s = await open_session(first, ticket)
            self._watch(s, end)
            reader = asyncio.create_task(self._guard(s, read(first, it, engine, s)))
            # the RPC's end frees the session even where grpc drops this generator unfinished
            # (a client gone while a frame was being sent); the finally below is the other way
            loop = asyncio.get_running_loop()
            context.add_done_callback(lambda _, e=engine, s=s, r=reader, t=ticket: loop.call_soon_threadsafe(
                self._release, e, s, r, t, end))
            s.sending_since = loop.time()
            yield header(pb.Header(session_id=s.id, skeleton=skeleton_message(engine.model, s.rig),
                                   clock=CLOCK_ENUM[s.clock]))
            s.sending_since = None
            while True:
                await s.event.wait()
                s.event.clear()
                while s.announce:  # a crowd's skeletons, each before the first frames that hold it
                    k = s.announce.popleft()
                    s.sending_since = loop.time()
                    yield header(pb.Header(session_id=s.id, skeleton=skeleton_message(engine.model, s.rigs[k]),
                                           clock=CLOCK_ENUM[s.clock], skeleton_index=k))
                while s.outbox:
                    s.sending_since = loop.time()
                    yield frame(s, s.take())
                    s.sent += 1
                    s.taken_at, s.sending_since = loop.time(), None  # the transport took it
                if s.ended is not None:
                    raise Refused(ENDS.get(s.ended[0], s.ended[0]), s.ended[1])
                if s.half_closed and s.pending == 0 and not s.outbox:
                    return
        except Refused as e:
            end["code"] = e.code
            await self._abort(context, e)
        except asyncio.CancelledError:
            end["code"] = end.get("reaped", grpc.StatusCode.CANCELLED)
            raise
        finally:
            if reader is not None:
                reader.cancel()
            if s is not None:
                await engine.close(s)
            self._ended(ticket, s, end)

    def revoke(self) -> int:
        """After a key reload: end the live streams of keys no longer in force (the reaper
        cuts any whose sender is stuck); how many."""
        gone = [s for s, (_, _, end) in self.live.items() if s.ended is None and not self.rt.keys.valid(end["client"])]
        for s in gone:
            s.end(grpc.StatusCode.UNAUTHENTICATED, "the stream's API key was revoked")
        return len(gone)

    def _watch(self, s: Session, end: dict) -> None:
        """The stream's handler, under the reaper's eye from now on."""
        self.live[s] = (asyncio.current_task(), asyncio.get_running_loop().time(), end)
        if self.reaper is None or self.reaper.done():
            self.reaper = asyncio.create_task(self._reap())

    def _ended(self, ticket: Ticket | None, s: Session | None, end: dict) -> None:
        """Once per stream: what it held given back, and its log line."""
        if ticket is not None and not ticket.close():
            return
        self.rt.metrics.requests.labels(end["client"].name, end["method"], end["code"].name).inc()
        log.info("stream end", extra={"fields": {
            "client": end["client"].name, "method": end["method"], "status": end["code"].name,
            "duration_s": round(time.perf_counter() - end["t0"], 3),
            "frames": s.sent if s is not None else 0, "avatars": len(s.avatar_ids) if s is not None else 0}})

    def _release(self, engine: Engine, s: Session, reader: asyncio.Task, ticket: Ticket, end: dict) -> None:
        """On the loop, once the RPC is over: stop reading, free the avatars."""
        reader.cancel()
        asyncio.ensure_future(engine.close(s))
        if not ticket.closed:
            end["code"] = grpc.StatusCode.CANCELLED
        self._ended(ticket, s, end)

    @staticmethod
    async def _guard(s: Session, reading) -> None:
        """Run a stream's reader: what goes wrong ends only that session, with a status."""
        try:
            await reading
            s.finish()  # the client half-closed: finish what it asked for, then end
        except Refused as e:
            s.end(e.code, e.message)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 - any client-side failure ends only this session
            s.end(grpc.StatusCode.CANCELLED, f"stream closed: {e}")
