"""BVH reading and writing.

The reader takes any channel order per joint, position channels on any joint and End
Sites; errors name the file and line. The writer keeps to what every BVH importer reads:
one ROOT with 6 channels, 3 rotation channels on every other joint, an End Site on each
leaf, `Frames:` equal to the data lines and a full-precision `Frame Time:`.
"""
from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import numpy as np
import torch

from .clip import Motion
from .rotations import euler_to_matrix, matrix_to_euler, matrix_to_quat, quat_rotate, quat_to_matrix
from .skeleton import Skeleton, unique_name

_POS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}
# BVH readers split names at white space and braces end blocks; three.js's BVHLoader keeps a
# name as it is and its animation binding reads ":" "." "/" "[" "]" as paths, so a joint
# named "mixamorig:Hips" or "Foot.L" stays at rest in a web viewer
_NAME_UNSAFE = re.compile(r"[^A-Za-z0-9_\-]")
_ROT = {"Xrotation": "X", "Yrotation": "Y", "Zrotation": "Z"}


class BVHError(ValueError):
    """A malformed file; the message names the file and line."""


class _Tokens:
    """The file's words in order, each with its line, for errors that name file and line."""

    def __init__(self, text: str, source: str):
        self.source, self.line = source, 0
        self._it = ((tok, n) for n, line in enumerate(text.splitlines(), 1) for tok in line.split())

    def error(self, message: str, line: int | None = None) -> BVHError:
        return BVHError(f"{self.source}:{self.line if line is None else line}: {message}")

    def next(self, expect: str | None = None) -> str:
        try:
            tok, self.line = next(self._it)
        except StopIteration:
            raise self.error("file ends early" + (f", expected {expect!r}" if expect else "")) from None
        if expect is not None and tok != expect:
            raise self.error(f"expected {expect!r}, found {tok!r}")
        return tok

    def number(self, what: str) -> float:
        tok = self.next()
        return _finite_number(tok, f"{self.source}:{self.line}: {what} is")

    def integer(self, what: str) -> int:
        try:
            return int(self.next())
        except ValueError:
            raise self.error(f"{what} is not an integer") from None


def read_bvh(path: str | Path) -> Motion:
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise BVHError(f"{path}: not a text file ({e})") from None
    return parse_bvh(text, str(path))


def parse_bvh(text: str, source: str = "<bvh>", max_joints: int | None = None, frames: int | None = None) -> Motion:
    """max_joints: refuse more, as soon as the hierarchy names one more; frames: read only
    the first this many (a rig needs one): a client's file is bounded before it allocates."""
    t = _Tokens(text, source)
    skeleton, channels = _hierarchy(t, max_joints)
    data, frame_time = _motion_data(text, t, sum(len(c) for c in channels), frames)
    return _motion_from_channels(skeleton, channels, data, frame_time, source)


def _joint_channels(t: _Tokens, joint: str) -> list[str]:
    t.next("CHANNELS")
    line = t.line
    chans = [t.next() for _ in range(t.integer("channel count"))]
    bad = [c for c in chans if c not in _POS and c not in _ROT]
    if bad or len([c for c in chans if c in _ROT]) not in (0, 3):
        raise t.error(f"bad CHANNELS for joint {joint!r}: {' '.join(chans)} "
                      f"(want 0 or 3 rotations and up to 3 positions)", line)
    return chans


def _hierarchy(t: _Tokens, max_joints: int | None = None) -> tuple[Skeleton, list[list[str]]]:
    """HIERARCHY: one ROOT, its JOINTs and End Sites, as a skeleton and each joint's channels."""
    names, parents, offsets, channels, ends = [], [], [], [], {}
    t.next("HIERARCHY")
    stack: list[int] = []
    tok = t.next("ROOT")
    while True:
        if tok in ("ROOT", "JOINT"):
            if max_joints is not None and len(names) >= max_joints:
                raise t.error(f"more than {max_joints} joints")
            names.append(t.next())
            parents.append(stack[-1] if stack else -1)
            t.next("{")
            t.next("OFFSET")
            offsets.append(tuple(t.number("OFFSET value") for _ in range(3)))
            channels.append(_joint_channels(t, names[-1]))
            stack.append(len(names) - 1)
        elif tok == "End":
            t.next("Site")
            t.next("{")
            t.next("OFFSET")
            ends[stack[-1]] = tuple(t.number("End Site OFFSET value") for _ in range(3))
            t.next("}")
        elif tok == "}":
            stack.pop()
            if not stack:
                return Skeleton(tuple(names), tuple(parents), tuple(offsets), ends), channels
        else:
            raise t.error(f"unexpected {tok!r} in HIERARCHY")
        tok = t.next()


def _motion_data(text: str, t: _Tokens, ncols: int, first: int | None = None) -> tuple[np.ndarray, float]:
    """MOTION: the frame time and the (frames, ncols) channel values, one line a frame;
    `first`: only the first so many frames, the rest of the file unread."""
    t.next("MOTION")
    t.next("Frames:")
    frames = t.integer("frame count")
    t.next("Frame")
    t.next("Time:")
    frame_time = t.number("Frame Time")
    if frame_time <= 0:
        raise t.error("Frame Time must be positive")
    if frames < 1:
        raise t.error("Frames: must be at least 1")
    data_start = t.line
    rows = ((i + data_start + 1, ln) for i, ln in enumerate(text.splitlines()[data_start:]) if ln.strip())
    # a rig's rest pose: its first frames; the other lines are not parsed
    rows = list(rows if first is None else itertools.islice(rows, min(first, frames)))
    if not rows or (first is None and len(rows) != frames):
        raise t.error(f"header says {frames} frames but {len(rows)} data lines follow",
                      rows[-1][0] if rows else data_start)
    frames = len(rows)
    try:
        data = np.array(" ".join(ln for _, ln in rows).split(), dtype=np.float64)
        ok = data.size == frames * ncols and np.isfinite(data).all()
    except ValueError:
        ok = False
    if not ok:
        _locate_bad_row(rows, ncols, t.source)
    return data.reshape(frames, ncols), frame_time


def _locate_bad_row(rows: list[tuple[int, str]], ncols: int, source: str) -> None:
    for lineno, ln in rows:
        vals = ln.split()
        if len(vals) != ncols:
            raise BVHError(f"{source}:{lineno}: {len(vals)} values, the channels need {ncols}")
        for v in vals:
            _finite_number(v, f"{source}:{lineno}:")
    raise BVHError(f"{source}: motion data malformed")


def _finite_number(tok: str, where: str) -> float:
    """float(tok), or a BVHError that starts with `where` (file and line)."""
    try:
        v = float(tok)
    except ValueError:
        raise BVHError(f"{where} not a number: {tok!r}") from None
    if not math.isfinite(v):
        raise BVHError(f"{where} not finite: {tok!r}")
    return v


def _motion_from_channels(skel: Skeleton, channels: list[list[str]], data: np.ndarray,
                          frame_time: float, source: str) -> Motion:
    F, J = data.shape[0], len(skel)
    pos = np.broadcast_to(np.array(skel.offsets), (F, J, 3)).copy()
    rot = torch.zeros(F, J, 4, dtype=torch.float64)
    rot[..., 0] = 1.0
    col, orders = 0, set()
    for j, chans in enumerate(channels):
        angles, order = [], ""
        for c in chans:
            if c in _POS:
                pos[:, j, _POS[c]] = data[:, col]
            else:
                angles.append(data[:, col])
                order += _ROT[c]
            col += 1
        if order:
            m = euler_to_matrix(torch.from_numpy(np.radians(np.stack(angles, -1))), order)
            rot[:, j] = matrix_to_quat(m)
            orders.add(order)
    order = orders.pop() if len(orders) == 1 else "ZXY"
    return Motion(skel, rot, torch.from_numpy(pos), frame_time, order, Path(source).stem,
                  file_channels=tuple(tuple(c) for c in channels))


def _root_translation(motion: Motion) -> torch.Tensor:
    """Root channel values that also carry the moving translation of the root's children.

    The dataset keeps a static root and moves the Hips by position channels; a file with
    rotation-only channels below the root can say the same by moving the root instead.
    """

    pos = motion.positions
    out = pos[:, 0].clone()
    for c in motion.skeleton.children(0):
        out += quat_rotate(motion.rotations[:, 0], pos[:, c] - pos[:1, c])
    return out


def format_bvh(motion: Motion, precision: int = 6) -> str:
    """BVH text for the widest compatibility (see the module docstring), or in the
    motion's own channel layout where it has one (a client's rig)."""
    if motion.channels is not None:
        return _format_with_channels(motion, precision)
    skel, order = motion.skeleton, motion.rotation_order
    rot_names = " ".join(f"{a}rotation" for a in order)
    root_pos = _root_translation(motion)
    # Offsets come from frame 0's translations, so files whose joints carry constant
    # position channels (as the dataset's do) keep their exact bone lengths; the root's
    # is zero: its position channels carry it (importers differ on adding the two)
    offs = motion.positions[0].tolist()
    offs[0] = [0.0, 0.0, 0.0]
    out, names = ["HIERARCHY"], bvh_names(skel.names)

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        head = "ROOT" if skel.parents[j] < 0 else "JOINT"
        out.append(f"{ind}{head} {names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {offs[j][0]:.{precision}f} {offs[j][1]:.{precision}f} {offs[j][2]:.{precision}f}")
        chans = f"6 Xposition Yposition Zposition {rot_names}" if head == "ROOT" else f"3 {rot_names}"
        out.append(f"{ind}\tCHANNELS {chans}")
        kids = skel.children(j)
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            e = skel.end_sites.get(j, (0.0, 0.0, 0.0))
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{",
                    f"{ind}\t\tOFFSET {e[0]:.{precision}f} {e[1]:.{precision}f} {e[2]:.{precision}f}",
                    f"{ind}\t}}"])
        out.append(f"{ind}}}")

    emit(0, 0)
    eul = torch.rad2deg(matrix_to_euler(quat_to_matrix(motion.rotations), order))
    cols = torch.cat([root_pos, eul.reshape(motion.frames, -1)], dim=1).numpy()
    out += ["MOTION", f"Frames: {motion.frames}", f"Frame Time: {motion.frame_time!r}"]
    fmt = " ".join([f"%.{precision}f"] * cols.shape[1])
    out += [fmt % tuple(r) for r in cols]
    return "\n".join(out) + "\n"


def bvh_names(names) -> list[str]:
    """Each joint's name as every BVH reader takes it: characters outside [A-Za-z0-9_-]
    (a space, a newline, a brace, Mixamo's ":" and Blender's ".") as "_", an empty one
    "joint<i>", a clash made unique by "_<n>". A rig's own names stay as they are
    everywhere else (glTF, the API)."""
    seen: set[str] = set()
    return [unique_name(_NAME_UNSAFE.sub("_", n) or f"joint{i}", seen) for i, n in enumerate(names)]


def default_channels(parents, order: str = "ZXY") -> tuple[tuple[str, ...], ...]:
    """The writer's default layout per joint: 6 channels on the root, 3 rotations elsewhere."""
    rot = tuple(f"{a}rotation" for a in order)
    return tuple(("Xposition", "Yposition", "Zposition", *rot) if p < 0 else rot for p in parents)


def _hierarchy_text(skel: Skeleton, offsets, channels, precision: int) -> list[str]:
    out, names = ["HIERARCHY"], bvh_names(skel.names)
    f = lambda v: " ".join(f"{x:.{precision}f}" for x in v)

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if skel.parents[j] < 0 else 'JOINT'} {names[j]}")
        out.extend(
            [
                f"{ind}{{",
                f"{ind}\tOFFSET {f(offsets[j])}",
                f"{ind}\tCHANNELS {len(channels[j])} {' '.join(channels[j])}",
            ]
        )
        kids = skel.children(j)
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            out.extend(
                [
                    f"{ind}\tEnd Site",
                    f"{ind}\t{{",
                    f"{ind}\t\tOFFSET {f(skel.end_sites.get(j, (0.0, 0.0, 0.0)))}",
                    f"{ind}\t}}",
                ]
            )
        out.append(f"{ind}}}")

    emit(0, 0)
    return out


def _format_with_channels(motion: Motion, precision: int) -> str:
    """Each joint's own CHANNELS: its position channels from its translation, its
    rotation channels as Euler angles in its own order."""
    skel, chans = motion.skeleton, motion.channels
    offsets = list(skel.offsets)
    if any(c in _POS for c in chans[0]):
        # the root's position channels carry all of its place: readers differ on adding
        # its OFFSET to them (three.js) or not (bvhio, Blender, this one); at 0 they agree
        offsets[0] = (0.0, 0.0, 0.0)
    out = _hierarchy_text(skel, offsets, chans, precision)
    cols = []
    for j, ch in enumerate(chans):
        order = "".join(_ROT[c] for c in ch if c in _ROT)
        eul = torch.rad2deg(matrix_to_euler(quat_to_matrix(motion.rotations[:, j]), order)) if order else None
        k = 0
        for c in ch:
            if c in _POS:
                cols.append(motion.positions[:, j, _POS[c]])
            else:
                cols.append(eul[:, k])
                k += 1
    data = torch.stack(cols, 1).numpy() if cols else np.zeros((motion.frames, 0))
    out += ["MOTION", f"Frames: {motion.frames}", f"Frame Time: {motion.frame_time!r}"]
    fmt = " ".join([f"%.{precision}f"] * data.shape[1])
    out += [fmt % tuple(r) for r in data]
    return "\n".join(out) + "\n"


def write_bvh(path: str | Path, motion: Motion, precision: int = 6) -> None:
    Path(path).write_text(format_bvh(motion, precision))
