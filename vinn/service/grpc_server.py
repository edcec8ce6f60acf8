"""The gRPC service (protos/vinn/v1/vinn.proto): avatar and crowd streams, skeleton, models."""
from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import NamedTuple

import grpc
import numpy as np

from vinn.runtime.requests import RequestError

from .admission import LimitReached, Ticket, open_session
from .auth import ANONYMOUS, ONE_KEY, Client, Keys
from .engine import Clock, End, Engine, Session
from ..gen.vinn.v1 import vinn_pb2 as pb
from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from .wire import Adds, adds_of, read_adds
from .messages import (CLOCK_ENUM, CLOCK_OF, BadMessage, _enum, control_args, crowd_response, model_info,
                       packed_velocities, parse, skeleton_message, start_args, with_dropped)
from .metrics import Metrics
from .runtime import Runtime

log = logging.getLogger("vinn.grpc")
OPEN_METHODS = ("/grpc.health.v1.Health/",)  # the probes need no key
BIG_ADD = 1000  # adds past this many are read on a thread, beside the event loop
MAX_DETAILS = 1000  # characters of a status message
STUCK_GRACE_S = 1.0  # an ended stream whose frames' sender has not returned by then is cancelled


def _authorizations(metadata) -> list[str]:
    return [v for k, v in metadata or () if k == "authorization"]


def _bearer(metadata) -> str | None:
    """The call's one `authorization` value; None where it has none or several (refused)."""
    found = _authorizations(metadata)
    return found[0] if len(found) == 1 else None


def _bounded(message: str) -> str:
    """A status message within what every client reads (it travels as trailing metadata,
    whose default limit is 8 KB; it may quote what the client sent)."""
    return message if len(message) <= MAX_DETAILS else message[:MAX_DETAILS] + " ..."


class KeyInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for a call without a valid key in its `authorization` metadata
    (`Bearer KEY`), before any of its messages is read; health checks pass."""

    def __init__(self, keys: Keys, metrics: Metrics):
        self.keys, self.metrics = keys, metrics

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None or not self.keys.required or details.method.startswith(OPEN_METHODS):
            return handler
        if self.keys.client(_bearer(details.invocation_metadata)) is not None:
            return handler
        self.metrics.rejected.labels("UNAUTHENTICATED").inc()

        several = len(_authorizations(details.invocation_metadata)) > 1

        async def deny(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, ONE_KEY if several else
                                "an API key is required: metadata authorization: Bearer KEY")
        kind = f"{'stream' if handler.request_streaming else 'unary'}_{'stream' if handler.response_streaming else 'unary'}"
        if handler.response_streaming:
            async def deny_stream(request, context):
                await deny(request, context)
                yield  # pragma: no cover - never reached; makes this an async generator
            return getattr(grpc, f"{kind}_rpc_method_handler")(deny_stream)
        return getattr(grpc, f"{kind}_rpc_method_handler")(deny)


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


@dataclass
class CrowdChanges:
    """One crowd request, checked: the avatars to remove and add, their steering."""

    removed: np.ndarray  # (n,) uint64 client ids
    add_ids: np.ndarray
    adds: dict | None  # start_args of the added avatars
    controls: list[tuple[int, dict]]  # (client id, control_args)
    vel_ids: np.ndarray  # packed velocities: client ids (n,) and (n, 2) m/s
    vel: np.ndarray


def _known(bad, what: str, ids: np.ndarray, live: np.ndarray) -> None:
    """Refuse a request naming avatars the stream does not hold."""
    if not len(ids):  # most requests name none (an advance)
        return
    unknown = ids[~np.isin(ids, live)]
    if len(unknown):
        raise bad(f"{what}: no avatars with ids {np.unique(unknown)[:10].tolist()}")


ENDS = {End.CLOSED: grpc.StatusCode.CANCELLED, End.FAILED: grpc.StatusCode.INTERNAL,
        End.DRAINED: grpc.StatusCode.UNAVAILABLE}  # the engine's reasons as statuses


class Refused(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code, self.message = code, message


class MotionService(pb_grpc.MotionServicer):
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
        await context.abort(e.code, _bounded(e.message))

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
               "client": self.rt.keys.client(_bearer(context.invocation_metadata())) or ANONYMOUS}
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

    # ------------------------------------------------------------ one avatar

    async def Avatar(self, request_iterator, context):  # an async generator, as grpc.aio wants
        async for r in self._serve(context, Parsed(request_iterator, pb.AvatarRequest), "Avatar", "Start message",
                                   self._open_avatar,
                                   self._read_avatar, lambda h: pb.AvatarResponse(header=h),
                                   lambda s, frame: with_dropped(frame, s.dropped)):
            yield r

    async def _open_avatar(self, first, ticket: Ticket):
        if first.WhichOneof("kind") != "start":
            raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "the first message must be Start")
        engine = self._engine(first.start.model)
        try:
            clock = _enum(CLOCK_OF, first.start.clock, "clock")
            ctl = engine.ctl[clock]
            args = start_args(adds_of([first.start]), ctl.limits, ctl.cfg.sampling,
                              self.rt.model(first.start.model).name)
        except ValueError as e:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
        rig = self._rig(first.start.skeleton)
        self._room(ticket, 1)
        return engine, await engine.open(clock, rig=rig, **args)

    async def _read_avatar(self, first, it, engine: Engine, s: Session) -> None:
        while (req := await self._next(it, s=s)) is not None:
            kind = req.WhichOneof("kind")
            if kind == "start":
                raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "the session has already started")
            if kind == "control":
                try:
                    ctl = engine.ctl[s.clock]
                    args = control_args(req.control, ctl.limits)
                    await self._in_order(s)
                    await engine.control(s, s.avatar_ids, **args)
                except (ValueError, KeyError) as e:
                    raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
            elif kind == "advance":
                self._check_advance(s, req.advance.frames)
                engine.advance(s, req.advance.frames)
            else:
                raise Refused(grpc.StatusCode.INVALID_ARGUMENT, "empty request: set start, control or advance")

    # ------------------------------------------------------------ a crowd

    async def Crowd(self, request_iterator, context):
        async for r in self._serve(context, Parsed(request_iterator, pb.CrowdRequest, wire=True), "Crowd", "request",
                                   self._open_crowd,
                                   self._read_crowd, lambda h: pb.CrowdResponse(header=h),
                                   lambda s, fr: crowd_response(fr, s.client_ids)):
            yield r

    async def _open_crowd(self, first: Wire, ticket: Ticket):
        first = first.msg
        engine = self._engine(first.model)
        rig = self._rig(first.skeleton)
        s = await engine.open(Clock.LOCKSTEP, crowd=True, rig=rig)
        s.ticket, s.model = ticket, self.rt.model(first.model).name
        return engine, s

    async def _read_crowd(self, first, it, engine: Engine, s: Session) -> None:
        req = first
        while req is not None:
            await self._crowd_request(req, engine, s)
            req = await self._next(it, s=s)

    async def _crowd_request(self, wire: Wire, engine: Engine, s: Session) -> None:
        """A request's changes in order (remove, add, control, velocities), then its
        advance; all checked first, so that a bad request changes nothing."""
        req = wire.msg
        adds = await self._read_adds(wire)
        c = self._crowd_changes(req, engine, s, adds)
        rig_of, rigs = self._add_rigs(adds, s) if c.adds else (None, [])
        if len(c.removed) or c.adds or c.controls or len(c.vel_ids):
            await self._in_order(s)
        if len(c.removed):
            await engine.remove(s, c.removed)
            if len(c.removed) > len(c.add_ids):
                s.ticket.grow(len(c.add_ids) - len(c.removed))
        if c.adds:
            s.add_rigs(rigs)
            await engine.add(s, client_ids=c.add_ids, rig_of=rig_of, **c.adds)
        if c.controls:
            try:
                await engine.call(s.clock, self._apply_controls, engine, s, c.controls)
            except RequestError as e:
                raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
        if len(c.vel_ids):
            await engine.call(s.clock, self._apply_velocities, engine, s, c.vel_ids, c.vel)
        if req.frames:
            engine.advance(s, req.frames)

    @staticmethod
    async def _read_adds(wire: Wire) -> Adds | None:
        """The request's adds as arrays, read from its bytes; past BIG_ADD of them on a
        thread, beside the event loop (vinn/service/wire.py reads them without the GIL)."""
        n = len(wire.msg.add)
        if not n:
            return None
        read = lambda: read_adds(wire.raw, n) or adds_of(wire.msg.add)
        return await asyncio.to_thread(read) if n > BIG_ADD else read()

    def _add_rigs(self, adds: Adds, s: Session) -> tuple[np.ndarray | None, list]:
        """Each add's skeleton number in the stream (None: all on the stream's), and the
        rigs first named here, checked; nothing is changed yet."""
        names = adds.names["skeleton"]
        if not any(names):
            return None, []
        number = {"": 0, **{r.rig_id: k for k, r in enumerate(s.rigs) if r is not None}}
        new = [n for n in names if n not in number]
        if len(s.rigs) + len(new) > self.rt.cfg.max_crowd_skeletons:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"a crowd's avatars are on at most {self.rt.cfg.max_crowd_skeletons} skeletons")
        rigs = [self._rig(n) for n in new]
        number.update({n: len(s.rigs) + i for i, n in enumerate(new)})
        return np.array([number[n] for n in names], np.int16)[adds.codes["skeleton"]], rigs

    def _crowd_changes(self, req, engine: Engine, s: Session, adds: Adds | None) -> CrowdChanges:
        """Check a crowd request against the stream's avatars as they will be after it
        (ids as arrays: a crowd of 10,000 is checked at every request that steers it)."""
        bad = lambda m: Refused(grpc.StatusCode.INVALID_ARGUMENT, m)
        if req.model and req.model != s.model:
            raise bad("the model is set by the first request of a crowd stream")
        if req.skeleton and (s.rig is None or req.skeleton != s.rig.rig_id):
            raise bad("the skeleton is set by the first request of a crowd stream")
        live = s.client_ids
        removed = np.unique(np.asarray(req.remove, np.uint64)) if len(req.remove) else np.zeros(0, np.uint64)
        _known(bad, "remove", removed, live)
        live = live[~np.isin(live, removed)] if len(removed) else live
        add_ids = adds.ids if adds is not None else np.zeros(0, np.uint64)
        if len(add_ids) and (len(np.unique(add_ids)) != len(add_ids) or np.isin(add_ids, live).any()):
            raise bad("add: avatar ids must be new and unique in the stream")
        if len(live) + len(add_ids) > self.rt.cfg.max_crowd_avatars:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"a crowd holds at most {self.rt.cfg.max_crowd_avatars} avatars")
        if len(add_ids) > len(removed):
            self._room(s.ticket, len(add_ids) - len(removed))
        live = np.concatenate([live, add_ids]) if len(add_ids) else live
        ctl = engine.ctl[s.clock]
        try:
            args = None if adds is None else start_args(adds, ctl.limits, ctl.cfg.sampling, s.model)
            controls = [(c.id, control_args(c.control, ctl.limits)) for c in req.control]
            vel_ids, vel = packed_velocities(req, ctl.limits)
        except ValueError as e:
            raise bad(str(e)) from None
        _known(bad, "control", np.array([c for c, _ in controls], np.uint64), live)
        _known(bad, "velocities", vel_ids, live)
        if req.frames:
            self._check_advance(s, req.frames)
        return CrowdChanges(removed, add_ids, args, controls, vel_ids, vel)

    @staticmethod
    def _apply_velocities(engine: Engine, s: Session, client_ids: np.ndarray, v: np.ndarray) -> None:
        engine.ctl[s.clock].set_controls(s.avatars_of(client_ids), velocity=v)

    @staticmethod
    def _apply_controls(engine: Engine, s: Session, controls) -> None:
        """One vectorised set_controls per combination of fields, not one per avatar."""
        groups: dict[tuple, list] = {}
        for cid, args in controls:
            groups.setdefault(tuple(sorted(args)), []).append((cid, args))
        ctl = engine.ctl[s.clock]
        for keys, items in groups.items():  # refusals first: a request is applied whole or not at all
            if "gesture" in keys:
                ctl.check_gesture(s.avatars_of([cid for cid, _ in items]), [a["gesture"] for _, a in items])
        for keys, items in groups.items():
            ids = s.avatars_of([cid for cid, _ in items])
            engine.ctl[s.clock].set_controls(ids, **{k: [a[k] for _, a in items] for k in keys})

    # ------------------------------------------------------------ unary

    async def GetSkeleton(self, request, context):
        try:
            return skeleton_message(self.rt.model(parse(pb.GetSkeletonRequest, request).model))
        except BadMessage as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, _bounded(str(e)))
        except KeyError as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, _bounded(str(e.args[0])))

    async def ListModels(self, request, context):
        try:
            parse(pb.ListModelsRequest, request)
        except BadMessage as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, _bounded(str(e)))
        return pb.ListModelsResponse(models=[model_info(m, self.rt.default, self.rt.engine(m.name).model.name)
                                             for m in self.rt.models.values()])
