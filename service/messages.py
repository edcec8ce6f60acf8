"""Between protobuf messages and the controller: validation on the way in, packing out."""
from __future__ import annotations

import math

import grpc
import numpy as np

from model.nets.checkpoint import TrainedModel
from model.runtime.export import rig_summary, skeleton_in_metres
from model.config import GESTURES, MAX_GESTURE_SECONDS
from model.runtime.controller import Frames

from .gen.vinn.v1 import vinn_pb2 as pb
from .wire import Adds

CLOCK_NAMES = {pb.CLOCK_UNSPECIFIED: "realtime", pb.CLOCK_REAL_TIME: "realtime", pb.CLOCK_LOCKSTEP: "lockstep"}
CLOCK_ENUM = {"realtime": pb.CLOCK_REAL_TIME, "lockstep": pb.CLOCK_LOCKSTEP}
SAMPLING_NAMES = {pb.SAMPLING_UNSPECIFIED: "step", pb.SAMPLING_FRAME: "frame", pb.SAMPLING_STEP: "step",
                  pb.SAMPLING_SMOOTH: "smooth"}


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v}")


def _enum(table: dict, value: int, what: str) -> str:
    if value not in table:
        raise ValueError(f"unknown {what} {value}")
    return table[value]


def start_args(adds: Adds, model: TrainedModel, max_position: float, lod: tuple[str, ...] = (),
               default: str = "") -> dict:
    """Keyword arguments for Engine.open/add from Starts' or CrowdAdds' fields as arrays
    (service/wire.py), checked as arrays. Each avatar's model is its own or `default`, one
    of `lod` (the engine's models)."""
    names = adds.names
    models = [m or default for m in names["model"]]
    if lod:
        _lod_check(set(models), lod)
    styles = [v or "normal" for v in names["style"]]
    unknown = set(styles) - set(model.features.styles)
    if unknown:
        raise ValueError(f"unknown style {sorted(unknown)[0]!r}; styles: {', '.join(model.features.styles)}")
    pos, head = adds.positions, adds.headings
    if not np.isfinite(pos).all():
        raise ValueError("position must be a finite number")
    far = np.abs(pos).max(1, initial=0) > max_position
    if far.any():
        x, z = pos[np.argmax(far)]
        raise ValueError(f"position ({x:g}, {z:g}) is farther than {max_position:g} m from the origin "
                         f"(place avatars in a local frame)")
    if not np.isfinite(head).all():
        raise ValueError("heading must be a finite number")
    bad = set(np.unique(adds.sampling).tolist()) - set(SAMPLING_NAMES)
    if bad:
        raise ValueError(f"unknown sampling {min(bad)}")
    numbers = sorted(SAMPLING_NAMES)
    sampling = np.array([SAMPLING_NAMES[k] for k in numbers], object)[np.searchsorted(numbers, adds.sampling)]
    per = lambda values, field: np.array(values, object)[adds.codes[field]]
    return {"seeds": adds.seeds, "styles": per(styles, "style"), "positions": pos, "headings": head,
            "sampling": sampling, "models": per(models, "model") if lod else None}


def _lod_check(names: set[str], lod: tuple[str, ...]) -> None:
    bad = names - set(lod) - {""}
    if bad:
        raise ValueError(f"model {sorted(bad)[0]!r} cannot drive this stream's avatars; its level-of-detail "
                         f"group is {', '.join(lod)} (ListModels: lod_group)")


def control_args(c, model: TrainedModel, max_speed: float, max_position: float,
                 lod: tuple[str, ...] = ()) -> dict:
    """Keyword arguments for Controller.set_controls, checked (the controller checks again).
    A crowd sends one per avatar each tick, so each field is read once."""
    out: dict = {}
    if c.model:
        _lod_check({c.model}, lod or (model.name,))
        out["model"] = c.model
    if c.HasField("velocity"):
        x, z = c.velocity.x, c.velocity.z
        _finite("velocity", x, z)
        if x * x + z * z > max_speed * max_speed:
            raise ValueError(f"velocity {math.hypot(x, z):.2f} m/s is above the limit of {max_speed:.2f} m/s "
                             f"(the fastest run of the model's capture)")
        out["velocity"] = [x, z]
    if c.HasField("facing"):
        facing = c.facing
        _finite("facing", facing)
        out["facing"] = facing
    which = c.WhichOneof("locomotion")
    if which == "gait":
        gait = c.gait
        if gait not in model.features.gaits:
            raise ValueError(f"unknown gait {gait!r}; gaits: {', '.join(model.features.gaits)}")
        out["gait"] = gait
    elif which == "speed":
        speed = c.speed
        _finite("speed", speed)
        if not 0 <= speed <= max_speed:
            raise ValueError(f"speed {speed} m/s is outside 0..{max_speed:.2f} m/s (the fastest run of the "
                             f"model's capture)")
        out["speed"] = speed
    style = c.style
    if style:
        if style not in model.features.styles:
            raise ValueError(f"unknown style {style!r}; styles: {', '.join(model.features.styles)}")
        out["style"] = style
    if c.gesture:
        if c.gesture not in GESTURES:
            raise ValueError(f"unknown gesture {c.gesture!r}; gestures: {', '.join(GESTURES)}")
        if not model.features.gestures:
            raise ValueError(f"model {model.name!r} was trained without gestures")
        secs = c.gesture_seconds
        _finite("gesture_seconds", secs)
        if not 0 <= secs <= MAX_GESTURE_SECONDS:
            raise ValueError(f"gesture_seconds {secs} is outside 0..{MAX_GESTURE_SECONDS:g}")
        out["gesture"], out["gesture_seconds"] = c.gesture, (secs or None)
    if len(c.trajectory):
        want = sum(1 for o in model.features.window if o > 0)
        if len(c.trajectory) != want:
            raise ValueError(f"trajectory needs exactly {want} points, got {len(c.trajectory)}")
        pts = [[p.x, p.z] for p in c.trajectory]
        flat = [v for p in pts for v in p]
        _finite("trajectory", *flat)
        if max(map(abs, flat)) > max_position:
            raise ValueError(f"trajectory points must be within {max_position:g} m of the origin")
        out["trajectory"] = pts
    return out


def skeleton_summary(model: TrainedModel) -> dict:
    """The skeleton in metres: GET /skeleton as it is, the gRPC Skeleton with flat offsets.
    Its offsets and End Sites are those the BVH files write (the root's zero)."""
    scale = model.features.units_per_metre
    return {"model": model.name, **skeleton_in_metres(model.skeleton.with_end_sites(scale), scale),
            "fps": model.features.fps, "foot_contacts": list(model.features.foot_joints)}


def skeleton_message(model: TrainedModel, rig=None) -> pb.Skeleton:
    """The model's skeleton, or the rig's (a model.runtime.export.Output) that a session's frames are on."""
    d = skeleton_summary(model) if rig is None else rig_summary(model, rig)
    d.pop("end_sites")
    return pb.Skeleton(**{**d, "offsets": [v for o in d["offsets"] for v in o]}, id="" if rig is None else rig.rig_id)


def model_summary(model: TrainedModel, default: str, lod_group: str = "") -> dict:
    """One served model: GET /models (with the epochs trained) and the gRPC ModelInfo.
    `lod_group`: the family of models its avatars can move between (Runtime.families)."""
    n = model.config.network
    return {"name": model.name, "kind": n.kind,
            "variational_layers": list(n.variational if n.kind == "vinn" else ()),
            "styles": list(model.features.styles), "gaits": list(model.features.gaits),
            "fps": model.features.fps, "licence": model.meta.get("licence", ""),
            "is_default": model.name == default, "epochs_trained": model.meta.get("epochs_trained"),
            "max_speed": model.speed_limit(),
            "gestures": list(GESTURES) if model.features.gestures else [],
            "natural_walk": {s: model.natural_speed(s, "walk") for s in model.features.styles},
            "natural_run": {s: model.natural_speed(s, "run") for s in model.features.styles},
            "lod_group": lod_group or model.name,
            "mflop_per_frame": round(model.flops_per_frame() / 1e6, 3)}


def model_info(model: TrainedModel, default: str, lod_group: str = "") -> pb.ModelInfo:
    return pb.ModelInfo(**{k: v for k, v in model_summary(model, default, lod_group).items()
                           if k != "epochs_trained"})


# ---------------------------------------------------------------- frames as wire bytes

def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _tag(field: int, wire: int) -> bytes:  # wire types: 0 varint, 2 length-delimited, 5 fixed32
    return _varint(field << 3 | wire)


def avatar_frames(fr: Frames) -> list[bytes]:
    """Each row as the wire bytes of AvatarResponse{frame: Frame}, all rows in one numpy
    pass: built field by field, the messages cost the real-time loop a fifth of its time
    at 200 streams. Every field is written, defaults too, which any protobuf parser reads
    as the same message (tests/test_messages.py compares with messages built field by field)."""
    n, J, C = len(fr.ids), fr.positions.shape[1], fr.contacts.shape[1]
    segments = [  # (what precedes the floats, the floats (n, k)), in Frame's field order;
        # root_position is a Vec3 of three tagged floats, 3 * 5 bytes
        (_tag(2, 2) + _varint(3 * 5) + _tag(1, 5), fr.root_position[:, 0:1]), (_tag(2, 5), fr.root_position[:, 1:2]),
        (_tag(3, 5), fr.root_position[:, 2:3]), (_tag(3, 5), fr.heading[:, None]),
        (_tag(4, 2) + _varint(16 * J), fr.rotations.reshape(n, -1)),
        (_tag(5, 2) + _varint(12 * J), fr.positions.reshape(n, -1)),
        (_tag(6, 2) + _varint(4 * C), fr.contacts), (_tag(7, 5), fr.phase[:, None])]
    block = np.empty((n, sum(len(p) + 4 * v.shape[1] for p, v in segments)), np.uint8)
    o = 0
    for prefix, values in segments:
        block[:, o:o + len(prefix)] = np.frombuffer(prefix, np.uint8)
        o += len(prefix)
        block[:, o:o + 4 * values.shape[1]] = np.ascontiguousarray(values, "<f4").view(np.uint8)
        o += 4 * values.shape[1]
    index_tag, frame_tag = _tag(1, 0), _tag(2, 2)
    out = []
    for index, row in zip(fr.frame.tolist(), block):
        body = index_tag + _varint(index) + row.tobytes()
        out.append(frame_tag + _varint(len(body)) + body)
    return out


def with_dropped(avatar_frame: bytes, dropped: int) -> bytes:
    """An encoded AvatarResponse{frame} with its dropped_frames set."""
    return avatar_frame + _tag(3, 0) + _varint(dropped) if dropped else avatar_frame


def serialize(message) -> bytes:
    """Responses may come encoded already (avatar_frames)."""
    return message if isinstance(message, bytes) else message.SerializeToString()


class BadMessage(ValueError):
    """A request whose bytes are not the message they should be."""


def parse(cls, raw: bytes):
    """A request message from its wire bytes."""
    from google.protobuf.message import DecodeError

    msg = cls()
    try:
        msg.ParseFromString(raw)
    except (DecodeError, RuntimeWarning, ValueError) as e:
        raise BadMessage(f"the request is not a valid {cls.DESCRIPTOR.full_name}: {e}") from None
    return msg


def add_servicer(servicer, server) -> None:
    """vinn_pb2_grpc.add_MotionServicer_to_server, built from the service's descriptor, but
    with `serialize` for responses."""
    service = pb.DESCRIPTOR.services_by_name["Motion"]
    handlers = {}
    for m in service.methods:
        make = getattr(grpc, f"{'stream' if m.client_streaming else 'unary'}_"
                             f"{'stream' if m.server_streaming else 'unary'}_rpc_method_handler")
        # requests come as bytes and are parsed by the servicer (parse): a corrupt message
        # is then INVALID_ARGUMENT with what is wrong, not grpc's UNKNOWN or CANCELLED
        handlers[m.name] = make(getattr(servicer, m.name), request_deserializer=None, response_serializer=serialize)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name, handlers),))
    server.add_registered_method_handlers(service.full_name, handlers)


def _varints(a: np.ndarray) -> bytes:
    """Unsigned integers as consecutive varints, in one numpy pass (a packed repeated field)."""
    v = np.asarray(a, np.uint64)[:, None] >> (np.uint64(7) * np.arange(10, dtype=np.uint64))
    n = 1 + (v[:, 1:] > 0).sum(1)  # each value's 7-bit groups
    k = np.arange(10)
    groups = (v & np.uint64(0x7F)).astype(np.uint8) | np.where(k < (n - 1)[:, None], 0x80, 0).astype(np.uint8)
    return groups[k < n[:, None]].tobytes()


def _bytes_of(a: np.ndarray) -> memoryview | bytes:
    """An array's memory as bytes, without a copy (a view cannot cast an empty shape)."""
    return memoryview(a.reshape(-1)).cast("B") if a.size else b""


_CROWD_ARRAYS = ((2, "frame", "<i8"), (3, "root_position", "<f4"), (4, "heading", "<f4"), (5, "rotations", "<f4"),
                 (6, "positions", "<f4"), (7, "contacts", "<f4"), (8, "phase", "<f4"))  # CrowdFrames field, Frames array


def crowd_response(fr: Frames | list, client_ids: np.ndarray) -> bytes:
    """A crowd's tick as the wire bytes of CrowdResponse{frames: CrowdFrames}, written in
    one join of the arrays' own memory (a message built and wrapped copied its 6 MB for
    10,000 avatars four times over, 11 ms of the event loop; tests/test_messages.py
    compares with one built field by field). fr: the tick's Frames in the order of
    client_ids, or, once the crowd's avatars have skeletons of their own, [(skeleton
    number, Frames, their client ids)], a part per skeleton, each avatar's arrays at its
    own joint count."""
    parts = fr if isinstance(fr, list) else [(None, fr, client_ids)]
    ids = np.concatenate([np.asarray(p[2], np.uint64) for p in parts]) if parts else np.zeros(0, np.uint64)
    fields = [(1, [_varints(ids)])]
    for number, name, dtype in _CROWD_ARRAYS:
        fields.append((number, [_bytes_of(np.ascontiguousarray(getattr(f, name), dtype)) for _, f, _ in parts]))
    if isinstance(fr, list):
        fields.append((9, [np.full(len(i), k, "<u2").tobytes() for k, _, i in parts]))
    chunks = []
    for number, data in fields:
        size = sum(len(d) for d in data)
        if size:
            chunks += [_tag(number, 2), _varint(size), *data]
    body = sum(len(c) for c in chunks)
    return b"".join([_tag(2, 2), _varint(body), *chunks])


def packed_velocities(msg, max_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """A CrowdRequest's velocity_ids and velocities as arrays (n,) and (n, 2), checked."""
    ids = np.asarray(msg.velocity_ids, np.uint64)
    if len(msg.velocities) != 8 * len(ids):
        raise ValueError(f"velocities must hold 2 float32 for each of the {len(ids)} velocity_ids, "
                         f"got {len(msg.velocities)} bytes")
    v = np.frombuffer(msg.velocities, "<f4").reshape(-1, 2)
    if not np.isfinite(v).all():
        raise ValueError("velocities must be finite numbers")
    fast = np.linalg.norm(v, axis=1) > max_speed
    if fast.any():
        raise ValueError(f"velocity of avatar {int(ids[fast][0])} is above the limit of {max_speed:.2f} m/s "
                         f"(the fastest run of the model's capture)")
    return ids, v
