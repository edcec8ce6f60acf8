"""A CrowdRequest's adds read from its wire bytes as arrays, compiled and without the GIL.

Read through protobuf's objects, a big add is tens of milliseconds of Python holding the
GIL, and every real-time tick waits for the GIL at each return from a kernel: its frames
come late (docs/history/performance.md). The bytes are read only after protobuf has
parsed them (so they are well formed); anything this reader does not expect (a group)
sends the caller back to the objects.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

STRINGS = ("style", "model", "skeleton")  # CrowdAdd fields 3, 7, 8, in this order in `spans`


@dataclass
class Adds:
    """n adds as arrays, in request order. Strings are codes into `names[field]`."""

    ids: np.ndarray  # (n,) uint64
    seeds: np.ndarray  # (n,) uint64
    positions: np.ndarray  # (n, 2) float64: x, z
    headings: np.ndarray  # (n,) float64
    sampling: np.ndarray  # (n,) int64: the enum's numbers
    codes: dict[str, np.ndarray]  # field -> (n,) int64 into names[field]
    names: dict[str, list[str]]  # field -> its distinct values, in the order they first come

    def strings(self, field: str) -> list[str]:
        """One string per add (for the few who want them so)."""
        names = self.names[field]
        return [names[c] for c in self.codes[field].tolist()]


@njit(nogil=True, cache=True)
def _varint(b, p):
    v, shift = np.uint64(0), np.uint64(0)
    while p < len(b):
        c = b[p]
        p += 1
        if shift < 64:
            v |= np.uint64(c & 0x7F) << shift
        if c < 0x80:
            return v, p
        shift += np.uint64(7)
    return v, -1


@njit(nogil=True, cache=True)
def _skip(b, p, wire):
    """Past one field's value; -1 for what this reader leaves to protobuf (groups)."""
    if wire == 0:
        return _varint(b, p)[1]
    if wire == 1:
        return p + 8
    if wire == 5:
        return p + 4
    if wire == 2:
        n, p = _varint(b, p)
        return -1 if p < 0 else p + np.int64(n)
    return -1


@njit(nogil=True, cache=True)
def _fixed32(b, p):
    """A float's four bytes as a uint32 (viewed as float32 by the caller)."""
    return np.uint32(b[p]) | (np.uint32(b[p + 1]) << 8) | (np.uint32(b[p + 2]) << 16) | (np.uint32(b[p + 3]) << 24)


@njit(nogil=True, cache=True)
def _one_add(b, p, end, k, ints, floats, spans):
    """Fields of one CrowdAdd in [p, end); a field given twice: the last one, a Vec2 merged."""
    while p < end:
        key, p = _varint(b, p)
        if p < 0:
            return False
        field, wire = key >> np.uint64(3), key & np.uint64(7)
        if wire == 0 and (field == 1 or field == 2 or field == 6):
            v, p = _varint(b, p)
            ints[k, 0 if field == 1 else (1 if field == 2 else 2)] = v
        elif wire == 5 and field == 5:
            floats[k, 2] = _fixed32(b, p)
            p += 4
        elif wire == 2 and field == 4:  # position: Vec2 {x = 1, z = 2}
            n, p = _varint(b, p)
            stop = p + np.int64(n)
            while 0 <= p < stop:
                key, p = _varint(b, p)
                if p < 0:
                    return False
                f, w = key >> np.uint64(3), key & np.uint64(7)
                if w == 5 and (f == 1 or f == 2):
                    floats[k, 0 if f == 1 else 1] = _fixed32(b, p)
                    p += 4
                else:
                    p = _skip(b, p, w)
            if p != stop:
                return False
        elif wire == 2 and (field == 3 or field == 7 or field == 8):
            n, p = _varint(b, p)
            s = 0 if field == 3 else (1 if field == 7 else 2)
            spans[k, s, 0], spans[k, s, 1] = p, n
            p += np.int64(n)
        else:
            p = _skip(b, p, wire)
        if p < 0 or p > end:
            return False
    return p == end


@njit(nogil=True, cache=True)
def _read(b, n, ints, floats, spans):
    """The adds (CrowdRequest field 2) in b; False where the caller must use protobuf."""
    p, k = 0, 0
    while p < len(b):
        key, p = _varint(b, p)
        if p < 0:
            return False
        field, wire = key >> np.uint64(3), key & np.uint64(7)
        if field == 2 and wire == 2:
            size, p = _varint(b, p)
            end = p + np.int64(size)
            if k >= n or p < 0 or end > len(b) or not _one_add(b, p, end, k, ints, floats, spans):
                return False
            k += 1
            p = end
        else:
            p = _skip(b, p, wire)
            if p < 0:
                return False
    return k == n and p == len(b)


@njit(nogil=True, cache=True)
def _hashes(b, spans):
    """FNV-1a of each string, (n, fields)."""
    n, m = spans.shape[0], spans.shape[1]
    out = np.empty((n, m), np.uint64)
    for i in range(n):
        for j in range(m):
            h = np.uint64(14695981039346656037)
            for q in range(spans[i, j, 0], spans[i, j, 0] + spans[i, j, 1]):
                h = (h ^ np.uint64(b[q])) * np.uint64(1099511628211)
            out[i, j] = h
    return out


@njit(nogil=True, cache=True)
def _same(b, spans, first):
    """Whether every string equals the first one of its hash (no collision)."""
    for i in range(len(first)):
        r = first[i]
        if spans[i, 1] != spans[r, 1]:
            return False
        for q in range(spans[i, 1]):
            if b[spans[i, 0] + q] != b[spans[r, 0] + q]:
                return False
    return True


def read_adds(raw: bytes, n: int) -> Adds | None:
    """The n adds of a CrowdRequest's bytes; None where protobuf's objects must be read."""
    b = np.frombuffer(raw, np.uint8)
    ints, bits = np.zeros((n, 3), np.uint64), np.zeros((n, 3), np.uint32)
    spans = np.zeros((n, len(STRINGS), 2), np.int64)
    if not _read(b, n, ints, bits, spans):
        return None
    floats = bits.view(np.float32)
    h = _hashes(b, spans)
    codes, names = {}, {}
    for j, field in enumerate(STRINGS):
        _, first, inverse = np.unique(h[:, j], return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        if not _same(b, np.ascontiguousarray(spans[:, j]), first[inverse]):
            return None
        order = np.argsort(first)  # the names in the order they first come, as adds_of has them
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        codes[field] = rank[inverse].astype(np.int64)
        names[field] = [bytes(b[s:s + ln]).decode() for s, ln in spans[first[order], j]]
    sampling = ints[:, 2].astype(np.uint32).view(np.int32).astype(np.int64)  # an int32 enum: its low 32 bits
    return Adds(ints[:, 0].copy(), ints[:, 1].copy(), floats[:, :2].astype(np.float64),
                floats[:, 2].astype(np.float64), sampling, codes, names)


def adds_of(messages) -> Adds:
    """The same arrays from Start or CrowdAdd objects (one Start; or the reader's fallback)."""
    codes, names = {}, {}
    for field in STRINGS:
        values = [getattr(a, field) for a in messages]
        names[field] = list(dict.fromkeys(values))
        index = {v: i for i, v in enumerate(names[field])}
        codes[field] = np.array([index[v] for v in values], np.int64)
    n = len(messages)
    return Adds(np.array([getattr(a, "id", 0) for a in messages], np.uint64).reshape(n),
                np.array([a.seed for a in messages], np.uint64).reshape(n),
                np.array([(a.position.x, a.position.z) for a in messages], np.float64).reshape(n, 2),
                np.array([a.heading for a in messages], np.float64).reshape(n),
                np.array([a.sampling for a in messages], np.int64).reshape(n), codes, names)


def warm_up() -> None:
    """Load the compiled reader at start-up: the first call reads its cache from disk."""
    from ..gen.vinn.v1 import vinn_pb2 as pb

    raw = pb.CrowdRequest(add=[pb.CrowdAdd(id=1, style="normal", position=pb.Vec2(x=1.0))]).SerializeToString()
    read_adds(raw, 1)
