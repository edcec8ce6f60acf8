"""One avatar's arithmetic of a tick, compiled (numba) and run over the controller's rows.

These are PFNN's run-time steps around the network: build the input from the trajectory
(history, prediction and desire blended), then move the root, the phase, the predicted
trajectory and the pose by the output. Per avatar they are a few hundred flops; as numpy
they were some 150 array operations a tick, each paying its call and a pass over memory,
which cost nearly as much as the network for small crowds. Each kernel runs rows lo..hi;
each row's result depends only on its own inputs, so an avatar's bits never depend on its
batch, nor on how model/rows.py cuts it between the cores.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .features import gait_row

TWO_PI = 2 * math.pi


@njit(cache=True, nogil=True)
def inputs(lo, hi, x, gait, gait_target, gait_auto, root, heading, vel, gain, facing, facing_set, traj,
           traj_set, fut_pos, fut_dir, hist_pos, hist_dir, hist_gait, style, jpos, jvel, gesture, code, past,
           fut_offsets, sp, sd, cols, gait_blend, ramps, ramp_index, metres_per_s, x_mean, x_std):
    """Fill x (n, n_in), normalised by the training statistics, and move each gait a step
    towards its target: the set one, or the one the speed asks for (features.gait_row).
    cols: first columns of traj_pos, traj_dir, gait, style, joint_pos, joint_vel, gesture,
    code; gain scales the desired path's speed (the speed loop, update_speed);
    metres_per_s turns skeleton units per frame into m/s."""
    kp, kf, g_n = len(past), len(fut_offsets), gait.shape[1]
    target = np.empty(g_n)
    for i in range(lo, hi):
        vx, vz = vel[i, 0], vel[i, 1]
        speed = math.sqrt(vx * vx + vz * vz)
        if gait_auto[i]:
            gait_row(speed * metres_per_s, ramps, ramp_index, -1, target)
        else:
            target[:] = gait_target[i]
        face = facing[i] if facing_set[i] else (math.atan2(vx, vz) if speed > 1e-4 else heading[i])
        fs, fc = math.sin(face), math.cos(face)
        c, s = math.cos(heading[i]), math.sin(heading[i])
        rx, rz = root[i, 0], root[i, 1]
        for g in range(g_n):
            gait[i, g] += (target[g] - gait[i, g]) * gait_blend
        for p in range(kp + kf):
            if p < kp:  # the past, from the history
                h = past[p]
                px, pz, dx, dz = hist_pos[i, h, 0], hist_pos[i, h, 1], hist_dir[i, h, 0], hist_dir[i, h, 1]
            else:  # the future: the prediction blended towards the desire
                j = p - kp
                if traj_set[i]:
                    tx, tz = traj[i, j, 0], traj[i, j, 1]
                else:
                    tx, tz = rx + vx * gain[i] * fut_offsets[j], rz + vz * gain[i] * fut_offsets[j]
                px = fut_pos[i, j, 0] + (tx - fut_pos[i, j, 0]) * sp[j]
                pz = fut_pos[i, j, 1] + (tz - fut_pos[i, j, 1]) * sp[j]
                dx = fut_dir[i, j, 0] + (fs - fut_dir[i, j, 0]) * sd[j]
                dz = fut_dir[i, j, 1] + (fc - fut_dir[i, j, 1]) * sd[j]
                norm = max(math.sqrt(dx * dx + dz * dz), 1e-6)
                dx, dz = dx / norm, dz / norm
            px, pz = px - rx, pz - rz
            # into the root's frame: turn by -heading
            x[i, cols[0] + 2 * p], x[i, cols[0] + 2 * p + 1] = c * px - s * pz, c * pz + s * px
            x[i, cols[1] + 2 * p], x[i, cols[1] + 2 * p + 1] = c * dx - s * dz, c * dz + s * dx
            for g in range(g_n):
                if p < kp - 1:
                    v = hist_gait[i, past[p], g]
                elif p == kp - 1:
                    v = gait[i, g]
                else:
                    v = gait[i, g] + (target[g] - gait[i, g]) * sp[p - kp]
                x[i, cols[2] + g_n * p + g] = v
        x[i, cols[3]:cols[3] + style.shape[1]] = style[i]
        x[i, cols[4]:cols[4] + jpos[i].size] = jpos[i].ravel()
        x[i, cols[5]:cols[5] + jvel[i].size] = jvel[i].ravel()
        x[i, cols[6]:cols[6] + gesture.shape[1]] = gesture[i]
        x[i, cols[7]:cols[7] + code.shape[1]] = code[i]
        for k in range(x.shape[1]):
            x[i, k] = (x[i, k] - x_mean[k]) / x_std[k]


@njit(cache=True, nogil=True)
def advance(lo, hi, y, root, heading, phase, fut_pos, fut_dir, jpos, jvel, hist_pos, hist_dir, hist_gait,
            gait, world, root_m, contacts, crossed, cols, pred_idx, pose_blend, metres):
    """Apply the output y (raw): root, heading and phase move; the predicted trajectory and
    the pose are stored for the next input; world and root_m get the joints and the root
    in metres. cols: first columns of root, phase, contacts, traj_pos, traj_dir,
    joint_pos, joint_vel."""
    n_j, n_c, n_h = jpos.shape[1], contacts.shape[1], hist_pos.shape[1]
    for i in range(lo, hi):
        dx, dz, dth = y[i, cols[0]], y[i, cols[0] + 1], y[i, cols[0] + 2]
        oc, os_ = math.cos(heading[i]), math.sin(heading[i])
        rx, rz = root[i, 0] + oc * dx + os_ * dz, root[i, 1] + oc * dz - os_ * dx
        root[i, 0], root[i, 1] = rx, rz
        root_m[i, 0], root_m[i, 1], root_m[i, 2] = rx * metres, 0.0, rz * metres
        h = (heading[i] + dth + math.pi) % TWO_PI - math.pi
        heading[i] = h
        dp = min(max(y[i, cols[1]], 0.0), math.pi / 2)
        crossed[i] = math.floor((phase[i] + dp) / math.pi) > math.floor(phase[i] / math.pi)
        phase[i] = (phase[i] + dp) % TWO_PI
        for k in range(n_c):
            contacts[i, k] = min(max(y[i, cols[2] + k], 0.0), 1.0)
        c, s = math.cos(h), math.sin(h)
        for j in range(len(pred_idx)):
            q = pred_idx[j]
            tx, tz = y[i, cols[3] + 2 * q], y[i, cols[3] + 2 * q + 1]
            fut_pos[i, j, 0], fut_pos[i, j, 1] = rx + c * tx + s * tz, rz + c * tz - s * tx
            tx, tz = y[i, cols[4] + 2 * q], y[i, cols[4] + 2 * q + 1]
            fut_dir[i, j, 0], fut_dir[i, j, 1] = c * tx + s * tz, c * tz - s * tx
        # PFNN's pose blend, lerp(previous pose moved by the predicted velocity, prediction),
        # in the new root frame: the previous pose steps back by the root's move and turns
        tc, ts = math.cos(dth), -math.sin(dth)
        for b in range(n_j):
            vx, vy, vz = y[i, cols[6] + 3 * b], y[i, cols[6] + 3 * b + 1], y[i, cols[6] + 3 * b + 2]
            px, py, pz = jpos[i, b, 0] - dx, jpos[i, b, 1], jpos[i, b, 2] - dz
            mx, my, mz = tc * px + ts * pz + vx, py + vy, tc * pz - ts * px + vz
            nx = mx + (y[i, cols[5] + 3 * b] - mx) * pose_blend
            ny = my + (y[i, cols[5] + 3 * b + 1] - my) * pose_blend
            nz = mz + (y[i, cols[5] + 3 * b + 2] - mz) * pose_blend
            jpos[i, b, 0], jpos[i, b, 1], jpos[i, b, 2] = nx, ny, nz
            jvel[i, b, 0], jvel[i, b, 1], jvel[i, b, 2] = vx, vy, vz
            world[i, b, 0] = (c * nx + s * nz + rx) * metres
            world[i, b, 1] = ny * metres
            world[i, b, 2] = (c * nz - s * nx + rz) * metres
        for t in range(n_h - 1):  # the history moves on by a frame
            hist_pos[i, t] = hist_pos[i, t + 1]
            hist_dir[i, t] = hist_dir[i, t + 1]
            hist_gait[i, t] = hist_gait[i, t + 1]
        hist_pos[i, n_h - 1, 0], hist_pos[i, n_h - 1, 1] = rx, rz
        hist_dir[i, n_h - 1, 0], hist_dir[i, n_h - 1, 1] = s, c
        hist_gait[i, n_h - 1] = gait[i]


@njit(cache=True, nogil=True)
def sixd_to_quat(lo, hi, sixd, heading, out):
    """out (m, J, 4) from sixd (m, J, 6): Gram-Schmidt, then Shepperd's largest candidate
    (as rotations.sixd_to_matrix and matrix_to_quat); joint 0 turned by heading (m,)."""
    for i in range(lo, hi):
        for b in range(sixd.shape[1]):
            d = sixd[i, b]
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
                hw, hy = math.cos(heading[i] / 2), math.sin(heading[i] / 2)
                w, x, y, z = hw * w - hy * y, hw * x + hy * z, hw * y + hy * w, hw * z - hy * x
            out[i, b, 0], out[i, b, 1], out[i, b, 2], out[i, b, 3] = w, x, y, z


@njit(cache=True, nogil=True)
def update_speed(lo, hi, vel, root_before, root, traj_set, speed_avg, gain, rate, window, lo_gain, hi_gain):
    """The speed loop: the network's stride meets a commanded speed only roughly (PFNN's
    blend of its own predicted path with the desired one), so each avatar's desired path
    is scaled by a gain that integrates the relative error of its measured speed (a mean
    over `window` frames, about a stride)."""
    for i in range(lo, hi):
        dx, dz = root[i, 0] - root_before[i, 0], root[i, 1] - root_before[i, 1]
        speed_avg[i] += (math.sqrt(dx * dx + dz * dz) - speed_avg[i]) / window
        want = math.sqrt(vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1])
        if traj_set[i] or want < 1e-3:
            continue
        g = gain[i] * math.exp(rate * (want - speed_avg[i]) / want)
        gain[i] = min(max(g, lo_gain), hi_gain)


@njit(cache=True, nogil=True)
def forward_kinematics(lo, hi, rot, hips, offsets, parents, out):
    """Joint positions out (m, J, 3) of local rotations rot (m, J, 4, joint 0 in world),
    the hips at hips (m, 3) and the rig's offsets (J, 3): the body the rotations describe."""
    for i in range(lo, hi):
        g = np.empty((rot.shape[1], 4))
        for j in range(rot.shape[1]):
            w, x, y, z = rot[i, j, 0], rot[i, j, 1], rot[i, j, 2], rot[i, j, 3]
            p = parents[j]
            if p < 0:
                g[j, 0], g[j, 1], g[j, 2], g[j, 3] = w, x, y, z
                out[i, j, 0], out[i, j, 1], out[i, j, 2] = hips[i, 0], hips[i, 1], hips[i, 2]
                continue
            pw, px, py, pz = g[p, 0], g[p, 1], g[p, 2], g[p, 3]
            g[j, 0] = pw * w - px * x - py * y - pz * z
            g[j, 1] = pw * x + px * w + py * z - pz * y
            g[j, 2] = pw * y - px * z + py * w + pz * x
            g[j, 3] = pw * z + px * y - py * x + pz * w
            vx, vy, vz = offsets[j, 0], offsets[j, 1], offsets[j, 2]
            tx = 2 * (py * vz - pz * vy)  # v + w t + u x t, t = 2 u x v
            ty = 2 * (pz * vx - px * vz)
            tz = 2 * (px * vy - py * vx)
            out[i, j, 0] = out[i, p, 0] + vx + pw * tx + (py * tz - pz * ty)
            out[i, j, 1] = out[i, p, 1] + vy + pw * ty + (pz * tx - px * tz)
            out[i, j, 2] = out[i, p, 2] + vz + pw * tz + (px * ty - py * tx)
