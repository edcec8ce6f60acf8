"""A clip as the file a client asked for: BVH or binary glTF, on the model's own
skeleton or retargeted onto the client's rig."""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field, replace

import torch

from .bvh import Motion, format_bvh
from .checkpoint import TrainedModel
from .controller import Frames
from .skeleton import forward_kinematics
from .gltf import motion_to_glb
from .retarget import Retargeter, Rig, standing_pose

FORMATS = {"bvh": ("bvh", "application/octet-stream"), "glb": ("glb", "model/gltf-binary")}


@dataclass(frozen=True)
class Output:
    """What a clip becomes: its format, and the rig (with its id and explicit mapping)."""

    format: str = "bvh"
    rig: Rig | None = None
    rig_id: str = ""
    mapping: dict[str, str] = field(default_factory=dict)


_RETARGETERS: "OrderedDict[tuple[str, str], Retargeter]" = OrderedDict()
_POSES: dict[str, tuple] = {}


def retargeter(model: TrainedModel, out: Output) -> Retargeter:
    """One per model and rig, kept for the next clips (the few most recent)."""
    key = (model.name, out.rig_id)
    if key not in _RETARGETERS:
        if model.name not in _POSES:
            _POSES[model.name] = standing_pose(model)
        _RETARGETERS[key] = Retargeter(out.rig, model.skeleton, _POSES[model.name], out.mapping or None)
        while len(_RETARGETERS) > 32:
            _RETARGETERS.popitem(last=False)
    _RETARGETERS.move_to_end(key)
    return _RETARGETERS[key]


def on_rig(model: TrainedModel, motion: Motion, out: Output) -> tuple[Motion, float]:
    """The motion in the rig's hierarchy, names, channels and units, and those units per
    metre; the model's own motion and units without a rig."""
    if out.rig is None:
        return motion, model.features.units_per_metre
    rt = retargeter(model, out)
    rot, pos = rt(motion.rotations, motion.positions[:, 0])
    rig = out.rig
    units = rig.units_per_metre or rt.scale * model.features.units_per_metre
    return Motion(rig.skeleton, rot, pos, motion.frame_time, "ZXY", motion.name, rig.channels), units


def frames_on_rig(model: TrainedModel, out: Output, fr: Frames) -> Frames:
    """A tick's frames (any avatars) on the rig: its local rotations, its joints' global
    positions in metres (FK of those), the rest as they were. One batched call for all
    rows: the retargeting runs over the avatars as it runs over a clip's frames."""
    rt = retargeter(model, out)
    units = out.rig.units_per_metre or rt.scale * model.features.units_per_metre
    rot = torch.from_numpy(fr.rotations).double()
    hips = torch.from_numpy(fr.positions[:, 0]).double() * model.features.units_per_metre
    local, off = rt(rot, hips)
    _, pos = forward_kinematics(out.rig.skeleton.parents, local, off)
    return replace(fr, rotations=local.float().numpy(), positions=(pos / units).float().numpy(), sixd=None)


def rig_summary(model: TrainedModel, out: Output) -> dict:
    """The rig as GET /skeleton gives the model's: names, parents, offsets in metres."""
    rt = retargeter(model, out)
    units = out.rig.units_per_metre or rt.scale * model.features.units_per_metre
    skel = out.rig.skeleton
    inv = {s: t for t, s in rt.mapping.items()}
    return {"model": model.name, "joint_names": list(skel.names), "parents": list(skel.parents),
            "offsets": [[0.0, 0.0, 0.0]] + [[v / units for v in o] for o in skel.offsets[1:]],
            "fps": model.features.fps, "foot_contacts": [inv.get(j, j) for j in model.features.foot_joints]}


def clip_file(model: TrainedModel, motion: Motion, out: Output) -> bytes:
    """The bytes of the file: BVH text, or a GLB (with a simple body on the model's own
    skeleton; a client's rig brings its own mesh)."""
    m, units = on_rig(model, motion, out)
    if out.format == "glb":
        return motion_to_glb(m, units, rest=None if out.rig is None else out.rig.rest, body=out.rig is None)
    return format_bvh(m).encode()
