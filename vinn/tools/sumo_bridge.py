"""`vinn sumo`: a SUMO scenario's pedestrians as avatars of one crowd, in lockstep.

SUMO runs headless (libsumo, or TraCI) ahead of the animation by the model's trajectory
window (SumoConfig.look_ahead_s): each avatar is steered by its person's *future* path,
as a velocity read from it plus a pull towards where the person will be, not by a chase of
where it was. Where the person stands (waiting at a light, stopped), its avatar gets a
goal on the spot, facing as SUMO says, and stands there. SUMO's sideways jumps (a lane
change, leaving a stop) are spread over a natural step's time before the avatar sees them.

Conventions (docs/simulators.md): SUMO's (x, y) in metres is the output's ground
(x, z) = (x, -y), y up; SUMO's angle (degrees clockwise from north, +y) is the heading
pi - angle (radians about +y, 0 facing +z); frame k of a person is at SUMO time
t0 + k / fps, t0 the first step at which SUMO reports the person.
"""
from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vinn.motion.skeleton import Skeleton

from ..service.config import SumoConfig

# ---------------------------------------------------------------- conventions

def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """SUMO (x, y) metres -> the output's ground (x, z)."""
    return np.stack([x, -y], -1)


def heading_of(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO's angle (degrees clockwise from north) -> heading (radians about +y, 0 faces +z)."""
    return np.angle(np.exp(1j * (math.pi - np.radians(angle_deg))))


# ---------------------------------------------------------------- SUMO

def sumo_connection(config: str | Path, use_traci: bool = False):
    """SUMO started headless on a scenario: libsumo in process where installed, else TraCI."""
    try:
        if use_traci:
            raise ImportError
        import libsumo as traci
    except ImportError:
        import traci
    import sumo

    binary = str(Path(sumo.SUMO_HOME) / "bin" / "sumo")
    traci.start([binary, "-c", str(config), "--no-step-log", "true", "--no-warnings", "true"])
    return traci


@dataclass
class Person:
    """One SUMO person while it lives, and its avatar's record."""

    id: str
    slot: int
    t0: float  # SUMO time of its first report: its frame 0
    avatar: int
    frames: int = 0  # frames made so far: negative while it walks in before t0
    v0: np.ndarray | None = None  # its velocity as it appears, m/s
    last_seen: float = 0.0  # SUMO time of its last report
    gone: bool = False  # SUMO no longer reports it
    stand_goal: np.ndarray | None = None  # where its avatar was sent to stand
    root: np.ndarray | None = None  # its avatar's root (x, z) at the last frame
    errors: list = field(default_factory=list)  # per frame: root to the person's tracked path, m
    raw_errors: list = field(default_factory=list)  # and to SUMO's own position
    standing: list = field(default_factory=list)  # per frame: whether the person stands
    roots: list = field(default_factory=list)  # per frame: the avatar's root (x, z)
    path: list = field(default_factory=list)  # per frame: the person's position (x, z)
    joints: list = field(default_factory=list)  # per frame: the avatar's joints (J, 3), m
    spool: object = None  # the open file of its frames, with --out


class Track:
    """The persons' samples from SUMO's last steps, one column (slot) per person: a ring of
    SUMO times with positions on the output's ground and headings, read at any time
    between them by linear interpolation, for every person at once."""

    def __init__(self, steps: int, slots: int = 64):
        self.R = steps
        self.t = np.full(steps, -np.inf)
        self.pos = np.zeros((steps, slots, 2))  # tracked: jumps spread
        self.raw = np.zeros((steps, slots, 2))  # SUMO's own
        self.head = np.zeros((steps, slots))
        self.speed = np.zeros((steps, slots))  # SUMO's own, m/s
        self.jump = np.zeros((steps, slots))  # m of a jump still to take up
        self.offset = np.zeros((slots, 2))  # a jump not yet taken up, per slot
        self.prev = np.full((slots, 2), np.nan)  # last raw position, per slot
        self.n = 0  # steps stored
        self._order = None  # the ring's time order, as of n steps

    @property
    def slots(self) -> int:
        return self.pos.shape[1]

    def grow(self, slots: int) -> None:
        """Room for more persons: the ring's arrays gain slots on axis 1, the per-slot ones on axis 0."""
        extra = slots - self.slots
        pad = lambda a, axis, v=0.0: np.concatenate(
            [a, np.full(a.shape[:axis] + (extra,) + a.shape[axis + 1:], v)], axis)
        self.pos, self.raw, self.head = pad(self.pos, 1), pad(self.raw, 1), pad(self.head, 1)
        self.speed, self.jump = pad(self.speed, 1), pad(self.jump, 1)
        self.offset, self.prev = pad(self.offset, 0), pad(self.prev, 0, np.nan)

    def push(self, t: float, dt: float, slots: np.ndarray, xy: np.ndarray, angle: np.ndarray,
             speed: np.ndarray, cfg: SumoConfig) -> None:
        """One SUMO step: the reported persons' slots, positions, angles and speeds. A move
        past what the person's own speed walks in the step (by jump_m) is a jump: the
        rest of the move goes into the slot's offset, taken up at jump_speed."""
        k = self.n % self.R
        raw = ground(xy[:, 0], xy[:, 1]) if len(slots) else np.zeros((0, 2))
        last = self.prev[slots]
        step = np.where(np.isnan(last), 0.0, raw - last)
        d = np.linalg.norm(step, axis=1)
        walked = np.minimum(d, np.maximum(speed, 0.0) * dt)
        jump = d > walked + cfg.jump_m
        extra = step * np.where(jump, 1.0 - walked / np.maximum(d, 1e-9), 0.0)[:, None]
        off = self.offset[slots] + extra
        n = np.linalg.norm(off, axis=1, keepdims=True)
        off *= np.maximum(0.0, 1.0 - cfg.jump_speed * dt / np.maximum(n, 1e-9))
        self.offset[slots], self.prev[slots] = off, raw
        self.pos[k], self.raw[k], self.head[k] = self.pos[k - 1], self.raw[k - 1], self.head[k - 1]
        self.pos[k, slots], self.raw[k, slots], self.head[k, slots] = raw - off, raw, heading_of(angle)
        self.speed[k], self.jump[k] = self.speed[k - 1], self.jump[k - 1]
        self.speed[k, slots], self.jump[k, slots] = speed, np.linalg.norm(off, axis=1)
        self.t[k] = t
        self.n += 1

    def forget(self, slots: np.ndarray) -> None:
        self.prev[slots], self.offset[slots] = np.nan, 0.0

    def at(self, t: np.ndarray, slots: np.ndarray, what: str = "pos") -> np.ndarray:
        """Each slot's value at its time: t and slots of one shape (any), held at the ends
        of what is stored."""
        a = getattr(self, what)
        if self._order is None or self._order[0] != self.n:
            order = np.argsort(self.t)
            self._order = (self.n, order, self.t[order])
        _, order, ts = self._order
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, self.R - 1)
        j = np.minimum(i + 1, self.R - 1)
        span = ts[j] - ts[i]
        w = np.where(span > 0, np.clip((t - ts[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0), 0.0)
        lo, hi = a[order[i], slots], a[order[j], slots]
        if what == "head":
            return lo + w * np.angle(np.exp(1j * (hi - lo)))
        return lo + (w[..., None] if lo.ndim > w.ndim else w) * (hi - lo)


# ---------------------------------------------------------------- the crowd, in process or remote

class EngineCrowd:
    """The engine in this process (no server)."""

    def __init__(self, model_name: str, parallel_rows: int = 32):
        from vinn.config import ControllerConfig
        from vinn.nets.checkpoint import load_checkpoint
        from vinn.runtime.controller import Controller

        self.model = load_checkpoint(model_name)
        self.model_name = self.model.name
        u = self.model.features.units_per_metre
        self.skeleton_m = Skeleton(self.model.skeleton.names, self.model.skeleton.parents,
                                   tuple(tuple(v / u for v in o) for o in self.model.skeleton.offsets))
        # the bridge has the process to itself: both cores from small crowds on
        self.ctl = Controller(self.model, ControllerConfig(parallel_rows=parallel_rows))
        self.fps = self.model.features.fps

    def add(self, seeds, styles, positions, headings) -> np.ndarray:
        return self.ctl.add(seeds, styles=styles, positions=positions, headings=headings)

    def remove(self, ids) -> None:
        self.ctl.remove(ids)

    def steer(self, ids, velocity, facing, position) -> None:
        self.ctl.set_controls(ids, velocity=velocity, facing=facing, position=position)

    def stand(self, ids, goal, facing, position) -> None:
        self.ctl.set_controls(ids, goal=goal, goal_facing=facing, position=position)

    def pin(self, ids, position) -> None:
        self.ctl.set_controls(ids, position=position)

    def tick(self, ids):
        """Each avatar's root (x, y, z) m, local rotations (J, 4) and global joints (J, 3) m."""
        fr = self.ctl.tick(ids)
        return fr.root_position, fr.rotations, fr.positions

    def close(self) -> None:
        pass


class RemoteCrowd:
    """One `Crowd` stream of a running server, in lockstep: a request per frame with the
    adds, removals and controls gathered since the last, then that frame's arrays."""

    def __init__(self, target: str, model: str = "", api_key: str | None = None):
        import queue

        import grpc

        from ..client import unpack_crowd
        from ..gen.vinn.v1 import vinn_pb2 as pb
        from ..gen.vinn.v1 import vinn_pb2_grpc as pb_grpc

        self.pb, self.unpack = pb, unpack_crowd
        self.channel = grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 256 << 20)])
        self.q: queue.Queue = queue.Queue()
        meta = [("authorization", f"Bearer {api_key}")] if api_key else []
        self.q.put(pb.CrowdRequest(model=model))
        self.stream = pb_grpc.MotionStub(self.channel).Crowd(iter(self.q.get, None), metadata=meta)
        sk = next(self.stream).header.skeleton
        self.J, self.C = len(sk.joint_names), len(sk.foot_contacts)
        self.skeleton_m = Skeleton(tuple(sk.joint_names), tuple(sk.parents),
                                   tuple(tuple(sk.offsets[3 * j:3 * j + 3]) for j in range(self.J)))
        info = {m.name: m for m in pb_grpc.MotionStub(self.channel).ListModels(pb.ListModelsRequest(),
                                                                               metadata=meta).models}
        self.model_name = model or next(n for n, m in info.items() if m.is_default)
        self.fps = info[self.model_name].fps
        self.next_id = 0
        self._reset()

    def _reset(self) -> None:
        self.adds, self.removes, self.controls = [], [], {}

    def _control(self, i: int):
        return self.controls.setdefault(int(i), self.pb.Control())

    def add(self, seeds, styles, positions, headings) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + len(seeds))
        self.next_id += len(seeds)
        for i, s, st, p, h in zip(ids, seeds, styles, positions, headings):
            self.adds.append(self.pb.CrowdAdd(id=int(i), seed=int(s), style=st,
                                              position=self.pb.Vec2(x=float(p[0]), z=float(p[1])), heading=float(h)))
        return ids

    def remove(self, ids) -> None:
        self.removes.extend(int(i) for i in ids)

    def steer(self, ids, velocity, facing, position) -> None:
        self.pin(ids, position)
        for i, v, f in zip(ids, velocity, facing):
            c = self._control(i)
            c.velocity.x, c.velocity.z, c.facing = float(v[0]), float(v[1]), float(f)

    def stand(self, ids, goal, facing, position) -> None:
        self.pin(ids, position)
        for i, g, f in zip(ids, goal, facing):
            c = self._control(i)
            c.goal.x, c.goal.z, c.goal_facing = float(g[0]), float(g[1]), float(f)

    def pin(self, ids, position) -> None:
        for i, p in zip(ids, position):
            c = self._control(i)
            c.position.x, c.position.z = float(p[0]), float(p[1])

    def tick(self, ids):
        self.q.put(self.pb.CrowdRequest(
            add=self.adds, remove=self.removes, frames=1,
            control=[self.pb.CrowdControl(id=i, control=c) for i, c in self.controls.items()]))
        self._reset()
        msg = next(self.stream)
        while msg.WhichOneof("kind") != "frames":
            msg = next(self.stream)
        fr = self.unpack(msg.frames, self.J, self.C)
        row = {int(i): k for k, i in enumerate(fr["ids"])}
        order = np.array([row[int(i)] for i in ids])
        return fr["root_position"][order], fr["rotations"][order], fr["positions"][order]

    def close(self) -> None:
        self.q.put(None)
        self.channel.close()


# ---------------------------------------------------------------- who each person is

def person_seed(base: int, person: str) -> int:
    """A person's seed: the same for the same id and base, run after run."""
    import hashlib

    return (base + int.from_bytes(hashlib.blake2b(person.encode(), digest_size=8).digest(), "little")) % 2**64


def person_style(seed: int, mix: dict[str, float], vtype: str, by_type: dict[str, str]) -> str:
    """Its SUMO type's style where the mapping names one, else drawn from the mix by its seed."""
    if vtype in by_type:
        return by_type[vtype]
    names, w = list(mix), np.array(list(mix.values()), float)
    return names[
        int(np.searchsorted(np.cumsum(w / w.sum()), (seed % 10**9) / 10**9, side="right").clip(0, len(names) - 1))
    ]


# ---------------------------------------------------------------- the bridge

class Bridge:
    """SUMO and one crowd in lockstep: SUMO a look-ahead in front, an avatar per person."""

    def __init__(self, traci, crowd, cfg: SumoConfig, styles: dict[str, float] | None = None,
                 type_styles: dict[str, str] | None = None, seed: int = 0, keep: bool = True,
                 out: "BvhOut | None" = None):
        import traci.constants as tc

        self.sumo, self.crowd, self.cfg = traci, crowd, cfg
        self.vars = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED)
        self.dt = traci.simulation.getDeltaT()
        self.fps = crowd.fps
        self.track = Track(int(math.ceil((cfg.look_ahead_s + 1.0) / self.dt)) + 3)
        self.mix, self.by_type, self.seed, self.keep = styles or {"normal": 1.0}, type_styles or {}, seed, keep
        self.live: dict[str, Person] = {}  # reported by SUMO or still animating
        self.done: list[Person] = []
        self.free: list[int] = []
        self.t_sumo = traci.simulation.getTime()
        self.t_start = self.t_sumo
        # the animation's clock, in SUMO time: it starts a walk-in early, so that every
        # person's frames keep to it (frame k at t0 + k / fps) from the first step on
        self.t_anim = self.t_sumo - cfg.warm_s
        self.ticks = 0
        self.tick_s = 0.0  # seconds in the crowd's ticks
        self.out = out
        self.active = 0

    # ---- SUMO ahead
    def _sumo_step(self) -> bool:
        """One SUMO step, its persons into the track; False once SUMO has nothing left."""
        s = self.sumo
        if s.simulation.getMinExpectedNumber() <= 0:
            return False
        s.simulationStep()
        self.t_sumo = s.simulation.getTime()
        ids = s.person.getIDList()
        for pid in ids:
            if pid not in self.live:
                s.person.subscribe(pid, self.vars)
                self._new(pid)
        res = s.person.getAllSubscriptionResults()
        here = [pid for pid in ids if pid in res]
        slots = np.array([self.live[p].slot for p in here], np.int64)
        xy = np.array([res[p][self.vars[0]] for p in here], float).reshape(-1, 2)
        ang = np.array([res[p][self.vars[1]] for p in here], float)
        speed = np.array([res[p][self.vars[2]] for p in here], float)
        self.track.push(self.t_sumo, self.dt, slots, xy, ang, speed, self.cfg)
        seen = set(here)
        for p in self.live.values():
            if p.id in seen:
                p.last_seen = self.t_sumo
            elif not p.gone and p.t0 < self.t_sumo:
                p.gone = True
        return True

    def _new(self, pid: str) -> None:
        if not self.free:
            n = self.track.slots
            self.track.grow(2 * n)
            self.free = list(range(2 * n - 1, n - 1, -1))
        slot = self.free.pop()
        self.track.forget(np.array([slot]))
        self.live[pid] = Person(pid, slot, self.t_sumo, -1, last_seen=self.t_sumo)

    # ---- the animation's frame
    def _at(self, act: list[Person], dt=0.0, what: str = "pos") -> np.ndarray:
        """The persons' tracked path (or "raw", "head", "jump") at their frame's time plus
        each of dt (a number, or offsets (m,): then (n, m, ...)); before a person's first
        report, walked back from it at its first velocity."""
        t0 = np.array([p.t0 for p in act])[:, None]
        slots = np.array([p.slot for p in act])[:, None]
        dts = np.atleast_1d(np.asarray(dt, float))
        if what in ("pos",) and self.cfg.corner_s:  # SUMO turns corners on the spot: a person
            w = self.cfg.corner_s  # rounds them, over a triangle window
            dts = (dts[:, None] + np.array([-w, -w / 2, 0, w / 2, w])).ravel()
        t = t0 + np.array([p.frames for p in act])[:, None] / self.fps + dts
        out = self.track.at(np.maximum(t, t0), np.broadcast_to(slots, t.shape), what)
        if what in ("pos", "raw"):
            out = out + np.stack([p.v0 for p in act])[:, None] * np.minimum(t - t0, 0.0)[..., None]
        if what == "pos" and self.cfg.corner_s:
            out = np.tensordot(out.reshape(len(act), -1, 5, 2), np.array([1, 2, 3, 2, 1]) / 9, axes=([2], [0]))
        return out[:, 0] if np.ndim(dt) == 0 else out

    def _add_due(self) -> None:
        warm = round(self.cfg.warm_s * self.fps)
        due = [p for p in self.live.values() if p.avatar < 0 and p.t0 - warm / self.fps <= self.t_anim + 0.5 / self.fps]
        if not due:
            return
        slots, t0 = np.array([p.slot for p in due]), np.array([p.t0 for p in due])
        # SUMO's own speed and angle as it appears (its first steps may hold a jump)
        h0, s0 = self.track.at(t0, slots, "head"), self.track.at(t0, slots, "speed")
        for p, h, v in zip(due, h0, s0):
            p.v0, p.frames = v * np.array([math.sin(h), math.cos(h)]), -warm
        seeds = [person_seed(self.seed, p.id) for p in due]
        styles = [person_style(s, self.mix, self.sumo.person.getTypeID(p.id), self.by_type) for s, p in zip(seeds, due)]
        v0 = np.stack([p.v0 for p in due])
        head = np.where(np.linalg.norm(v0, axis=1) > self.cfg.face_travel_speed, np.arctan2(v0[:, 0], v0[:, 1]),
                        self._at(due, what="head"))
        ids = self.crowd.add(seeds, styles, self._at(due), head)
        for p, i, r in zip(due, ids, self._at(due)):
            p.avatar, p.root = int(i), r

    def _retire(self) -> None:
        out = [p for p in self.live.values() if p.avatar >= 0 and p.gone and p.t0 + p.frames / self.fps > p.last_seen]
        if not out:
            return
        self.crowd.remove([p.avatar for p in out])
        for p in out:
            del self.live[p.id]
            self.free.append(p.slot)
            self.done.append(p)
            self.finished(p)

    def finished(self, p: Person) -> None:
        if self.out is not None:
            self.out.finish(p)

    def _steer(self, act: list[Person]) -> np.ndarray:
        """Velocity from the person's path ahead plus a pull towards it, and the root pinned
        to it; a stand on the spot where it stands over the look-ahead. Returns who stands."""
        c = self.cfg
        h = 0.1
        ahead = np.linspace(0.0, c.look_ahead_s, 6)
        pts = self._at(act, np.concatenate([ahead, [c.lead_s - h, c.lead_s + h, c.aim_s, 1.0 / self.fps]]))
        path = pts[:, :6]  # (n, 6, 2)
        stand = np.linalg.norm(np.diff(path, axis=1), axis=2).max(1) / (ahead[1] - ahead[0]) < c.stand_speed
        v_ff = (pts[:, 7] - pts[:, 6]) / (2 * h)
        root = np.stack([p.root for p in act])
        vel = v_ff + c.gain * (pts[:, 8] - root)
        vel *= np.minimum(1.0, c.max_speed / np.maximum(np.linalg.norm(vel, axis=1, keepdims=True), 1e-9))
        # SUMO's angle is where its person faces (walking, or backing up a step); a jump
        # being taken up moves the path sideways, and the body turns that way rather than
        # side-stepping it
        fast = np.linalg.norm(v_ff, axis=1) > c.face_travel_speed
        jumping = self._at(act, c.lead_s, "jump") > c.stand_move_m
        head = self._at(act, [c.lead_s, c.look_ahead_s], "head")
        face = np.where(fast & jumping, np.arctan2(v_ff[:, 0], v_ff[:, 1]), head[:, 0])
        pin = pts[:, 9]  # where it is at the frame made
        go = np.flatnonzero(~stand)
        if len(go):
            self.crowd.steer([act[k].avatar for k in go], vel[go], face[go], pin[go])
            for k in go:
                act[k].stand_goal = None
        spot, spot_face = path[:, -1], head[:, 1]
        new = [k for k in np.flatnonzero(stand) if act[k].stand_goal is None
               or np.linalg.norm(act[k].stand_goal - spot[k]) > c.stand_move_m]
        if new:
            self.crowd.stand([act[k].avatar for k in new], spot[new], spot_face[new], pin[new])
            for k in new:
                act[k].stand_goal = spot[k]
        still = np.setdiff1d(np.flatnonzero(stand), new)
        if len(still):
            self.crowd.pin([act[k].avatar for k in still], pin[still])
        return stand

    def frame(self) -> None:
        """One animation frame: SUMO run ahead, avatars added, steered, ticked, retired."""
        while self.t_sumo < self.t_anim + self.cfg.look_ahead_s + self.cfg.corner_s + self.dt and self._sumo_step():
            pass
        self._add_due()
        act = [p for p in self.live.values() if p.avatar >= 0]
        if act:
            stand = self._steer(act)
            t = time.perf_counter()
            root, rot, joints = self.crowd.tick([p.avatar for p in act])
            self.tick_s += time.perf_counter() - t
            for p in act:
                p.frames += 1
            here, raw = self._at(act), self._at(act, what="raw")  # at the frame made
            r2 = root[:, [0, 2]]
            err, rerr = np.linalg.norm(r2 - here, axis=1), np.linalg.norm(r2 - raw, axis=1)
            for k, p in enumerate(act):
                p.root = r2[k]
                if p.frames < 0:  # walking in: not its person's yet
                    continue
                if self.keep:
                    p.roots.append(r2[k])
                    p.errors.append(err[k])
                    p.raw_errors.append(rerr[k])
                    p.standing.append(bool(stand[k]))
                    p.path.append(raw[k])
                    p.joints.append(joints[k])
                self.record(p, rot[k], joints[k, 0])
        self.active = len(act)
        self.ticks += 1
        self.t_anim += 1.0 / self.fps
        self._retire()

    def record(self, p: Person, rotations: np.ndarray, hips: np.ndarray) -> None:
        if self.out is not None:
            self.out.record(p, rotations, hips)

    def running(self) -> bool:
        return bool(self.live) or self.sumo.simulation.getMinExpectedNumber() > 0

    def run(self, until: float | None = None, progress=None, realtime: bool = False) -> None:
        """To SUMO's end (or `until`, SUMO time); `realtime` paces a frame per 1 / fps."""
        start, t_start = time.perf_counter(), self.t_anim
        while self.running() and (until is None or self.t_anim < until):
            self.frame()
            if realtime:
                lag = (self.t_anim - t_start) - (time.perf_counter() - start)
                if lag > 0:
                    time.sleep(lag)
            if progress is not None:
                progress(self)

    def close(self) -> None:
        """The persons still live (a run cut short by `until`) end with what they have."""
        for p in list(self.live.values()):
            if p.avatar >= 0:
                self.done.append(p)
                self.finished(p)
        self.live.clear()


# ---------------------------------------------------------------- figures

def _stretches(mask: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """(start, end) of each run of True at least min_len long."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.flatnonzero(np.diff(m))
    return [(a, b) for a, b in zip(d[::2], d[1::2]) if b - a >= min_len]


def person_figures(p: Person, model, fps: float) -> dict:
    """Tracking, standing and skate figures of one person's avatar, from the joints sent."""
    from vinn.data.features import foot_contacts
    from vinn.training.evaluation import touch_downs
    from vinn.training.motion_report import clip_metrics

    e, raw, st = np.array(p.errors), np.array(p.raw_errors), np.array(p.standing, bool)
    out = {"person": p.id, "frames": len(e), "p50_m": float(np.median(e)), "p95_m": float(np.percentile(e, 95)),
           "max_m": float(e.max()), "raw_p95_m": float(np.percentile(raw, 95)), "raw_max_m": float(raw.max()),
           "standing_s": float(st.sum() / fps)}
    if model is not None:  # a server's model this process cannot load has no feet figures
        g = np.stack(p.joints).astype(np.float64) * model.features.units_per_metre
        out["skate_contact"] = clip_metrics(g, model.skeleton, model.features)["skate_contact"]
    # standing: from a second after the person stops (its avatar's last step) until it moves
    settle = round(1.0 * fps)
    roots = np.array(p.roots)
    import torch
    contacts = None if model is None else foot_contacts(torch.from_numpy(g), model.skeleton, model.features)
    speeds, steps, paths = [], 0, []
    for a, b in _stretches(st, settle + round(0.5 * fps)):
        a += settle
        d = np.linalg.norm(np.diff(roots[a:b], axis=0), axis=1)
        speeds.append(float(d.mean() * fps))
        paths.append(float(d.sum()))
        steps += 0 if contacts is None else len(touch_downs(contacts[a:b]))
    out.update(stands=len(speeds), stand_speed_max=max(speeds, default=0.0), stand_steps=steps,
               stand_path_max_m=max(paths, default=0.0))
    return out


def figures(persons: list[Person], model, fps: float) -> dict:
    """Per person and over all their frames."""
    rows = [person_figures(p, model, fps) for p in persons if len(p.errors) > 1]
    e = np.concatenate([p.errors for p in persons if len(p.errors) > 1])
    raw = np.concatenate([p.raw_errors for p in persons if len(p.errors) > 1])
    return {"persons": rows, "frames": int(len(e)), "p50_m": float(np.median(e)), "p95_m": float(np.percentile(e, 95)),
            "max_m": float(e.max()), "raw_p95_m": float(np.percentile(raw, 95)), "raw_max_m": float(raw.max()),
            "stand_speed_max": max((r["stand_speed_max"] for r in rows), default=0.0),
            "stand_steps": sum(r["stand_steps"] for r in rows),
            "stand_path_max_m": max((r["stand_path_max_m"] for r in rows), default=0.0),
            "skate_contact_median": float(np.median([r.get("skate_contact", np.nan) for r in rows]))}


# ---------------------------------------------------------------- output

class BvhOut:
    """One BVH per person in `folder` (`<person id>.bvh`, metres, the output's axes), its
    frames spooled to disk while the person lives so that memory stays bounded; with
    `scene`, each finished person's motion and t0 are also kept for one GLB of the whole
    scene (scene_glb)."""

    def __init__(self, folder: str | Path, skeleton_m: Skeleton, fps: float, scene: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.skel, self.fps = skeleton_m.with_end_sites(1.0), fps
        self.spool = Path(tempfile.mkdtemp(prefix="vinn-sumo-", dir=self.folder))
        self.written: list[Path] = []
        self.scene: list | None = [] if scene else None

    def record(self, p: Person, rotations: np.ndarray, hips: np.ndarray) -> None:
        if p.spool is None:
            p.spool = open(self.spool / f"{len(self.written)}-{abs(hash(p.id))}.f32", "wb")
        frame = np.concatenate([np.asarray(hips, np.float32).ravel(), np.asarray(rotations, np.float32).ravel()])
        frame.tofile(p.spool)

    def finish(self, p: Person) -> Path | None:
        import torch

        from vinn.motion.bvh import write_bvh
        from vinn.motion.clip import Motion

        if p.spool is None:
            return None
        p.spool.close()
        J = len(self.skel)
        a = np.fromfile(p.spool.name, np.float32).reshape(-1, 3 + 4 * J)
        os.unlink(p.spool.name)
        pos = self.skel.offsets_tensor().expand(len(a), J, 3).clone()
        pos[:, 0] = torch.from_numpy(a[:, :3]).double()
        rot = torch.from_numpy(a[:, 3:].reshape(-1, J, 4)).double()
        out = self.folder / f"{safe_name(p.id)}.bvh"
        motion = Motion(self.skel, rot, pos, 1.0 / self.fps, "ZXY", p.id)
        write_bvh(out, motion)
        self.written.append(out)
        if self.scene is not None:  # kept in float32: the GLB's precision, half the memory
            self.scene.append((Motion(self.skel, rot.float(), pos.float(), motion.frame_time, "ZXY", p.id), p.t0))
        return out

    def scene_glb(self, path: str | Path, begin: float) -> Path | None:
        """Every finished person in one GLB (gltf.scene_to_glb), metres, in SUMO time less
        the scenario's `begin`, each shown from its t0 while it lives; None without any."""
        from vinn.motion.gltf import scene_to_glb

        if not self.scene:
            return None
        path = Path(path)
        path.write_bytes(scene_to_glb([(m, max(t0 - begin, 0.0)) for m, t0 in self.scene], 1.0, name="sumo"))
        return path

    def close(self) -> None:
        for f in self.spool.glob("*"):
            f.unlink()
        self.spool.rmdir()


def safe_name(person: str) -> str:
    """A person's id as a file name: SUMO ids may hold any character but these stay."""
    keep = "".join(c if c.isalnum() or c in "-_.#" else "_" for c in person).lstrip(".")
    return keep[:120] or "person"


def plot_paths(persons: list[Person], out: str | Path) -> Path:
    """Top view: each person's path in SUMO against its avatar's root."""
    from vinn.motion.render import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 8))
    for k, p in enumerate(persons):
        if len(p.path) < 2:
            continue
        P, R = np.array(p.path), np.array(p.roots)
        col = f"C{k % 10}"
        ax.plot(P[:, 0], -P[:, 1], "-", color=col, lw=3, alpha=0.35)
        ax.plot(R[:, 0], -R[:, 1], "-", color=col, lw=0.8)
        ax.annotate(p.id, (P[0, 0], -P[0, 1]), fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("SUMO x (m) = output x")
    ax.set_ylabel("SUMO y (m) = -output z")
    ax.set_title("SUMO's persons (wide) and their avatars' roots (thin)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


# ---------------------------------------------------------------- generated scenarios

def grid_scenario(folder: str | Path, persons: int, grid: int = 5, length: float = 50.0, cycle: float = 60.0,
                  depart_s: float = 5.0, seed: int = 0) -> Path:
    """A grid of traffic lights with sidewalks and crossings (SUMO's netgenerate) and
    `persons` pedestrians between random streets, all out within depart_s: the benchmark's
    scenarios and a check on grids other than the test's. Returns the .sumocfg."""
    import subprocess

    import sumo

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    net = d / "grid.net.xml"
    subprocess.run([str(Path(sumo.SUMO_HOME) / "bin" / "netgenerate"), "--grid", "--grid.number", str(grid),
                    "--grid.length", str(length), "--default-junction-type", "traffic_light",
                    "--tls.cycle.time", str(int(cycle)), "--sidewalks.guess", "--crossings.guess", "--walkingareas",
                    "--seed", str(seed), "-o", str(net)], check=True, capture_output=True)
    import re

    edges = sorted(set(re.findall(r'<edge id="([A-Z]+\d+[A-Z]+\d+)"', net.read_text())))
    rng = np.random.default_rng(seed)
    people = []  # (depart, line): SUMO wants them in order of departure
    for i in range(persons):
        a, b = rng.choice(len(edges), 2, replace=False)
        kind = "slow" if rng.random() < 0.25 else "ped"
        depart = round(rng.uniform(0, depart_s), 1)
        people.append((depart, f'    <person id="p{i}" depart="{depart:.1f}" type="{kind}" '
                               f'departPos="{rng.uniform(5, length - 15):.1f}"><walk from="{edges[a]}" '
                               f'to="{edges[b]}" arrivalPos="{rng.uniform(5, length - 15):.1f}"/></person>'))
    people.sort(key=lambda p: p[0])
    lines = ['<routes>', '    <vType id="ped" vClass="pedestrian"/>',
             '    <vType id="slow" vClass="pedestrian" speedFactor="0.7"/>', *(line for _, line in people), '</routes>']
    (d / "persons.rou.xml").write_text("\n".join(lines) + "\n")
    cfg = d / "scenario.sumocfg"
    cfg.write_text('<configuration>\n    <input><net-file value="grid.net.xml"/><route-files value="persons.rou.xml"/>'
                   '</input>\n    <time><begin value="0"/><step-length value="0.1"/></time>\n'
                   '    <processing><pedestrian.model value="striping"/></processing>\n</configuration>\n')
    return cfg


def sumo_bench(sizes: list[int], seconds: float, model: str = "vinn-crowd") -> list[dict]:
    """The bridge's real-time factor (SUMO seconds per wall second) on generated grids with
    this many persons, all out before measuring starts, in process on the given model."""
    rows = []
    crowd = EngineCrowd(model)
    for n in sizes:
        with tempfile.TemporaryDirectory() as d:
            grid = max(4, int(math.ceil(math.sqrt(n / 4))))
            traci = sumo_connection(grid_scenario(d, n, grid=grid, depart_s=5.0))
            try:
                crowd.ctl.remove(crowd.ctl.ids.copy())
                b = Bridge(traci, crowd, SumoConfig(), keep=False)
                b.run(until=6.0)  # everyone out
                t, t_sim, ticks = time.perf_counter(), b.t_anim, b.tick_s
                b.run(until=6.0 + seconds)
                wall = time.perf_counter() - t
                b.close()
            finally:
                traci.close()
        rows.append({"persons": n, "avatars": b.active, "sumo_s": round(b.t_anim - t_sim, 1),
                     "wall_s": round(wall, 2), "realtime_factor": round((b.t_anim - t_sim) / wall, 2),
                     "engine_share": round((b.tick_s - ticks) / wall, 2)})
    return rows
