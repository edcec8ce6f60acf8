"""One avatar's arithmetic of a tick, compiled (numba) and run over the controller's rows.

These are PFNN's run-time steps around the network: build the input from the trajectory
(history, prediction and desire blended), then move the root, the phase, the predicted
trajectory and the pose by the output. Per avatar they are a few hundred flops, which as
array operations would each pay a call and a pass over memory (docs/history/performance.md). The
kernels take the controller's state in named groups (Trajectory, Pose, Controls,
Steering, SpeedLoop, FootLocks) and the layouts' columns by name; a helper that branches reads
its groups' arrays into locals first, outside its branches (numba counts references to an
array taken from a tuple inside a branch, an atomic pair per row that cost more than the
arithmetic: docs/history/performance.md). Each kernel runs rows lo..hi;
each row's result depends only on its own inputs, so an avatar's bits never depend on its
batch, nor on how vinn/runtime/rows.py cuts it between the cores.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..data.features import run_share

TWO_PI = 2 * math.pi


class Trajectory(NamedTuple):
    """Each avatar's root and trajectory window (eq. 5's inputs), the controller's units."""

    root: np.ndarray  # (n, 2) x, z
    heading: np.ndarray  # (n,)
    gait: np.ndarray  # (n, G) now
    hist_pos: np.ndarray  # (n, H, 2) the past samples, oldest first
    hist_dir: np.ndarray  # (n, H, 2)
    hist_gait: np.ndarray  # (n, H, G)
    fut_pos: np.ndarray  # (n, K, 2) the network's last prediction, world
    fut_dir: np.ndarray  # (n, K, 2)


class Pose(NamedTuple):
    """Each avatar's pose as the network gave it, in its root's frame, and its phase."""

    jpos: np.ndarray  # (n, J, 3)
    jvel: np.ndarray  # (n, J, 3)
    phase: np.ndarray  # (n,)


class Controls(NamedTuple):
    """What each avatar is asked for (Controller.set_controls), and its take code."""

    vel: np.ndarray  # (n, 2) the ground velocity it goes for now (steer), units per frame
    face: np.ndarray  # (n,) the facing it goes for now (steer)
    slower: np.ndarray  # (n,) frames since steer last slowed vel (the speed loop's brake acts after)
    facing: np.ndarray  # (n,)
    facing_set: np.ndarray  # (n,) bool: else it faces where it goes
    traj: np.ndarray  # (n, K, 2) a desired future path, world
    traj_set: np.ndarray  # (n,) bool
    gait_target: np.ndarray  # (n, G)
    gait_auto: np.ndarray  # (n,) bool: the gait follows the intensity, not gait_target
    style: np.ndarray  # (n, S)
    gesture: np.ndarray  # (n, gesture channels)
    code: np.ndarray  # (n, code width)
    pin_set: np.ndarray  # (n,) bool: pinned this frame (a simulator's person it follows)


class Steering(NamedTuple):
    """What steer turns into each avatar's vel and face: the commanded velocity, or a goal."""

    vel_cmd: np.ndarray  # (n, 2) as commanded, units per frame
    goal: np.ndarray  # (n, 2) world, units
    goal_set: np.ndarray  # (n,) bool
    goal_speed: np.ndarray  # (n,) the speed it walks there at, units per frame
    goal_facing: np.ndarray  # (n,) radians, to end in
    goal_facing_set: np.ndarray  # (n,) bool
    goal_done: np.ndarray  # (n,) bool: arrived, stands until the goal moves away
    travel: np.ndarray  # (n, 2) the root's move per frame lately (the direction loop's)
    face_give: np.ndarray  # (n,) radians the facing gives way towards the travel (the direction loop's)
    settle: np.ndarray  # (n,) frames since the last new command (the speed loop's)


class Steer(NamedTuple):
    """steer's constants (ControllerConfig), in skeleton units and frames."""

    accel: float  # most gain of speed a frame
    slow: float  # most loss of speed a frame
    turn: float  # most change of the velocity's direction a frame, radians
    reverse: float  # the cosine of the angle off the velocity from which a command is a reversal
    decel: float  # a goal's approach: v = sqrt(2 decel d)
    lead: float  # frames: the body moves on this long at its speed after its command reaches 0
    min_speed: float  # the last steps' speed
    radius: float  # at a goal within this
    release: float  # an arrived avatar walks again once its goal is this far
    face_radius: float  # a goal's facing is taken up within this
    side: float  # radians: facing off the direction of travel, walking
    run_side: float  # and faster than walk_speed
    back: float  # from this far off (backwards), up to back_speed
    walk_speed: float
    back_speed: float
    settled: int  # frames of a command after which a diagonal behind is walked straight back


class SpeedLoop(NamedTuple):
    """The speed loop's state per avatar (_speed_row)."""

    move_avg: np.ndarray  # (n, 2) the root's move per frame, averaged over the loop's window
    settle: np.ndarray  # (n,) frames since the last new command
    speed_gain: np.ndarray  # (n,) on the desired path's speed
    intensity: np.ndarray  # (n,) 0 stand, 1 walk, 2 run
    run_shift: np.ndarray  # (n,) added to a run's share (features.run_share) where it runs too fast or slow
    speed_cmd: np.ndarray  # (n,) the last commanded speed
    natural: np.ndarray  # (n, 2) the style's walk and run speeds
    travel: np.ndarray  # (n, 2) the root's move per frame, averaged over the loop's window
    dir_fix: np.ndarray  # (n,) radians the desired path is turned by, so that travel meets it
    face_give: np.ndarray  # (n,) radians the facing gives way towards the travel, where that is not enough
    stride: np.ndarray  # (n,) the root's move per frame times this (the feet held by frame_pose's locks)
    net_speed: np.ndarray  # (n,) the network's own root speed (before stride and brake), averaged over brake_frames
    brake: np.ndarray  # (n,) at most this stride, so that the body is no faster than its command (brake_margin)


class XCols(NamedTuple):
    """The first column of each group of the network's input x."""

    traj_pos: int
    traj_dir: int
    gait: int
    style: int
    joint_pos: int
    joint_vel: int
    gesture: int
    code: int


class YCols(NamedTuple):
    """The first column of each group of the network's output y."""

    root: int
    phase: int
    contacts: int
    traj_pos: int
    traj_dir: int
    joint_pos: int
    joint_vel: int


class Window(NamedTuple):
    """The trajectory window's constants (FeatureConfig.window)."""

    past: np.ndarray  # (kp,) the history's samples that go in
    fut_offsets: np.ndarray  # (K,) frames ahead
    sp: np.ndarray  # (K,) the blend towards the desired path: positions (ControllerConfig.bias_pos)
    sd: np.ndarray  # (K,) and directions
    pred_idx: np.ndarray  # (K,) each future sample's index in the network's prediction


class Settings(NamedTuple):
    """The tick's constants (ControllerConfig and the model's statistics)."""

    ramp_index: np.ndarray  # the stand, walk and run columns of a gait
    jog: np.ndarray  # a run's jog speeds (units per frame) and share (features.run_share)
    gait_blend: float  # per frame, the gait towards its target
    gesture_idle: float  # a standing avatar's gestures that are off go in at -this
    stand_hold: float  # a standing avatar's contacts are at least this times its stand weight
    pose_blend: float  # PFNN's lerp(previous pose moved, prediction)
    metres: float  # per unit
    x_mean: np.ndarray  # (n_in,)
    x_scale: np.ndarray  # (n_in,) 1 / std
    loop: np.ndarray  # the loops: rate, intensity rate, window, settle frames, lowest and highest gain,
    #                   direction rate, largest direction fix (radians), direction window, the error
    #                   the facing gives way for (radians), the run share's rate and its lowest,
    #                   the stride's rate, lowest and highest, the facing's give-way rate,
    #                   the cosine of the angle off the asked direction within which the stride
    #                   acts, the brake's margin, its slack (units per frame) and its floor,
    #                   the stride's ease back to 1 after a new command, the brake's window,
    #                   its let-go rate, a walk's cap and the gain up to which it holds
    pin: np.ndarray  # a pin's pull: the share of the distance taken a frame, the most a frame


@njit(cache=True, nogil=True)
def inputs(lo, hi, x, tr, pose, c, sl, win, xc, k):
    """Fill x (n, n_in), normalised by the training statistics, and move each gait a step
    towards its target: the set one, or the blend the avatar's intensity asks for
    (0 stand, 1 walk, 2 run, linear between; the speed loop moves it, _speed_row).
    The speed loop's gain scales the desired path's speed. A gesture channel that is off
    (0) goes in as -gesture_idle times the stand weight: the capture stands idle for only
    moments between gestures, and at 0 a standing avatar raises a hand unasked after a few
    seconds; held a little past off it stands idle (walking, where the capture's 0 is
    plenty, is left alone). tr: Trajectory, pose: Pose, c: Controls, sl: SpeedLoop,
    win: Window, xc: XCols, k: Settings."""
    past, fut_offsets, sp, sd = win.past, win.fut_offsets, win.sp, win.sd
    gait, root, heading, vel, gain = tr.gait, tr.root, tr.heading, c.vel, sl.speed_gain
    ramp_index = k.ramp_index
    kp, kf, g_n = len(past), len(fut_offsets), gait.shape[1]
    target = np.empty(g_n)
    for i in range(lo, hi):
        vx, vz = vel[i, 0], vel[i, 1]
        if c.gait_auto[i]:
            w = min(max(sl.intensity[i], 0.0), 2.0)
            target[:] = 0
            target[ramp_index[0]] = max(0.0, 1.0 - w)
            target[ramp_index[1]] = max(0.0, 1.0 - abs(w - 1.0))
            target[ramp_index[2]] = max(0.0, w - 1.0)
        else:
            target[:] = c.gait_target[i]
        run = target[ramp_index[2]]
        if run > 0.0 and k.jog[2] < 1.0:  # a run goes in as training labelled one of this speed
            if c.traj_set[i]:
                want = math.sqrt((c.traj[i, kf - 1, 0] - root[i, 0]) ** 2 + (c.traj[i, kf - 1, 1] - root[i, 1]) ** 2) \
                    / fut_offsets[kf - 1]
            else:
                want = math.sqrt(vx * vx + vz * vz)
            base = run_share(want, k.jog)
            share = min(max(base + sl.run_shift[i], k.loop[11]), 1.0)
            sl.run_shift[i] = share - base  # no winding up past the share's bounds
            target[ramp_index[1]] += run * (1.0 - share)
            target[ramp_index[2]] = run * share
        fs, fc = math.sin(c.face[i]), math.cos(c.face[i])
        fs_fix, fc_fix = math.sin(sl.dir_fix[i]), math.cos(sl.dir_fix[i])  # the direction loop's turn
        hc, hs = math.cos(heading[i]), math.sin(heading[i])
        rx, rz = root[i, 0], root[i, 1]
        for g in range(g_n):
            gait[i, g] += (target[g] - gait[i, g]) * k.gait_blend
        for p in range(kp + kf):
            if p < kp:  # the past, from the history
                h = past[p]
                px, pz = tr.hist_pos[i, h, 0], tr.hist_pos[i, h, 1]
                dx, dz = tr.hist_dir[i, h, 0], tr.hist_dir[i, h, 1]
            else:  # the future: the prediction blended towards the desire
                j = p - kp
                if c.traj_set[i]:
                    tx, tz = c.traj[i, j, 0], c.traj[i, j, 1]
                else:
                    tx = rx + (vx * fc_fix + vz * fs_fix) * gain[i] * fut_offsets[j]
                    tz = rz + (vz * fc_fix - vx * fs_fix) * gain[i] * fut_offsets[j]
                px = tr.fut_pos[i, j, 0] + (tx - tr.fut_pos[i, j, 0]) * sp[j]
                pz = tr.fut_pos[i, j, 1] + (tz - tr.fut_pos[i, j, 1]) * sp[j]
                dx = tr.fut_dir[i, j, 0] + (fs - tr.fut_dir[i, j, 0]) * sd[j]
                dz = tr.fut_dir[i, j, 1] + (fc - tr.fut_dir[i, j, 1]) * sd[j]
                norm = max(math.sqrt(dx * dx + dz * dz), 1e-6)
                dx, dz = dx / norm, dz / norm
            px, pz = px - rx, pz - rz
            # into the root's frame: turn by -heading
            x[i, xc.traj_pos + 2 * p], x[i, xc.traj_pos + 2 * p + 1] = hc * px - hs * pz, hc * pz + hs * px
            x[i, xc.traj_dir + 2 * p], x[i, xc.traj_dir + 2 * p + 1] = hc * dx - hs * dz, hc * dz + hs * dx
            for g in range(g_n):
                if p < kp - 1:
                    v = tr.hist_gait[i, past[p], g]
                elif p == kp - 1:
                    v = gait[i, g]
                else:
                    v = gait[i, g] + (target[g] - gait[i, g]) * sp[p - kp]
                x[i, xc.gait + g_n * p + g] = v
        x[i, xc.style:xc.style + c.style.shape[1]] = c.style[i]
        x[i, xc.joint_pos:xc.joint_pos + pose.jpos[i].size] = pose.jpos[i].ravel()
        x[i, xc.joint_vel:xc.joint_vel + pose.jvel[i].size] = pose.jvel[i].ravel()
        for g in range(c.gesture.shape[1]):  # gestures are made standing: on as far as it stands
            v = c.gesture[i, g]
            x[i, xc.gesture + g] = v * gait[i, ramp_index[0]] if v > 0.0 else \
                (v if v < 0.0 else -k.gesture_idle * gait[i, ramp_index[0]])
        x[i, xc.code:xc.code + c.code.shape[1]] = c.code[i]
        for q in range(x.shape[1]):
            x[i, q] = (x[i, q] - k.x_mean[q]) * k.x_scale[q]  # x_scale = 1 / std: a product, not a division


@njit(cache=True, nogil=True, inline="always")
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@njit(cache=True, nogil=True)
def steer(lo, hi, tr, c, g, k):
    """Each avatar's velocity and facing for this frame, as a person would take them up.

    A goal asks for the speed that stops there (v = sqrt(2 decel d), d less the distance
    the body moves on at its speed after the command ends, and no slower than min_speed),
    and, once there, none until the goal moves away: no creep.
    The velocity goes towards what is asked at most `accel` a frame in speed and `turn` in
    direction, and a reversal slows down first: a stop from a run takes a person's
    distance, not the network's half second. The facing is the one asked for where the
    capture holds that offset from the direction of travel (diagonals to `side`,
    backwards from `back` at walking speeds); elsewhere the body turns no further from it
    than the nearest offset the capture holds: `side`, or `back` for a diagonal behind, and
    straight backwards once the command has lasted `settled` frames (the capture backs up
    straight; at 165-173 degrees off, the network backed up 16 to 33 % short). A goal's
    steps, and a simulator's corrections, whose speed keeps changing, stay at `back`: turned
    further, a pedestrian stepped about where it should stand. tr: Trajectory,
    c: Controls, g: Steering, k: Steer."""
    root, heading = tr.root, tr.heading
    for i in range(lo, hi):
        cx, cz = g.vel_cmd[i, 0], g.vel_cmd[i, 1]
        want, want_set = c.facing[i], c.facing_set[i]
        if g.goal_set[i]:
            dx, dz = g.goal[i, 0] - root[i, 0], g.goal[i, 1] - root[i, 1]
            d = math.sqrt(dx * dx + dz * dz)
            if g.goal_done[i] and d > k.release:
                g.goal_done[i] = False
            lead = k.lead * math.sqrt(g.travel[i, 0] * g.travel[i, 0] + g.travel[i, 1] * g.travel[i, 1])
            if not g.goal_done[i] and d < k.radius + lead:
                g.goal_done[i] = True
            s = 0.0 if g.goal_done[i] else min(g.goal_speed[i], max(k.min_speed,
                                                                     math.sqrt(2 * k.decel * max(d - lead, 0.0))))
            cx, cz = (dx / d * s, dz / d * s) if d > 1e-6 else (0.0, 0.0)
            if g.goal_facing_set[i] and d < k.face_radius:
                want, want_set = g.goal_facing[i], True
        vx, vz = c.vel[i, 0], c.vel[i, 1]
        sp, sc = math.sqrt(vx * vx + vz * vz), math.sqrt(cx * cx + cz * cz)
        if sp < 1e-6:  # from standing: straight off in the asked direction
            ns = min(sc, k.accel)
            ux, uz = (cx / sc, cz / sc) if sc > 1e-9 else (0.0, 0.0)
        elif sc > 1e-9 and vx * cx + vz * cz < k.reverse * sp * sc:  # a reversal: slow down first
            ns, ux, uz = max(sp - k.slow, 0.0), vx / sp, vz / sp
        else:
            ns = sp + min(max(sc - sp, -k.slow), k.accel)
            a = math.atan2(vx, vz)
            if sc > 1e-9:
                a += min(max(_wrap(math.atan2(cx, cz) - a), -k.turn), k.turn)
            ux, uz = math.sin(a), math.cos(a)
        c.slower[i] = 0 if ns < sp - 1e-9 else c.slower[i] + 1
        c.vel[i, 0], c.vel[i, 1] = ux * ns, uz * ns
        if ns < 1e-4:
            c.face[i] = want if want_set else heading[i]
            continue
        travel = math.atan2(ux, uz)
        if not want_set:
            c.face[i] = travel
            continue
        off = _wrap(want - travel)
        a, side = abs(off), k.side if ns <= k.walk_speed else k.run_side
        if a > side and not (ns <= k.back_speed and a >= k.back):
            behind = math.pi if g.settle[i] >= k.settled and not g.goal_set[i] else k.back
            a = behind if (ns <= k.back_speed and a > 0.5 * (side + k.back)) else side
        if g.face_give[i] >= math.pi:  # going the wrong way: face where it must go
            a = 0.0
        elif a < 0.5 * math.pi:  # a person who walks no diagonal this wide turns further
            a = max(a - g.face_give[i], 0.0)
        c.face[i] = travel + (a if off >= 0 else -a)


@njit(cache=True, nogil=True, inline="always")
def _root_move(i, dx, dz, heading, standing, c, sl, loop):
    """This frame's root move of one avatar from the network's (dx, dz, root frame): in the
    root frame and the world, and the share its phase advances by. Standing (no velocity,
    no path), the move fades with the stand weight; moving, it is times the stride, at
    most the brake, and while the command slows the phase slows alike (the legs cycle as
    slowly as the body goes, the planted feet held). An avatar asked to go against its
    facing never moves the wrong way: where its travel is against the asked velocity, the
    move's share against it is dropped (take codes that set off forwards mark time, the
    feet held, and then step back)."""
    vel, traj_set, slower, pin_set, stride, travel = c.vel, c.traj_set, c.slower, c.pin_set, sl.stride, sl.travel
    natural, net_speed, move_avg, brake, gain = sl.natural, sl.net_speed, sl.move_avg, sl.brake, sl.speed_gain
    vx, vz, slow = vel[i, 0], vel[i, 1], 1.0
    if not traj_set[i]:
        b = _brake_row(i, vel, slower, pin_set, natural, net_speed, move_avg, brake, stride, gain, loop)
        if vx == 0.0 and vz == 0.0:
            on, b = min(max(standing, 0.0), 1.0), min(b, 1.0)
            keep, slow = (1.0 - on) * b, b + (1.0 - b) * on
            dx, dz = dx * keep, dz * keep
        else:  # the speed loop's stride: the network's own speeds end somewhere
            s = min(stride[i], b)
            dx, dz = dx * s, dz * s
            if slower[i] < loop[2]:
                slow = min(b / stride[i], 1.0)
    oc, os_ = math.cos(heading), math.sin(heading)
    mx, mz = oc * dx + os_ * dz, oc * dz - os_ * dx
    along, w2 = mx * vx + mz * vz, vx * vx + vz * vz
    if not traj_set[i] and along < 0.0 and w2 > 1e-12 and vx * os_ + vz * oc < 0.0 and \
            travel[i, 0] * vx + travel[i, 1] * vz < 0.0:
        mx, mz = mx - along * vx / w2, mz - along * vz / w2
        dx, dz = oc * mx - os_ * mz, os_ * mx + oc * mz
    return dx, dz, mx, mz, slow


@njit(cache=True, nogil=True)
def advance(lo, hi, y, tr, pose, c, sl, win, yc, k, world, root_m, contacts, crossed):
    """Apply the output y (raw): root, heading and phase move; the predicted trajectory and
    the pose are stored for the next input; world and root_m get the joints and the root
    in metres. An avatar told to stand (no velocity, no path) keeps its root in place as
    far as its gait is stand: the network's root drifts a centimetre or
    two a second there, and the body's sway is in the pose, not the root (_root_move).
    Then the speed loop (_speed_row) sees the root's move. tr: Trajectory, pose: Pose, c: Controls,
    sl: SpeedLoop, win: Window, yc: YCols, k: Settings."""
    root, heading, gait, phase = tr.root, tr.heading, tr.gait, pose.phase
    fut_pos, fut_dir, jpos, jvel = tr.fut_pos, tr.fut_dir, pose.jpos, pose.jvel
    hist_pos, hist_dir, hist_gait = tr.hist_pos, tr.hist_dir, tr.hist_gait
    pred_idx, metres, stand, loop, jog = win.pred_idx, k.metres, k.ramp_index[0], k.loop, k.jog
    n_j, n_c, n_h, n_g = jpos.shape[1], contacts.shape[1], hist_pos.shape[1], hist_gait.shape[2]
    for i in range(lo, hi):
        dx, dz, dth = y[i, yc.root], y[i, yc.root + 1], y[i, yc.root + 2]
        own = math.sqrt(dx * dx + dz * dz)
        dx, dz, mx, mz, slow = _root_move(i, dx, dz, heading[i], gait[i, stand], c, sl, loop)
        rx, rz = root[i, 0] + mx, root[i, 1] + mz
        _speed_row(i, mx, mz, own, c, sl, loop, jog)
        root[i, 0], root[i, 1] = rx, rz
        root_m[i, 0], root_m[i, 1], root_m[i, 2] = rx * metres, 0.0, rz * metres
        h = (heading[i] + dth + math.pi) % TWO_PI - math.pi
        heading[i] = h
        dp = min(max(y[i, yc.phase], 0.0), math.pi / 2) * slow
        crossed[i] = math.floor((phase[i] + dp) / math.pi) > math.floor(phase[i] / math.pi)
        phase[i] = (phase[i] + dp) % TWO_PI
        # standing, a foot counts as touching at least this far: a lock it has is held while
        # near (pose.hold), so a stand that marks time on the spot keeps its feet planted
        hold = k.stand_hold * min(max(gait[i, stand], 0.0), 1.0)
        for q in range(n_c):
            contacts[i, q] = max(min(max(y[i, yc.contacts + q], 0.0), 1.0), hold)
        hc, hs = math.cos(h), math.sin(h)
        for j in range(len(pred_idx)):
            q = pred_idx[j]
            tx, tz = y[i, yc.traj_pos + 2 * q], y[i, yc.traj_pos + 2 * q + 1]
            fut_pos[i, j, 0], fut_pos[i, j, 1] = rx + hc * tx + hs * tz, rz + hc * tz - hs * tx
            tx, tz = y[i, yc.traj_dir + 2 * q], y[i, yc.traj_dir + 2 * q + 1]
            fut_dir[i, j, 0], fut_dir[i, j, 1] = hc * tx + hs * tz, hc * tz - hs * tx
        # PFNN's pose blend, lerp(previous pose moved by the predicted velocity, prediction),
        # in the new root frame: the previous pose steps back by the root's move and turns
        tc, ts = math.cos(dth), -math.sin(dth)
        for b in range(n_j):
            vx, vy, vz = y[i, yc.joint_vel + 3 * b], y[i, yc.joint_vel + 3 * b + 1], y[i, yc.joint_vel + 3 * b + 2]
            px, py, pz = jpos[i, b, 0] - dx, jpos[i, b, 1], jpos[i, b, 2] - dz
            mx, my, mz = tc * px + ts * pz + vx, py + vy, tc * pz - ts * px + vz
            nx = mx + (y[i, yc.joint_pos + 3 * b] - mx) * k.pose_blend
            ny = my + (y[i, yc.joint_pos + 3 * b + 1] - my) * k.pose_blend
            nz = mz + (y[i, yc.joint_pos + 3 * b + 2] - mz) * k.pose_blend
            jpos[i, b, 0], jpos[i, b, 1], jpos[i, b, 2] = nx, ny, nz
            jvel[i, b, 0], jvel[i, b, 1], jvel[i, b, 2] = vx, vy, vz
            world[i, b, 0] = (hc * nx + hs * nz + rx) * metres
            world[i, b, 1] = ny * metres
            world[i, b, 2] = (hc * nz - hs * nx + rz) * metres
        for t in range(n_h - 1):  # the history moves on by a frame (element by element: a
            # slice assignment per sample costs numba a view each, most of this kernel's time)
            hist_pos[i, t, 0], hist_pos[i, t, 1] = hist_pos[i, t + 1, 0], hist_pos[i, t + 1, 1]
            hist_dir[i, t, 0], hist_dir[i, t, 1] = hist_dir[i, t + 1, 0], hist_dir[i, t + 1, 1]
            for g in range(n_g):
                hist_gait[i, t, g] = hist_gait[i, t + 1, g]
        hist_pos[i, n_h - 1, 0], hist_pos[i, n_h - 1, 1] = rx, rz
        hist_dir[i, n_h - 1, 0], hist_dir[i, n_h - 1, 1] = hs, hc
        hist_gait[i, n_h - 1] = gait[i]


@njit(cache=True, nogil=True)
def pin(lo, hi, rows, tr, target, k, world, root_m):
    """After advance, the rows (of `rows`) pinned this frame (Controls.pin): the root and
    the whole body with it (the pose is about it; the foot locks then hold planted feet,
    frame_pose) pulled towards the target by a share of the distance, at most a fixed
    amount plus a share of the frame's own step (the network's move, the history's last
    two samples): a walking body takes the pull up in its stride, a standing one would slide."""
    root, hist_pos, fut_pos, metres = tr.root, tr.hist_pos, tr.fut_pos, k.metres
    last = hist_pos.shape[1] - 1
    for r in range(lo, hi):
        i = rows[r]
        sx, sz = hist_pos[i, last, 0] - hist_pos[i, last - 1, 0], hist_pos[i, last, 1] - hist_pos[i, last - 1, 1]
        ex, ez = target[i, 0] - root[i, 0], target[i, 1] - root[i, 1]
        d = math.sqrt(ex * ex + ez * ez)
        if d < 1e-9:
            continue
        take = min(d * k.pin[0], k.pin[1] + k.pin[2] * math.sqrt(sx * sx + sz * sz)) / d
        qx, qz = ex * take, ez * take
        root[i, 0] += qx
        root[i, 1] += qz
        hist_pos[i, last, 0] += qx
        hist_pos[i, last, 1] += qz
        for j in range(fut_pos.shape[1]):
            fut_pos[i, j, 0] += qx
            fut_pos[i, j, 1] += qz
        root_m[i, 0] += qx * metres
        root_m[i, 2] += qz * metres
        for b in range(world.shape[1]):
            world[i, b, 0] += qx * metres
            world[i, b, 2] += qz * metres


@njit(cache=True, nogil=True)
def _speed_row(i, dx, dz, own, c, sl, loop, jog):
    """The speed loop of one avatar whose root moved (dx, dz) this frame.

    The network keeps close to the speeds its gait and style had in the capture and follows
    the desired path's speed only partly (PFNN's blend of its own predicted path with the
    desired one), so integrators act on the relative error of the measured speed (a
    mean over a window of about a stride): a gain on the desired path's speed; below a
    walk, the gait's intensity (0 stand, 1 walk) where the gait follows the speed; above a
    jog's speed, a run's share of run (the rest walk, as training labelled slower runs); and,
    within bounds, the stride the root's move is scaled by (advance), for where the network's
    own speeds end (no walk slower than the capture's, no sprint past its runs) or it follows
    too slowly: the foot locks hold the planted feet, so its steps shorten or lengthen. A
    brake (_brake_row) holds the root's speed to the command's plus a margin: a slowing
    command slows the body with it, where the network, which the capture never showed
    slowing from a run, runs on and then stands in a few frames. None
    integrates for some frames after a new command (speed_settle_frames; the direction
    loop's facing waits settle_frames before it gives way). A
    new command (15 % off the last one) starts the intensity from the avatar's style's
    natural walk and run speeds (natural, skeleton units per frame): stand to walk in
    proportion, then walk up to halfway to the run (or a run's jog speed, if lower), run (2)
    beyond, which goes in as a run of the speed asked (inputs).
    c: Controls, sl: SpeedLoop, loop: Settings.loop, jog: Settings.jog."""
    vel, traj_set, gait_auto = c.vel, c.traj_set, c.gait_auto
    jogs = jog[0] if jog[2] < 1.0 else math.inf  # weights with one label per run know no jog
    move_avg, settle, gain, intensity, run_shift, speed_cmd, natural, travel, dir_fix, face_give, stride, \
        net_speed, _ = sl
    move_avg[i, 0] += (dx - move_avg[i, 0]) / loop[2]
    move_avg[i, 1] += (dz - move_avg[i, 1]) / loop[2]
    net_speed[i] += (own - net_speed[i]) / loop[21]
    settle[i] += 1
    _direction_row(i, dx, dz, vel, traj_set, travel, dir_fix, face_give, settle[i] >= loop[3], loop)
    want = math.sqrt(vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1])
    if abs(want - speed_cmd[i]) > 0.15 * max(speed_cmd[i], 0.1 * natural[i, 0]):
        w, r = natural[i, 0], max(natural[i, 1], natural[i, 0] * 1.01)
        intensity[i] = want / w if want <= w else (1.0 if want <= min(0.5 * (w + r), jogs) else 2.0)
        speed_cmd[i], settle[i], gain[i], run_shift[i] = want, 0, 1.0, 0.0
    if settle[i] < loop[25]:  # the stride eases back to 1 (at once, the root's speed would jump)
        stride[i] = 1.0 + (stride[i] - 1.0) * (1.0 - loop[20])
    if traj_set[i] or want < 1e-3 or settle[i] < loop[25]:
        return
    err = min(max((want - _speed(move_avg, i)) / want, -0.5), 0.5)
    gain[i] = min(max(gain[i] * math.exp(loop[0] * err), loop[4]), loop[5])
    tx, tz = travel[i, 0], travel[i, 1]  # the stride only once the avatar goes where asked
    along = (tx * vel[i, 0] + tz * vel[i, 1]) / max(math.sqrt(tx * tx + tz * tz) * want, 1e-9)
    stride[i] = min(max(stride[i] * math.exp(loop[12] * err), loop[13]), loop[14]) if along > loop[16] else \
        1.0 + (stride[i] - 1.0) * (1.0 - loop[12])
    if want > jogs:  # faster than a jog: a run's share of run moves too (the path alone barely
        # moves a run; slower, a named run's label alone came nearer its style's speed than with it)
        run_shift[i] = min(max(run_shift[i] + loop[10] * err, -1.0), 1.0)
    if gait_auto[i] and want < natural[i, 0]:  # slower than a walk; a walk-run blend is too abrupt
        intensity[i] = min(max(intensity[i] + loop[1] * err, 0.05), 1.0)


@njit(cache=True, nogil=True, inline="always")
def _speed(move, i):
    """The body's speed as the loops measure it: its mean move's length (progress; a walk
    that sways sideways goes slower than its path's length says)."""
    return math.sqrt(move[i, 0] * move[i, 0] + move[i, 1] * move[i, 1])


@njit(cache=True, nogil=True, inline="always")
def _brake_row(i, vel, slower, pin_set, natural, net_speed, move_avg, brake, stride, gain, loop):
    """The brake on this frame's move (advance), while the command slows and a stride's
    window after: the root's speed held to the command's plus brake_margin, the network's
    own speed being its mean over brake_frames; steps no shorter than the stride's lowest
    at a run's speed, shorter the slower the command below it, to brake_floor (a stop's last
    steps). After, it lets go gradually, and at once where the command is above the body's
    speed (setting off again); and at a walk's speeds, where gain, intensity and stride
    all integrate one error and overshoot it in a walk's first seconds, it holds the
    body's mean speed to walk_cap over the command (the phase left alone), unless the gain
    is past walk_cap_gain: a network pushed that hard surges, and clipping its surges
    starves its mean."""
    want, speed = math.sqrt(vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1]), _speed(move_avg, i)
    if slower[i] < loop[2] or want < 1e-3:
        floor = max(loop[13] * min(want / max(natural[i, 1], 1e-6), 1.0), loop[19])
        b = min(max((want * (1.0 + loop[17]) + loop[18]) / max(net_speed[i], 1e-6), floor), loop[14])
    elif want > speed:
        b = loop[14]
    else:
        b = min(brake[i] * (1.0 + loop[22]), loop[14])
        # a walk's overshoot; not where the avatar follows a pinned person, whose position it
        # must catch up with after the simulator moves it (a cap there left it a metre behind)
        if want <= natural[i, 0] and gain[i] <= loop[24] and not pin_set[i]:
            now = min(stride[i], brake[i])
            b = min(b, max(want * (1.0 + loop[23]) * now / max(speed, 1e-6), loop[13]))
    brake[i] = b
    return b


@njit(cache=True, nogil=True, inline="always")
def _direction_row(i, dx, dz, vel, traj_set, travel, dir_fix, face_give, settled, loop):
    """The direction loop: the network walks nearer its facing than a diagonal or a side
    step asks (the capture has few), so the desired path is turned by an integral of the
    angle between the asked direction and the root's travel (averaged over loop[8]
    frames), at most loop[7] either way; it fades out while the avatar stands or turns
    round. Where the turn is at its most and the travel still falls short (a take code
    of someone who walks no diagonal), the facing gives way towards the travel instead
    (face_give, steer): the direction is met, the body turns no further than it must."""
    travel[i, 0] += (dx - travel[i, 0]) / loop[8]
    travel[i, 1] += (dz - travel[i, 1]) / loop[8]
    want = math.sqrt(vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1])
    moved = math.sqrt(travel[i, 0] * travel[i, 0] + travel[i, 1] * travel[i, 1])
    if traj_set[i] or want < 1e-3 or moved < 0.25 * want:
        dir_fix[i] *= 0.95
        face_give[i] = 0.0 if want < 1e-3 else face_give[i]
        return
    err = _wrap(math.atan2(vel[i, 0], vel[i, 1]) - math.atan2(travel[i, 0], travel[i, 1]))
    if abs(err) > 0.5 * math.pi:  # turning round or reversing: the path itself leads the way,
        dir_fix[i] *= 0.95  # and if it still goes the wrong way once settled, the facing gives way whole
        if settled:
            face_give[i] = min(face_give[i] + loop[15] * abs(err), math.pi)
        return
    dir_fix[i] = min(max(dir_fix[i] + loop[6] * err, -loop[7]), loop[7])
    if abs(dir_fix[i]) >= 0.95 * loop[7] and abs(err) > loop[9] and settled:
        face_give[i] = min(face_give[i] + loop[15] * abs(err), math.pi)
    elif abs(dir_fix[i]) < 0.8 * loop[7] and face_give[i] < 0.5 * math.pi:  # the path's turn is
        # enough again: the facing comes back (a full give-way holds until the avatar stops)
        face_give[i] = max(face_give[i] - 0.2 * loop[15] * loop[9], 0.0)
