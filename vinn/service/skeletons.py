"""Clients' rigs (POST /skeletons): read and mapped once, kept by id for their clips."""
from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field

from vinn.motion.bvh import bvh_names
from vinn.nets.checkpoint import TrainedModel
from vinn.runtime.export import Output, retargeter, source_pose
from vinn.runtime.retarget import RetargetError, Rig, tpose_rig

from .auth import Client

TPOSE = "tpose"  # the model's own skeleton with a T-pose rest, there for every client


@dataclass
class Entry:
    id: str
    owner: str  # the API key's name that sent it: only it may delete it
    rig: Rig
    mapping: dict[str, str]  # rig joint -> model joint, as chosen (found and given)
    explicit: dict[str, str]
    scale: float  # rig units per model unit, from leg lengths
    nbytes: int = 0  # the uploaded file's size: what it counts against its key's bytes
    used_at: float = field(default_factory=time.monotonic)  # added, or last named by a clip or stream

    def summary(self) -> dict:
        names = self.rig.skeleton.names
        return {"id": self.id, "name": self.rig.name, "joints": list(names), "parents": list(self.rig.skeleton.parents),
                "mapping": self.mapping, "unmapped": [n for n in names if n not in self.mapping],
                "bvh_names": {n: b for n, b in zip(names, bvh_names(names)) if n != b},
                "scale": round(self.scale, 6)}

    def output(self, fmt: str) -> Output:
        return Output(fmt, self.rig, self.id, self.explicit)


class QuotaReached(Exception):
    """A key at its rigs' count or bytes: 429 (DELETE some, or let them expire)."""


class Skeletons:
    """The rigs of all clients, up to `limit` in all and each key's quota of count and
    bytes; a rig no clip or stream has named for `ttl_s` is dropped. Checked against the
    default model's skeleton when they come (a rig that cannot be mapped never gets an id)."""

    def __init__(self, model: TrainedModel, limit: int, key_bytes: int, ttl_s: float):
        self.model, self.limit, self.key_bytes, self.ttl_s = model, limit, key_bytes, ttl_s
        self.entries: dict[str, Entry] = {}
        self.lock = threading.Lock()  # adds run on a thread (mapping a rig is CPU work)

    def _expire(self) -> None:
        """Drop the rigs unused for ttl_s; under the lock (adds run on threads)."""
        old = time.monotonic() - self.ttl_s
        for k in [k for k, e in self.entries.items() if k != TPOSE and e.used_at < old]:
            del self.entries[k]

    def room(self, client: Client, nbytes: int) -> None:
        """Refuse a rig of nbytes that the server or the client's key has no room for
        (LookupError: the server is full; QuotaReached: the key is)."""
        with self.lock:
            self._expire()
            self._check(client, nbytes)

    def _check(self, client: Client, nbytes: int) -> None:
        """room's checks; under the lock."""
        held = [e for k, e in self.entries.items() if k != TPOSE]
        if len(held) >= self.limit:
            raise LookupError(f"the server holds {self.limit} rigs; DELETE some first")
        own = [e for e in held if e.owner == client.name]
        if client.skeletons is not None and len(own) >= client.skeletons:
            raise QuotaReached(f"key {client.name!r} holds {len(own)} rigs, its limit; DELETE some, or let "
                               f"unused ones expire ({self.ttl_s:g} s)")
        if sum(e.nbytes for e in own) + nbytes > self.key_bytes:
            raise QuotaReached(f"key {client.name!r}'s rigs would hold more than {self.key_bytes} bytes of "
                               "files; DELETE some first")

    def add(self, rig: Rig, nbytes: int, client: Client, explicit: dict[str, str] | None = None,
            units_per_metre: float | None = None) -> Entry:
        """A rig read from a file of nbytes (vinn/service/rig_reader.py), mapped and kept.
        RetargetError (the client's to fix: the message says what), LookupError (full) or
        QuotaReached: the room is checked as the rig is kept (the caller asks `room` first,
        before the file is read). The rig's retargeter, made here to check it, is the one
        its clips and streams use."""
        if units_per_metre is not None:  # else the file's own: a glTF's metres, none for BVH
            rig.units_per_metre = units_per_metre
        id = uuid.uuid4().hex[:16]
        try:
            rt = retargeter(self.model, Output("bvh", rig, id, dict(explicit or {})))
        except (ValueError, IndexError, ZeroDivisionError, RuntimeError) as err:
            if isinstance(err, RetargetError):
                raise
            raise RetargetError(f"the rig cannot be mapped: {type(err).__name__}: {err}") from None
        e = Entry(id, client.name, rig, rt.mapping, dict(explicit or {}), rt.scale, nbytes)
        with self.lock:
            self._expire()
            self._check(client, nbytes)
            self.entries[e.id] = e
        return e

    def get(self, id: str) -> Entry:
        if id == TPOSE and id not in self.entries:
            rig = tpose_rig(self.model, source_pose(self.model))
            rt = retargeter(self.model, Output("bvh", rig, TPOSE))
            with self.lock:
                self.entries[id] = Entry(id, "", rig, rt.mapping, {}, rt.scale)
        with self.lock:
            self._expire()
            e = self.entries.get(id)
        if e is None:
            raise KeyError(f"no skeleton {id!r}; POST /skeletons makes one (unused rigs expire after "
                           f"{self.ttl_s:g} s)")
        e.used_at = time.monotonic()
        return e

    def delete(self, id: str, owner: str) -> None:
        e = self.get(id)
        if id == TPOSE:
            raise PermissionError("the T-pose skeleton is the server's own")
        if e.owner != owner:
            raise PermissionError("only the client that sent a skeleton may delete it")
        with self.lock:
            self.entries.pop(id, None)
