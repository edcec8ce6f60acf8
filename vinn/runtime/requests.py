"""What a client may ask of the run time, checked in one place: an avatar's start and a
control, against the model's own features and the running configuration (Limits). The
controller checks with these before it changes anything; the servers (gRPC, REST) and the
CLI translate their messages into the same calls and map RequestError to their own
errors (a clip's own rules: synthesis.validate, which uses these for what it shares)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import GESTURES, MAX_GESTURE_SECONDS, ControllerConfig, FeatureConfig, Sampling
from ..nets.checkpoint import TrainedModel


class RequestError(ValueError):
    """A request refused: `field` names what is wrong, for the caller's error."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Limits:
    """What a controller takes: its models' features and names, and the running limits."""

    features: FeatureConfig
    models: tuple[str, ...]  # the networks an avatar may be on, the first the default
    max_speed: float  # m/s: the configured limit or the capture's fastest run, the lower
    max_position: float  # m from the origin
    future: int  # points of a desired trajectory (the window's future samples)

    @classmethod
    def of(cls, models: tuple[TrainedModel, ...], cfg: ControllerConfig) -> Limits:
        f = models[0].features
        return cls(f, tuple(m.name for m in models), models[0].speed_limit(cfg.max_speed),
                   cfg.max_position, sum(1 for o in f.window if o > 0))


# A crowd's request carries a control per avatar, each checked alone: a number or a pair
# is checked as Python numbers, arrays as arrays.
_NUMBER = (int, float)


def _few(values) -> tuple | None:
    """A number or a flat list of numbers as a tuple; None for anything else (arrays)."""
    if isinstance(values, _NUMBER):
        return (values,)
    if isinstance(values, (list, tuple)) and all(isinstance(v, _NUMBER) for v in values):
        return tuple(values)
    return None


def _finite(field: str, values) -> None:
    if isinstance(values, float):
        ok = math.isfinite(values)
    else:
        few = _few(values)
        ok = all(map(math.isfinite, few)) if few is not None else np.isfinite(np.asarray(values, np.float64)).all()
    if not ok:
        raise RequestError(field, f"{field} must be a finite number")


def _names(values) -> set:
    return {values} if isinstance(values, str) else set(np.atleast_1d(np.asarray(values, object)).tolist())


def _one_of(field: str, values, allowed, what: str) -> None:
    bad = sorted(_names(values) - set(allowed), key=str)
    if bad:
        raise RequestError(field, f"unknown {what} {bad[0]!r}; {what}s: {', '.join(map(str, allowed))}")


def _known_models(lim: Limits, models) -> None:
    bad = sorted({m for m in _names(models) if m} - set(lim.models))
    if bad:
        raise RequestError("model", f"unknown model {bad[0]!r} here: an avatar moves only between the models of its "
                                    f"level-of-detail group, {', '.join(lim.models)}")


def check_start(lim: Limits, styles=None, positions=None, headings=None, sampling=None, models=None) -> None:
    """Avatars' starts, a value each or one for all: styles and models by name (None or ""
    for a model: the default), positions (n, 2) in metres, headings in radians, sampling
    (config.Sampling)."""
    if styles is not None:
        _one_of("style", styles, lim.features.styles, "style")
    if models is not None:
        _known_models(lim, models)
    if positions is not None:
        p = np.asarray(positions, np.float64)
        _finite("position", p)
        far = np.abs(p.reshape(-1, 2)).max(1, initial=0) > lim.max_position
        if far.any():
            x, z = p.reshape(-1, 2)[np.argmax(far)]
            raise RequestError("position", f"position ({x:g}, {z:g}) is farther than {lim.max_position:g} m from "
                                           f"the origin (place avatars in a local frame)")
    if headings is not None:
        _finite("heading", headings)
    if sampling is not None:
        _one_of("sampling", sampling, tuple(Sampling), "sampling")


def _ground_point(lim: Limits, name: str, value) -> None:
    """One (x, z) world position in metres (per avatar), finite and within max_position."""
    g = np.asarray(value, np.float64)
    if g.shape[-1:] != (2,):
        raise RequestError(name, f"{name} must be one (x, z) position in metres")
    _finite(name, g)
    if np.abs(g).max(initial=0) > lim.max_position:
        raise RequestError(name, f"{name} must be within {lim.max_position:g} m of the origin")


def check_control(lim: Limits, velocity=None, facing=None, gait=None, speed=None, style=None, trajectory=None,
                  gesture=None, gesture_seconds=None, model=None, goal=None, goal_facing=None,
                  position=None) -> None:
    """One control for some avatars, as Controller.set_controls takes it: velocity (x, z)
    m/s, facing radians, gait a name or weights, speed m/s, style, a trajectory of the
    window's future points (x, z) in metres, a gesture name ("none" to stop) held for
    gesture_seconds (None or 0: until told otherwise), a model (level of detail), a goal
    (x, z) in metres to stop at and the facing (radians) to end in there, a position
    (x, z) in metres to pin the root to for the next frame."""
    fastest = lambda: f"{lim.max_speed:.2f} m/s (the fastest run of the model's capture)"
    top = lim.max_speed * (1 + 1e-6)
    if velocity is not None:
        if type(velocity) is list and len(velocity) == 2 and type(velocity[0]) is float and type(velocity[1]) is float:
            x, z = velocity  # one (x, z), as a message gives it
            if not (math.isfinite(x) and math.isfinite(z)):
                raise RequestError("velocity", "velocity must be a finite number")
            fast = math.hypot(x, z)
        else:
            _finite("velocity", velocity)
            fast = float(np.linalg.norm(np.asarray(velocity, np.float64).reshape(-1, 2), axis=1).max(initial=0))
        if fast > top:
            raise RequestError("velocity", f"velocity {fast:.2f} m/s is above the limit of {fastest()}")
    if facing is not None:
        _finite("facing", facing)
    if speed is not None:
        _finite("speed", speed)
        few = (speed,) if type(speed) is float else _few(speed)
        lo, hi = (min(few), max(few)) if few is not None else (float(np.min(speed)), float(np.max(speed)))
        if lo < 0 or hi > top:
            raise RequestError("speed", f"speed {hi if hi > top else lo:g} m/s is outside 0..{fastest()}")
    if gait is not None and (isinstance(gait, str) or np.asarray(gait).dtype.kind in "UOS"):  # by name
        _one_of("gait", gait, lim.features.gaits, "gait")
    elif gait is not None:  # weights
        w = np.asarray(gait, np.float64)
        if w.shape[-1:] != (len(lim.features.gaits),) or not np.isfinite(w).all() or (w < 0).any() \
                or not (w.sum(-1) > 0).all():
            raise RequestError("gait", "gait weights must be finite, non-negative and not all zero")
    if style is not None:
        _one_of("style", style, lim.features.styles, "style")
    if gesture is not None:
        _one_of("gesture", gesture, tuple(GESTURES), "gesture")
        for g in _names(gesture) - {"none"}:
            if not lim.features.gestures:
                raise RequestError("gesture", f"model {lim.models[0]!r} was trained without gestures")
            if not set(GESTURES[g]) <= set(lim.features.gestures):
                raise RequestError("gesture", f"model {lim.models[0]!r} has no gesture {g!r}")
    if gesture_seconds is not None:  # one, or one per avatar (None there: until told otherwise)
        for secs in np.atleast_1d(np.asarray(gesture_seconds, object)).tolist():
            secs = float(secs or 0.0)
            if not (math.isfinite(secs) and 0 <= secs <= MAX_GESTURE_SECONDS):
                raise RequestError("gesture_seconds", f"gesture_seconds {secs:g} is outside 0..{MAX_GESTURE_SECONDS:g}")
    if trajectory is not None:
        t = np.asarray(trajectory, np.float64)
        if t.shape[-2:] != (lim.future, 2):
            raise RequestError("trajectory", f"trajectory needs exactly {lim.future} (x, z) points, "
                                             f"got {t.shape[-2] if t.ndim >= 2 else t.size}")
        _finite("trajectory", t)
        if np.abs(t).max(initial=0) > lim.max_position:
            raise RequestError("trajectory", f"trajectory points must be within {lim.max_position:g} m of the origin")
    if position is not None:
        _ground_point(lim, "position", position)
    if model is not None:
        _known_models(lim, model)
    if goal_facing is not None:
        if goal is None:
            raise RequestError("goal_facing", "goal_facing needs a goal")
        _finite("goal_facing", goal_facing)
    if goal is not None:
        _ground_point(lim, "goal", goal)
        if velocity is not None or trajectory is not None:
            raise RequestError("goal", "give a goal or a velocity or a trajectory, not two of them")
        if "stand" in _names(gait) if isinstance(gait, (str, list, tuple)) else False:
            raise RequestError("goal", "gait 'stand' contradicts a goal")
    if gesture is not None and not (_names(gesture) <= {"none"}):
        moving = (velocity is not None and np.abs(np.asarray(velocity, np.float64)).sum() > 0) or goal is not None \
            or (speed is not None and np.asarray(speed, np.float64).max(initial=0) > 0) or trajectory is not None \
            or (isinstance(gait, str) and gait != "stand")
        if moving:
            raise RequestError("gesture", "a gesture is made standing: it cannot come with a velocity, speed, "
                                          "moving gait, goal or trajectory; stop the avatar first, then gesture")
