"""The wire encoding of avatar frames against messages built field by field."""
import numpy as np
import pytest

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.nets.checkpoint import load_checkpoint
from vinn.runtime.controller import Controller
from vinn.service.messages import avatar_frames, crowd_response, serialize, with_dropped
from vinn.service.wire import STRINGS, adds_of, read_adds


def frame_message(fr, i: int) -> pb.Frame:
    r = fr.root_position[i]
    return pb.Frame(index=int(fr.frame[i]), root_position=pb.Vec3(x=r[0], y=r[1], z=r[2]),
                    heading=float(fr.heading[i]), rotations=fr.rotations[i].ravel().tolist(),
                    positions=fr.positions[i].ravel().tolist(), contacts=fr.contacts[i].tolist(),
                    phase=float(fr.phase[i]))


def crowd_message(parts) -> pb.CrowdFrames:
    """A CrowdFrames built field by field from [(skeleton number, Frames, client ids)];
    `skeletons` only where there is a number."""
    cat = lambda name, dtype="<f4": b"".join(
        np.ascontiguousarray(getattr(f, name), dtype).tobytes() for _, f, _ in parts
    )
    msg = pb.CrowdFrames(ids=[int(i) for _, _, ids in parts for i in ids], frame_index=cat("frame", "<i8"),
                         root_positions=cat("root_position"), headings=cat("heading"), rotations=cat("rotations"),
                         positions=cat("positions"), contacts=cat("contacts"), phases=cat("phase"))
    if parts and parts[0][0] is not None:
        msg.skeletons = b"".join(np.full(len(ids), k, "<u2").tobytes() for k, _, ids in parts)
    return msg


@pytest.fixture(scope="module")
def frames():
    ctl = Controller(load_checkpoint("vinn-var1n2n3"))
    ids = ctl.add(seeds=np.arange(6), positions=[[0, 0], [-1.5, 2], [0, 0], [3, -4], [0, 0], [1e4, -1e4]])
    ctl.set_controls(ids, speed=[0, 1.3, 2, 3.2, 0, ctl.max_speed])
    for _ in range(200):  # frame indices past one byte of varint
        fr = ctl.tick()
    return fr


def test_encoded_frames_parse_to_the_same_messages(frames):
    enc = avatar_frames(frames)
    assert len(enc) == len(frames.ids)
    for i, (b, dropped) in enumerate(zip(enc, [0, 1, 127, 128, 300, 2**40])):
        want = pb.AvatarResponse(frame=frame_message(frames, i), dropped_frames=dropped)
        got = pb.AvatarResponse.FromString(with_dropped(b, dropped))
        assert got == want, i
        assert got.WhichOneof("kind") == "frame"


def test_serialize_takes_messages_and_bytes():
    m = pb.AvatarResponse(dropped_frames=3)
    assert serialize(m) == m.SerializeToString()
    assert serialize(b"\x18\x03") == b"\x18\x03"


def test_crowd_responses_framed_by_hand_parse_to_the_same_messages(frames):
    ids = np.array([5, 2**40, 0, 7, 300, 1], np.uint64)
    mixed = [(0, frames.rows(0, 2), ids[:2]), (3, frames.rows(2, 6), ids[2:])]
    for fr, parts in ((frames, [(None, frames, ids)]), (mixed, mixed)):
        got = pb.CrowdResponse.FromString(crowd_response(fr, ids))
        assert got.WhichOneof("kind") == "frames" and got == pb.CrowdResponse(frames=crowd_message(parts))
    assert pb.CrowdResponse.FromString(crowd_response(frames.rows(0, 0), ids[:0])).WhichOneof("kind") == "frames"


def _random_adds(rng: np.random.Generator, n: int) -> list:
    return [pb.CrowdAdd(id=int(rng.integers(0, 2**63)) * 2 + 1, seed=int(rng.integers(0, 2**64, dtype=np.uint64)),
                        style=str(rng.choice(["", "normal", "brisk", "é"])),
                        position=pb.Vec2(x=float(rng.normal() * 1e3), z=float(rng.normal())),
                        heading=float(rng.normal()), sampling=int(rng.integers(-3, 5)),
                        model=str(rng.choice(["", "vinn-crowd"])), skeleton=str(rng.choice(["", "abc"])))
            for _ in range(n)]


def _same_adds(a, b) -> None:
    for k in ("ids", "seeds", "positions", "headings", "sampling"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    for field in STRINGS:
        assert a.strings(field) == b.strings(field) and a.names[field] == b.names[field], field


def test_adds_read_from_the_wire_are_what_protobuf_reads():
    """The compiled reader against protobuf's objects, on requests with every field set,
    fields given twice (the last one wins, a Vec2 merges), unknown fields and other
    fields of the request between the adds."""
    rng = np.random.default_rng(0)
    for trial in range(40):
        n = int(rng.integers(0, 40))
        raw = pb.CrowdRequest(model="m", add=_random_adds(rng, n), remove=[1, 2], frames=3,
                              velocity_ids=[5], velocities=b"12345678").SerializeToString()
        if trial % 2:
            late = (pb.CrowdAdd(style="late", position=pb.Vec2(z=7)).SerializeToString()
                    + pb.CrowdAdd(position=pb.Vec2(x=2)).SerializeToString()
                    + b"\x78\x05" + b"\x82\x01\x02ab")  # unknown fields 15 (varint) and 16 (bytes)
            raw += b"\x12" + bytes([len(late)]) + late + pb.CrowdRequest(frames=9).SerializeToString()
        msg = pb.CrowdRequest.FromString(raw)
        got = read_adds(raw, len(msg.add))
        assert got is not None
        _same_adds(got, adds_of(msg.add))


def test_adds_the_reader_leaves_to_protobuf():
    """A group (wire type 3) is valid protobuf that the reader does not read: it says so."""
    add = pb.CrowdAdd(id=4, style="normal").SerializeToString() + b"\x7b\x7c"  # group 15, empty
    raw = b"\x12" + bytes([len(add)]) + add
    msg = pb.CrowdRequest.FromString(raw)
    assert msg.add[0].id == 4 and read_adds(raw, 1) is None
