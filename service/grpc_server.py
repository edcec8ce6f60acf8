"""The gRPC service (protos/vinn/v1/vinn.proto): avatar and crowd streams, skeleton, models."""
from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import grpc
import numpy as np

from .engine import Engine, Session
from .gen.vinn.v1 import vinn_pb2 as pb
from .gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from .messages import (CLOCK_ENUM, CLOCK_NAMES, _enum, control_args, crowd_frames, model_info,
                       packed_velocities, skeleton_message, start_args, with_dropped)
from .runtime import Runtime

log = logging.getLogger("vinn.grpc")


@dataclass
class CrowdChanges:
    """One crowd request, checked: the avatars to remove and add, their steering."""

    removed: list[int]
    add_ids: list[int]
    adds: list[dict]  # start_args of each added avatar
    controls: list[tuple[int, dict]]  # (client id, control_args)
    vel_ids: np.ndarray  # packed velocities: client ids (n,) and (n, 2) m/s
    vel: np.ndarray


class Refused(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code, self.message = code, message


class MotionService(pb_grpc.MotionServicer):
    def __init__(self, rt: Runtime):
        self.rt = rt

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
        if s.clock == "lockstep" and not s.computed.is_set():
            await self._unless_idle(asyncio.ensure_future(s.computed.wait()), "frame taken", s)

    def _admit(self) -> None:
        if self.rt.draining or not self.rt.ready:
            raise Refused(grpc.StatusCode.UNAVAILABLE, "server is shutting down; not taking new sessions")
        if self.rt.live_sessions() >= self.rt.cfg.max_sessions:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"session limit of {self.rt.cfg.max_sessions} reached")

    def _room(self, avatars: int) -> None:
        """Refuse avatars past the server's limit: each holds memory, and all share the ticks."""
        if self.rt.live_avatars() + avatars > self.rt.cfg.max_avatars:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"the server holds at most {self.rt.cfg.max_avatars} avatars")

    def _engine(self, name: str) -> Engine:
        try:
            return self.rt.engine(name)
        except KeyError as e:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e.args[0])) from None

    async def _abort(self, context, e: Refused):
        self.rt.metrics.rejected.labels(e.code.name).inc()
        await context.abort(e.code, e.message)

    def _check_advance(self, s: Session, frames: int) -> None:
        """A lockstep ask for frames (ticks, for a crowd): within one request's limit and the
        stream's limit of frames asked for and not yet sent."""
        cfg = self.rt.cfg
        if s.clock != "lockstep":
            raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "Advance is only for lockstep sessions")
        if not 1 <= frames <= cfg.max_advance:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, f"frames must be 1..{cfg.max_advance}, got {frames}")
        if s.backlog + frames > cfg.max_pending_frames:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"more than {cfg.max_pending_frames} frames asked for and not yet read")

    async def _serve(self, context, it, first_what: str, open_session, read, header, frame):
        """The shape of both streams: a session opened from the first request, a header,
        the rest of the requests read in a task, frames until the session ends."""
        s = engine = reader = None
        try:
            first = await self._next(it, first_what)
            if first is None:
                return
            self._admit()
            engine, s = await open_session(first)
            reader = asyncio.create_task(self._guard(s, read(first, it, engine, s)))
            # the RPC's end frees the session even where grpc drops this generator unfinished
            # (a client gone while a frame was being sent); the finally below is the other way
            loop = asyncio.get_running_loop()
            context.add_done_callback(lambda _, e=engine, s=s, r=reader: loop.call_soon_threadsafe(self._release, e, s, r))
            yield header(pb.Header(session_id=s.id, skeleton=skeleton_message(engine.model),
                                   clock=CLOCK_ENUM[s.clock]))
            while True:
                await s.event.wait()
                s.event.clear()
                while s.outbox:
                    yield frame(s, s.take())
                    s.taken_at = asyncio.get_running_loop().time()  # the transport took it
                if s.ended is not None:
                    raise Refused(*s.ended)
                if s.half_closed and s.pending == 0 and not s.outbox:
                    return
        except Refused as e:
            await self._abort(context, e)
        finally:
            if reader is not None:
                reader.cancel()
            if s is not None:
                await engine.close(s)

    @staticmethod
    def _release(engine: Engine, s: Session, reader: asyncio.Task) -> None:
        """On the loop, once the RPC is over: stop reading, free the avatars."""
        reader.cancel()
        asyncio.ensure_future(engine.close(s))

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
        async for r in self._serve(context, request_iterator.__aiter__(), "Start message", self._open_avatar,
                                   self._read_avatar, lambda h: pb.AvatarResponse(header=h),
                                   lambda s, frame: with_dropped(frame, s.dropped)):
            yield r

    async def _open_avatar(self, first):
        if first.WhichOneof("kind") != "start":
            raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "the first message must be Start")
        engine = self._engine(first.start.model)
        try:
            clock = _enum(CLOCK_NAMES, first.start.clock, "clock")
            args = start_args(first.start, engine.model, engine.ctl[clock].cfg.max_position)
        except ValueError as e:
            raise Refused(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
        self._room(1)
        return engine, await engine.open(clock, **args)

    async def _read_avatar(self, first, it, engine: Engine, s: Session) -> None:
        while (req := await self._next(it, s=s)) is not None:
            kind = req.WhichOneof("kind")
            if kind == "start":
                raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "the session has already started")
            if kind == "control":
                try:
                    args = control_args(req.control, engine.model, engine.ctl[s.clock].max_speed)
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
        async for r in self._serve(context, request_iterator.__aiter__(), "request", self._open_crowd,
                                   self._read_crowd, lambda h: pb.CrowdResponse(header=h),
                                   lambda s, fr: pb.CrowdResponse(frames=crowd_frames(fr, s.client_ids))):
            yield r

    async def _open_crowd(self, first):
        engine = self._engine(first.model)
        return engine, await engine.open("lockstep", crowd=True)

    async def _read_crowd(self, first, it, engine: Engine, s: Session) -> None:
        req = first
        while req is not None:
            await self._crowd_request(req, engine, s)
            req = await self._next(it, s=s)

    async def _crowd_request(self, req, engine: Engine, s: Session) -> None:
        """A request's changes in order (remove, add, control, velocities), then its
        advance; all checked first, so that a bad request changes nothing."""
        c = self._crowd_changes(req, engine, s)
        if c.removed or c.adds or c.controls or len(c.vel_ids):
            await self._in_order(s)
        if c.removed:
            await engine.remove(s, c.removed)
        if c.adds:
            merged = {k: [v for a in c.adds for v in a[k]] for k in c.adds[0]}
            await engine.add(s, client_ids=c.add_ids, **merged)
        if c.controls:
            await engine.call(self._apply_controls, engine, s, c.controls)
        if len(c.vel_ids):
            await engine.call(self._apply_velocities, engine, s, c.vel_ids, c.vel)
        if req.frames:
            engine.advance(s, req.frames)

    def _crowd_changes(self, req, engine: Engine, s: Session) -> CrowdChanges:
        """Check a crowd request against the stream's avatars as they will be after it."""
        bad = lambda m: Refused(grpc.StatusCode.INVALID_ARGUMENT, m)
        if req.model and self.rt.models.get(req.model) is not engine.model:
            raise bad("the model is set by the first request of a crowd stream")
        live = set(s.client_ids.tolist())
        removed = set(req.remove)
        if removed - live:
            raise bad(f"remove: no avatars with ids {sorted(removed - live)[:10]}")
        live -= removed
        add_ids = [a.id for a in req.add]
        if len(set(add_ids)) != len(add_ids) or set(add_ids) & live:
            raise bad("add: avatar ids must be new and unique in the stream")
        if len(live) + len(add_ids) > self.rt.cfg.max_crowd_avatars:
            raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"a crowd holds at most {self.rt.cfg.max_crowd_avatars} avatars")
        if add_ids:
            self._room(len(add_ids) - len(removed))
        live |= set(add_ids)
        ctl = engine.ctl[s.clock]
        try:
            adds = [start_args(a, engine.model, ctl.cfg.max_position) for a in req.add]
            controls = [(c.id, control_args(c.control, engine.model, ctl.max_speed)) for c in req.control]
            vel_ids, vel = packed_velocities(req, ctl.max_speed)
        except ValueError as e:
            raise bad(str(e)) from None
        unknown = [c for c, _ in controls if c not in live]
        if unknown:
            raise bad(f"control: no avatars with ids {unknown[:10]}")
        unknown = set(vel_ids.tolist()) - live
        if unknown:
            raise bad(f"velocities: no avatars with ids {sorted(unknown)[:10]}")
        if req.frames:
            self._check_advance(s, req.frames)
        return CrowdChanges(sorted(removed), add_ids, adds, controls, vel_ids, vel)

    @staticmethod
    def _apply_velocities(engine: Engine, s: Session, client_ids: np.ndarray, v: np.ndarray) -> None:
        engine.ctl[s.clock].set_controls(s.avatars_of(client_ids), velocity=v)

    @staticmethod
    def _apply_controls(engine: Engine, s: Session, controls) -> None:
        """One vectorised set_controls per combination of fields, not one per avatar."""
        groups: dict[tuple, list] = {}
        for cid, args in controls:
            groups.setdefault(tuple(sorted(args)), []).append((cid, args))
        for keys, items in groups.items():
            ids = s.avatars_of([cid for cid, _ in items])
            engine.ctl[s.clock].set_controls(ids, **{k: [a[k] for _, a in items] for k in keys})

    # ------------------------------------------------------------ unary

    async def GetSkeleton(self, request, context):
        try:
            return skeleton_message(self.rt.model(request.model))
        except KeyError as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e.args[0]))

    async def ListModels(self, request, context):
        return pb.ListModelsResponse(models=[model_info(m, self.rt.default) for m in self.rt.models.values()])
