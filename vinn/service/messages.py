"""Between protobuf messages and the controller: translation on the way in (the model's
own checks, vinn/runtime/requests.py, judge it), packing out."""
from __future__ import annotations

import grpc
import numpy as np

from vinn.config import GESTURES, Sampling
from vinn.nets.checkpoint import TrainedModel
from vinn.runtime.controller import Frames
from vinn.runtime.export import rig_summary, skeleton_in_metres
from vinn.runtime.requests import Limits, RequestError, check_control, check_start

from ..gen.vinn.v1 import vinn_pb2 as pb
from .engine import Clock
from .wire import Adds

CLOCK_OF = {pb.CLOCK_UNSPECIFIED: Clock.REALTIME, pb.CLOCK_REAL_TIME: Clock.REALTIME, pb.CLOCK_LOCKSTEP: Clock.LOCKSTEP}
CLOCK_ENUM = {Clock.REALTIME: pb.CLOCK_REAL_TIME, Clock.LOCKSTEP: pb.CLOCK_LOCKSTEP}
SAMPLING_OF = {pb.SAMPLING_UNSPECIFIED: None, pb.SAMPLING_FRAME: Sampling.FRAME, pb.SAMPLING_STEP: Sampling.STEP,
               pb.SAMPLING_SMOOTH: Sampling.SMOOTH}  # None: the server's (ControllerConfig.sampling)


def _enum(table: dict, value: int, what: str) -> str:
    if value not in table:
        raise ValueError(f"unknown {what} {value}")
    return table[value]


def start_args(adds: Adds, limits: Limits, sampling: Sampling, default: str = "") -> dict:
    """Keyword arguments for Engine.open/add from Starts' or CrowdAdds' fields as arrays
    (vinn/service/wire.py), checked by the model's own checks (requests.check_start) on the
    distinct names and whole arrays. Each avatar's model is its own or `default`; an
    unset sampling is the server's (`sampling`)."""
    names = adds.names
    models = [m or default for m in names["model"]]
    styles = [v or limits.features.default_style for v in names["style"]]
    bad = set(np.unique(adds.sampling).tolist()) - set(SAMPLING_OF)
    if bad:
        raise RequestError("sampling", f"unknown sampling {min(bad)}")
    numbers = sorted(SAMPLING_OF)
    modes = np.array([SAMPLING_OF[k] or sampling for k in numbers], object)[np.searchsorted(numbers, adds.sampling)]
    check_start(limits, styles=styles, positions=adds.positions, headings=adds.headings, models=models)
    per = lambda values, field: np.array(values, object)[adds.codes[field]]
    return {"seeds": adds.seeds, "styles": per(styles, "style"), "positions": adds.positions,
            "headings": adds.headings, "sampling": modes, "models": per(models, "model")}


def control_args(c, limits: Limits) -> dict:
    """Keyword arguments for Controller.set_controls from a Control, checked by the
    model's own checks (requests.check_control). A crowd sends one per avatar each tick,
    so each field is read once."""
    out: dict = {}
    if c.model:
        out["model"] = c.model
    if c.HasField("velocity"):
        out["velocity"] = [c.velocity.x, c.velocity.z]
    if c.HasField("facing"):
        out["facing"] = c.facing
    which = c.WhichOneof("locomotion")
    if which == "gait":
        out["gait"] = c.gait
    elif which == "speed":
        out["speed"] = c.speed
    if c.style:
        out["style"] = c.style
    if c.gesture:
        out["gesture"], out["gesture_seconds"] = c.gesture, c.gesture_seconds
    if len(c.trajectory):
        out["trajectory"] = [[p.x, p.z] for p in c.trajectory]
    if c.HasField("goal"):
        out["goal"] = [c.goal.x, c.goal.z]
    if c.HasField("goal_facing"):
        out["goal_facing"] = c.goal_facing
    if c.HasField("position"):
        out["position"] = [c.position.x, c.position.z]
    check_control(limits, **out)
    if "gesture_seconds" in out:
        out["gesture_seconds"] = out["gesture_seconds"] or None  # 0: until told otherwise
    return out


def skeleton_summary(model: TrainedModel) -> dict:
    """The skeleton in metres: GET /skeleton as it is, the gRPC Skeleton with flat offsets.
    Its offsets and End Sites are those the BVH files write (the root's zero)."""
    scale = model.features.units_per_metre
    return {"model": model.name, **skeleton_in_metres(model.skeleton.with_end_sites(scale), scale),
            "fps": model.features.fps, "foot_contacts": list(model.features.foot_joints)}


def skeleton_message(model: TrainedModel, rig=None) -> pb.Skeleton:
    """The model's skeleton, or the rig's (a vinn.runtime.export.Output) that a session's frames are on."""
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


# each array of a crowd's reply: its CrowdFrames field number, its Frames array, its wire type
_CROWD_ARRAYS = (
    (2, "frame", "<i8"),
    (3, "root_position", "<f4"),
    (4, "heading", "<f4"),
    (5, "rotations", "<f4"),
    (6, "positions", "<f4"),
    (7, "contacts", "<f4"),
    (8, "phase", "<f4"),
)


def crowd_response(fr: Frames | list, client_ids: np.ndarray) -> bytes:
    """A crowd's tick as the wire bytes of CrowdResponse{frames: CrowdFrames}, written in
    one join of the arrays' own memory (a message built and wrapped copies a crowd's arrays
    over and over on the event loop; tests/test_messages.py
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


def packed_velocities(msg, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """A CrowdRequest's velocity_ids and velocities as arrays (n,) and (n, 2), checked."""
    ids = np.asarray(msg.velocity_ids, np.uint64)
    if len(msg.velocities) != 8 * len(ids):
        raise RequestError("velocities", f"velocities must hold 2 float32 for each of the {len(ids)} velocity_ids, "
                                         f"got {len(msg.velocities)} bytes")
    v = np.frombuffer(msg.velocities, "<f4").reshape(-1, 2)
    check_control(limits, velocity=v)
    return ids, v
