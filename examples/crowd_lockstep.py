"""Drive a crowd in lockstep, as a synchronous simulator does, and print its throughput.
Every tick it steers every avatar (each turns slowly) with packed velocities.

    python examples/crowd_lockstep.py --target localhost:50051 --avatars 500 --ticks 300
"""
from __future__ import annotations

import argparse
import time

import grpc
import numpy as np

from service.gen.vinn.v1 import vinn_pb2 as pb
from service.gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from service.client import pack_velocities, unpack_crowd


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--target", default="localhost:50051")
    ap.add_argument("--avatars", type=int, default=100)
    ap.add_argument("--ticks", type=int, default=300)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    adds = [pb.CrowdAdd(id=i, seed=i, style=str(rng.choice(["normal", "elderly", "youthful", "feminine"])),
                        position=pb.Vec2(x=float(i % 50), z=float(i // 50)), heading=0.0,
                        sampling=pb.SAMPLING_STEP) for i in range(a.avatars)]
    speed = rng.uniform(0.8, 1.6, a.avatars)
    angle, turn = rng.uniform(0, 2 * np.pi, a.avatars), rng.uniform(-0.01, 0.01, a.avatars)  # rad per tick

    def steer(tick: int) -> dict:
        """Each avatar's velocity at this tick, as packed arrays (cheap for the server)."""
        ang = angle + turn * tick
        return pack_velocities(range(a.avatars), speed[:, None] * np.stack([np.sin(ang), np.cos(ang)], 1))

    first = pb.CrowdRequest(add=adds, frames=1, **steer(0))
    with grpc.insecure_channel(a.target, options=[("grpc.max_receive_message_length", 64 << 20)]) as ch:
        # lockstep: one request per tick, sent once the previous tick's frames have arrived
        sent, got = [first], []

        def requests():
            yield first
            while len(sent) < a.ticks:
                while len(got) < len(sent):
                    time.sleep(0.0002)
                sent.append(pb.CrowdRequest(frames=1, **steer(len(sent))))
                yield sent[-1]

        stream = pb_grpc.MotionStub(ch).Crowd(requests())
        header = next(stream).header
        J, C = len(header.skeleton.joint_names), len(header.skeleton.foot_contacts)
        t0 = time.perf_counter()
        times = []
        for resp in stream:
            frames = unpack_crowd(resp.frames, J, C)
            got.append(frames)
            times.append(time.perf_counter())
            if len(got) == a.ticks:
                break
        dt = np.diff([t0] + times)
        total = time.perf_counter() - t0
        last = got[-1]
        print(f"{a.avatars} avatars x {len(got)} ticks in {total:.2f} s: {a.avatars * len(got) / total:,.0f} "
              f"avatar-frames/s, {len(got) / total:.1f} ticks/s, p99 tick {1000 * np.percentile(dt, 99):.1f} ms")
        print(f"mean distance walked {np.linalg.norm(last['root_position'][:, [0, 2]] - got[0]['root_position'][:, [0, 2]], axis=1).mean():.2f} m")
        stream.cancel()


if __name__ == "__main__":
    main()
