"""Retargeting: the model's motion on a client's own rig (its hierarchy, names, units,
rest pose and channel order).

A rig's joints are matched to the model's by role: the limbs by name (the common
conventions: CMU/cgspeed, Mixamo, Unreal's mannequin, Rigify, this dataset's), hips,
spine, chest and neck by structure (the hips are where the legs meet, the chest where the
arms meet). The source is posed like the rig's rest pose (each mapped bone swung onto the
rig's bone direction, from the model's own standing pose, which keeps the twist natural),
and each mapped joint then takes the source's world-space change from that pose:
G_target = G_source . R_source^-1 . R_target. The hips move by the source's, scaled by the
ratio of leg lengths (heights from each one's floor); the legs are solved by two-bone IK
onto the source's ankles placed alike, so that each leg reaches as far for its length as
the source's, and feet touch and slide as the source's do, per leg length. Where the
source's toe is in contact, the rig's toe is held where it touched down, as the model holds
its own (pose.frame_pose): a foot of other proportions turned as the source's would slide.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ...config import ControllerConfig
from ...motion.bvh import default_channels
from ...motion.rotations import matrix_to_quat, quat_between, quat_inv, quat_mul, quat_rotate
from ...motion.skeleton import Skeleton, forward_kinematics, side_and_base
from . import kernels as rig_kernels
from .rig import RetargetError, Rig

Tensor = torch.Tensor
LIMBS = {  # role -> the names (side, separators and case removed) that stand for it
    "upperleg": ("upleg", "upperleg", "thigh", "hip", "uleg"),
    "lowerleg": ("leg", "lowerleg", "calf", "shin", "knee", "loleg", "lleg"),
    "foot": ("foot", "ankle"),
    "toes": ("toebase", "toe", "toes", "ball"),
    "shoulder": ("shoulder", "clavicle", "collar"),
    "upperarm": ("arm", "upperarm", "uparm", "humerus"),
    "lowerarm": ("forearm", "lowerarm", "elbow", "loarm"),
    "hand": ("hand", "wrist"),
}
CHAINS = (("upperleg", "lowerleg", "foot", "toes"), ("shoulder", "upperarm", "lowerarm", "hand"))
REQUIRED = ("upperleg", "lowerleg", "foot")
SIDES = ("L", "R")
# which joint a mapped bone is swung towards, to pose the source like the rig's rest
AIM = {"spine": ("chest", "neck", "head"), "chest": ("neck", "head"), "neck": ("head",),
       "upperleg": ("lowerleg",), "lowerleg": ("foot",), "foot": ("toes",),
       "shoulder": ("upperarm",), "upperarm": ("lowerarm",), "lowerarm": ("hand",)}


def _ancestors(parents, j: int) -> list[int]:
    out = []
    while j >= 0:
        out.append(j)
        j = parents[j]
    return out


def _lca(parents, a: int, b: int) -> int:
    up = set(_ancestors(parents, a))
    return next(j for j in _ancestors(parents, b) if j in up)


def roles(skel: Skeleton) -> dict[str, int]:
    """Role ("hips", "spine", "chest", "neck", "head", "upperleg_L", ...) -> joint index.
    Limbs by name along each chain (a role's joint is a descendant of the one before);
    hips where the legs meet, chest where the arms meet, spine and neck the joints just
    above hips and chest on the way up, head by name."""
    found: dict[str, int] = {}
    named = [side_and_base(n) for n in skel.names]
    for chain in CHAINS:
        for side in SIDES:
            prev = None
            for role in chain:
                cands = [j for j, (s, b) in enumerate(named) if s == side and b.rstrip("0123456789") in LIMBS[role]
                         and b not in ("hipjoint",) and (prev is None or prev in _ancestors(skel.parents, j))]
                if not cands and role == "shoulder":
                    continue
                if cands:
                    prev = found[f"{role}_{side}"] = min(cands, key=lambda j: len(_ancestors(skel.parents, j)))
    if "upperleg_L" in found and "upperleg_R" in found:
        found["hips"] = _lca(skel.parents, skel.parents[found["upperleg_L"]], skel.parents[found["upperleg_R"]])
    arms = [found.get(f"shoulder_{s}", found.get(f"upperarm_{s}")) for s in SIDES]
    heads = [j for j, (s, b) in enumerate(named) if not s and b.startswith("head") and "end" not in b
             and "top" not in b]
    if heads:
        found["head"] = min(heads, key=lambda j: len(_ancestors(skel.parents, j)))
    if None not in arms and "hips" in found:
        chest = _lca(skel.parents, skel.parents[arms[0]], skel.parents[arms[1]])
        path = _ancestors(skel.parents, chest)
        if found["hips"] in path and chest != found["hips"]:
            found["chest"] = chest
            below = path[:path.index(found["hips"])]
            if len(below) > 1:
                found["spine"] = below[-1]
            if "head" in found:
                up = _ancestors(skel.parents, found["head"])
                if chest in up and up.index(chest) > 1:
                    found["neck"] = up[up.index(chest) - 1]
    return found


def _aim(r: dict[str, int], role: str, usable=lambda j: True) -> int | None:
    """The first joint of AIM's list for a role that the skeleton has and `usable` takes."""
    base, _, side = role.partition("_")
    keys = (a + (f"_{side}" if side else "") for a in AIM.get(base, ()))
    return next((r[k] for k in keys if k in r and usable(r[k])), None)


def _swing_onto(skel: Skeleton, r: dict[str, int], local: Tensor, off: Tensor, toward,
                usable=lambda j: True) -> tuple[Tensor, Tensor, Tensor]:
    """Pose a skeleton by swinging, parents first, each role's bone (from its joint to the
    joint it aims at, the first of AIM's that is `usable`) onto the world direction
    `toward(role, joint, aim)` gives (None: left as it is): the shortest arc, so each bone
    keeps its twist. Returns the local and global rotations and the global positions."""
    local = local.clone()
    g, p = _globals(skel.parents, local, off)
    one = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    for role, j in sorted(r.items(), key=lambda kv: kv[1]):
        aim = _aim(r, role, usable)
        d = None if aim is None else toward(role, j, aim)
        if d is None or float((p[aim] - p[j]).norm()) < 1e-9 or float(d.norm()) < 1e-9:
            continue
        parent_g = g[skel.parents[j]] if skel.parents[j] >= 0 else one
        local[j] = quat_mul(quat_inv(parent_g), quat_mul(quat_between(p[aim] - p[j], d), g[j]))
        g, p = _globals(skel.parents, local, off)
    return local, g, p


def role_name(role: str) -> str:
    base, _, side = role.partition("_")
    return f"{'left' if side == 'L' else 'right'} {base}" if side else base


def tpose_rig(model, pose: tuple[Tensor, Tensor]) -> Rig:
    """The model's own skeleton with a T-pose rest (legs and spine straight, arms out to
    the sides, feet as they stand), identity rotations at rest: what engine retargeters
    (Unreal's IK Retargeter, Blender add-ons) map without hand work. `pose`: standing_pose."""
    skel = model.skeleton
    rot, hips = pose
    off = skel.offsets_tensor().clone()
    off[0] = hips
    r = roles(skel)
    p = _globals(skel.parents, rot, off)[1]
    left = float(torch.sign(p[r["upperleg_L"], 0] - p[r["upperleg_R"], 0]))
    want = {"spine": (0, 1, 0), "chest": (0, 1, 0), "neck": (0, 1, 0)}
    for side, sign in (("L", 1.0), ("R", -1.0)):
        want.update({f"upperleg_{side}": (0, -1, 0), f"lowerleg_{side}": (0, -1, 0),
                     **{f"{b}_{side}": (sign * left, 0, 0) for b in ("shoulder", "upperarm", "lowerarm")}})
    # the hips as they stand (heading 0); the limbs and spine swung onto the T
    toward = lambda role, j, aim: torch.tensor(want[role], dtype=torch.float64) if role in want else None
    _, g, _ = _swing_onto(skel, r, rot, off, toward)
    # offsets in the T-pose's world directions; at rest every rotation is the identity
    offsets = [tuple(float(v) for v in hips)] + [tuple(float(v) for v in quat_rotate(g[skel.parents[j]], off[j]))
                                                 for j in range(1, len(skel))]
    ends = {j: tuple(float(v) for v in quat_rotate(g[j], torch.tensor(e, dtype=torch.float64)))
            for j, e in skel.with_end_sites(model.features.units_per_metre).end_sites.items()}
    rest = torch.zeros(len(skel), 4, dtype=torch.float64)
    rest[:, 0] = 1
    return Rig(Skeleton(skel.names, skel.parents, tuple(offsets), ends), rest, default_channels(skel.parents),
               f"{model.name}-tpose", model.features.units_per_metre)


def map_rig(target: Skeleton, source: Skeleton, explicit: dict[str, str] | None = None) -> dict[str, str]:
    """Target joint -> source joint, by role, with `explicit` pairs over the found ones."""
    t_roles, s_roles = roles(target), roles(source)
    if explicit:
        bad = [k for k in explicit if k not in target.names] + [v for v in explicit.values() if v not in source.names]
        if bad:
            raise RetargetError(f"mapping names joints that do not exist: {', '.join(bad)}")
    mapping = {target.names[j]: source.names[s_roles[r]] for r, j in t_roles.items() if r in s_roles}
    if explicit:
        taken = set(explicit.values())
        mapping = {t: s for t, s in mapping.items() if t not in explicit and s not in taken}
        mapping.update(explicit)
    have = {source.names.index(s) for s in mapping.values()}
    missing = [role_name(r) for r in ("hips",) + tuple(f"{p}_{s}" for s in SIDES for p in REQUIRED)
               if s_roles[r] not in have]
    if missing:
        raise RetargetError(f"no joint of the rig could be matched to: {', '.join(missing)} "
                            f"(rig joints: {', '.join(target.names)}); name them, or give the mapping "
                            f"as {{\"target joint\": \"source joint\"}}")
    return mapping


def _leg_length(p: Tensor, legs) -> float:
    """The mean over legs of hip to knee plus knee to ankle, from global positions."""
    return sum(float((p[b] - p[a]).norm() + (p[c] - p[b]).norm()) for a, b, c in legs) / len(legs)


def _globals(parents, rot: Tensor, pos: Tensor) -> tuple[Tensor, Tensor]:
    return forward_kinematics(tuple(parents), rot, pos)


def _snap(v: Tensor) -> Tensor:
    """The signed coordinate axis nearest v: rigs are built along their world's axes."""
    out = torch.zeros_like(v)
    k = int(v.abs().argmax())
    out[k] = torch.sign(v[k])
    return out


def _frame(pos: Tensor, left: int, right: int, top: int, hips: int) -> Tensor:
    """(3, 3) the body's axes as columns (left, up, forward), each the world axis nearest
    it, from rest positions."""
    up = _snap(pos[top] - pos[hips])
    left_v = pos[left] - pos[right]
    left_v = _snap(left_v - (left_v * up).sum() * up)
    return torch.stack([left_v, up, torch.cross(left_v, up, dim=-1)], 1)


class Retargeter:
    """Source motion (the model's skeleton, its units) -> the rig's, for any frames."""

    def __init__(self, rig: Rig, source: Skeleton, source_pose: tuple[Tensor, Tensor],
                 explicit: dict[str, str] | None = None, contact_joints: tuple[str, ...] = (),
                 blend: float = ControllerConfig.foot_blend_frames,
                 toe_turn_deg: float = ControllerConfig.rig_toe_turn_deg):
        """source_pose: (Js, 4) local rotations and the hips' world position of a natural
        standing pose of the source, facing its +Z (standing_pose); contact_joints: the
        source joints that the contacts given to `frames` stand for, in their order;
        blend: frames a toe lock takes to fade in or out (as the source's); toe_turn_deg: the
        most a toe lock turns its foot."""
        self.rig, self.source = rig, source
        self.mapping = map_rig(rig.skeleton, source, explicit)
        tgt, src = rig.skeleton, source
        t_of = {tgt.index(t): src.index(s) for t, s in self.mapping.items()}
        s_roles = roles(src)
        s_role_of = {j: r for r, j in s_roles.items()}
        # the rig's joints by the role of the source joint each stands for (a mapping
        # given by hand names them as much as one found by name)
        t_roles = {s_role_of[s]: t for t, s in t_of.items() if s in s_role_of}
        # the rig's rest in its own world, and its axes against the source's
        t_off = tgt.offsets_tensor()
        t_rest_g, t_rest_p = _globals(tgt.parents, rig.rest.double(), t_off)
        stand_rot, stand_hips = source_pose
        s_off0 = src.offsets_tensor().clone()
        s_off0[0] = stand_hips
        _, stand_p = _globals(src.parents, stand_rot.double(), s_off0)
        top_t = t_roles.get("head", t_roles.get("chest", t_roles.get("spine")))
        top_s = s_roles.get("head", s_roles.get("chest", s_roles.get("spine")))
        if top_t is None:
            raise RetargetError("no joint above the hips was found (head, chest or spine)")
        ax_t = _frame(t_rest_p, t_roles["upperleg_L"], t_roles["upperleg_R"], top_t, t_roles["hips"])
        ax_s = _frame(stand_p, s_roles["upperleg_L"], s_roles["upperleg_R"], top_s, s_roles["hips"])
        w = matrix_to_quat(ax_s @ ax_t.T)  # the rig's world -> the source's
        rest_g = quat_mul(w.expand_as(t_rest_g), t_rest_g)  # the rig at rest, in the source's world
        rest_p = quat_rotate(w.expand(len(tgt), 4), t_rest_p)
        # the source posed as the rig's rest: each mapped bone (not the hips) swung onto the
        # rig's bone towards the joint its aim maps to
        inv = {s: t for t, s in t_of.items()}

        def toward(role: str, j: int, aim: int):
            return None if j not in inv or role == "hips" else rest_p[inv[aim]] - rest_p[inv[j]]
        _, src_ref_g, _ = _swing_onto(src, s_roles, stand_rot.double(), s_off0, toward, usable=lambda j: j in inv)
        # scale: the legs' lengths (hip, knee, ankle), so that each leg reaches as far for
        # its length as the source's (a rig's hips may stand higher for its legs: scaled by
        # hip heights, its legs went straight short of their goals)
        hips_t, hips_s = t_roles["hips"], s_roles["hips"]
        legs_t = [tuple(t_roles[f"{r}_{s}"] for r in REQUIRED) for s in SIDES]
        legs_s = [tuple(s_roles[f"{r}_{s}"] for r in REQUIRED) for s in SIDES]
        ankles_s = [c for _, _, c in legs_s]
        for a, _, _ in legs_t:
            if tgt.parents[a] < 0:
                raise RetargetError(f"the rig's upper leg {tgt.names[a]!r} has no parent joint (the hips)")
        if not float(rest_p[hips_t, 1]) > float(rest_p[:, 1].min()):
            raise RetargetError("the rig's hips are not above its feet at rest (with its head above the hips)")
        self.scale = _leg_length(rest_p, legs_t) / _leg_length(stand_p, legs_s)
        if not (self.scale > 0 and math.isfinite(self.scale)):  # its units' bounds: export.retargeter
            raise RetargetError("the rig's legs have no length at rest")
        # the constants of the compiled solve (rig_kernels.retarget_rows): a mapped joint's
        # R_source^-1 . R_rig, the identity for the others
        offset_q = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).repeat(len(tgt), 1)
        mapped_t = sorted(t_of)
        mapped_s = [t_of[t] for t in mapped_t]
        offset_q[mapped_t] = quat_mul(quat_inv(src_ref_g[mapped_s]), rest_g[mapped_t])
        # the rig's toes, held where the source's toe is in contact, and the joints that
        # turn with each foot
        toes = []
        for side, (_, _, c) in zip(SIDES, legs_t):
            t, st = t_roles.get(f"toes_{side}"), s_roles.get(f"toes_{side}")
            col = contact_joints.index(src.names[st]) if st is not None and src.names[st] in contact_joints else -1
            toes.append((-1 if t is None or c not in _ancestors(tgt.parents, t)[1:] else t, col))
        foot_of = [next((leg for leg, (_, _, c) in enumerate(legs_t) if c in _ancestors(tgt.parents, j)), -1)
                   for j in range(len(tgt))]
        ints = lambda v: np.asarray(v, dtype=np.int64)
        f64 = lambda t: np.ascontiguousarray(t.double().numpy() if isinstance(t, Tensor) else t, dtype=np.float64)
        self.kernel = rig_kernels.RigKernel(
            s_parents=ints(src.parents), s_offsets=f64(src.offsets_tensor()),
            t_parents=ints(tgt.parents), t_offsets=f64(t_off),
            source_of=ints([t_of.get(t, -1) for t in range(len(tgt))]), offset_q=f64(offset_q),
            rest_q=f64(rig.rest), w=f64(w), above_hips=ints(_ancestors(tgt.parents, hips_t)[1:][::-1]),
            hips=ints([hips_t, hips_s]), legs=ints([(a, b, c, sc) for (a, b, c), sc in zip(legs_t, ankles_s)]),
            toes=ints(toes), foot_of=ints(foot_of),
            place=f64([self.scale, 1e-4 * _leg_length(rest_p, legs_t), blend,
                      math.radians(toe_turn_deg)]))

    def frames(self, rot: np.ndarray, root: np.ndarray, contacts: np.ndarray | None = None,
               locks: rig_kernels.RigLocks | None = None, slots: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Source local rotations (F, Js, 4) and hips positions (F, 3), its units -> the
        rig's local rotations (F, Jt, 4), local translations (F, Jt, 3) and global
        positions (F, Jt, 3), in its units and world. With the source's contacts (F, C),
        the rig's toes are held where they touch down: frame i in row slots[i] of locks
        (a tick's avatars, each its own row); without locks, the frames are one clip's,
        in order."""
        F, jt = rot.shape[0], len(self.rig.skeleton)
        local, off, pos = np.empty((F, jt, 4)), np.empty((F, jt, 3)), np.empty((F, jt, 3))
        if contacts is None:
            contacts = np.zeros((F, 0), np.float32)
        if locks is None:
            locks, slots = new_locks(1), np.zeros(F, np.int64)
        rig_kernels.retarget_rows(self.kernel, np.ascontiguousarray(rot, dtype=np.float64),
                           np.ascontiguousarray(root, dtype=np.float64),
                           np.ascontiguousarray(contacts, dtype=np.float32), locks,
                           np.ascontiguousarray(slots, dtype=np.int64), local, off, pos)
        return local, off, pos

    def __call__(self, rot: Tensor, root: Tensor, contacts: np.ndarray | None = None) -> tuple[Tensor, Tensor]:
        """frames of one clip, for tensors: the rig's local rotations and local translations."""
        local, off, _ = self.frames(rot.double().numpy(), root.double().numpy(), contacts)
        return torch.from_numpy(local), torch.from_numpy(off)


def new_locks(n: int) -> rig_kernels.RigLocks:
    """Toe locks for n avatars (or one clip), none held yet."""
    return rig_kernels.RigLocks(
        np.zeros((n, len(SIDES), 3)), np.zeros((n, len(SIDES))), np.zeros((n, len(SIDES)), bool), np.ones(n, bool)
    )
