"""Rotation math as small functions that broadcast over leading dimensions.

Quaternions are (w, x, y, z), matrices act on column vectors, angles are radians
unless a name says degrees. Every function works for float32 and float64 tensors.
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor
_AXES = {"X": 0, "Y": 1, "Z": 2}


def normalize(v: Tensor, eps: float = 1e-12) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_inv(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v by unit quaternions q (the two-cross-product form)."""
    u = q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + q[..., :1] * t + torch.cross(u, t, dim=-1)


def quat_from_axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    half = angle[..., None] / 2.0
    return torch.cat([torch.cos(half), torch.sin(half) * normalize(axis)], dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    w, x, y, z = normalize(q).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: Tensor) -> Tensor:
    """Shepperd's method: pick the largest of the four candidates for stability."""
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
        torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
        torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
        torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
    ], dim=-2)
    diag = torch.stack([m00 + m11 + m22, m00, m11, m22], -1)
    best = diag.argmax(-1, keepdim=True)[..., None].expand(diag.shape + (4,))[..., :1, :]
    q = torch.gather(cands, -2, best).squeeze(-2)
    q = normalize(q)
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0).to(q)


def quat_slerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    """Shortest-arc spherical interpolation; t broadcasts against a[..., 0]."""
    dot = (a * b).sum(-1, keepdim=True)
    b = torch.where(dot < 0, -b, b)
    dot = dot.abs().clamp(max=1.0)
    t = t[..., None]
    theta = torch.acos(dot)
    sin = torch.sin(theta)
    near = sin < 1e-6
    wa = torch.where(near, 1 - t, torch.sin((1 - t) * theta) / torch.where(near, 1.0, sin))
    wb = torch.where(near, t, torch.sin(t * theta) / torch.where(near, 1.0, sin))
    return normalize(wa * a + wb * b)


def largest_turn(q: Tensor) -> float:
    """The largest rotation, in radians, of any joint from one frame to the next of local
    rotations (F, J, 4): a flip or a pop shows as one."""
    return float((2 * torch.acos((q[1:] * q[:-1]).sum(-1).abs().clamp(max=1.0))).max())


def _axis_matrix(axis: int, angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {
        0: [o, z, z, z, c, -s, z, s, c],
        1: [c, z, s, z, o, z, -s, z, c],
        2: [c, -s, z, s, c, z, z, z, o],
    }[axis]
    return torch.stack(rows, -1).reshape(angle.shape + (3, 3))


def euler_to_matrix(angles: Tensor, order: str) -> Tensor:
    """Intrinsic Euler angles, applied in the order written (BVH: 'ZXY' is Rz @ Rx @ Ry)."""
    m = _axis_matrix(_AXES[order[0]], angles[..., 0])
    for k in (1, 2):
        m = m @ _axis_matrix(_AXES[order[k]], angles[..., k])
    return m


def matrix_to_euler(m: Tensor, order: str) -> Tensor:
    """Inverse of euler_to_matrix for Tait-Bryan orders (three distinct axes)."""
    i, j, k = (_AXES[a] for a in order)
    cyclic = (j - i) % 3 == 1
    sign = 1.0 if cyclic else -1.0
    b = torch.asin((sign * m[..., i, k]).clamp(-1.0, 1.0))
    a = torch.atan2(-sign * m[..., j, k], m[..., k, k])
    c = torch.atan2(-sign * m[..., i, j], m[..., i, i])
    return torch.stack([a, b, c], -1)


def matrix_to_sixd(m: Tensor) -> Tensor:
    """The first two columns (Zhou et al. 2019): continuous, unlike Euler angles."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def sixd_to_matrix(d: Tensor) -> Tensor:
    """Gram-Schmidt back to a rotation matrix."""
    a = normalize(d[..., :3])
    b = normalize(d[..., 3:] - (a * d[..., 3:]).sum(-1, keepdim=True) * a)
    return torch.stack([a, b, torch.cross(a, b, dim=-1)], dim=-1)


def yaw_quat(heading: Tensor) -> Tensor:
    """Rotation about +Y by heading (0 faces +Z)."""
    axis = torch.zeros(heading.shape + (3,), dtype=heading.dtype, device=heading.device)
    axis[..., 1] = 1.0
    return quat_from_axis_angle(axis, heading)


def quat_between(a: Tensor, b: Tensor) -> Tensor:
    """The shortest-arc rotation taking direction a to direction b (a half-turn about an
    axis perpendicular to a where they are opposite)."""
    a, b = normalize(a), normalize(b)
    w = 1.0 + (a * b).sum(-1, keepdim=True)
    xyz = torch.cross(a, b, dim=-1)
    # opposite: any axis perpendicular to a
    alt = torch.cross(a, torch.zeros_like(a).index_fill_(-1, torch.tensor([0]), 1.0), dim=-1)
    alt = torch.where(alt.norm(dim=-1, keepdim=True) < 1e-6,
                      torch.cross(a, torch.zeros_like(a).index_fill_(-1, torch.tensor([1]), 1.0), dim=-1), alt)
    opposite = w < 1e-9
    q = torch.cat([torch.where(opposite, torch.zeros_like(w), w), torch.where(opposite, normalize(alt), xyz)], -1)
    return normalize(q)
