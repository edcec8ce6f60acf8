"""A client's rig: its hierarchy, rest pose and channel layout, read from BVH or glTF."""
from __future__ import annotations

import struct
from dataclasses import dataclass

import torch

from ...motion.bvh import BVHError, default_channels, parse_bvh
from ...motion.clip import Motion
from ...motion.gltf import MAX_JOINTS, GLTFError, gltf_rig
from ...motion.rotations import normalize
from ...motion.skeleton import Skeleton

Tensor = torch.Tensor
# a rig's units per metre, given or found from its legs: kilometres to a tenth of a
# millimetre; outside, its frames leave float32's range or lose their precision
UNITS_PER_METRE = (1e-3, 1e4)


@dataclass
class Rig:
    """A client's skeleton: hierarchy and rest pose in its own units and world frame,
    and each joint's BVH channels, to write motion back in its own layout."""

    skeleton: Skeleton  # offsets: the rest translations (the root's: its rest position)
    rest: Tensor  # (J, 4) rest local rotations
    channels: tuple[tuple[str, ...], ...]
    name: str = "rig"
    units_per_metre: float | None = None  # None: as if its hips were as high as the source's
    source: bytes = b""  # a glTF or GLB upload, whole: its clips as GLB are that file, animated
    nodes: tuple[int, ...] = ()  # there, each joint's node

    @classmethod
    def from_motion(cls, m: Motion, name: str = "rig") -> "Rig":
        """A BVH file's rig: its hierarchy, and its first frame as the rest pose."""
        skel = Skeleton(m.skeleton.names, m.skeleton.parents,
                        tuple(tuple(float(v) for v in p) for p in m.positions[0]), m.skeleton.end_sites)
        return cls(skel, m.rotations[0].clone(), m.file_channels or default_channels(skel.parents), name)


class RetargetError(ValueError):
    """A rig that cannot be mapped; the message names what is missing."""


def read_rig(data: bytes, name: str = "rig") -> Rig:
    """A rig from a file's bytes: BVH (its first frame the rest pose), glTF or GLB (its
    first skin, the nodes' own pose as rest)."""
    head = data[:64].lstrip()
    if not (head.startswith(b"HIERARCHY") or head.startswith(b"glTF") or head.startswith(b"{")):
        raise RetargetError("not a rig file: send BVH (starting with HIERARCHY), glTF JSON or GLB")
    try:
        if head.startswith(b"HIERARCHY"):
            rig = Rig.from_motion(parse_bvh(data.decode("utf-8", "replace"), name, MAX_JOINTS, frames=1), name)
        else:
            skel, rest, channels, generator, nodes = gltf_rig(data)
            rig = Rig(skel, rest, channels, generator, units_per_metre=1.0, source=data, nodes=nodes)
    except (BVHError, GLTFError) as e:
        raise RetargetError(str(e)) from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError, struct.error) as e:
        # a glTF whose JSON is not what the format says (a string for a matrix, ...)
        raise RetargetError(f"not a rig this service can read: {type(e).__name__}: {e}") from None
    if len(rig.skeleton) > MAX_JOINTS:
        raise RetargetError(f"a rig of {len(rig.skeleton)} joints; at most {MAX_JOINTS}")
    if not (torch.isfinite(rig.skeleton.offsets_tensor()).all() and torch.isfinite(rig.rest).all()):
        raise RetargetError("the rig's offsets or rest rotations are not finite numbers")
    if (rig.rest.norm(dim=-1) < 1e-6).any():
        raise RetargetError("a rest rotation of the rig is not a rotation (a zero quaternion)")
    rig.rest = normalize(rig.rest.double())
    return rig
