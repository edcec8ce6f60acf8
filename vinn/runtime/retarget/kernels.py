"""The retargeting's per-row solve, compiled (numba): the source's world rotations onto the rig's
joints, its legs by two-joint IK onto the source's ankles, its toes held where they touched down
(solve.py builds the constants, RigKernel, once per rig)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..pose import fk_row, hold, qinv, qmul, qrot, turn_foot, two_joint, vsub


class RigKernel(NamedTuple):
    """A retargeter's constants (vinn/runtime/retarget/solve.py), as retarget_rows reads them: the
    source's skeleton, the rig's, and how one maps onto the other."""

    s_parents: np.ndarray  # (Js,) the source's parents
    s_offsets: np.ndarray  # (Js, 3)
    t_parents: np.ndarray  # (Jt,) the rig's parents (parents first)
    t_offsets: np.ndarray  # (Jt, 3) its rest translations
    source_of: np.ndarray  # (Jt,) the source joint each rig joint follows, -1: none (kept at rest)
    offset_q: np.ndarray  # (Jt, 4) a followed joint's constant R_source^-1 . R_rig
    rest_q: np.ndarray  # (Jt, 4) the rig's rest local rotations
    w: np.ndarray  # (4,) the rig's world -> the source's
    above_hips: np.ndarray  # the rig's joints above its hips, root first
    hips: np.ndarray  # (2,) the hips: the rig's, the source's
    legs: np.ndarray  # (2, 4) per leg: the rig's hip, knee and ankle, the source's ankle
    toes: np.ndarray  # (2, 2) per leg: the rig's toe and the contacts' column of the source's, -1: none
    foot_of: np.ndarray  # (Jt,) the leg whose ankle a joint is (or is under), -1: none
    place: np.ndarray  # (4,) scale, IK slack, frames a toe lock fades in, the most it may turn a foot (radians)


class RigLocks(NamedTuple):
    """A rig's toe locks (retarget_rows): a row per avatar of a tick, or one for a clip's
    frames in order."""

    toe_lock: np.ndarray  # (n, 2, 3) where a toe touched down: the rig's units, the source's world
    toe_weight: np.ndarray  # (n, 2) each lock's weight, fading in and out
    toe_on: np.ndarray  # (n, 2) bool: in contact at the last frame
    foot_ik: np.ndarray  # (n,) bool: whether the source's feet are locked at all


@njit(cache=True, nogil=True, inline="always")
def _row(a, j):
    return (a[j, 0], a[j, 1], a[j, 2], a[j, 3])


@njit(cache=True, nogil=True, inline="always")
def _set(a, j, v):
    for k in range(len(v)):
        a[j, k] = v[k]


@njit(cache=True, nogil=True, inline="always")
def _placed(rig, v):
    """A source world point (its units) on the rig: scaled about the origin, so that the
    source's ground is the rig's y = 0 whatever height the rig's rest pose stood at."""
    s = rig.place[0]
    return (v[0] * s, v[1] * s, v[2] * s)


@njit(cache=True, nogil=True)
def _rig_positions(rig, g, off, p):
    """The rig's global positions p (the source's world) from global rotations g."""
    w = (rig.w[0], rig.w[1], rig.w[2], rig.w[3])
    for j in range(g.shape[0]):
        par = rig.t_parents[j]
        v = qrot(w if par < 0 else _row(g, par), off[j])
        _set(p, j, v if par < 0 else (p[par, 0] + v[0], p[par, 1] + v[1], p[par, 2] + v[2]))


@njit(cache=True, nogil=True)
def _hold_toes(rig, contacts, locks, k, g, p):
    """The rig's toes held where they touched down (locks row k), each by turning its foot
    about the ankle, as frame_pose holds the model's: a foot of other proportions than the
    source's cannot keep both its ankle and its toe on the source's, and the ankle follows
    the source's. The turn, not the goal, fades with the lock's weight, and is at most
    place[3]: a toe far from its lock as the contact ends then lets go as smoothly as it
    touched down. Returns whether a foot turned."""
    turned = False
    for leg in range(rig.toes.shape[0]):
        t, col = rig.toes[leg, 0], rig.toes[leg, 1]
        if t < 0 or col < 0:
            continue
        w = hold(contacts[col], locks.toe_on[k], locks.toe_weight[k], locks.toe_lock[k], leg, p[t],
                  rig.place[2], 0.0)  # a rig's toe lets go at 0.5, as before: held longer, it did not slide less
        if w > 0:
            ok, q = turn_foot(p[rig.legs[leg, 2]], p[t], locks.toe_lock[k, leg], rig.place[3], w)
            if ok:
                for j in range(g.shape[0]):  # the foot and all below it
                    if rig.foot_of[j] == leg:
                        _set(g, j, qmul(q, _row(g, j)))
                turned = True
    return turned


@njit(cache=True, nogil=True)
def _retarget_row(rig, rot, root, contacts, locks, k, local, off, pos, sg, sp, g, lr, p):
    """One frame of retarget_rows."""
    w = (rig.w[0], rig.w[1], rig.w[2], rig.w[3])
    fk_row(rot, root, rig.s_offsets, rig.s_parents, sg, sp)
    # world rotations in the source's world: a followed joint the source's change from its
    # reference on the rig's rest, the others at rest under their parents
    for j in range(g.shape[0]):
        s, par = rig.source_of[j], rig.t_parents[j]
        q = qmul(_row(sg, s), _row(rig.offset_q, j)) if s >= 0 else \
            qmul(w if par < 0 else _row(g, par), _row(rig.rest_q, j))
        _set(g, j, q)
    # the hips' translation puts them where the source's are, placed, through any joints above
    off[:] = rig.t_offsets
    pg, pp = w, (0.0, 0.0, 0.0)
    for j in rig.above_hips:
        v = qrot(pg, off[j])
        pp, pg = (pp[0] + v[0], pp[1] + v[1], pp[2] + v[2]), _row(g, j)
    h = _placed(rig, sp[rig.hips[1]])
    _set(off, rig.hips[0], qrot(qinv(pg), vsub(h, pp)))
    _rig_positions(rig, g, off, p)
    for leg in range(rig.legs.shape[0]):
        a, b, c, sc = rig.legs[leg, 0], rig.legs[leg, 1], rig.legs[leg, 2], rig.legs[leg, 3]
        goal = _placed(rig, sp[sc])
        pa = rig.t_parents[a]
        _set(lr, a, qmul(qinv(_row(g, pa)), _row(g, a)))
        _set(lr, b, qmul(qinv(_row(g, a)), _row(g, b)))
        _set(lr, c, qmul(qinv(_row(g, b)), _row(g, c)))
        two_joint(lr, g, p, pa, a, b, c, goal, rig.place[1])
        _set(g, a, qmul(_row(g, pa), _row(lr, a)))
        _set(g, b, qmul(_row(g, a), _row(lr, b)))  # c (the ankle) keeps its world rotation
    _rig_positions(rig, g, off, p)
    if contacts.shape[0] and locks.foot_ik[k] and _hold_toes(rig, contacts, locks, k, g, p):
        _rig_positions(rig, g, off, p)
    wi = qinv(w)
    for j in range(g.shape[0]):
        par = rig.t_parents[j]
        _set(local, j, qmul(wi if par < 0 else qinv(_row(g, par)), _row(g, j)))
        _set(pos, j, qrot(wi, p[j]))


@njit(cache=True, nogil=True)
def retarget_rows(rig, rot, root, contacts, locks, slots, local, off, pos):
    """Source frames (F, Js, 4) local rotations and (F, 3) hips positions (its units) ->
    the rig's local rotations (F, Jt, 4), local translations (F, Jt, 3) and global
    positions (F, Jt, 3), in its units and world: each mapped joint takes the source's
    world-space change from its reference pose, the hips move by the source's scaled,
    and each leg is bent by two-joint IK to put its ankle on the source's, placed alike;
    then, where contacts (F, C) are given (else (F, 0)), the rig's toes are held where
    they touched down, frame i in locks row slots[i] (vinn/runtime/retarget/solve.py)."""
    js, jt = rot.shape[1], rig.t_parents.shape[0]
    sg, sp = np.empty((js, 4)), np.empty((js, 3))
    g, lr, p = np.empty((jt, 4)), np.empty((jt, 4)), np.empty((jt, 3))
    for i in range(rot.shape[0]):
        _retarget_row(rig, rot[i], root[i], contacts[i], locks, slots[i], local[i], off[i], pos[i], sg, sp, g,
                      lr, p)
