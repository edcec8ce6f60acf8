"""Clients' rigs (POST /skeletons): read and mapped once, kept by id for their clips."""
from __future__ import annotations

import threading
import uuid
from dataclasses import dataclass

from model.checkpoint import TrainedModel
from model.export import Output
from model.retarget import Retargeter, RetargetError, Rig, read_rig, standing_pose, tpose_rig

TPOSE = "tpose"  # the model's own skeleton with a T-pose rest, there for every client


@dataclass
class Entry:
    id: str
    owner: str  # the API key's name that sent it: only it may delete it
    rig: Rig
    mapping: dict[str, str]  # rig joint -> model joint, as chosen (found and given)
    explicit: dict[str, str]
    scale: float  # rig units per model unit, from hip heights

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
        self.pose = None  # the model's standing pose, made at the first rig
        self.entries: dict[str, Entry] = {}
        self.lock = threading.Lock()  # adds run on a thread (reading a rig is CPU work)

    def add(self, data: bytes, name: str, owner: str, explicit: dict[str, str] | None = None,
            units_per_metre: float | None = None) -> Entry:
        """RetargetError (the client's to fix: the message says what) or LookupError (full)."""
        if len([k for k in self.entries if k != TPOSE]) >= self.limit:
            raise LookupError(f"the server holds {self.limit} rigs; DELETE some first")
        rig = read_rig(data, name)
        rig.name, rig.units_per_metre = name, units_per_metre
        if len(rig.skeleton) > 512:
            raise RetargetError(f"a rig of {len(rig.skeleton)} joints; at most 512")
        if self.pose is None:
            self.pose = standing_pose(self.model)
        try:
            rt = Retargeter(rig, self.model.skeleton, self.pose, explicit)
        except (ValueError, IndexError, ZeroDivisionError, RuntimeError) as err:
            if isinstance(err, RetargetError):
                raise
            raise RetargetError(f"the rig cannot be mapped: {type(err).__name__}: {err}") from None
        e = Entry(uuid.uuid4().hex[:16], owner, rig, rt.mapping, dict(explicit or {}), rt.scale)
        with self.lock:
            if len([k for k in self.entries if k != TPOSE]) >= self.limit:
                raise LookupError(f"the server holds {self.limit} rigs; DELETE some first")
            self.entries[e.id] = e
        return e

    def get(self, id: str) -> Entry:
        if id == TPOSE and id not in self.entries:
            if self.pose is None:
                self.pose = standing_pose(self.model)
            rig = tpose_rig(self.model)
            rt = Retargeter(rig, self.model.skeleton, self.pose)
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
