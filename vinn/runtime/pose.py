"""The frames' pose, compiled (numba) per row: the network's 6-D rotations to quaternions, the
forward kinematics of the body, two-joint IK and the foot locks that hold a contact where it
began. The small quaternion and vector helpers are inlined into every kernel that calls them,
the rig's (retarget/kernels.py) included."""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit


class FootLocks(NamedTuple):
    """Each avatar's foot locks (frame_pose): per leg, heel then toe."""

    foot_lock: np.ndarray  # (n, L, 2, 3) where a contact began
    foot_weight: np.ndarray  # (n, L, 2) each lock's weight, fading in and out
    foot_on: np.ndarray  # (n, L, 2) bool: in contact at the last frame
    foot_ik: np.ndarray  # (n,) bool: whether a row's feet are locked at all


class Body(NamedTuple):
    """The skeleton as frame_pose poses it."""

    offsets: np.ndarray  # (J, 3) metres
    parents: np.ndarray  # (J,)
    legs: np.ndarray  # (L, 4) hip, knee, heel, toe joints
    blend: float  # frames a lock takes to fade in or out
    toe_turn: float  # radians: the most a toe lock turns its foot
    reach: float  # metres: a fading contact lets go of a joint this far from its lock
    stand_reach: float  # and (1 + this) times as far while standing (times the stand weight)
    shown: float  # metres: a held joint this near its lock is sent as touching


@njit(cache=True, nogil=True, inline="always")
def _sixd_row(sixd, heading, out):
    """One row of sixd_to_quat: (J, 6) to (J, 4)."""
    for b in range(sixd.shape[0]):
        d = sixd[b]
        n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        ax, ay, az = d[0] / n, d[1] / n, d[2] / n
        dot = ax * d[3] + ay * d[4] + az * d[5]
        bx, by, bz = d[3] - dot * ax, d[4] - dot * ay, d[5] - dot * az
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # columns a, b, c
        tr = ax + by + cz
        if tr >= ax and tr >= by and tr >= cz:
            w, x, y, z = 1 + tr, bz - cy, cx - az, ay - bx
        elif ax >= by and ax >= cz:
            w, x, y, z = bz - cy, 1 + ax - by - cz, bx + ay, cx + az
        elif by >= cz:
            w, x, y, z = cx - az, bx + ay, 1 - ax + by - cz, cy + bz
        else:
            w, x, y, z = ay - bx, cx + az, cy + bz, 1 - ax - by + cz
        n = math.sqrt(w * w + x * x + y * y + z * z) * (-1.0 if w < 0 else 1.0)
        w, x, y, z = w / n, x / n, y / n, z / n
        if b == 0:  # yaw (hw, 0, hy, 0) times the root joint
            hw, hy = math.cos(heading / 2), math.sin(heading / 2)
            w, x, y, z = hw * w - hy * y, hw * x + hy * z, hw * y + hy * w, hw * z - hy * x
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = w, x, y, z


@njit(cache=True, nogil=True)
def sixd_to_quat(lo, hi, sixd, heading, out):
    """out (m, J, 4) from sixd (m, J, 6): Gram-Schmidt, then Shepperd's largest candidate
    (as rotations.sixd_to_matrix and matrix_to_quat); joint 0 turned by heading (m,)."""
    for i in range(lo, hi):
        _sixd_row(sixd[i], heading[i], out[i])


@njit(cache=True, nogil=True, inline="always")
def qmul(a, b):
    return (a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])


@njit(cache=True, nogil=True, inline="always")
def qinv(q):
    return (q[0], -q[1], -q[2], -q[3])


@njit(cache=True, nogil=True, inline="always")
def qrot(q, v):
    tx = 2 * (q[2] * v[2] - q[3] * v[1])
    ty = 2 * (q[3] * v[0] - q[1] * v[2])
    tz = 2 * (q[1] * v[1] - q[2] * v[0])
    return (v[0] + q[0] * tx + (q[2] * tz - q[3] * ty),
            v[1] + q[0] * ty + (q[3] * tx - q[1] * tz),
            v[2] + q[0] * tz + (q[1] * ty - q[2] * tx))


@njit(cache=True, nogil=True, inline="always")
def vsub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True, nogil=True, inline="always")
def _norm(v):
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return n, (v[0] / max(n, 1e-12), v[1] / max(n, 1e-12), v[2] / max(n, 1e-12))


@njit(cache=True, nogil=True, inline="always")
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, nogil=True, inline="always")
def _angle(u, v):
    _, a = _norm(u)
    _, b = _norm(v)
    return math.acos(min(max(a[0] * b[0] + a[1] * b[1] + a[2] * b[2], -1.0), 1.0))


@njit(cache=True, nogil=True, inline="always")
def _axis_angle(axis, angle):
    s = math.sin(angle / 2)
    return (math.cos(angle / 2), axis[0] * s, axis[1] * s, axis[2] * s)


@njit(cache=True, nogil=True)
def fk_row(rot, hips, offsets, parents, g, p):
    """Global rotations g (J, 4) and positions p (J, 3) of one row (parents come first)."""
    for j in range(rot.shape[0]):
        if parents[j] < 0:
            g[j, 0], g[j, 1], g[j, 2], g[j, 3] = rot[j, 0], rot[j, 1], rot[j, 2], rot[j, 3]
            p[j, 0], p[j, 1], p[j, 2] = hips[0], hips[1], hips[2]
        else:
            _fk_joint(rot, offsets, parents, g, p, j)


@njit(cache=True, nogil=True, inline="always")
def _fk_joint(rot, offsets, parents, g, p, j):
    """One joint of forward kinematics from its parent's global rotation and position."""
    par = parents[j]
    q = qmul(g[par], rot[j])
    g[j, 0], g[j, 1], g[j, 2], g[j, 3] = q
    v = qrot(g[par], offsets[j])
    p[j, 0], p[j, 1], p[j, 2] = p[par, 0] + v[0], p[par, 1] + v[1], p[par, 2] + v[2]


@njit(cache=True, nogil=True)
def two_joint(rot, g, p, pa, a, b, c, target, slack):
    """Orangeduck's two-joint IK: new local rotations of a (hip) and b (knee) so that c
    (ankle) reaches target, bending in the leg's plane, lengths kept; c keeps its world
    rotation. pa is a's parent; the leg stops `slack` short of straight."""
    lab, _ = _norm(vsub(p[b], p[a]))
    lcb, _ = _norm(vsub(p[b], p[c]))
    lat, _ = _norm(vsub(target, p[a]))
    lat = min(max(lat, slack), lab + lcb - slack)
    ca, ba, ta = vsub(p[c], p[a]), vsub(p[b], p[a]), vsub(target, p[a])
    ac_ab0, ba_bc0, ac_at0 = _angle(ca, ba), _angle(vsub(p[a], p[b]), vsub(p[c], p[b])), _angle(ca, ta)
    ac_ab1 = math.acos(min(max((lcb * lcb - lab * lab - lat * lat) / (-2 * lab * lat), -1.0), 1.0))
    ba_bc1 = math.acos(min(max((lat * lat - lab * lab - lcb * lcb) / (-2 * lab * lcb), -1.0), 1.0))
    n0, axis0 = _norm(_cross(ca, ba))
    n1, axis1 = _norm(_cross(ca, ta))
    if n0 < 1e-9:  # a straight leg: no plane to bend in
        return
    r0 = _axis_angle(qrot(qinv(g[a]), axis0), ac_ab1 - ac_ab0)
    r1 = _axis_angle(qrot(qinv(g[b]), axis0), ba_bc1 - ba_bc0)
    r2 = _axis_angle(qrot(qinv(g[a]), axis1), ac_at0) if n1 > 1e-9 else (1.0, 0.0, 0.0, 0.0)
    gc = (g[c, 0], g[c, 1], g[c, 2], g[c, 3])
    la = qmul(rot[a], qmul(r2, r0))  # bend (r0, r1), then aim (r2)
    lb = qmul(rot[b], r1)
    rot[a, 0], rot[a, 1], rot[a, 2], rot[a, 3] = la
    rot[b, 0], rot[b, 1], rot[b, 2], rot[b, 3] = lb
    gb = qmul(qmul(g[pa], la), lb)
    rot[c, 0], rot[c, 1], rot[c, 2], rot[c, 3] = qmul(qinv(gb), gc)


@njit(cache=True, nogil=True, inline="always")
def hold(contact, on, weight, lock, k, at, blend, reach):
    """One foot lock's step (frame_pose, retarget_rows): taken where a contact begins (over
    0.5), at `at` or where a lock still fading out holds the joint, its weight fading in
    over `blend` frames while the contact lasts and out after. A contact lasts until it
    falls under 0.3 (a standing avatar's contacts waver about 0.5 as it shifts its weight,
    and a lock let go each time lifted its heel) or the joint is `reach` from its lock (a
    foot that leaves fast is not held back by the knee)."""
    dx, dy, dz = at[0] - lock[k, 0], at[1] - lock[k, 1], at[2] - lock[k, 2]
    near = dx * dx + dy * dy + dz * dz < reach * reach
    touching = contact > 0.5 or (on[k] and contact > 0.3 and near)
    if touching and not on[k]:  # where the foot is shown: a lock still fading out (a contact
        # that wavered about 0.5) holds it away from `at`, and taking `at` would pop it there
        w = weight[k]
        lock[k, 0], lock[k, 1], lock[k, 2] = at[0] - dx * w, at[1] - dy * w, at[2] - dz * w
    on[k] = touching
    w = weight[k] + (1.0 if touching else -1.0) / blend
    weight[k] = min(max(w, 0.0), 1.0)
    return weight[k]


@njit(cache=True, nogil=True, inline="always")
def _held_contact(contacts, q, on, weight, at, lock, shown):
    """A standing avatar's joint shown where its lock holds it is sent as touching, as far as
    it holds (weight: the lock's times the stand weight): a standing network's contacts waver
    about 0.5 on a planted foot (stand_hold), and a client reading them would hear steps the
    feet do not take. A lock the leg cannot reach is not."""
    dx, dy, dz = at[0] - lock[0], at[1] - lock[1], at[2] - lock[2]
    if on and dx * dx + dy * dy + dz * dz < shown * shown:
        contacts[q] = max(contacts[q], weight)


@njit(cache=True, nogil=True, inline="always")
def _toward(at, lock, w):
    """The goal of a lock of weight w: `at` pulled that far towards it."""
    return (at[0] + (lock[0] - at[0]) * w, at[1] + (lock[1] - at[1]) * w, at[2] + (lock[2] - at[2]) * w)


@njit(cache=True, nogil=True)
def turn_foot(ankle, toe, goal, most=math.pi, part=1.0):
    """The world rotation about the ankle that aims its toe at the goal (a toe lock held by
    turning the foot), by at most `most` radians, `part` of it; and whether there is one."""
    _, u = _norm(vsub(toe, ankle))
    _, v = _norm(vsub(goal, ankle))
    sn, axis = _norm(_cross(u, v))
    if sn > 1e-9:
        return True, _axis_angle(axis, min(math.atan2(sn, u[0] * v[0] + u[1] * v[1] + u[2] * v[2]), most) * part)
    return False, (1.0, 0.0, 0.0, 0.0)


@njit(cache=True, nogil=True, inline="always")
def _pose_row(rot, hips, offsets, parents, contacts, legs, lock, weight, on, blend, toe_turn, reach, shown, standing,
              enabled, g, p):
    """One row of frame_pose's pose: rot (J, 4) corrected in place, positions in p (J, 3)."""
    fk_row(rot, hips, offsets, parents, g, p)
    if not enabled:
        return
    for leg in range(legs.shape[0]):
        a, b, c, t = legs[leg, 0], legs[leg, 1], legs[leg, 2], legs[leg, 3]
        for k in range(2):  # heel, toe
            hold(contacts[2 * leg + k], on[leg], weight[leg], lock[leg], k, p[c if k == 0 else t], blend, reach)
        w = weight[leg, 0]
        if w > 0:
            goal = _toward(p[c], lock[leg, 0], w)
            two_joint(rot, g, p, parents[a], a, b, c, goal, 1e-3)
            for j in (a, b, c, t):  # the leg's chain (legs are hip, knee, heel, toe)
                _fk_joint(rot, offsets, parents, g, p, j)
        w = weight[leg, 1]
        if w > 0 and parents[t] == c:
            # the turn fades with the weight and is bounded, as a rig's toe lock (_hold_toes): a toe
            # far from its lock as a flickering contact ends lets go instead of twisting the foot
            turned, q = turn_foot(p[c], p[t], lock[leg, 1], toe_turn, w)
            if turned:
                lc = qmul(qinv(g[parents[c]]), qmul(q, g[c]))  # the foot turned about the ankle
                rot[c, 0], rot[c, 1], rot[c, 2], rot[c, 3] = lc
                _fk_joint(rot, offsets, parents, g, p, c)
                _fk_joint(rot, offsets, parents, g, p, t)
        for k in range(2):
            _held_contact(contacts, 2 * leg + k, on[leg, k], weight[leg, k] * standing, p[c if k == 0 else t],
                          lock[leg, k], shown)


@njit(cache=True, nogil=True)
def frame_pose(lo, hi, sixd, heading, rot, hips, contacts, standing, feet, body, out):
    """A tick's frames in one pass over the rows: the network's 6-D rotations (m, J, 6) to
    quaternions in rot (as sixd_to_quat), then the forward kinematics of the body from its
    hips (m, 3) into out (m, J, 3), with the feet locked where the network says they touch:
    a heel in contact is held where its contact began (two-joint IK on hip and knee, the
    ankle keeps its world rotation), a toe in contact is held by turning the foot about the
    ankle, both correcting rot. Locks fade in and out over `body.blend` frames so that feet
    never pop; a standing avatar's (standing: (m,) its stand weight) hold further, so that a
    stand that marks time on the spot keeps its feet planted. contacts (m, 2 L): heel then
    toe per leg; feet: FootLocks, body: Body."""
    g = np.empty((rot.shape[1], 4))
    p = np.empty((rot.shape[1], 3))
    for i in range(lo, hi):
        _sixd_row(sixd[i], heading[i], rot[i])
        st = min(max(standing[i], 0.0), 1.0)
        _pose_row(rot[i], hips[i], body.offsets, body.parents, contacts[i], body.legs, feet.foot_lock[i],
                  feet.foot_weight[i], feet.foot_on[i], body.blend, body.toe_turn,
                  body.reach * (1.0 + body.stand_reach * st), body.shown, st, feet.foot_ik[i], g, p)
        out[i] = p
