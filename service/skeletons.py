"""Clients' rigs (POST /skeletons): read and mapped once, kept by id for their clips."""
from __future__ import annotations

import threading
import uuid
from dataclasses import dataclass

from model.nets.checkpoint import TrainedModel
from model.runtime.export import Output, retargeter, source_pose
from model.motion.rig import RetargetError, Rig, read_rig
from model.runtime.retarget import tpose_rig

TPOSE = "tpose"  # the model's own skeleton with a T-pose rest, there for every client


@dataclass
class Entry:
    id: str
    owner: str  # the API key's name that sent it: only it may delete it
    rig: Rig
    mapping: dict[str, str]  # rig joint -> model joint, as chosen (found and given)
    explicit: dict[str, str]
    scale: float  # rig units per model unit, from leg lengths

    def summary(self) -> dict:
        names = self.rig.skeleton.names
        return {"id": self.id, "name": self.rig.name, "joints": list(names), "parents": list(self.rig.skeleton.parents),
                "mapping": self.mapping, "unmapped": [n for n in names if n not in self.mapping],
                "scale": round(self.scale, 6)}

    def output(self, fmt: str) -> Output:
        return Output(fmt, self.rig, self.id, self.explicit)


class Skeletons:
    """The rigs of all clients, up to `limit`; checked against the default model's
    skeleton when they come (a rig that cannot be mapped never gets an id)."""

    def __init__(self, model: TrainedModel, limit: int):
        self.model, self.limit = model, limit
        self.entries: dict[str, Entry] = {}
        self.lock = threading.Lock()  # adds run on a thread (reading a rig is CPU work)

    def _full(self) -> None:
        if sum(k != TPOSE for k in self.entries) >= self.limit:
            raise LookupError(f"the server holds {self.limit} rigs; DELETE some first")

    def add(self, data: bytes, name: str, owner: str, explicit: dict[str, str] | None = None,
            units_per_metre: float | None = None) -> Entry:
        """RetargetError (the client's to fix: the message says what) or LookupError (full).
        The rig's retargeter, made here to check it, is the one its clips and streams use."""
        self._full()
        rig = read_rig(data, name)
        rig.name, rig.units_per_metre = name, units_per_metre
        id = uuid.uuid4().hex[:16]
        try:
            rt = retargeter(self.model, Output("bvh", rig, id, dict(explicit or {})))
        except (ValueError, IndexError, ZeroDivisionError, RuntimeError) as err:
            if isinstance(err, RetargetError):
                raise
            raise RetargetError(f"the rig cannot be mapped: {type(err).__name__}: {err}") from None
        e = Entry(id, owner, rig, rt.mapping, dict(explicit or {}), rt.scale)
        with self.lock:
            self._full()
            self.entries[e.id] = e
        return e

    def get(self, id: str) -> Entry:
        if id == TPOSE and id not in self.entries:
            rig = tpose_rig(self.model, source_pose(self.model))
            rt = retargeter(self.model, Output("bvh", rig, TPOSE))
            with self.lock:
                self.entries[id] = Entry(id, "", rig, rt.mapping, {}, rt.scale)
        try:
            return self.entries[id]
        except KeyError:
            raise KeyError(f"no skeleton {id!r}; POST /skeletons makes one") from None

    def delete(self, id: str, owner: str) -> None:
        e = self.get(id)
        if id == TPOSE:
            raise PermissionError("the T-pose skeleton is the server's own")
        if e.owner != owner:
            raise PermissionError("only the client that sent a skeleton may delete it")
        with self.lock:
            self.entries.pop(id, None)
