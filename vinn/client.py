"""What a Python client of the service uses beside the generated messages: crowd velocities
packed into a CrowdRequest, a CrowdFrames' packed arrays as NumPy arrays, and one crowd
spread over several servers in lockstep. It knows nothing of the server (the examples and
the benchmarks' clients use it)."""
from __future__ import annotations

import queue
import socket

import grpc
import numpy as np

from .gen.vinn.v1 import vinn_pb2 as pb
from .gen.vinn.v1 import vinn_pb2_grpc as pb_grpc


def pack_velocities(ids, velocities) -> dict:
    """Client side: CrowdRequest fields that steer these avatars, (n, 2) m/s (x, z)."""
    return {"velocity_ids": [int(i) for i in ids], "velocities": np.ascontiguousarray(velocities, "<f4").tobytes()}


def unpack_crowd(msg: pb.CrowdFrames, joints, contacts: int) -> dict[str, np.ndarray]:
    """Client side: the packed arrays of a CrowdFrames as numpy arrays. joints: the joint
    count, or each skeleton's by number once the stream's avatars have skeletons of their
    own; then "skeleton" is each avatar's number, and "rotations" and "positions" map a
    number to its avatars' arrays (in the order of ids)."""
    n = len(msg.ids)
    f = lambda b, *shape: np.frombuffer(b, "<f4").reshape((n,) + shape)
    out = {"ids": np.array(msg.ids, np.uint64), "frame": np.frombuffer(msg.frame_index, "<i8"),
           "root_position": f(msg.root_positions, 3), "heading": f(msg.headings),
           "contacts": f(msg.contacts, contacts), "phase": f(msg.phases)}
    if not msg.skeletons:
        return {**out, "rotations": f(msg.rotations, joints, 4), "positions": f(msg.positions, joints, 3)}
    k = np.frombuffer(msg.skeletons, "<u2")
    rot, pos = np.frombuffer(msg.rotations, "<f4"), np.frombuffer(msg.positions, "<f4")
    out.update(skeleton=k, rotations={}, positions={})
    r = p = 0
    for number in dict.fromkeys(k.tolist()):  # the avatars of one skeleton come together
        m, j = int((k == number).sum()), joints[number]
        out["rotations"][number] = rot[r:r + m * j * 4].reshape(m, j, 4)
        out["positions"][number] = pos[p:p + m * j * 3].reshape(m, j, 3)
        r, p = r + m * j * 4, p + m * j * 3
    return out


def shard_targets(spec: str) -> list[str]:
    """The servers of a sharded crowd: "host:port,host:port" as given, or
    "dns:///name:port" (a Kubernetes headless service) as every address behind that name,
    sorted, so that every client of one simulator splits its crowd the same way."""
    if not spec.startswith("dns:///"):
        return [t.strip() for t in spec.split(",") if t.strip()]
    host, _, port = spec[len("dns:///"):].rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"{spec!r}: a headless service is dns:///NAME:PORT")
    found = {info[4][0] for info in socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)}
    return [f"[{a}]:{port}" if ":" in a else f"{a}:{port}" for a in sorted(found)]


class CrowdShards:
    """One simulator's crowd spread over several servers, one `Crowd` stream each, stepped
    in lockstep: every step goes to all shards at once and their frames come back joined in
    the caller's order. An avatar's frames depend on its own seed, style and controls only
    (docs/api.md, "Determinism"), so they are the frames one server would send.

    Avatars go to the shard with the fewest (the first such), and keep it for life. Frames
    on per-avatar rigs (CrowdAdd.skeleton) are not joined: use one stream per rig."""

    def __init__(self, targets: list[str], model: str = "", metadata=(), credentials=None,
                 options=(("grpc.max_receive_message_length", 64 << 20),)):
        if not targets:
            raise ValueError("a sharded crowd needs at least one target")
        self.targets = list(targets)
        self.model, self.metadata = model, tuple(metadata)
        self._channels = [grpc.secure_channel(t, credentials, options) if credentials else
                          grpc.insecure_channel(t, options) for t in self.targets]
        self._queues = [queue.SimpleQueue() for _ in self.targets]
        self._calls = [None] * len(self.targets)
        self.order: list[int] = []  # the caller's ids, in the order frames come back
        self.shard_of: dict[int, int] = {}
        self._count = [0] * len(self.targets)
        self.header = None
        self._join: tuple | None = None  # each shard's ids as last seen, and the gather index for them

    def step(self, add=(), remove=(), velocity_ids=(), velocities=None, control=(), frames: int = 1) -> list[dict]:
        """Change the crowd (CrowdAdd messages, ids to remove, packed velocities as (n, 2)
        m/s, CrowdControl messages), advance `frames` frames, and return each frame joined in
        the caller's order: unpack_crowd's arrays, as one server's stream gives them."""
        self._check(add, remove, velocity_ids, control)
        reqs = [dict(add=[], remove=[], control=[]) for _ in self.targets]
        gone = {int(i) for i in remove}
        for i in gone:
            s = self.shard_of.pop(i)
            reqs[s]["remove"].append(i)
            self._count[s] -= 1
        if gone:
            self.order = [i for i in self.order if i not in gone]
        for a in add:
            s = self._count.index(min(self._count))
            self.shard_of[int(a.id)], self._count[s] = s, self._count[s] + 1
            self.order.append(int(a.id))
            reqs[s]["add"].append(a)
        for c in control:
            reqs[self.shard_of[int(c.id)]]["control"].append(c)
        ids = np.asarray(velocity_ids, np.uint64)
        v = np.asarray(velocities if len(ids) else np.zeros((0, 2)), "<f4").reshape(-1, 2)
        on = np.array([self.shard_of[int(i)] for i in ids], np.int64)
        for s, r in enumerate(reqs):
            first = self._calls[s] is None
            self._queues[s].put(pb.CrowdRequest(model=self.model if first else "", frames=frames, **r,
                                                **pack_velocities(ids[on == s], v[on == s])))
            if first:
                self._calls[s] = pb_grpc.MotionStub(self._channels[s]).Crowd(
                    iter(self._queues[s].get, None), metadata=self.metadata)
        if add or gone:
            self._join = None
        if self.header is None:
            self.header = [self._next(s).header for s in range(len(self.targets))][0]
        J, C = len(self.header.skeleton.joint_names), len(self.header.skeleton.foot_contacts)
        return [self._joined([unpack_crowd(self._next(s).frames, J, C) for s in range(len(self.targets))])
                for _ in range(frames)]

    def _check(self, add, remove, velocity_ids, control) -> None:
        """Refuse a step, before anything is sent, that names an avatar the crowd lacks or
        adds one it has (the servers would refuse it on one shard only)."""
        for a in add:
            if a.skeleton:
                raise ValueError(f"avatar {a.id}: frames on a rig of its own are not joined across shards")
        new = [int(a.id) for a in add]
        if len(set(new)) < len(new) or any(i in self.shard_of for i in new):
            raise ValueError("avatars added twice or already in the crowd: "
                             f"{sorted({i for i in new if i in self.shard_of or new.count(i) > 1})[:10]}")
        steered = [*map(int, velocity_ids), *(int(c.id) for c in control)]  # may be added in this step
        unknown = [i for i in dict.fromkeys(map(int, remove)) if i not in self.shard_of] + \
            [i for i in dict.fromkeys(steered) if i not in self.shard_of and i not in new]
        if unknown:
            raise ValueError(f"avatars not in this crowd: {unknown[:10]}")

    def _next(self, s: int):
        try:
            return next(self._calls[s])
        except grpc.RpcError as e:
            raise ShardError(self.targets[s], e) from e

    def _joined(self, parts: list[dict]) -> dict:
        """The shards' frames as one frame in the caller's order. The gather index is made
        again after the crowd changes, or if a shard's order is not the one it was made for."""
        if self._join is None or any(not np.array_equal(p["ids"], ids) for p, ids in zip(parts, self._join[0])):
            where = {int(i): k for k, i in enumerate(np.concatenate([p["ids"] for p in parts]).tolist())}
            self._join = [p["ids"] for p in parts], np.array([where[i] for i in self.order], np.int64)
        index = self._join[1]
        return {name: np.concatenate([p[name] for p in parts])[index] for name in parts[0]}

    def close(self) -> None:
        """End every shard's stream (the servers free the avatars) and close the channels."""
        for q in self._queues:
            q.put(None)
        for call in self._calls:
            if call is not None:
                call.cancel()
        for ch in self._channels:
            ch.close()

    def __enter__(self) -> "CrowdShards":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ShardError(RuntimeError):
    """A shard's stream failed: which server, and its gRPC status."""

    def __init__(self, target: str, error: grpc.RpcError):
        code = error.code() if hasattr(error, "code") else None
        detail = error.details() if hasattr(error, "details") else str(error)
        super().__init__(f"crowd shard {target}: {code.name if code else 'error'}: {detail}")
        self.target, self.code = target, code
