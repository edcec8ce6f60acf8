"""A clip as the file a client asked for: BVH, binary glTF or USD, on the model's own
skeleton or retargeted onto the client's rig."""
from __future__ import annotations

import importlib.util
import threading
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np

from ..motion.bvh import format_bvh
from ..motion.clip import Motion
from ..motion.gltf import animate_gltf, motion_to_glb, skinned_meshes
from ..motion.skeleton import Skeleton
from ..motion.usd import FORMATS as USD_FORMATS
from ..motion.usd import motion_to_usd
from ..nets.checkpoint import TrainedModel
from .controller import Frames, standing_pose
from .retarget import UNITS_PER_METRE, Retargeter, RetargetError, Rig, RigLocks

FORMATS = {"bvh": ("bvh", "application/octet-stream"), "glb": ("glb", "model/gltf-binary"),
           "usda": ("usda", "model/vnd.usda"), "usd": ("usd", "model/vnd.usd"), "usdz": ("usdz", "model/vnd.usdz+zip")}


@dataclass(frozen=True)
class Output:
    """What a clip becomes: its format, and the rig (with its id and explicit mapping)."""

    format: str = "bvh"
    rig: Rig | None = None
    rig_id: str = ""
    mapping: dict[str, str] = field(default_factory=dict)


_RETARGETERS: "OrderedDict[tuple[str, str], Retargeter]" = OrderedDict()
_POSES: dict[str, tuple] = {}
_LOCK = threading.Lock()  # a server's two clocks' threads and its rig uploads (on threads) share these


def source_pose(model: TrainedModel) -> tuple:
    """The model's standing pose (controller.standing_pose), made once per model."""
    with _LOCK:
        if model.name not in _POSES:
            _POSES[model.name] = standing_pose(model)
        return _POSES[model.name]


def retargeter(model: TrainedModel, out: Output) -> Retargeter:
    """One per model and rig, kept for the next clips and ticks (the few most recent)."""
    key = (model.name, out.rig_id)
    with _LOCK:
        rt = _RETARGETERS.get(key)
    if rt is None:
        rt = Retargeter(out.rig, model.skeleton, source_pose(model), out.mapping or None,
                        contact_joints=model.features.foot_joints)
        (lo, hi), units = UNITS_PER_METRE, rig_units(model, out, rt)
        if not lo <= units <= hi:
            raise RetargetError(f"the rig's units come to {units:.3g} per metre (from "
                                f"{'units_per_metre' if out.rig.units_per_metre else 'its leg lengths'}); "
                                f"this service takes {lo:g} to {hi:g}: give units_per_metre, or scale the rig")
    with _LOCK:
        rt = _RETARGETERS.setdefault(key, rt)
        _RETARGETERS.move_to_end(key)
        while len(_RETARGETERS) > 32:
            _RETARGETERS.popitem(last=False)
    return rt


def rig_units(model: TrainedModel, out: Output, rt: Retargeter) -> float:
    """The rig's units per metre: given with it, or from the hip-height scale."""
    return out.rig.units_per_metre or rt.scale * model.features.units_per_metre


def skeleton_in_metres(skel: Skeleton, units_per_metre: float) -> dict:
    """Names, parents, offsets and End Sites in metres, the root's offset zero (every frame
    carries its position): GET /skeleton and the gRPC Skeleton, of the model or a rig."""
    m = lambda v: [x / units_per_metre for x in v]
    return {"joint_names": list(skel.names), "parents": list(skel.parents),
            "offsets": [[0.0, 0.0, 0.0]] + [m(o) for o in skel.offsets[1:]],
            "end_sites": {skel.names[j]: m(e) for j, e in sorted(skel.end_sites.items())}}


def on_rig(model: TrainedModel, motion: Motion, out: Output) -> tuple[Motion, float]:
    """The motion in the rig's hierarchy, names, channels and units, and those units per
    metre; the model's own motion and units without a rig."""
    if out.rig is None:
        return motion, model.features.units_per_metre
    rt = retargeter(model, out)
    rot, pos = rt(motion.rotations, motion.positions[:, 0], motion.contacts)
    rig = out.rig
    on = Motion(rig.skeleton, rot, pos, motion.frame_time, "ZXY", motion.name, rig.channels)
    return on, rig_units(model, out, rt)


def frames_on_rig(model: TrainedModel, out: Output, fr: Frames,
                  locks: tuple[RigLocks, np.ndarray] | None = None) -> Frames:
    """A tick's frames (any avatars) on the rig: its local rotations, its joints' global
    positions in metres (FK of those), the rest as they were. One batched call for all
    rows: the retargeting runs over the avatars as it runs over a clip's frames. locks:
    the avatars' toe locks and each row's slot in them (Controller.rig_locks)."""
    rt = retargeter(model, out)
    units = rig_units(model, out, rt)
    held = (None, None, None) if locks is None else (fr.contacts, *locks)
    local, _, pos = rt.frames(fr.rotations, fr.positions[:, 0] * model.features.units_per_metre, *held)
    return replace(fr, rotations=local.astype(np.float32), positions=(pos / units).astype(np.float32), sixd=None)


def rig_summary(model: TrainedModel, out: Output) -> dict:
    """The rig as GET /skeleton gives the model's: its joints in metres, and the joints its
    frames' contacts refer to (those the model's foot joints map to)."""
    rt = retargeter(model, out)
    inv = {s: t for t, s in rt.mapping.items()}
    return {"model": model.name, **skeleton_in_metres(out.rig.skeleton, rig_units(model, out, rt)),
            "fps": model.features.fps, "foot_contacts": [inv.get(j, j) for j in model.features.foot_joints]}


def available_formats() -> tuple[str, ...]:
    """The formats this installation writes: USD's where usd-core is installed. Found, not
    imported: pxr is large, and only the clip worker writing a USD file needs it."""
    if importlib.util.find_spec("pxr") is None:
        return tuple(f for f in FORMATS if f not in USD_FORMATS)
    return tuple(FORMATS)


def clip_file(model: TrainedModel, motion: Motion, out: Output) -> bytes:
    """The bytes of the file: BVH text, a GLB (with a simple body on the model's own
    skeleton; a client's rig brings its own mesh) or USD (the skeleton and its animation)."""
    m, units = on_rig(model, motion, out)
    rig = out.rig
    rest, source = (None, b"") if rig is None else (rig.rest, rig.source)  # source: a glTF or GLB upload's file
    if out.format == "glb":
        return animate_gltf(source, rig.nodes, m) if source else motion_to_glb(m, units, rest=rest, body=rig is None)
    if out.format in USD_FORMATS:
        meshes, bind = skinned_meshes(source, rig.nodes) if source else ([], None)
        return motion_to_usd(m, units, out.format, rest=rest, meshes=meshes, bind=bind)
    return format_bvh(m).encode()
