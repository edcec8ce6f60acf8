"""Whole clips: many avatars generated in one batch, one avatar per clip, and their BVH."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from ..config import MAX_GESTURE_SECONDS, ClipConfig, ControllerConfig
from ..motion.clip import Motion
from ..nets.checkpoint import TrainedModel
from .controller import Controller, Frames, seed_array
from .requests import Limits, RequestError, check_control, check_start

CLIP = ClipConfig()


@dataclass
class ClipSpec:
    """What one clip should show. Positions in metres, angles in degrees."""

    frames: int | None = 600  # None with a path: until the avatar has stopped at its end
    gait: str | None = None  # stand | walk | run; None: picked from the speed
    speed: float | None = None  # m/s; None: the gait's usual speed
    turn: float = 0.0  # degrees per second
    path: list[tuple[float, float]] | None = None  # waypoints (x, z); the avatar stops at the end
    style: str | None = None  # None: the model's default style
    seed: int = 0
    sampling: str | None = None  # config.Sampling; None: the controller's (ControllerConfig.sampling)
    foot_ik: bool = True
    start: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0  # degrees, 0 is +Z: the direction of travel (and the body's, without facing)
    facing: float | None = None  # degrees: the body's, held while it moves (backwards: heading + 180)
    goal_facing: float | None = None  # degrees: with a path, the heading to end in at its end
    gesture: str | None = None  # a name of config.GESTURES, while standing
    gesture_start: float = 1.0  # seconds into the clip
    gesture_seconds: float = 3.0  # then back to idle
    max_frames: int = CLIP.max_frames  # an open-ended path clip ends here at the latest


@dataclass
class Clip:
    """One generated clip: each field of controller.Frames over its frames, (frames, ...)."""

    spec: ClipSpec
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def stacked(self, name: str) -> np.ndarray:
        return self.arrays[name]


def clip_frames(seconds: float | None, frames: int | None, fps: float) -> int:
    """A clip's length from seconds or frames (not both), CLIP.default_seconds if neither."""
    if seconds is not None and frames is not None:
        raise ValueError("give seconds or frames, not both")
    if frames is not None:
        return frames
    return max(1, round((CLIP.default_seconds if seconds is None else seconds) * fps))  # any positive length: a frame


def validate(spec: ClipSpec, model: TrainedModel, max_frames: int = CLIP.max_frames,
             cfg: ControllerConfig | None = None) -> None:
    """Refuse out-of-range or contradictory specs before any work is done (RequestError,
    naming the field): what a clip shares with a stream's start and controls by their
    checks (requests.py), against the running configuration `cfg`, then its own."""
    f = model.features
    lim = Limits.of((model,), cfg or ControllerConfig())
    check_start(lim, styles=spec.style, sampling=spec.sampling)
    check_control(lim, gait=spec.gait, speed=spec.speed, gesture=spec.gesture)  # a gesture with a gait or speed too
    if spec.gesture not in (None, "none") and (spec.path or spec.turn):  # what a clip moves by besides
        raise RequestError("gesture", "a gesture is made standing: it cannot come with a turn, a path or a goal")
    if spec.frames is None and not spec.path:
        raise RequestError("frames", "a clip without a length needs a path (it ends once the avatar has stopped)")
    if spec.frames is not None and not (1 <= spec.frames <= max_frames):
        raise RequestError("frames", f"frames must be between 1 and {max_frames}, got {spec.frames}")
    if spec.gesture is not None:
        if not 0 < spec.gesture_seconds <= MAX_GESTURE_SECONDS:
            raise RequestError("gesture_seconds", f"gesture_seconds must be in (0, {MAX_GESTURE_SECONDS:g}]")
        if not 0 <= spec.gesture_start <= max_frames / f.fps:
            raise RequestError("gesture_start", f"gesture_start must be within the clip's longest "
                                             f"{max_frames / f.fps:g} s")
    try:
        seed_array(spec.seed)  # the controller's own check, before any work
    except ValueError as e:
        raise RequestError("seed", str(e)) from None
    if spec.goal_facing is not None and not spec.path:
        raise RequestError("goal_facing", "goal_facing needs a path or goal to end in")
    for name, nums in (("turn", [spec.turn]), ("heading", [spec.heading]), ("start", spec.start),
                       ("facing", [spec.facing or 0.0]), ("goal_facing", [spec.goal_facing or 0.0]),
                       ("path", [c for p in spec.path or [] for c in p])):
        if not all(math.isfinite(float(v)) for v in nums):
            raise RequestError(name, f"{name}: numbers must be finite")
    for name, pts in (("start", [spec.start]), ("path", spec.path or [])):
        if any(abs(float(c)) > lim.max_position for p in pts for c in p):
            raise RequestError(name, f"{name}: positions must be within {lim.max_position:g} m of the origin "
                                  f"(place clips in a local frame)")
    if abs(spec.turn) > CLIP.max_turn:
        raise RequestError("turn", f"turn must be within +-{CLIP.max_turn:g} degrees per second, got {spec.turn}")
    if spec.gait == "stand" and spec.speed:
        raise RequestError("speed", "gait 'stand' contradicts a non-zero speed")
    if spec.path is not None:
        if len(spec.path) < 1 or any(len(p) != 2 for p in spec.path):
            raise RequestError("path", "path must be a list of [x, z] waypoints")
        if spec.turn:
            raise RequestError("turn", "give either a path or a turn rate, not both")
        if spec.gait == "stand":
            raise RequestError("path", "gait 'stand' contradicts a path")


def _standing(spec: ClipSpec) -> bool:
    """A gesture asked for with no locomotion: the avatar stands and gestures."""
    return bool(spec.gesture) and spec.gait is None and spec.speed is None and not spec.path and not spec.turn


def _speed(spec: ClipSpec, model: TrainedModel) -> float:
    if spec.speed is not None:
        return spec.speed
    if _standing(spec):
        return 0.0
    return min(model.natural_speed(spec.style or model.features.default_style, spec.gait or "walk"),
               model.speed_limit())


def path_seconds(spec: ClipSpec, model: TrainedModel) -> float:
    """A generous estimate of an open-ended path clip's length, for request budgets."""
    pts = np.array([spec.start] + list(spec.path or []), np.float64)
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    return 1.5 * length / max(_speed(spec, model), 0.3) + 4.0


class _Pilot:
    """Per-frame controls for a batch of specs, as arrays (turning and path following)."""

    def __init__(self, specs: list[ClipSpec], model: TrainedModel):
        self.n = len(specs)
        self.speed = np.array([_speed(s, model) for s in specs], np.float32)
        self.turn = np.radians([s.turn for s in specs]).astype(np.float32)
        self.head = np.radians([s.heading for s in specs]).astype(np.float32)
        longest = max([len(s.path) for s in specs if s.path] or [1])
        self.has_path = np.array([bool(s.path) for s in specs])
        self.wp = np.zeros((self.n, longest, 2), np.float32)
        self.wp_count = np.ones(self.n, np.int64)
        for i, s in enumerate(specs):
            if s.path:
                self.wp[i, :len(s.path)] = s.path
                self.wp[i, len(s.path):] = s.path[-1]
                self.wp_count[i] = len(s.path)
        self.wp_next = np.zeros(self.n, np.int64)

    def velocity(self, t: float, root: np.ndarray) -> np.ndarray:
        """Desired ground velocity (n, 2) in m/s at time t, given root positions (metres):
        along the heading turning at the spec's rate, or towards the next waypoint (the
        last one is a goal: on_last)."""
        ang = self.head + self.turn * t
        v = np.stack([np.sin(ang), np.cos(ang)], 1) * self.speed[:, None]
        if self.has_path.any():
            rows = np.arange(self.n)
            d = np.linalg.norm(self.wp[rows, self.wp_next] - root, axis=1)
            last = self.wp_next >= self.wp_count - 1
            self.wp_next = np.where((d < CLIP.arrive_radius) & ~last, self.wp_next + 1, self.wp_next)
            to = self.wp[rows, self.wp_next] - root
            pv = to / np.maximum(np.linalg.norm(to, axis=1), 1e-6)[:, None] * self.speed[:, None]
            v = np.where(self.has_path[:, None], pv, v)
        return v.astype(np.float32)

    def on_last(self) -> np.ndarray:
        """Whether each avatar walks its path's last leg (False without a path)."""
        return self.has_path & (self.wp_next >= self.wp_count - 1)


class Generation:
    """Clips being generated: one controller, one avatar per clip, one forward pass a
    frame. `step` advances some frames, so that a server can run other work between."""

    def __init__(self, model: TrainedModel, specs: list[ClipSpec], cfg: ControllerConfig | None = None):
        for s in specs:
            validate(s, model, cfg=cfg)
        self.model, self.specs = model, specs
        self.ctl = ctl = Controller(model, cfg)
        ids = ctl.add(seeds=[s.seed for s in specs],
                      styles=[s.style or model.features.default_style for s in specs],
                      positions=np.array([s.start for s in specs], np.float32),
                      headings=np.radians([s.heading if s.facing is None else s.facing for s in specs]),
                      sampling=[s.sampling or ctl.cfg.sampling for s in specs])
        for i, s in zip(ids, specs):
            gait = s.gait or ("stand" if _standing(s) else None)
            if gait is not None:
                ctl.set_controls([i], gait=gait, speed=_speed(s, model) if gait != "stand" else 0.0)
            if s.facing is not None:
                ctl.set_controls([i], facing=math.radians(s.facing))
        ctl.state["foot_ik"][:] = [s.foot_ik for s in specs]  # the streams' foot locks, frame by frame
        self.pilot = _Pilot(specs, model)
        self.auto = np.array([s.gait is None and not _standing(s) for s in specs])
        self.root = np.array([s.start for s in specs], np.float32)
        fps = model.features.fps
        self.limit = np.array([s.frames if s.frames is not None else max_frames_of(s, model) for s in specs])
        self.ends = np.array([s.frames if s.frames is not None else -1 for s in specs])  # -1: until stopped
        self.still = np.zeros(len(specs), np.int64)  # frames at rest at the path's end
        self.gesture_frames = [(i, round(s.gesture_start * fps)) for i, s in enumerate(specs) if s.gesture]
        self.total = int(self.limit.max())
        self.arrays: dict[str, np.ndarray] = {}  # each field of Frames, (total, clips, ...), filled per tick
        self.t = 0

    @property
    def done(self) -> bool:
        return self.t >= self.total or bool((self.ends >= 0).all() and self.t >= self.ends.max())

    def step(self, frames: int) -> None:
        fps, ctl = self.model.features.fps, self.ctl
        for _ in range(frames):
            if self.done:
                return
            t = self.t
            for i, at in self.gesture_frames:
                if at == t:
                    s = self.specs[i]
                    ctl.set_controls(ctl.ids[i:i + 1], gesture=s.gesture, gesture_seconds=s.gesture_seconds)
            ctl.state["vel_cmd"][:] = self.pilot.velocity(t / fps, self.root) * (ctl.scale / fps)
            self._goals()
            ctl.state["gait_auto"][:] = self.auto
            self._keep(ctl.tick())
            before, self.root = self.root, self.arrays["root_position"][t][:, [0, 2]]
            self._stopped(np.linalg.norm(self.root - before, axis=1) * fps, self.t)

    def _goals(self) -> None:
        """A path's last waypoint is a goal (step.steer): the avatar slows down in time and
        stops there, at its speed."""
        new = np.flatnonzero(self.pilot.on_last() & ~self.ctl.state["goal_set"])
        for i in new:
            p, s = self.pilot, self.specs[i]
            face = None if s.goal_facing is None else math.radians(s.goal_facing)
            self.ctl.set_controls(self.ctl.ids[i:i + 1], goal=p.wp[i, p.wp_count[i] - 1], speed=float(p.speed[i]),
                                  goal_facing=face)

    def _keep(self, frames: Frames) -> None:
        """A tick's frames into the clips' arrays, time first: each tick writes one
        contiguous slab, so the fresh memory's page faults come a few at a time. (Clip-major
        arrays, or stacking the ticks at the end, touched all of it at once: with
        transparent huge pages that first touch stalled whatever shared the process.)"""
        if not self.arrays:
            self.arrays = {k: np.empty((self.total,) + getattr(frames, k).shape, getattr(frames, k).dtype)
                           for k in Frames.__dataclass_fields__}
        for k, a in self.arrays.items():
            a[self.t] = getattr(frames, k)
        self.t += 1

    def _stopped(self, speed: np.ndarray, t: int) -> None:
        """Open-ended path clips end a second after the avatar has come to rest at the end."""
        open_ = self.ends < 0
        if not open_.any():
            return
        at_end = self.pilot.on_last() & self.ctl.state["goal_done"]
        self.still = np.where(open_ & at_end & (speed < CLIP.rest_speed), self.still + 1, 0)
        fps = self.model.features.fps
        self.ends = np.where(open_ & (self.still >= round(CLIP.rest_seconds * fps)), t, self.ends)
        self.ends = np.where((self.ends < 0) & (t >= self.limit), t, self.ends)

    def clips(self) -> list[Clip]:
        """The clips, each a view of its column of the arrays, up to its end."""
        ends = np.where(self.ends < 0, self.t, self.ends)
        return [Clip(s, {k: v[:ends[i], i] for k, v in self.arrays.items()}) for i, s in enumerate(self.specs)]


class Stopped(Exception):
    """generate() was told to stop (its caller's client is gone)."""


def generate(model: TrainedModel, specs: list[ClipSpec], progress: bool = False,
             cfg: ControllerConfig | None = None, stop: Callable[[], bool] | None = None) -> list[Clip]:
    """All clips in one batch (a Generation run to the end); `stop` is asked every
    STOP_EVERY frames, and Stopped raised where it says yes."""
    g = Generation(model, specs, cfg)
    with tqdm(total=g.total, desc="generate", unit="frame", disable=not progress) as bar:
        while not g.done:
            if stop is not None and g.t % STOP_EVERY == 0 and stop():
                raise Stopped(f"stopped at frame {g.t}")
            g.step(1)
            bar.update(1)
    return g.clips()


STOP_EVERY = 30  # frames: half a second of motion, a few milliseconds of a batch


def max_frames_of(spec: ClipSpec, model: TrainedModel) -> int:
    """The frames an open-ended path clip may take at most."""
    return min(spec.max_frames, round(max(path_seconds(spec, model), CLIP.default_seconds) * 2 * model.features.fps))


def clip_motion(model: TrainedModel, clip: Clip, name: str = "clip") -> Motion:
    """The clip on the training skeleton, in its units: the Hips carry the motion (the
    capture's static joint_Root above them is left out). Its rotations are the frames'
    own, feet locked where the spec asked (and its contacts kept for a rig's feet then)."""
    scale = model.features.units_per_metre
    skel = model.skeleton.with_end_sites(scale)
    rot = torch.from_numpy(clip.stacked("rotations")).double()
    pos = skel.offsets_tensor().expand(len(rot), len(skel), 3).clone()
    pos[:, 0] = torch.from_numpy(clip.stacked("positions")[:, 0]).double() * scale
    return Motion(skel, rot, pos, 1.0 / model.features.fps, "ZXY", name,
                  contacts=clip.stacked("contacts") if clip.spec.foot_ik else None)
