"""Request helpers for the service tests."""
from __future__ import annotations

from service.gen.vinn.v1 import vinn_pb2 as pb
from service.process import ServerProcess as Server  # noqa: F401


def start(seed: int = 0, clock=pb.CLOCK_LOCKSTEP, **kw) -> pb.AvatarRequest:
    return pb.AvatarRequest(start=pb.Start(seed=seed, clock=clock, **kw))


def control(**kw) -> pb.AvatarRequest:
    return pb.AvatarRequest(control=pb.Control(**kw))


def advance(n: int) -> pb.AvatarRequest:
    return pb.AvatarRequest(advance=pb.Advance(frames=n))
