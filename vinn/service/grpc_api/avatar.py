"""The Avatar stream: one avatar, started by its first message, steered by Control, in real
time or lockstep (Advance)."""
from __future__ import annotations

import grpc

from ...gen.vinn.v1 import vinn_pb2 as pb
from ..admission import Ticket
from ..engine import Engine, Session
from ..messages import CLOCK_OF, _enum, control_args, start_args, with_dropped
from ..wire import adds_of
from .core import Parsed, Refused, StreamCore


class AvatarStreams(StreamCore):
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
