"""Drive a crowd in lockstep, as a synchronous simulator does, and print its throughput.
Every tick it steers every avatar (each turns slowly) with packed velocities. With several
targets the crowd is spread over them, one stream each, and their frames joined in the
caller's order (vinn.client.CrowdShards); a headless service's endpoints are
`--targets dns:///vinn-grpc-headless:50051`.

    python examples/crowd_lockstep.py --targets localhost:50051 --avatars 500 --ticks 300
    python examples/crowd_lockstep.py --targets A:50051,B:50051,C:50051 --avatars 3000 --dump roots.npz
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from vinn.client import CrowdShards, shard_targets
from vinn.gen.vinn.v1 import vinn_pb2 as pb


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--targets", "--target", dest="targets", default="localhost:50051",
                    help="host:port[,host:port...] or dns:///NAME:PORT (every address behind a headless service)")
    ap.add_argument("--avatars", type=int, default=100)
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--dump", help="write root_positions (ticks x avatars x 3, the caller's order) to this .npz")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    ids = np.arange(a.avatars)
    adds = [pb.CrowdAdd(id=int(i), seed=int(i), style=str(rng.choice(["normal", "elderly", "youthful", "feminine"])),
                        position=pb.Vec2(x=float(i % 50), z=float(i // 50)), heading=0.0,
                        sampling=pb.SAMPLING_STEP) for i in ids]
    speed = rng.uniform(0.8, 1.6, a.avatars)
    angle, turn = rng.uniform(0, 2 * np.pi, a.avatars), rng.uniform(-0.01, 0.01, a.avatars)  # rad per tick

    def steer(tick: int) -> np.ndarray:
        """Each avatar's velocity (m/s, x and z) at this tick."""
        ang = angle + turn * tick
        return speed[:, None] * np.stack([np.sin(ang), np.cos(ang)], 1)

    targets = shard_targets(a.targets)
    roots, times = [], []
    with CrowdShards(targets) as crowd:
        # lockstep: one step per tick, sent once the previous tick's frames have arrived
        frames = crowd.step(add=adds, velocity_ids=ids, velocities=steer(0))[0]
        first = frames["root_position"]
        t0 = time.perf_counter()
        for tick in range(a.ticks):
            if tick:
                frames = crowd.step(velocity_ids=ids, velocities=steer(tick))[0]
            roots.append(frames["root_position"])
            times.append(time.perf_counter())
    dt = np.diff([t0] + times)
    total = times[-1] - t0
    print(f"{a.avatars} avatars x {len(roots)} ticks in {total:.2f} s: {a.avatars * len(roots) / total:,.0f} "
          f"avatar-frames/s, {len(roots) / total:.1f} ticks/s, p99 tick {1000 * np.percentile(dt, 99):.1f} ms"
          f" over {len(targets)} server{'s' if len(targets) > 1 else ''}")
    print(f"mean distance walked {np.linalg.norm(roots[-1][:, [0, 2]] - first[:, [0, 2]], axis=1).mean():.2f} m")
    if a.dump:
        np.savez(a.dump, root_positions=np.stack(roots), ids=ids, targets=np.array(targets))


if __name__ == "__main__":
    main()
