"""Stream one avatar in real time along a path and print the frame rate.

    python examples/stream_avatar.py --target localhost:50051 --seconds 10
"""
from __future__ import annotations

import argparse
import math
import queue
import time

import grpc

from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.gen.vinn.v1 import vinn_pb2_grpc as pb_grpc

PATH = [(0.0, 4.0), (4.0, 8.0), (8.0, 4.0), (4.0, 0.0)]  # metres


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--target", default="localhost:50051")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    outbox: queue.Queue = queue.Queue()
    outbox.put(pb.AvatarRequest(start=pb.Start(seed=a.seed, style="normal", clock=pb.CLOCK_REAL_TIME)))

    def requests():
        while (req := outbox.get()) is not None:
            yield req

    with grpc.insecure_channel(a.target) as channel:
        stream = pb_grpc.MotionStub(channel).Avatar(requests())
        header = next(stream).header
        print(f"session {header.session_id}: {len(header.skeleton.joint_names)} joints at {header.skeleton.fps:g} fps")
        t0, n, waypoint = time.perf_counter(), 0, 0
        last = t0  # the first rate is printed after a second, not over the first frame
        for resp in stream:
            f = resp.frame
            n += 1
            x, z = f.root_position.x, f.root_position.z
            tx, tz = PATH[waypoint]
            if math.hypot(tx - x, tz - z) < 0.5:
                waypoint = (waypoint + 1) % len(PATH)
                tx, tz = PATH[waypoint]
            if n % 10 == 0:  # steer towards the waypoint at walking speed
                d = max(math.hypot(tx - x, tz - z), 1e-6)
                outbox.put(
                    pb.AvatarRequest(control=pb.Control(velocity=pb.Vec2(x=1.3 * (tx - x) / d, z=1.3 * (tz - z) / d)))
                )
            now = time.perf_counter()
            if now - last >= 1.0:
                print(f"{n / (now - t0):6.1f} frames/s  frame {f.index}  at ({x:5.2f}, {z:5.2f})  "
                      f"dropped {resp.dropped_frames}")
                last = now
            if now - t0 >= a.seconds:
                break
        outbox.put(None)
        stream.cancel()


if __name__ == "__main__":
    main()
