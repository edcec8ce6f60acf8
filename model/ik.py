"""Foot locking: two-joint IK on hip, knee and ankle while a foot is in contact."""
from __future__ import annotations

import numpy as np
import torch

from .rotations import normalize, quat_from_axis_angle, quat_inv, quat_mul, quat_rotate
from .skeleton import forward_kinematics

Tensor = torch.Tensor


def two_joint_ik(ga: Tensor, gb: Tensor, gc: Tensor, qa: Tensor, qb: Tensor, la: Tensor, lb: Tensor,
                 target: Tensor, eps: float = 1e-3) -> tuple[Tensor, Tensor]:
    """New local rotations of joints a (hip) and b (knee) so that c (ankle) reaches target.

    ga, gb, gc: global positions; qa, qb: global rotations; la, lb: local rotations. The
    knee bends in its current plane and the leg's lengths never change (after orangeduck's
    "Simple Two Joint IK", with the aim applied after the bend so that it is exact)."""
    lab, lcb = (gb - ga).norm(dim=-1), (gb - gc).norm(dim=-1)
    lat = torch.minimum((target - ga).norm(dim=-1).clamp_min(eps), lab + lcb - eps)

    def angle(u, v):
        return torch.acos((normalize(u) * normalize(v)).sum(-1).clamp(-1, 1))

    ac_ab0, ba_bc0, ac_at0 = angle(gc - ga, gb - ga), angle(ga - gb, gc - gb), angle(gc - ga, target - ga)
    ac_ab1 = torch.acos(((lcb ** 2 - lab ** 2 - lat ** 2) / (-2 * lab * lat)).clamp(-1, 1))
    ba_bc1 = torch.acos(((lat ** 2 - lab ** 2 - lcb ** 2) / (-2 * lab * lcb)).clamp(-1, 1))
    axis0 = normalize(torch.cross(gc - ga, gb - ga, dim=-1))
    axis1 = normalize(torch.cross(gc - ga, target - ga, dim=-1))
    r0 = quat_from_axis_angle(quat_rotate(quat_inv(qa), axis0), ac_ab1 - ac_ab0)
    r1 = quat_from_axis_angle(quat_rotate(quat_inv(qb), axis0), ba_bc1 - ba_bc0)
    r2 = quat_from_axis_angle(quat_rotate(quat_inv(qa), axis1), ac_at0)
    # first bend (r0, r1), then aim (r2): in local terms r2 multiplies before r0
    return quat_mul(la, quat_mul(r2, r0)), quat_mul(lb, r1)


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
        rot[:, a], rot[:, b] = two_joint_ik(gpos[:, a], gpos[:, b], gpos[:, c], grot[:, a], grot[:, b],
                                            rot[:, a], rot[:, b], goal)
        new_gb = quat_mul(quat_mul(grot[:, parents[a]], rot[:, a]), rot[:, b])
        rot[:, c] = quat_mul(quat_inv(new_gb), grot[:, c])  # the foot keeps its world rotation
        grot, gpos = forward_kinematics(parents, rot, pos)
    return rot
