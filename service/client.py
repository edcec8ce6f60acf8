"""What a Python client of the service uses beside the generated messages: crowd velocities
packed into a CrowdRequest, and a CrowdFrames' packed arrays as NumPy arrays. It knows
nothing of the server (the examples and the benchmarks' clients use it)."""
from __future__ import annotations

import numpy as np

from .gen.vinn.v1 import vinn_pb2 as pb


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
