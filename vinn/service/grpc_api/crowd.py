"""The Crowd stream: a simulator's avatars in lockstep, added, removed and steered in batches
(ids and velocities as arrays), one reply per tick."""
from __future__ import annotations

import asyncio
from dataclasses import dataclass

import grpc
import numpy as np

from vinn.runtime.requests import RequestError

from ...gen.vinn.v1 import vinn_pb2 as pb
from ..admission import Ticket
from ..engine import Clock, Engine, Session
from ..messages import control_args, crowd_response, packed_velocities, start_args
from ..wire import Adds, adds_of, read_adds
from .core import Parsed, Refused, StreamCore, Wire

BIG_ADD = 1000  # adds past this many are read on a thread, beside the event loop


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


class CrowdStreams(StreamCore):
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
