"""The batched run-time controller: N avatars advance one frame per tick in one forward pass.

Per avatar it keeps the trajectory history and future, gait, style, phase, last pose, a
seeded random stream and the eps in use, all as arrays with one row per avatar; nothing
on the tick loops over avatars. Positions and velocities at this interface are in metres
(and m/s); inside, the skeleton's units, as the features were computed.
"""
from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..config import GESTURES, PHASE_FUNCTIONS, ControllerConfig, Sampling
from ..data.features import gait_ramps
from ..nets.checkpoint import TrainedModel
from ..nets.distilled import DistilledNetwork
from . import pose, step
from .avatars import Column, blank
from .distilled_pass import DistilledPass
from .memory import populate
from .phase_table import PhaseTable, run_dtype
from .requests import Limits, RequestError, check_control, check_start
from .retarget import kernels as rig_kernels
from .rng import normals
from .rows import cores, over_rows

CODE_STREAM = 0xC0DE5EED  # keys the take-code stream apart from the eps stream of a seed
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}  # config.DTYPE_NAMES
TWO_PI = 2 * math.pi
FRAME, STEP, SMOOTH = (s.code for s in Sampling)  # the sampling codes the state holds


@dataclass
class Frames:
    """One tick's output for the avatars in `ids` (row order)."""

    ids: np.ndarray  # (N,)
    frame: np.ndarray  # (N,) index of this frame in each avatar's life
    root_position: np.ndarray  # (N, 3) metres, on the ground
    heading: np.ndarray  # (N,) radians about +Y, 0 faces +Z
    rotations: np.ndarray | None  # (N, J, 4) local quaternions (w, x, y, z); joint 0 in world
    positions: np.ndarray  # (N, J, 3) global joint positions, metres
    contacts: np.ndarray  # (N, C) foot contact in [0, 1]
    phase: np.ndarray  # (N,) radians
    sixd: np.ndarray  # (N, J, 6) the network's rotations (joint 0 relative to the root frame)

    def rows(self, lo: int, hi: int) -> "Frames":
        return self.take(slice(lo, hi))

    def take(self, rows: slice | np.ndarray) -> "Frames":
        """These rows; all of them in order is these frames themselves (no copy)."""
        if isinstance(rows, np.ndarray) and np.array_equal(rows, np.arange(len(self.ids))):
            return self
        return Frames(*(None if getattr(self, k) is None else getattr(self, k)[rows]
                        for k in self.__dataclass_fields__))


def sixd_to_quat(sixd: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Frame rotations (..., J, 4) from the network's 6-D output (..., J, 6), for any leading
    shape (a tick's avatars or a whole clip), joint 0 turned by the heading (...)."""
    lead = sixd.shape[:-2]
    out = np.empty(lead + sixd.shape[-2:-1] + (4,), np.float32)
    flat = sixd.reshape((-1,) + sixd.shape[-2:]).astype(np.float32, copy=False)
    over_rows(pose.sixd_to_quat, len(flat), flat, np.ascontiguousarray(heading, np.float32).reshape(-1),
              out.reshape((-1,) + out.shape[-2:]))
    return out


_TABLES: "weakref.WeakKeyDictionary[torch.nn.Module, dict]" = weakref.WeakKeyDictionary()


def phase_table(model: TrainedModel, name: str, dtype: torch.dtype) -> PhaseTable | DistilledPass:
    """The run-time layout of the phase function (eq. 9 exactly, or PFNN's tables), made
    once per network and shared by every controller of it (the tables are large)."""
    if name not in PHASE_FUNCTIONS:
        raise ValueError(f"unknown phase function {name!r}; one of {', '.join(PHASE_FUNCTIONS)}")
    spec = PHASE_FUNCTIONS[name]
    cache = _TABLES.setdefault(model.net, {})
    if isinstance(model.net, DistilledNetwork):  # no phase function: one layout
        name = "dense"
    if (name, dtype) not in cache:
        cache[(name, dtype)] = (DistilledPass(model.net, dtype) if name == "dense"
                                else PhaseTable(model.net, spec[1], spec[0], dtype))
    return cache[(name, dtype)]


def seed_array(seeds) -> np.ndarray:
    """Seeds as the random streams take them: any integer in 0..2**64 - 1 (gRPC's uint64)."""
    a = np.atleast_1d(np.asarray(seeds))
    if a.dtype.kind == "u" or (a.dtype.kind == "i" and (a >= 0).all()):  # a crowd's array
        return a.astype(np.uint64)
    a = np.atleast_1d(np.asarray(seeds, dtype=object))  # Python ints of any size, or not ints
    if not all(isinstance(v, (int, np.integer)) and 0 <= v < 2**64 for v in a):
        raise ValueError(f"seeds must be integers in 0..2**64 - 1, got {a[:5].tolist()}")
    return a.astype(np.uint64)


def _dir(angle: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(angle), np.cos(angle)], -1)


class Controller:
    """Drives many avatars of one model, or of several that share its features, output and
    skeleton (levels of detail: `companions`, such as a cheaper crowd network), each avatar
    on one of them (state "net") and free to move between them (`set_model`). Rows are
    compact and in id order."""

    def __init__(self, model: TrainedModel, cfg: ControllerConfig | None = None,
                 companions: tuple[TrainedModel, ...] = ()):
        self.model, self.cfg = model, cfg or ControllerConfig()
        for c in companions:
            why = lod_mismatch(model, c)
            if why:
                raise ValueError(f"model {c.name!r} cannot share avatars with {model.name!r}: {why}")
        self.models = (model, *companions)
        if self.cfg.dtype not in ("auto", *DTYPES):
            raise ValueError(f"unknown dtype {self.cfg.dtype!r}; one of auto, {', '.join(DTYPES)}")
        self.dtype = DTYPES[run_dtype(self.cfg.dtype)]
        f = model.features
        self.f = f
        self.scale = f.units_per_metre
        self.J, self.G, self.S = len(model.skeleton), len(f.gaits), len(f.styles)
        self.H = -min(f.window) + 1
        self.fut_offsets = np.array([o for o in f.window if o > 0], dtype=np.float32)
        blend_t = self.fut_offsets / (max(f.window) + (f.window[1] - f.window[0]))
        self.window = step.Window(past=np.array([self.H - 1 + o for o in f.window if o <= 0], np.int64),
                                  fut_offsets=self.fut_offsets,
                                  sp=(1 - (1 - blend_t) ** self.cfg.bias_pos).astype(np.float32),
                                  sd=(1 - (1 - blend_t) ** self.cfg.bias_dir).astype(np.float32),
                                  pred_idx=np.array([f.future.index(o) for o in self.fut_offsets.astype(int)],
                                                    np.int64))
        self.eps_dims = [m.net.eps_dim if m.net.stochastic else 0 for m in self.models]
        self.E = max(model.net.eps_dim, *self.eps_dims)
        yl = model.y_layout
        self.ys = {g: yl.slice(g) for g, _ in yl.groups}
        xl = model.x_layout
        self.x_cols = step.XCols(*(xl.slice(g).start if g in dict(xl.groups) else 0 for g in step.XCols._fields))
        self.y_cols = step.YCols(*(yl.slice(g).start for g in step.YCols._fields))
        self.rest_pose = model.stats["x_mean"][xl.slice("joint_pos")].numpy().reshape(self.J, 3)
        self.tables = [phase_table(m, m.phase_function or self.cfg.phase_function, self.dtype) for m in self.models]
        self.y_scale = [(m.stats["y_std"].numpy(), m.stats["y_mean"].numpy()) for m in self.models]
        self.table = self.tables[0]
        self.binned = any(tb.sorts_rows for tb in self.tables)
        self.parallel_rows = self.cfg.distilled_parallel_rows if isinstance(self.table, DistilledPass) \
            else self.cfg.parallel_rows
        self.offsets_m = (model.skeleton.offsets_tensor().numpy() / self.scale).astype(np.float32)
        self.parents = np.array(model.skeleton.parents, np.int64)
        self.legs = foot_chains(model)
        self.body = pose.Body(self.offsets_m, self.parents, self.legs, float(self.cfg.foot_blend_frames),
                              math.radians(self.cfg.toe_turn_deg), self.cfg.lock_reach, self.cfg.stand_reach,
                              self.cfg.contact_shown)
        c = self.cfg
        per_frame = self.scale / f.fps  # m/s to skeleton units a frame
        self.settings = step.Settings(
            ramp_index=gait_ramps(f)[1],
            jog=np.array([*(v * self.scale / f.fps for v in f.jog_speeds), f.jog_run_share]),
            gait_blend=float(c.gait_blend),
            gesture_idle=float(c.gesture_idle),
            stand_hold=float(c.stand_contact),
            pose_blend=float(c.pose_blend),
            metres=1.0 / self.scale,
            x_mean=model.stats["x_mean"].numpy(),
            x_scale=(1.0 / model.stats["x_std"].numpy()).astype(np.float32),
            loop=np.array(
                [
                    c.speed_loop_rate,
                    c.intensity_rate,
                    c.speed_loop_frames,
                    c.settle_frames,
                    *c.speed_loop_gain,
                    c.direction_loop_rate,
                    math.radians(c.direction_fix_deg),
                    c.direction_loop_frames,
                    math.radians(c.direction_give_deg),
                    c.run_share_rate,
                    c.lowest_run_share,
                    c.stride_rate,
                    *c.stride_range,
                    c.direction_give_rate,
                    math.cos(math.radians(c.stride_within_deg)),
                    c.brake_margin,
                    c.brake_slack * per_frame,
                    c.brake_floor,
                    c.stride_ease,
                    c.brake_frames,
                    c.brake_release,
                    c.walk_cap,
                    c.walk_cap_gain,
                    c.speed_settle_frames,
                ],
                np.float64,
            ),
            pin=np.array(
                [1.0 - math.exp(-c.pin_rate / f.fps), c.pin_speed * self.scale / f.fps, c.pin_step_share], np.float64
            ),
        )
        deg = math.pi / 180 / f.fps
        self.steering = step.Steer(
            accel=c.max_accel * per_frame / f.fps, slow=c.max_decel * per_frame / f.fps, turn=c.max_turn_rate * deg,
            reverse=math.cos(math.radians(c.reversal_deg)), decel=c.goal_decel * per_frame / f.fps,
            lead=c.goal_lead_s * f.fps, min_speed=c.goal_min_speed * per_frame, radius=c.goal_radius * self.scale,
            release=c.goal_release * self.scale,
            face_radius=c.goal_face_radius * self.scale, side=math.radians(c.side_deg),
            run_side=math.radians(c.run_side_deg), back=math.radians(c.back_deg),
            walk_speed=c.walk_speed * per_frame, back_speed=c.back_speed * per_frame, settled=c.settle_frames)
        self.gesture_cols = xl.slice("gesture") if "gesture" in dict(xl.groups) else slice(0, 0)
        self.code_cols = xl.slice("code") if "code" in dict(xl.groups) else slice(0, 0)
        self.spreads = [code_spreads(m) for m in self.models]
        self.code_dim = self.spreads[0][0].shape[1]
        # a style control redraws codes only where some network's spread depends on the style
        self.codes_by_style = any("styles" in (m.meta.get("take_code") or {}) for m in self.models)
        self.limits = Limits.of(self.models, self.cfg)
        self.gesture_timers = False  # whether any avatar's gesture or its release is timed
        self.next_id = 0
        self.columns = self._columns()
        self.state = self._blank(0, 0)
        self._store: dict[str, np.ndarray] = {}  # where reserve() left room, per state array
        self._bufs: dict[str, np.ndarray] = {}  # the tick's scratch arrays (_scratch)
        # called with each tick's network inputs (x, phase, eps) where set: distillation's rollouts
        self.tap: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None

    # ------------------------------------------------------------ avatars

    def _columns(self) -> dict[str, Column]:
        """Every per-avatar array (the network's inputs and outputs kept from frame to frame,
        the controls, the random streams), with a new avatar's value."""
        f32, K, legs = np.float32, len(self.fut_offsets), len(self.legs)
        stand = np.zeros(self.G, f32)
        stand[self.f.gaits.index("stand")] = 1
        ahead = np.array([0, 1], f32)  # a direction: facing +Z
        C = lambda shape, dtype=f32, new=0, carried=True: Column(shape, dtype, new, carried)
        return {
            "ids": C((), np.int64, carried=False), "net": C((), np.int8, carried=False),  # its network (LOD)
            "net_from": C((), np.int8, carried=False), "net_blend": C((), f32, 1, carried=False),
            "seed": C((), np.uint64, carried=False), "draws": C((), np.int64, carried=False),  # eps stream
            "frame": C((), np.int64),
            "sampling": C((), np.int8, Sampling(self.cfg.sampling).code, carried=False),
            # the trajectory window (eq. 5's inputs): past samples, the root, the future
            "hist_pos": C((self.H, 2)), "hist_dir": C((self.H, 2), new=ahead),
            "hist_gait": C((self.H, self.G), new=stand),
            "root": C((2,)), "heading": C(()), "fut_pos": C((K, 2)), "fut_dir": C((K, 2), new=ahead),
            "gait": C((self.G,), new=stand), "style": C((self.S,)), "phase": C(()),
            "jpos": C((self.J, 3), new=self.rest_pose), "jvel": C((self.J, 3)),
            "eps": C((self.E,)), "eps_next": C((self.E,)), "step_start": C(()),  # VINN's noise (3.4)
            # the controls
            "vel": C((2,)), "face": C(()), "facing": C(()), "facing_set": C((), bool),
            "gait_target": C((self.G,), new=stand),
            # steering (step.steer): the commanded velocity, or a goal
            "vel_cmd": C((2,)), "goal": C((2,)), "goal_set": C((), bool), "goal_speed": C(()),
            "goal_facing": C(()), "goal_facing_set": C((), bool), "goal_done": C((), bool),
            "gait_auto": C((), bool, True), "traj": C((K, 2)), "traj_set": C((), bool),
            "pin": C((2,)), "pin_set": C((), bool, carried=False),  # for the next frame only
            "code": C((self.code_cols.stop - self.code_cols.start,)),
            "gesture": C((self.gesture_cols.stop - self.gesture_cols.start,)),
            "gesture_until": C((), np.int64, -1), "gesture_release": C((), np.int64, -1),
            # the speed loop (step._speed_row) and the style's natural speeds
            "speed_gain": C((), f32, 1), "move_avg": C((2,)), "settle": C((), np.int64), "intensity": C(()),
            "run_shift": C(()),
            "speed_cmd": C(()), "natural": C((2,)), "travel": C((2,)), "dir_fix": C(()), "face_give": C(()),
            "stride": C((), f32, 1), "net_speed": C(()), "brake": C((), f32, 1),
            "slower": C((), np.int64, 1 << 30),
            # the foot locks (pose.frame_pose)
            "foot_ik": C((), bool, self.cfg.foot_lock), "foot_lock": C((legs, 2, 3)), "foot_weight": C((legs, 2)),
            "foot_on": C((legs, 2), bool),
            # a rig's toe locks, for an avatar whose frames are retargeted (retarget.new_locks)
            "rig_toe_lock": C((legs, 3), np.float64), "rig_toe_weight": C((legs,), np.float64),
            "rig_toe_on": C((legs,), bool),
        }

    def _blank(self, n: int, first_id: int) -> dict[str, np.ndarray]:
        new = blank(self.columns, n)
        new["ids"] = np.arange(first_id, first_id + n, dtype=np.int64)
        return new

    def __len__(self) -> int:
        return len(self.state["ids"])

    @property
    def max_speed(self) -> float:
        """m/s: the fastest a command may ask (Limits)."""
        return self.limits.max_speed

    @property
    def ids(self) -> np.ndarray:
        return self.state["ids"]

    def add(self, seeds, styles=None, positions=None, headings=None, sampling=None,
            state: dict[str, np.ndarray] | None = None, models=None) -> np.ndarray:
        """Add avatars; returns their ids. `state` (from `snapshot`) starts them mid-motion;
        `models` names each one's network (a name or one per avatar; None: the first)."""
        check_start(self.limits, styles, positions, headings, sampling, models)
        seeds = seed_array(seeds)
        n = len(seeds)
        new = self._blank(n, self.next_id)
        if state is not None:
            for k, c in self.columns.items():
                if c.carried and state[k].shape[1:] == new[k].shape[1:]:
                    new[k] = np.array(np.broadcast_to(state[k], new[k].shape))
        if models is not None:
            new["net"] = self.net_index(models, n)
        new["seed"] = seeds
        if styles is not None:
            new["style"] = self.style_vectors(styles, n)
        elif state is None:
            new["style"][:, 0] = 1
        new["natural"] = self._natural_units(new["style"])
        if positions is not None:
            p = (np.broadcast_to(np.asarray(positions, np.float64), (n, 2)) * self.scale).astype(np.float32)
            new["root"] = p.copy()
            new["hist_pos"][:] = p[:, None]
            new["fut_pos"][:] = p[:, None]
        if headings is not None:
            h = np.broadcast_to(np.asarray(headings, np.float32), (n,)).copy()
            new["heading"], new["facing"], new["face"] = h, h, h
            new["hist_dir"][:] = _dir(h)[:, None]
            new["fut_dir"][:] = _dir(h)[:, None]
        if sampling is not None:
            new["sampling"][:] = [Sampling(s).code for s in np.broadcast_to(np.asarray(sampling, object), (n,))]
        new["eps"] = self._draw(new, np.arange(n))
        new["eps_next"] = self._draw(new, np.arange(n))
        new["code"] = self.take_codes(seeds, new["net"], new["style"])  # the seed's own, even from a state
        if state is not None:
            self.gesture_timers = True  # checked (and cleared) at the next tick
        self.next_id += n
        for k in self.columns:
            self.state[k] = self._append(k, new[k])
        return new["ids"]

    def reserve(self, n: int) -> None:
        """Room for n more avatars: adds in chunks then append in place instead of copying
        every row at each chunk (a big add in chunks copies its rows over and over), and the
        tick's own scratch arrays are sized for them (see prefault)."""
        for k in self.columns:
            cur = self.state[k]
            if self._spare(k) < n:
                store = np.empty((len(cur) + n,) + cur.shape[1:], cur.dtype)
                store[:len(cur)] = cur
                self._store[k] = store
                self.state[k] = store[:len(cur)]
        for name, width in self._scratch_shapes().items():
            self._scratch(name, len(self) + n, width)

    def prefault(self) -> None:
        """Fault in the rows reserve() left free and the tick's scratch arrays, from any
        thread (memory.populate changes no byte, so a tick may run meanwhile): their
        first touch inside a tick would stall the real-time clock."""
        for k, store in list(self._store.items()):
            populate(store[len(self.state[k]):])
        for buf in list(self._bufs.values()):
            populate(buf)

    def _scratch_shapes(self) -> dict[str, tuple]:
        return {"x": (self.model.x_layout.size,), "sixd": (self.J, 6)}

    def _scratch(self, name: str, rows: int, width: tuple) -> np.ndarray:
        """A tick-internal array of `rows` rows, a view of a buffer kept from tick to tick
        (grown as needed): its memory is touched once, not every tick."""
        buf = self._bufs.get(name)
        if buf is None or len(buf) < rows:
            buf = self._bufs[name] = np.empty((rows,) + width, np.float32)
        return buf[:rows]

    def _spare(self, k: str) -> int:
        """Rows free behind state[k] in its store (0 if state[k] is no longer its prefix)."""
        cur, store = self.state[k], self._store.get(k)
        if store is None or cur.__array_interface__["data"][0] != store.__array_interface__["data"][0]:
            return 0
        return len(store) - len(cur)

    def _append(self, k: str, rows: np.ndarray) -> np.ndarray:
        cur = self.state[k]
        if self._spare(k) < len(rows):
            return np.concatenate([cur, rows])
        n = len(cur)
        self._store[k][n:n + len(rows)] = rows
        return self._store[k][:n + len(rows)]

    def remove(self, ids) -> None:
        keep = ~np.isin(self.state["ids"], np.atleast_1d(ids))
        for k in self.columns:
            self.state[k] = self.state[k][keep]

    def row_index(self, ids) -> np.ndarray:
        """Rows of avatars by id (ids are handed out rising and rows keep their order)."""
        ids = np.atleast_1d(np.asarray(ids, np.int64))
        have = self.state["ids"]
        rows = np.minimum(np.searchsorted(have, ids), max(len(have) - 1, 0))
        missing = (have[rows] != ids) if len(have) else np.ones(len(ids), bool)
        if missing.any():
            raise KeyError(f"no avatar with id {int(ids[np.argmax(missing)])}")
        return rows

    def rig_locks(self, ids) -> tuple[rig_kernels.RigLocks, np.ndarray]:
        """These avatars' toe locks on their rig (export.frames_on_rig): the columns
        themselves, written in place, and each avatar's row in them."""
        st = self.state
        return rig_kernels.RigLocks(st["rig_toe_lock"], st["rig_toe_weight"], st["rig_toe_on"], st["foot_ik"]), \
            self.row_index(ids)

    def snapshot(self, ids) -> dict[str, np.ndarray]:
        """A copy of some avatars' state, to start others (of any model) from it."""
        r = self.row_index(ids)
        return {k: self.state[k][r].copy() for k in self.columns}

    def take_codes(self, seeds: np.ndarray, nets: np.ndarray | None = None,
                   styles: np.ndarray | None = None) -> np.ndarray:
        """Each avatar's own take code, held for its life (and its style's): drawn from the
        spread of its style's learned codes on its network (mean + L n, code_spreads) by a
        stream of its seed apart from the eps stream (the same n on every network and style,
        so a seed stays at the same place in each spread)."""
        if not self.code_dim:
            return np.zeros((len(seeds), 0), np.float32)
        n = normals(seeds ^ np.uint64(CODE_STREAM), np.zeros(len(seeds), np.int64), self.code_dim)
        nets = np.zeros(len(seeds), np.int8) if nets is None else nets
        style = np.zeros(len(seeds), np.int64) if styles is None else np.argmax(styles, 1)
        out = np.empty_like(n)
        for k in np.unique(nets):
            means, chols = self.spreads[k]
            sel = nets == k
            out[sel] = codes_at(n[sel], means, chols, style[sel])
        return out

    def net_index(self, models, n: int) -> np.ndarray:
        """(n,) network indices from a model name or names ("" or None: the first)."""
        names = [m.name for m in self.models]
        wanted = [models] * n if models is None or isinstance(models, str) else list(models)
        out = np.zeros(n, np.int8)
        for i, m in enumerate(wanted):
            if m:
                out[i] = names.index(m)  # known: requests.check_start / check_control
        return out

    def set_model(self, ids, models) -> None:
        """Move live avatars onto another network (a level of detail): the state they share
        (trajectory, pose, phase, gait, and eps where the widths agree) carries on; the take
        code is the seed's on the new network."""
        check_control(self.limits, model=models)
        r = self.row_index(ids)
        self._move(r, self.net_index(models, len(r)))

    def _move(self, r: np.ndarray, nets: np.ndarray) -> None:
        st = self.state
        change = st["net"][r] != nets
        moved = r[change]
        if not len(moved):
            return
        widths = np.array(self.eps_dims)
        before = widths[st["net"][moved]]
        # the output fades from the old network's to the new one's over lod_blend_frames
        st["net_from"][moved], st["net_blend"][moved] = st["net"][moved], 0.0
        st["net"][moved] = nets[change]
        st["code"][moved] = self.take_codes(st["seed"][moved], st["net"][moved], st["style"][moved])
        # eps carries on where the new network reads it alike (the same width: the same
        # step goes on); at another width it is drawn afresh
        redraw = moved[widths[st["net"][moved]] != before]
        if len(redraw):
            st["eps"][redraw] = self._draw(st, redraw)
            st["eps_next"][redraw] = self._draw(st, redraw)

    def natural(self, style_rows: np.ndarray, gait: str) -> np.ndarray:
        """The capture's median speed (m/s) of these style vectors' styles in a gait."""
        table = np.array([self.model.natural_speed(s, gait) for s in self.f.styles], np.float32)
        return np.minimum(style_rows @ table, self.max_speed).astype(np.float32)

    def gesture_vectors(self, gesture, n: int) -> np.ndarray:
        """Condition weights (n, channels) from a gesture name (GESTURES) or names."""
        names = [gesture] * n if isinstance(gesture, str) else list(gesture)
        out = np.zeros((n, self.gesture_cols.stop - self.gesture_cols.start), np.float32)
        for i, g in enumerate(names):  # known: requests.check_control
            for ch in GESTURES[g]:
                out[i, self.f.gestures.index(ch)] = 1
        return out

    def _gesture_timers(self) -> None:
        """Timed gestures that are over go back to idle; pushes past off that are over end."""
        st = self.state
        ended = (st["gesture_until"] >= 0) & (st["frame"] >= st["gesture_until"])
        if ended.any():
            rows = np.flatnonzero(ended)
            st["gesture"][rows] = self._released(rows, st["gesture"][rows], 0 * st["gesture"][rows])
            st["gesture_until"][rows] = -1
        done = (st["gesture_release"] >= 0) & (st["frame"] >= st["gesture_release"])
        if done.any():
            st["gesture"][done] = np.maximum(st["gesture"][done], 0)
            st["gesture_release"][done] = -1
        self.gesture_timers = bool((st["gesture_until"] >= 0).any() or (st["gesture_release"] >= 0).any())

    def _released(self, rows: np.ndarray, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """The condition after a change of gesture: a channel that goes off is pushed past
        off, to -gesture_release, for gesture_release_frames. At 0 the network sometimes
        keeps a raised hand circling (a cycle of its own, from the data's few frames of
        lowering); pushed away from the gesture it brings the hand down, and it stays."""
        off = (before > 0) & (after <= 0)
        if off.any():
            after = np.where(off, -self.cfg.gesture_release, after).astype(np.float32)
            hit = rows[off.any(1)]
            self.state["gesture_release"][hit] = self.state["frame"][hit] + self.cfg.gesture_release_frames
            self.gesture_timers = True
        return after

    def style_vectors(self, styles, n: int) -> np.ndarray:
        out = np.zeros((n, self.S), np.float32)
        for i, s in enumerate(np.broadcast_to(np.asarray(styles, dtype=object), (n,))):  # known: check_start
            out[i, self.f.styles.index(s)] = 1
        return out

    # ------------------------------------------------------------ controls

    def set_controls(self, ids, velocity=None, facing=None, gait=None, speed=None, style=None,
                     trajectory=None, gesture=None, gesture_seconds=None, model=None, goal=None,
                     goal_facing=None, position=None) -> None:
        """Desired ground velocity (m/s, world x and z), facing (radians), gait (a name or
        weights; None with `speed` picks and blends it from the speed; a name alone moves
        at the style's natural speed for it), style, a desired future trajectory (K x 2
        world points in metres at the window's future offsets), a hand gesture (a name of
        GESTURES, "none" to stop; made standing) for `gesture_seconds` (None: until told
        otherwise), the network to move onto (`model`, a level of detail: see set_model),
        or a goal (x, z in metres) to walk to and stop at, at `speed` or the gait's natural
        speed (a walk's by default), ending in `goal_facing` (radians) if given; `position`
        (x, z in metres) pins the root for the next frame only: it is pulled there at most
        ControllerConfig.pin_speed plus a share of its own step (a simulator's person it
        follows, sent every tick). A velocity
        or speed without a goal ends the goal. Velocities are taken up as a person would
        (step.steer).

        Everything is checked before anything changes, so a bad control changes nothing."""
        check_control(self.limits, velocity, facing, gait, speed, style, trajectory, gesture, gesture_seconds, model,
                      goal, goal_facing, position)
        r, st = self.row_index(ids), self.state
        n, per_frame = len(r), self.scale / self.f.fps
        new: dict[str, np.ndarray] = {}
        nets = None if model is None else self.net_index(model, n)
        if style is not None:
            new["style"] = self.style_vectors(style, n)
        styles = new.get("style", st["style"][r])
        named = gait is not None and (isinstance(gait, str) or (len(gait) and isinstance(gait[0], str)))
        if goal is not None:
            new["goal"] = (np.broadcast_to(np.asarray(goal, np.float64), (n, 2)) * self.scale).astype(np.float32)
            new["goal_set"], new["goal_done"] = np.ones(n, bool), np.zeros(n, bool)
            cruise = speed if speed is not None else self._gait_speeds(styles, gait if named else "walk")
            new["goal_speed"] = np.broadcast_to(np.asarray(cruise, np.float32), (n,)) * per_frame
            new["goal_facing_set"] = np.full(n, goal_facing is not None)
            if goal_facing is not None:
                new["goal_facing"] = np.broadcast_to(np.asarray(goal_facing, np.float32), (n,))
            new["vel_cmd"] = np.zeros((n, 2), np.float32)
            speed = None
        elif velocity is not None or speed is not None:
            new["goal_set"] = np.zeros(n, bool)
        if velocity is not None:
            new["vel_cmd"] = np.broadcast_to(np.asarray(velocity, np.float32), (n, 2)) * per_frame
        if facing is not None:
            a = np.broadcast_to(np.asarray(facing, np.float32), (n,))
            new["facing"], new["facing_set"] = a, np.ones(n, bool)
        if speed is None and velocity is None and goal is None and named:
            speed = self._gait_speeds(styles, gait)
            new["goal_set"] = np.zeros(n, bool)
        if speed is not None:  # along the facing (the new one, the set one, or the heading)
            s = np.broadcast_to(np.asarray(speed, np.float32), (n,))
            ang = new.get("facing", np.where(st["facing_set"][r], st["facing"][r], st["heading"][r]))
            new["vel_cmd"] = _dir(ang) * (s * per_frame)[:, None]
        if gait is not None:
            new["gait_target"], new["gait_auto"] = self.gait_vectors(gait, n), np.zeros(n, bool)
            new["run_shift"] = np.zeros(n, np.float32)  # the run share's loop starts again
        elif velocity is not None or speed is not None or goal is not None:
            new["gait_auto"] = np.ones(n, bool)
        if gesture is not None:
            self._gesture_standing(r, gesture, new)
            new["gesture"] = self._released(r, st["gesture"][r], self.gesture_vectors(gesture, n))
            secs = np.array([float(v or 0.0) for v in np.broadcast_to(np.asarray(gesture_seconds, object), (n,))])
            # None or 0: until told otherwise
            new["gesture_until"] = np.where(secs > 0, st["frame"][r] + np.round(secs * self.f.fps), -1).astype(np.int64)
            self.gesture_timers = self.gesture_timers or bool((secs > 0).any())
        elif "vel_cmd" in new or "goal_set" in new:  # set off moving: a gesture held ends
            moving = self._moving(r, new)
            if moving.any() and (st["gesture"][r][moving] > 0).any():
                new["gesture"] = np.where(moving[:, None], self._released(r, st["gesture"][r], 0 * st["gesture"][r]),
                                          st["gesture"][r]).astype(np.float32)
        if trajectory is not None:
            t = np.asarray(trajectory, np.float64)
            new["traj"] = self._reachable(r, np.broadcast_to(t, (n,) + t.shape[-2:]) * self.scale)
            new["traj_set"] = np.ones(n, bool)
        if position is not None:
            new["pin"] = (np.broadcast_to(np.asarray(position, np.float64), (n, 2)) * self.scale).astype(np.float32)
            new["pin_set"] = np.ones(n, bool)
        if "style" in new:
            new["natural"] = self._natural_units(new["style"])
            if self.codes_by_style:
                new["code"] = self.take_codes(st["seed"][r], st["net"][r], new["style"])  # its style's people
        for k, v in new.items():
            st[k][r] = v
        if nets is not None:
            self._move(r, nets)

    def _gait_speeds(self, style_rows: np.ndarray, gait) -> np.ndarray:
        """(n,) the natural speed (m/s) of each row's style in a gait named once for all or
        once per row (a crowd's controls)."""
        if isinstance(gait, str):
            return self.natural(style_rows, gait)
        return np.array([self.natural(style_rows[k:k + 1], g)[0] for k, g in enumerate(gait)], np.float32)

    def _moving(self, r: np.ndarray, new: dict) -> np.ndarray:
        """(n,) whether these avatars are asked to move, after the changes in `new`."""
        st = self.state
        cmd = new.get("vel_cmd", st["vel_cmd"][r])
        goal = new.get("goal_set", st["goal_set"][r]) & ~new.get("goal_done", st["goal_done"][r])
        return (np.abs(cmd).sum(1) > 0) | goal | new.get("traj_set", st["traj_set"][r])

    def check_gesture(self, ids, gesture) -> None:
        """set_controls' refusal of a gesture to an avatar asked to move, alone: a caller
        that applies several controls checks them all first, so that none is half done."""
        self._gesture_standing(self.row_index(ids), gesture, {})

    def _gesture_standing(self, r: np.ndarray, gesture, new: dict) -> None:
        """A gesture is made standing (the capture has none walking): asked of an avatar
        that is asked to move, it is refused, naming it."""
        names = [gesture] * len(r) if isinstance(gesture, str) else list(gesture)
        moving = self._moving(r, new) & np.array([g != "none" for g in names])
        if moving.any():
            k = int(np.argmax(moving))
            raise RequestError("gesture", f"gesture {names[k]!r} is made standing, and avatar "
                                          f"{int(self.state['ids'][r[k]])} is asked to move: stop it first "
                                          f"(speed 0 or gait stand), then gesture")

    def _natural_units(self, style_rows: np.ndarray) -> np.ndarray:
        """(n, 2) the styles' natural walk and run speeds, skeleton units per frame."""
        per_frame = self.scale / self.f.fps
        return np.stack([self.natural(style_rows, "walk"), self.natural(style_rows, "run")], 1) * per_frame

    def _reachable(self, rows: np.ndarray, traj: np.ndarray) -> np.ndarray:
        """Desired points (n, K, 2) pulled towards the avatars' roots to what max_speed reaches
        by each point's time: a far or stale path steers, and cannot fling an avatar away.
        In float64, where any float32 point's distance is finite."""
        root = self.state["root"][rows][:, None, :].astype(np.float64)
        reach = self.cfg.max_speed * self.scale * self.fut_offsets / self.f.fps  # (K,)
        d = traj - root
        dist = np.linalg.norm(d, axis=-1)
        return (root + d * np.minimum(1.0, reach / np.maximum(dist, 1e-6))[..., None]).astype(np.float32)

    def gait_vectors(self, gait, n: int) -> np.ndarray:
        """Gait weights (n, G) from a name, a list of names, or weights."""
        names = [gait] * n if isinstance(gait, str) else gait
        if len(names) and isinstance(names[0], str):
            w = np.zeros((n, self.G), np.float32)
            for i, g in enumerate(names):  # known: requests.check_control
                w[i, self.f.gaits.index(g)] = 1
            return w
        w = np.broadcast_to(np.asarray(gait, np.float32), (n, self.G))
        return w / w.sum(1, keepdims=True)

    # ------------------------------------------------------------ the tick

    def _draw(self, st: dict, rows: np.ndarray) -> np.ndarray:
        """The next eps of each avatar's stream (and advance its counter), at its network's
        width (the same numbers whichever networks share the controller)."""
        if not len(rows):
            return np.zeros((0, self.E), np.float32)
        if len(self.models) == 1:
            z = normals(st["seed"][rows], st["draws"][rows], self.E)
        else:
            z = np.zeros((len(rows), self.E), np.float32)
            nets = st["net"][rows]
            for k in np.unique(nets):
                sel = np.flatnonzero(nets == k)
                if self.eps_dims[k]:
                    z[sel, :self.eps_dims[k]] = normals(st["seed"][rows[sel]], st["draws"][rows[sel]], self.eps_dims[k])
        st["draws"][rows] += 1
        return z

    def _groups(self) -> tuple:
        """The state as the tick's kernels take it: Trajectory, Pose, Controls, SpeedLoop."""
        st = self.state
        return tuple(g(*(st[f] for f in g._fields))
                     for g in (step.Trajectory, step.Pose, step.Controls, step.SpeedLoop))

    def _inputs(self) -> np.ndarray:
        """Normalised x for every row, after steering has taken up the commands (a tick's
        first step, for the benchmarks' inputs)."""
        x = self._scratch("x", len(self), (self.model.x_layout.size,))
        if self.gesture_timers:
            self._gesture_timers()
        over_rows(self._fill, len(x), x, self._groups())
        return x

    def _fill(self, lo: int, hi: int, x: np.ndarray, groups: tuple) -> None:
        """Rows lo..hi: steering (step.steer) takes up the commands, then x for them, each
        gait a step towards its target (step.inputs)."""
        st = self.state
        step.steer(lo, hi, groups[0], groups[2], step.Steering(*(st[f] for f in step.Steering._fields)),
                   self.steering)
        step.inputs(lo, hi, x, *groups, self.window, self.x_cols, self.settings)

    def tick(self, ids=None, rotations: bool = True) -> Frames:
        """Advance every avatar (or only `ids`, in that order) by one frame. Without
        `rotations` the frames keep only the 6-D form (convert later with sixd_to_quat)."""
        if ids is None:
            return self._tick(rotations)
        rows = self.row_index(ids)
        if len(rows) == len(self) and len(np.unique(rows)) == len(rows):  # all: no gather
            frames = self._tick(rotations)
            return frames.take(rows)
        full, timers = self.state, self.gesture_timers
        self.state = {k: v[rows] for k, v in full.items()}
        try:
            frames = self._tick(rotations)
        finally:
            sub, self.state = self.state, full
            self.gesture_timers = timers or self.gesture_timers  # the rows left out may have timers
        for k in self.columns:
            full[k][rows] = sub[k]
        return frames

    def _cores(self, n: int):
        """Batches of cfg.parallel_rows rows or more (distilled_parallel_rows for a distilled
        network) run on both cores, cut in two halves (vinn/runtime/rows.py); smaller ones on
        the calling thread."""
        return cores(n >= self.parallel_rows)

    @torch.no_grad()
    def network(self, x: np.ndarray, phase: np.ndarray, eps: np.ndarray | None,
                nets: np.ndarray | None = None) -> np.ndarray:
        """The bare batched forward pass on normalised x, returning raw y; `nets` gives
        each row's network (None: all on the first)."""
        with self._cores(len(x)):
            return self._pass(x, phase, eps, nets)

    def _pass(self, x: np.ndarray, phase: np.ndarray, eps: np.ndarray | None, nets: np.ndarray | None) -> np.ndarray:
        """network()'s pass on the calling thread's share of the cores (a tick's half)."""
        if nets is None or len(self.models) == 1 or not nets.any():
            return self._network(0, x, phase, eps)
        present = np.unique(nets)
        if len(present) == 1:  # a crowd all on one network: no gather
            return self._network(int(present[0]), x, phase, eps)
        y = np.empty((len(x), self.model.y_layout.size), np.float32)
        for k in present:
            r = np.flatnonzero(nets == k)
            y[r] = self._network(k, x[r], phase[r], eps[r] if eps is not None and self.eps_dims[k] else None)
        return y

    def _network(self, k: int, x: np.ndarray, phase: np.ndarray, eps: np.ndarray | None) -> np.ndarray:
        e = torch.from_numpy(eps[:, :self.eps_dims[k]]) if (eps is not None and self.eps_dims[k]) else None
        return self.tables[k].forward(torch.from_numpy(x), torch.from_numpy(phase), e, scale=self.y_scale[k]).numpy()

    def _tick(self, rotations: bool = True) -> Frames:
        with self._cores(len(self)):
            return self._tick_rows(rotations)

    def _tick_rows(self, rotations: bool) -> Frames:
        st, n = self.state, len(self)
        t = _Tick(x=self._scratch("x", n, (self.model.x_layout.size,)), eps=self.current_eps(),
                  y=np.empty((n, self.model.y_layout.size), np.float32), world=np.empty((n, self.J, 3), np.float32),
                  root_m=np.empty((n, 3), np.float32), contacts=np.empty((n, len(self.f.foot_joints)), np.float32),
                  crossed=np.empty(n, bool), rot=np.empty((n, self.J, 4), np.float32) if rotations else None,
                  sixd=self._scratch("sixd", n, (self.J, 6)), hips=np.empty((n, 3), np.float32),
                  pos=np.empty((n, self.J, 3), np.float32) if rotations else None,
                  standing=np.empty(n, np.float32))
        if n == 0:
            return self._frames(t, rotations)
        if self.gesture_timers:
            self._gesture_timers()
        phase = st["phase"].copy() if self.tap else None
        groups = self._groups()
        if self.binned:  # a phase table's pass sorts its rows by bin: cut once over the sorted
            # rows (each half then holds half the bins), not per half of the unsorted ones
            over_rows(self._fill, n, t.x, groups)
            t.y[:] = self._pass(t.x, st["phase"], t.eps, st["net"])
            over_rows(self._applied, n, t, groups)
        else:  # one handoff a tick: each half of the rows runs the whole pipeline (a row's
            # bits are its own in every step), not one handoff per step
            over_rows(self._tick_span, n, t, groups)
        if self.tap:
            self.tap(t.x, phase, t.eps)
        st["pin_set"][:] = False  # for this frame only
        self._advance_eps(t.crossed)
        st["frame"] += 1
        return self._frames(t, rotations)

    def _tick_span(self, lo: int, hi: int, t: "_Tick", groups: tuple) -> None:
        """Rows lo..hi of a tick on the calling thread: steering and inputs, the network's
        pass, the output applied, pins, and the frames' rotations and FK."""
        st = self.state
        self._fill(lo, hi, t.x, groups)
        t.y[lo:hi] = self._pass(t.x[lo:hi], st["phase"][lo:hi], t.eps[lo:hi], st["net"][lo:hi])
        self._applied(lo, hi, t, groups)

    def _applied(self, lo: int, hi: int, t: "_Tick", groups: tuple) -> None:
        """Rows lo..hi after the network's pass: the LOD fade, the output applied, pins,
        and the frames' rotations and FK."""
        st = self.state
        self._lod_blend(lo, hi, t)
        step.advance(lo, hi, t.y, *groups, self.window, self.y_cols, self.settings, t.world, t.root_m, t.contacts,
                     t.crossed)
        pinned = lo + np.flatnonzero(st["pin_set"][lo:hi])
        if len(pinned):
            trajectory = step.Trajectory(*(st[f] for f in step.Trajectory._fields))
            step.pin(0, len(pinned), pinned, trajectory, st["pin"], self.settings, t.world, t.root_m)
        if t.rot is not None:  # the rotations and their FK in one pass over the rows
            # contiguous always: numba compiles a kernel per array layout, and a view would
            # be contiguous for one avatar (the warm-up's) and not for a crowd
            t.sixd[lo:hi] = t.y[lo:hi, self.ys["joint_rot"]].reshape(hi - lo, self.J, 6)
            t.hips[lo:hi] = t.world[lo:hi, 0]
            t.standing[lo:hi] = st["gait"][lo:hi, self.f.gaits.index("stand")]
            feet = pose.FootLocks(*(st[f] for f in pose.FootLocks._fields))
            pose.frame_pose(lo, hi, t.sixd, st["heading"], t.rot, t.hips, t.contacts, t.standing, feet, self.body,
                            t.pos)

    def _lod_blend(self, lo: int, hi: int, t: "_Tick") -> None:
        """Rows that changed network lately: y from the old network's towards the new
        one's, a step of 1 / lod_blend_frames a frame: two networks' poses of one state
        differ, and faded the switch shows no jump."""
        st = self.state
        rows = lo + np.flatnonzero(st["net_blend"][lo:hi] < 1)
        if not len(rows):
            return
        old = self._pass(t.x[rows], st["phase"][rows], t.eps[rows], st["net_from"][rows])
        w = np.minimum(st["net_blend"][rows] + 1.0 / max(1, self.cfg.lod_blend_frames), 1.0)
        t.y[rows] = old + w[:, None] * (t.y[rows] - old)
        st["net_blend"][rows] = w

    def _advance_eps(self, crossed: np.ndarray) -> None:
        """frame: a new eps every frame; step: a new one at each foot contact (phase 0 or
        pi), held in between; smooth: from one step's sample to the next along a great
        circle, eps = cos(a) e_prev + sin(a) e_next with a = pi/2 * step progress, which
        keeps eps ~ N(0, I) at every frame and removes the jump at the contact."""
        st = self.state
        mode = st["sampling"]
        fresh = np.flatnonzero((mode == FRAME) | ((mode == STEP) & crossed))
        if len(fresh):
            st["eps"][fresh] = self._draw(st, fresh)
        smooth = np.flatnonzero((mode == SMOOTH) & crossed)
        if len(smooth):
            st["eps"][smooth] = st["eps_next"][smooth]  # where the last step ended
            st["eps_next"][smooth] = self._draw(st, smooth)
            st["step_start"][smooth] = np.floor(st["phase"][smooth] / math.pi) * math.pi

    def current_eps(self) -> np.ndarray:
        """The eps each avatar's next tick uses (for smooth: blended by step progress)."""
        st = self.state
        rows = np.flatnonzero(st["sampling"] == SMOOTH)
        if not len(rows):
            return st["eps"]
        eps = st["eps"].copy()
        prog = np.mod(st["phase"][rows] - st["step_start"][rows], TWO_PI) / math.pi
        a = (math.pi / 2) * np.clip(prog, 0, 1)[:, None]
        eps[rows] = np.cos(a) * st["eps"][rows] + np.sin(a) * st["eps_next"][rows]
        return eps

    def _frames(self, t: "_Tick", rotations: bool) -> Frames:
        """With rotations, the positions are their forward kinematics from the predicted
        hips (_applied): a client that poses its rig from the rotations sees the body the
        positions show. Without, they are the network's own (clips convert and pose later)."""
        st = self.state
        sixd = t.y[:, self.ys["joint_rot"]].reshape(len(t.y), self.J, 6)
        rot, pos = (t.rot, t.pos) if rotations else (None, t.world)
        return Frames(st["ids"].copy(), st["frame"].copy(), t.root_m, st["heading"].copy(), rot, pos, t.contacts,
                      st["phase"].copy(), sixd)


@dataclass
class _Tick:
    """One tick's arrays, shared by its two halves (each writes its own rows)."""

    x: np.ndarray
    eps: np.ndarray
    y: np.ndarray
    world: np.ndarray
    root_m: np.ndarray
    contacts: np.ndarray
    crossed: np.ndarray
    rot: np.ndarray | None
    sixd: np.ndarray
    hips: np.ndarray
    pos: np.ndarray | None
    standing: np.ndarray  # each row's stand weight (frame_pose's reach)


def lod_mismatch(a: TrainedModel, b: TrainedModel) -> str:
    """Why b's network cannot drive a's avatars ("" if it can): an avatar's state is a's
    features, so b must read and write the same ones, normalised alike, on the same skeleton."""
    if a.x_layout.to_list() != b.x_layout.to_list() or a.y_layout.to_list() != b.y_layout.to_list():
        return "its inputs or outputs differ"
    if a.skeleton != b.skeleton:
        return "its skeleton differs"
    if any(not torch.allclose(a.stats[k], b.stats[k], rtol=1e-5, atol=1e-6) for k in a.stats):
        return "its normalisation differs (trained on other data)"
    if a.features != b.features:
        return "its feature settings differ"
    return ""


def _rows_times(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Each row of a (n, k) times its own matrix of m (n, d, k), with each row's bits
    independent of how many rows there are (BLAS takes another kernel for one row than for
    several, and a seed must be the same person alone and in a crowd)."""
    out = np.zeros(m.shape[:2], np.float32)
    for k in range(m.shape[2]):
        out += a[:, k:k + 1] * m[:, :, k]
    return out


def codes_at(n: np.ndarray, means: np.ndarray, chols: np.ndarray, style: np.ndarray) -> np.ndarray:
    """Take codes mean + L n at the places n (rows, D) in these styles' spreads
    (code_spreads), each row's bits its own."""
    return means[style] + _rows_times(n, chols[style])


def code_spread(m: TrainedModel) -> tuple[np.ndarray, np.ndarray]:
    """The mean and Cholesky factor of all the learned take codes (empty: no codes)."""
    spread = m.meta.get("take_code")
    if not spread:
        return np.zeros(0, np.float32), np.zeros((0, 0), np.float32)
    return np.asarray(spread["mean"], np.float32), np.asarray(spread["chol"], np.float32)


def code_spreads(m: TrainedModel) -> tuple[np.ndarray, np.ndarray]:
    """Per style, the mean (S, D) and Cholesky factor (S, D, D) an avatar's take code is
    drawn from: about its style's codes where training wrote them (train.style_spreads: a
    thin style's network has seen only its own takes' codes, another's makes it guess, and
    one guess was walking backwards), else all codes'."""
    mean, chol = code_spread(m)
    styles = m.features.styles
    means = np.repeat(mean[None], len(styles), 0).reshape(len(styles), len(mean))
    chols = np.repeat(chol[None], len(styles), 0).reshape(len(styles), len(mean), len(mean))
    for name, sp in (m.meta.get("take_code") or {}).get("styles", {}).items():
        if name in styles:
            means[styles.index(name)] = sp["mean"]
            chols[styles.index(name)] = sp["chol"]
    return means, chols


def foot_chains(model: TrainedModel) -> np.ndarray:
    """(legs, 4) joints hip, knee, heel and toe per leg, from the feature config's foot joints
    (heel and toe per foot, left then right)."""
    skel, feet = model.skeleton, model.features.foot_joints
    rows = []
    for k in range(0, len(feet) - 1, 2):
        heel, toe = skel.index(feet[k]), skel.index(feet[k + 1])
        knee = skel.parents[heel]
        rows.append((skel.parents[knee], knee, heel, toe))
    return np.array(rows, np.int64).reshape(-1, 4)


def warm_up(model: TrainedModel, cfg: ControllerConfig | None = None) -> None:
    """Compile the tick's kernels (numba caches them on disk) and lay out the phase tables
    before the first request needs them: streams and clips alike run ticks."""
    ctl = Controller(model, cfg)
    ctl.add(seeds=[0])
    ctl.tick()


def standing_pose(model: TrainedModel) -> tuple[torch.Tensor, torch.Tensor]:
    """(J, 4) local rotations and the hips' world position (skeleton units) of the model's
    own avatar standing at heading 0 (facing +Z) on the ground, once settled: the source's
    natural pose, its twists as the capture's."""
    ctl = Controller(model)
    ctl.add(seeds=[0])
    for _ in range(90):
        fr = ctl.tick()
    hips = torch.from_numpy(fr.positions[0, 0]).double() * model.features.units_per_metre
    return torch.from_numpy(fr.rotations[0]).double(), hips
