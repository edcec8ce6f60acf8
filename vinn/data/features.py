"""From BVH capture to the network's x and y vectors (docs/model.md, "Features").

Per clip: resample to 60 fps, character root frame, foot contacts, phase from contacts,
gait weights, trajectory windows (clamped at the clip edges, where the actors stand),
optionally mirrored. All joints are the subtree of `root_joint`; joints above it are
static in the data and left out.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit
from scipy.ndimage import gaussian_filter1d

from ..config import FeatureConfig
from ..motion.clip import Motion
from ..motion.rotations import (
    matrix_to_quat,
    matrix_to_sixd,
    quat_inv,
    quat_mul,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
    yaw_quat,
)
from ..motion.skeleton import Skeleton, forward_kinematics

Tensor = torch.Tensor


# ---------------------------------------------------------------- layout


@dataclass(frozen=True)
class Layout:
    """Named, ordered groups of a flat feature vector."""

    groups: tuple[tuple[str, int], ...]

    @property
    def size(self) -> int:
        return sum(n for _, n in self.groups)

    def slice(self, name: str) -> slice:
        start = 0
        for g, n in self.groups:
            if g == name:
                return slice(start, start + n)
            start += n
        raise KeyError(name)

    def to_list(self) -> list[list]:
        return [[g, n] for g, n in self.groups]


def layouts(cfg: FeatureConfig, joints: int) -> tuple[Layout, Layout]:
    """x and y layouts (docs/model.md, "Features"): the controller and the checkpoint share these."""
    w, f, g = len(cfg.window), len(cfg.future), len(cfg.gaits)
    x = Layout((("traj_pos", 2 * w), ("traj_dir", 2 * w), ("gait", g * w),
                ("style", len(cfg.styles)), ("joint_pos", 3 * joints), ("joint_vel", 3 * joints),
                ("gesture", len(cfg.gestures)), ("code", cfg.take_code)))
    x = Layout(tuple(g for g in x.groups if g[1] or g[0] not in ("gesture", "code")))  # older models
    y = Layout((("root", 3), ("phase", 1), ("contacts", len(cfg.foot_joints)),
                ("traj_pos", 2 * f), ("traj_dir", 2 * f), ("joint_pos", 3 * joints),
                ("joint_vel", 3 * joints), ("joint_rot", 6 * joints)))
    return x, y


# ---------------------------------------------------------------- clip-level steps


def resample(motion: Motion, fps: float) -> Motion:
    """Slerp rotations, lerp translations, onto a grid of 1/fps from the first frame."""
    src_fps = 1.0 / motion.frame_time
    if abs(src_fps - round(src_fps)) < 1e-3:  # files write 1/30 s as 0.0333333
        src_fps = float(round(src_fps))
    if abs(src_fps - fps) < 1e-6:
        return motion
    duration = (motion.frames - 1) / src_fps
    t = torch.arange(int(math.floor(duration * fps + 1e-6)) + 1, dtype=torch.float64) * src_fps / fps
    i0 = t.floor().long().clamp(max=motion.frames - 1)
    i1 = (i0 + 1).clamp(max=motion.frames - 1)
    a = (t - i0)[:, None]
    rot = quat_slerp(motion.rotations[i0], motion.rotations[i1], a.expand(-1, len(motion.skeleton)))
    pos = motion.positions[i0] * (1 - a[..., None]) + motion.positions[i1] * a[..., None]
    return Motion(motion.skeleton, rot, pos, 1.0 / fps, motion.rotation_order, motion.name)


def subtree(skel: Skeleton, root: str) -> list[int]:
    r = skel.index(root)
    keep = [r]
    for j in range(r + 1, len(skel)):
        if skel.parents[j] in keep:
            keep.append(j)
    return keep


def sub_skeleton(skel: Skeleton, root: str) -> Skeleton:
    keep = subtree(skel, root)
    remap = {j: i for i, j in enumerate(keep)}
    return Skeleton(tuple(skel.names[j] for j in keep),
                    tuple(remap.get(skel.parents[j], -1) for j in keep),
                    tuple(skel.offsets[j] for j in keep),
                    {remap[j]: e for j, e in skel.end_sites.items() if j in remap})


def global_pose(motion: Motion, root: str) -> tuple[Skeleton, Tensor, Tensor]:
    """Global rotations and positions of the root joint's subtree."""
    keep = subtree(motion.skeleton, root)
    grot, gpos = forward_kinematics(motion.skeleton.parents, motion.rotations, motion.positions)
    return sub_skeleton(motion.skeleton, root), grot[:, keep], gpos[:, keep]


def _signed_reflections() -> Tensor:
    """The 24 signed permutation matrices of det -1: a rig's local axes, mirrored."""
    import itertools
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = torch.zeros(3, 3, dtype=torch.float64)
            m[range(3), perm] = torch.tensor(signs, dtype=torch.float64)
            if torch.det(m) < 0:
                out.append(m)
    return torch.stack(out)


def mirror_reflections(skel: Skeleton, grot: Tensor, pairs: list[int]) -> Tensor:
    """Per joint, the local reflection S (3 x 3) with R'_j = M R_pair(j) S (M: x -> -x).

    FK puts a child c at R'_j offset_c, and the mirrored pose needs it at M R_pair(j)
    offset_pair(c), so S must carry every child's offset (End Sites too) onto its
    counterpart's: that is read from the skeleton. Only where the offsets leave S open
    (a twist about a bone, a leaf without children) does the data choose, as the S whose
    mirrored rotations come closest to the counterpart's own.
    """
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    cands = _signed_reflections()
    R = quat_to_matrix(grot.to(torch.float64))  # F, J, 3, 3
    offsets = skel.offsets_tensor(torch.float64)
    out = []
    for j, p in enumerate(pairs):
        kids, pkids = skel.children(j), skel.children(p)
        src = [offsets[c] for c in kids] + ([offsets.new_tensor(skel.end_sites[j])] if j in skel.end_sites else [])
        dst = [offsets[pairs[c]] for c in kids] + (
            [offsets.new_tensor(skel.end_sites[p])] if p in skel.end_sites else []
        )
        if len(pkids) != len(kids) or sorted(pairs[c] for c in kids) != sorted(pkids):
            raise ValueError(f"joint {skel.names[j]!r} and its mirror {skel.names[p]!r} have different children")
        cost = torch.zeros(len(cands), dtype=torch.float64)
        if src:
            a, b = torch.stack(src), torch.stack(dst)  # (k, 3)
            cost = ((cands[:, None] @ a[None, :, :, None])[..., 0] - b[None]).norm(dim=-1).max(-1).values
        scale = max(float(torch.stack(src).norm(dim=-1).max()) if src else 0.0, 1e-9)
        fits = cost <= cost.min() + 0.02 * scale  # a rig symmetric to a few per cent of its bones
        data = ((M @ R[:, p, None] @ cands[None]) - R[:, j, None]).square().sum((-1, -2)).mean(0)
        data[~fits] = float("inf")
        out.append(cands[int(data.argmin())])
    return torch.stack(out)


def mirror_pose(grot: Tensor, gpos: Tensor, pairs: list[int], reflections: Tensor) -> tuple[Tensor, Tensor]:
    """Left-right mirror of global rotations and positions across the x = 0 plane."""
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=grot.dtype))
    R = quat_to_matrix(grot[:, pairs])
    Rm = M @ R @ as_reflections(reflections).to(grot.dtype)
    return matrix_to_quat(Rm), gpos[:, pairs] * gpos.new_tensor([-1.0, 1.0, 1.0])


def as_reflections(saved) -> Tensor:
    """(J, 3, 3) from a checkpoint's list; older ones saved only the diagonals (J, 3)."""
    r = torch.as_tensor(saved, dtype=torch.float64)
    return torch.diag_embed(r) if r.dim() == 2 else r


def local_from_global(parents: tuple[int, ...], grot: Tensor) -> Tensor:
    par = torch.tensor([max(p, 0) for p in parents])
    loc = quat_mul(quat_inv(grot[:, par]), grot)
    loc[:, 0] = grot[:, 0]
    return loc


def root_frame(gpos: Tensor, skel: Skeleton, cfg: FeatureConfig) -> tuple[Tensor, Tensor]:
    """Ground projection of the root joint and the smoothed facing angle (0 faces +Z)."""
    l0, r0, l1, r1 = (skel.index(n) for n in cfg.across_joints)
    across = (gpos[:, l0] - gpos[:, r0]) + (gpos[:, l1] - gpos[:, r1])
    forward = torch.cross(across, across.new_tensor([0.0, 1.0, 0.0]).expand_as(across), dim=-1)
    forward = torch.from_numpy(gaussian_filter1d(forward.numpy(), cfg.facing_sigma_frames,
                                                 axis=0, mode="nearest"))
    pos = gpos[:, 0] * gpos.new_tensor([1.0, 0.0, 1.0])
    return pos, torch.atan2(forward[:, 0], forward[:, 2])


def to_root(v: Tensor, heading: Tensor) -> Tensor:
    """World vectors into a root frame of the given heading (rotation about +Y only)."""
    return quat_rotate(yaw_quat(-heading), v)


def _debounce(c: np.ndarray, n: int) -> np.ndarray:
    """Remove runs (of contact or no contact) shorter than n frames."""
    c = c.copy()
    for value in (True, False):
        edges = np.flatnonzero(np.diff(np.r_[~value, c == value, ~value].astype(np.int8)))
        starts, ends = edges[::2], edges[1::2]
        for s, e in zip(starts, ends):
            if e - s < n and s > 0 and e < len(c):
                c[s:e] = not value
    return c


def foot_contacts(gpos: Tensor, skel: Skeleton, cfg: FeatureConfig) -> np.ndarray:
    """Contact per foot joint: near its lowest height in the clip and nearly still."""
    idx = [skel.index(n) for n in cfg.foot_joints]
    p = gpos[:, idx].numpy()
    h = p[..., 1] - np.percentile(p[..., 1], 2, axis=0)
    v = np.linalg.norm(np.gradient(p, axis=0), axis=-1) * cfg.fps
    c = (h < cfg.contact_height) & (v < cfg.contact_speed)
    return np.stack([_debounce(c[:, k], cfg.contact_min_frames) for k in range(c.shape[1])], 1)


def phase_from_contacts(contacts: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Unwrapped phase: 0 (mod 2 pi) at each left touch-down, pi at each right one.

    Linear between touch-downs; before the first, after the last and across long gaps
    (standing) it advances at `standing_phase_rate`.
    """
    F = len(contacts)
    half = contacts.shape[1] // 2
    sides = [contacts[:, :half].any(1), contacts[:, half:].any(1)]
    events = sorted((int(t) + 1, s) for s, c in enumerate(sides)
                    for t in np.flatnonzero(~c[:-1] & c[1:]))
    rate = cfg.standing_phase_rate / cfg.fps
    max_gap = cfg.max_step_seconds * cfg.fps
    anchors: list[tuple[int, float]] = []
    for t, side in events:
        target = math.pi * side
        if anchors:
            pt, pp = anchors[-1]
            if t == pt:
                continue
            lo = pp + (rate * (t - pt) if t - pt > max_gap else 0.5)  # at least a bit of progress
            k = math.ceil((lo - target) / (2 * math.pi))
            anchors.append((t, target + 2 * math.pi * k))
        else:
            anchors.append((t, target))
    if not anchors:
        return np.arange(F) * rate
    ts = np.array([a[0] for a in anchors], dtype=np.float64)
    ps = np.array([a[1] for a in anchors])
    frames = np.arange(F, dtype=np.float64)
    phase = np.interp(frames, ts, ps)
    phase[frames < ts[0]] = ps[0] - rate * (ts[0] - frames[frames < ts[0]])
    phase[frames > ts[-1]] = ps[-1] + rate * (frames[frames > ts[-1]] - ts[-1])
    return phase


def gait_from_speed(speed_mps: np.ndarray, cfg: FeatureConfig, moving_gait: str | None = None) -> np.ndarray:
    """Gait weights (..., gaits) for a speed: stand ramps into `moving_gait`, or into walk
    and then run by speed where no moving gait is given."""
    speed = np.asarray(speed_mps, np.float64)
    out = np.zeros(speed.shape + (len(cfg.gaits),))
    ramps, index = gait_ramps(cfg)
    moving = -1 if moving_gait is None else cfg.gaits.index(moving_gait)
    _gait_rows(speed.reshape(-1), ramps, index, moving, out.reshape(-1, len(cfg.gaits)))
    return out


def gait_ramps(cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """gait_row's settings: the stand, move and run speeds (m/s), a run's jog speeds and
    share (run_share), and the stand, walk and run columns."""
    return (np.array([cfg.stand_speed, cfg.move_speed, cfg.run_speed, *cfg.jog_speeds, cfg.jog_run_share]),
            np.array([cfg.gaits.index(g) for g in ("stand", "walk", "run")], np.int64))


@njit(cache=True)
def gait_row(speed, ramps, index, moving_gait, out) -> None:
    """One row of gait_from_speed: smooth ramps, stand into the moving gait (a column; a
    run as the blend run_share gives its speed), or into walk and then run (-1)."""
    moving = _smoothstep(speed, ramps[0], ramps[1])
    out[:] = 0
    out[index[0]] = 1 - moving
    if moving_gait < 0:
        run = _smoothstep(speed, ramps[2] - 0.25, ramps[2] + 0.25)
        out[index[1]] += moving * (1 - run)
        out[index[2]] += moving * run
    elif moving_gait == index[2]:
        run = run_share(speed, ramps[3:6])
        out[index[1]] += moving * (1 - run)
        out[index[2]] += moving * run
    else:
        out[moving_gait] += moving


@njit(cache=True, nogil=True)
def run_share(speed, jog):
    """The run weight of a run at this speed, the rest walk: jog[2] up to jog[0], rising
    smoothly to 1 at jog[1] (the same in training's labels and a controller's inputs)."""
    return jog[2] + (1.0 - jog[2]) * _smoothstep(speed, jog[0], jog[1])


@njit(cache=True)
def _gait_rows(speed, ramps, index, moving_gait, out) -> None:
    for i in range(len(speed)):
        gait_row(speed[i], ramps, index, moving_gait, out[i])


@njit(cache=True, nogil=True)
def _smoothstep(v, lo, hi):
    a = min(max((v - lo) / (hi - lo), 0.0), 1.0)
    return a * a * (3 - 2 * a)


def gait_weights(speed_mps: np.ndarray, content_gait: str | None, cfg: FeatureConfig) -> np.ndarray:
    """Per-frame gait of a clip: a ramp by speed, not a switch, smoothed over time.

    A clip whose name gives no content (`None`) moves in the gait its speed suggests."""
    return gaussian_filter1d(gait_from_speed(speed_mps, cfg, content_gait), cfg.gait_smooth_frames,
                             axis=0, mode="nearest")


def mirrored_gestures(channels: tuple[str, ...]) -> tuple[str, ...]:
    """The channels of a mirrored take: each hand's gesture moves to the other hand (a
    channel of no hand, a bow, stays)."""
    swap = {"-left": "-right", "-right": "-left"}
    out = []
    for c in channels:
        side = next((k for k in swap if c.endswith(k)), None)
        out.append(c[:-len(side)] + swap[side] if side else c)
    return tuple(out)


def _rise(gpos: Tensor, skel: Skeleton, joint: str, sign: float, cfg: FeatureConfig) -> np.ndarray:
    """How far a joint is from its rest, per frame, in its gesture's direction. The rest is
    the lower of the clip's first and last frames (some takes start or end mid-gesture),
    and for a hand no higher than `hand_rest` below the hips (some hold it up throughout)."""
    h = sign * gpos[:, skel.index(joint), 1].numpy()
    rest = min(np.median(h[:10]), np.median(h[-10:]))
    if joint in cfg.hand_joints:
        rest = min(rest, sign * (float(np.median(gpos[:, skel.index(cfg.root_joint), 1].numpy())) - cfg.hand_rest))
    return h - rest


def resolve_hands(gpos: Tensor, skel: Skeleton, channels: tuple[str, ...], cfg: FeatureConfig) -> tuple[str, ...]:
    """A content's channels with "-any" read off the clip: the hand that rises higher
    (dataset-1 waves goodbye or shows the way with one hand, either)."""
    if not any(c.endswith("-any") for c in channels):
        return channels
    rise = [float(_rise(gpos, skel, hand, 1.0, cfg).max()) for hand in cfg.hand_joints]
    side = "-left" if rise[0] >= rise[1] else "-right"
    return tuple(c[:-4] + side if c.endswith("-any") else c for c in channels)


def gesture_labels(gpos: Tensor, skel: Skeleton, channels: tuple[str, ...], cfg: FeatureConfig) -> np.ndarray:
    """Per frame, 1 on each performed channel while it gestures, else 0.

    A channel gestures from a little before its joint (the hand, or gesture_joint's: the
    head going down for a bow) first moves its threshold from rest (_rise) until it last
    holds `gesture_hold` of its peak; the return after that is what the network learns to
    do when the condition goes off, so an avatar told to stop gesturing brings its hand
    down."""
    F = len(gpos)
    out = np.zeros((F, len(cfg.gestures)), np.float32)
    for ch in channels:
        hand = cfg.hand_joints[0 if ch.endswith("-left") else 1]
        joint, sign, threshold = cfg.gesture_joint.get(ch, (hand, 1.0, cfg.gesture_rise))
        rise = _rise(gpos, skel, joint, sign, cfg)
        up = np.flatnonzero(rise > threshold)
        if not len(up):
            continue
        held = np.flatnonzero(rise >= cfg.gesture_hold * rise.max())
        out[max(0, up[0] - cfg.gesture_lead_frames):held[-1] + 1, cfg.gestures.index(ch)] = 1.0
    return gaussian_filter1d(out, 3.0, axis=0, mode="nearest")


def parse_name(name: str, cfg: FeatureConfig, style_map: dict[str, str] | None = None,
               content_map: dict[str, str] | None = None) -> tuple[str | None, str]:
    """(content, style) from a file name, by the configurable pattern, through the maps.

    A name that does not match gets no content (gait from speed) and the first style."""
    m = re.match(cfg.name_pattern, name)
    if not m:
        return None, cfg.styles[0]
    content, style = m.group("content"), m.group("style")
    style = cfg.style_aliases.get(style, style)
    content, style = (content_map or {}).get(content, content), (style_map or {}).get(style, style)
    if content not in cfg.content_gait and content not in cfg.skip_contents:
        raise ValueError(f"{name}: content {content!r} has no gait in content_gait")
    if style not in cfg.styles:
        raise ValueError(f"{name}: style {style!r} is not one of {', '.join(cfg.styles)}")
    return content, style


def pad_trajectory(pos: Tensor, fwd: Tensor, gait: np.ndarray, reach: int,
                   vel_frames: int) -> tuple[Tensor, Tensor, np.ndarray]:
    """Extend a clip's root path by `reach` frames at each end for trajectory windows.

    Many clips are cut from longer takes while the actor still moves, so the path goes on
    at the edge's mean velocity (zero for a clip that does start or end at rest) with the
    edge's facing and gait, rather than stopping dead.
    """
    k = min(vel_frames, len(pos) - 1) or 1
    v0 = (pos[k] - pos[0]) / k
    v1 = (pos[-1] - pos[-1 - k]) / k
    steps = torch.arange(1, reach + 1, dtype=pos.dtype)[:, None]
    before = pos[0] - steps.flip(0) * v0
    after = pos[-1] + steps * v1
    ppos = torch.cat([before, pos, after])
    pfwd = torch.cat([fwd[:1].expand(reach, 3), fwd, fwd[-1:].expand(reach, 3)])
    pgait = np.concatenate([np.repeat(gait[:1], reach, 0), gait, np.repeat(gait[-1:], reach, 0)])
    return ppos, pfwd, pgait


# ---------------------------------------------------------------- per-clip features


@dataclass
class ClipFeatures:
    x: np.ndarray  # (F-1, n) input at frame i-1
    y: np.ndarray  # (F-1, m) output at frame i
    phase: np.ndarray  # (F-1,) phase at frame i-1, wrapped to [0, 2 pi)
    gait: np.ndarray  # (F, gaits) per frame
    contacts: np.ndarray  # (F, feet)
    unwrapped_phase: np.ndarray  # (F,)
    root_pos: np.ndarray  # (F, 3)
    heading: np.ndarray  # (F,)
    gpos: np.ndarray  # (F, J, 3)


def clip_features(grot: Tensor, gpos: Tensor, skel: Skeleton, gait_name: str, style: str,
                  cfg: FeatureConfig, gestures: tuple[str, ...] = ()) -> ClipFeatures:
    """Training pairs of one clip from global rotations and positions at cfg.fps. The take
    code's columns of x are zeros here: training fills them with the take's own code."""
    F, J = gpos.shape[:2]
    root_pos, heading = root_frame(gpos, skel, cfg)
    contacts = foot_contacts(gpos, skel, cfg)
    phase = phase_from_contacts(contacts, cfg)
    vel = np.gradient(root_pos.numpy(), axis=0) * cfg.fps / cfg.units_per_metre
    speed = gaussian_filter1d(np.linalg.norm(vel, axis=-1), 3, mode="nearest")
    gait = gait_weights(speed, gait_name, cfg)

    rq = yaw_quat(heading)  # F, 4
    rel = gpos - root_pos[:, None]
    jpos = to_root(rel, heading[:, None])
    dpos = torch.cat([gpos[1:2] - gpos[0:1], gpos[1:] - gpos[:-1]])
    jvel = to_root(dpos, heading[:, None])
    lrot = local_from_global(skel.parents, grot)
    lrot[:, 0] = quat_mul(quat_inv(rq), grot[:, 0])
    jrot = matrix_to_sixd(quat_to_matrix(lrot))

    fwd = torch.stack([torch.sin(heading), torch.zeros_like(heading), torch.cos(heading)], -1)
    reach = max(max(abs(o) for o in cfg.window), max(cfg.future))
    ppos, pfwd, pgait = pad_trajectory(root_pos, fwd, gait, reach, cfg.padding_velocity_frames)
    frames = torch.arange(F) + reach

    def window(offsets: tuple[int, ...]) -> tuple[Tensor, Tensor, np.ndarray]:
        idx = frames[:, None] + torch.tensor(offsets)[None]  # F, W
        p = to_root(ppos[idx] - root_pos[:, None], heading[:, None])[..., [0, 2]]
        d = to_root(pfwd[idx], heading[:, None])[..., [0, 2]]
        return p.reshape(F, -1), d.reshape(F, -1), pgait[idx.numpy()].reshape(F, -1)

    tp, td, tg = window(cfg.window)
    fp, fd, _ = window(cfg.future)
    style_vec = np.zeros((F, len(cfg.styles)))
    style_vec[:, cfg.styles.index(style)] = 1.0

    x = np.concatenate([tp, td, tg, style_vec, jpos.reshape(F, -1), jvel.reshape(F, -1),
                        gesture_labels(gpos, skel, gestures, cfg), np.zeros((F, cfg.take_code))], 1)[:-1]
    droot = to_root(root_pos[1:] - root_pos[:-1], heading[:-1])[:, [0, 2]]
    dhead = torch.remainder(heading[1:] - heading[:-1] + math.pi, 2 * math.pi) - math.pi
    y = np.concatenate([
        droot, dhead[:, None], np.diff(phase)[:, None], contacts[1:].astype(np.float64),
        fp[1:], fd[1:], jpos[1:].reshape(F - 1, -1), jvel[1:].reshape(F - 1, -1),
        jrot[1:].reshape(F - 1, -1)], 1)
    return ClipFeatures(x.astype(np.float32), y.astype(np.float32),
                        np.mod(phase[:-1], 2 * math.pi).astype(np.float32), gait.astype(np.float32),
                        contacts, phase, root_pos.numpy(), heading.numpy(), gpos.numpy())
