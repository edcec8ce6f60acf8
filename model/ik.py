"""Foot locking: two-joint IK on hip, knee and ankle while a foot is in contact."""
from __future__ import annotations

import numpy as np
import torch

from .rotations import normalize, quat_from_axis_angle, quat_inv, quat_mul, quat_rotate
from .skeleton import forward_kinematics

Tensor = torch.Tensor


def _between(a: Tensor, b: Tensor) -> Tensor:
    """The shortest rotation taking direction a to direction b."""
    a, b = normalize(a), normalize(b)
    axis = torch.cross(a, b, dim=-1)
    angle = torch.atan2(axis.norm(dim=-1), (a * b).sum(-1))
    fallback = torch.zeros_like(axis)
    fallback[..., 0] = 1.0
    axis = torch.where(axis.norm(dim=-1, keepdim=True) > 1e-8, axis, fallback)
    return quat_from_axis_angle(axis, angle)


def two_joint_ik(ga: Tensor, gb: Tensor, gc: Tensor, qa: Tensor, qb: Tensor, target: Tensor,
                 eps: float = 1e-3) -> tuple[Tensor, Tensor]:
    """New global rotations of joints a (hip) and b (knee) so that c (ankle) reaches target.

    The knee bends in its current plane; the leg's lengths never change."""
    lab, lcb = (gb - ga).norm(dim=-1), (gb - gc).norm(dim=-1)
    lat = (target - ga).norm(dim=-1).clamp(eps, None)
    lat = torch.minimum(lat, lab + lcb - eps)
    ac, ab, cb = gc - ga, gb - ga, gb - gc

    def angle(u, v):
        return torch.acos(((normalize(u) * normalize(v)).sum(-1)).clamp(-1, 1))

    ac_ab0, ba_bc0 = angle(ac, ab), angle(-ab, -cb)
    ac_at0 = angle(ac, target - ga)
    ac_ab1 = torch.acos(((lcb ** 2 - lab ** 2 - lat ** 2) / (-2 * lab * lat)).clamp(-1, 1))
    ba_bc1 = torch.acos(((lat ** 2 - lab ** 2 - lcb ** 2) / (-2 * lab * lcb)).clamp(-1, 1))
    axis0 = normalize(torch.cross(ac, -cb, dim=-1))
    axis1 = normalize(torch.cross(ac, target - ga, dim=-1))
    r0 = quat_from_axis_angle(quat_rotate(quat_inv(qa), axis0), ac_ab1 - ac_ab0)
    r1 = quat_from_axis_angle(quat_rotate(quat_inv(qb), axis0), ba_bc1 - ba_bc0)
    r2 = quat_from_axis_angle(quat_rotate(quat_inv(qa), axis1), ac_at0)
    return quat_mul(qa, quat_mul(r0, r2)), quat_mul(qb, r1)


def lock_feet(parents: tuple[int, ...], rot: Tensor, pos: Tensor, contact: Tensor,
              legs: list[tuple[int, int, int]], blend_frames: int = 4) -> Tensor:
    """Local rotations (F, J, 4) with each ankle held where its contact began.

    rot, pos: local rotations and translations of one clip (F, J, ...); contact (F, legs).
    The lock fades in and out over `blend_frames` so that feet never pop."""
    rot = rot.clone()
    grot, gpos = forward_kinematics(parents, rot, pos)
    for leg, (a, b, c) in enumerate(legs):
        on = contact[:, leg].numpy() > 0.5
        target = gpos[:, c].clone()
        weight = np.zeros(len(on), np.float32)
        t = 0
        while t < len(on):
            if not on[t]:
                t += 1
                continue
            end = t
            while end < len(on) and on[end]:
                end += 1
            target[t:end] = gpos[t, c]
            ramp = np.minimum(np.arange(end - t) + 1, np.arange(end - t)[::-1] + 1) / blend_frames
            weight[t:end] = np.minimum(ramp, 1.0)
            t = end
        w = torch.from_numpy(weight)[:, None].to(gpos.dtype)
        goal = gpos[:, c] + w * (target - gpos[:, c])
        ga_rot, gb_rot = two_joint_ik(gpos[:, a], gpos[:, b], gpos[:, c], grot[:, a], grot[:, b], goal)
        pa = parents[a]
        parent_rot = grot[:, pa]
        rot[:, a] = quat_mul(quat_inv(parent_rot), ga_rot)
        rot[:, b] = quat_mul(quat_inv(ga_rot), gb_rot)
        rot[:, c] = quat_mul(quat_inv(gb_rot), grot[:, c])  # the foot keeps its world rotation
        grot, gpos = forward_kinematics(parents, rot, pos)
    return rot
