"""Whole clips: many avatars generated in one batch, one avatar per clip, and their BVH."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from .bvh import Motion
from .checkpoint import TrainedModel
from .config import ClipConfig, ControllerConfig
from .controller import SAMPLING, Controller, Frames, seed_array, sixd_to_quat
from .ik import lock_feet

CLIP = ClipConfig()


@dataclass
class ClipSpec:
    """What one clip should show. Positions in metres, angles in degrees."""

    frames: int = 600
    gait: str | None = None  # stand | walk | run; None: picked from the speed
    speed: float | None = None  # m/s; None: the gait's usual speed
    turn: float = 0.0  # degrees per second
    path: list[tuple[float, float]] | None = None  # waypoints (x, z); the avatar stops at the end
    style: str = "normal"
    seed: int = 0
    sampling: str = "step"
    foot_ik: bool = True
    start: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0  # degrees, 0 faces +Z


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
    return frames if frames is not None else round((CLIP.default_seconds if seconds is None else seconds) * fps)


def validate(spec: ClipSpec, model: TrainedModel, max_frames: int = CLIP.max_frames) -> None:
    """Refuse out-of-range or contradictory specs before any work is done."""
    f, max_speed = model.features, ControllerConfig().max_speed
    if not (1 <= spec.frames <= max_frames):
        raise ValueError(f"frames must be between 1 and {max_frames}, got {spec.frames}")
    if spec.gait is not None and spec.gait not in f.gaits:
        raise ValueError(f"unknown gait {spec.gait!r}; gaits: {', '.join(f.gaits)}")
    if spec.style not in f.styles:
        raise ValueError(f"unknown style {spec.style!r}; styles: {', '.join(f.styles)}")
    if spec.sampling not in SAMPLING:
        raise ValueError(f"unknown sampling {spec.sampling!r}; one of {', '.join(SAMPLING)}")
    seed_array(spec.seed)  # the controller's own check, before any work
    nums = [spec.turn, spec.heading, *spec.start] + ([spec.speed] if spec.speed is not None else [])
    if spec.path:
        nums += [c for p in spec.path for c in p]
    if not all(math.isfinite(float(v)) for v in nums):
        raise ValueError("numbers must be finite")
    if spec.speed is not None and not (0 <= spec.speed <= max_speed):
        raise ValueError(f"speed must be between 0 and {max_speed:g} m/s, got {spec.speed}")
    if abs(spec.turn) > CLIP.max_turn:
        raise ValueError(f"turn must be within +-{CLIP.max_turn:g} degrees per second, got {spec.turn}")
    if spec.gait == "stand" and spec.speed:
        raise ValueError("gait 'stand' contradicts a non-zero speed")
    if spec.path is not None:
        if len(spec.path) < 1 or any(len(p) != 2 for p in spec.path):
            raise ValueError("path must be a list of [x, z] waypoints")
        if spec.turn:
            raise ValueError("give either a path or a turn rate, not both")
        if spec.gait == "stand":
            raise ValueError("gait 'stand' contradicts a path")


def _speed(spec: ClipSpec) -> float:
    if spec.speed is not None:
        return spec.speed
    return CLIP.gait_speed[spec.gait or "walk"]


class _Pilot:
    """Per-frame controls for a batch of specs, as arrays (turning and path following)."""

    def __init__(self, specs: list[ClipSpec]):
        self.n = len(specs)
        self.speed = np.array([_speed(s) for s in specs], np.float32)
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
        """Desired ground velocity (n, 2) in m/s at time t, given root positions (metres)."""
        ang = self.head + self.turn * t
        v = np.stack([np.sin(ang), np.cos(ang)], 1) * self.speed[:, None]
        if self.has_path.any():
            rows = np.arange(self.n)
            d = np.linalg.norm(self.wp[rows, self.wp_next] - root, axis=1)
            last = self.wp_next >= self.wp_count - 1
            self.wp_next = np.where((d < CLIP.arrive_radius) & ~last, self.wp_next + 1, self.wp_next)
            to = self.wp[rows, self.wp_next] - root
            dist = np.linalg.norm(to, axis=1)
            last = self.wp_next >= self.wp_count - 1
            slow = np.where(last, np.clip((dist - CLIP.arrive_radius / 2) / CLIP.slow_radius, 0, 1), 1.0)
            pv = to / np.maximum(dist, 1e-6)[:, None] * (self.speed * slow)[:, None]
            v = np.where(self.has_path[:, None], pv, v)
        return v.astype(np.float32)


class Generation:
    """Clips being generated: one controller, one avatar per clip, one forward pass a
    frame. `step` advances some frames, so that a server can run other work between."""

    def __init__(self, model: TrainedModel, specs: list[ClipSpec], cfg: ControllerConfig | None = None):
        for s in specs:
            validate(s, model)
        self.model, self.specs = model, specs
        self.ctl = ctl = Controller(model, cfg)
        ids = ctl.add(seeds=[s.seed for s in specs], styles=[s.style for s in specs],
                      positions=np.array([s.start for s in specs], np.float32),
                      headings=np.radians([s.heading for s in specs]),
                      sampling=[s.sampling for s in specs])
        for i, s in zip(ids, specs):
            if s.gait is not None:
                ctl.set_controls([i], gait=s.gait)
        self.pilot = _Pilot(specs)
        self.auto = np.array([s.gait is None for s in specs])
        self.root = np.array([s.start for s in specs], np.float32)
        self.total = max(s.frames for s in specs)
        self.ticks: list[Frames] = []

    @property
    def done(self) -> bool:
        return len(self.ticks) >= self.total

    def step(self, frames: int) -> None:
        fps, ctl = self.model.features.fps, self.ctl
        for _ in range(min(frames, self.total - len(self.ticks))):
            ctl.state["vel"][:] = self.pilot.velocity(len(self.ticks) / fps, self.root) * (ctl.scale / fps)
            ctl.state["gait_auto"][:] = self.auto
            self.ticks.append(ctl.tick(rotations=False))
            self.root = self.ticks[-1].root_position[:, [0, 2]]

    def clips(self) -> list[Clip]:
        """Whole clips at once: one stack per field, the rotations in one conversion."""
        arrays = {k: np.stack([getattr(f, k) for f in self.ticks], 1) for k in Frames.__dataclass_fields__
                  if k != "rotations"}
        arrays["rotations"] = sixd_to_quat(arrays["sixd"], arrays["heading"])
        return [Clip(s, {k: v[i, :s.frames] for k, v in arrays.items()}) for i, s in enumerate(self.specs)]


def generate(model: TrainedModel, specs: list[ClipSpec], progress: bool = False,
             cfg: ControllerConfig | None = None) -> list[Clip]:
    """All clips in one batch (a Generation run to the end)."""
    g = Generation(model, specs, cfg)
    for _ in tqdm(range(g.total), desc="generate", unit="frame", disable=not progress):
        g.step(1)
    return g.clips()


def clip_motion(model: TrainedModel, clip: Clip, name: str = "clip") -> Motion:
    """The clip on the training skeleton, in its units: the Hips carry the motion (the
    capture's static joint_Root above them is left out)."""
    skel = model.skeleton
    scale = model.features.units_per_metre
    rot = torch.from_numpy(clip.stacked("rotations")).double()
    pos = skel.offsets_tensor().expand(len(rot), len(skel), 3).clone()
    pos[:, 0] = torch.from_numpy(clip.stacked("positions")[:, 0]).double() * scale
    if clip.spec.foot_ik:
        contact = torch.from_numpy(clip.stacked("contacts"))
        f = model.features
        half = len(f.foot_joints) // 2
        feet = contact[:, [0, half]]  # the heel contacts hold the ankles
        legs = []
        for side in (f.left_suffix, f.right_suffix):
            ankle = skel.index(f.foot_joints[0 if side == f.left_suffix else half])
            knee = skel.parents[ankle]
            legs.append((skel.parents[knee], knee, ankle))
        rot = lock_feet(skel.parents, rot, pos, feet, legs)
    return Motion(skel, rot, pos, 1.0 / model.features.fps, "ZXY", name)
