"""The SUMO bridge end to end: a real SUMO (libsumo) runs the scenario in
tests/fixtures/sumo (a 3x3 grid of traffic lights, 8 persons, one with a stop), and `vinn
sumo` drives a crowd along its persons, in process and against a real server. What is
checked is what a client gets: the BVH files, read by an independent parser (bvhio), against
SUMO's own positions of the persons, read separately."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest

from vinn.gen.vinn.v1 import vinn_pb2 as pb

from serving import Server, Stream

pytestmark = pytest.mark.slow

pytest.importorskip("libsumo")
SCENARIO = Path(__file__).parent / "fixtures" / "sumo" / "scenario.sumocfg"
UNTIL = 45.0  # SUMO seconds: persons walk, wait at lights, one stops; the rest is more of it


def _vinn(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vinn", *args], capture_output=True, text=True, timeout=600)


def _sumo_truth(until: float) -> dict[str, np.ndarray]:
    """Per person: (time, SUMO x, SUMO y, angle) at every step, from SUMO alone."""
    import libsumo as traci
    import sumo

    traci.start([str(Path(sumo.SUMO_HOME) / "bin" / "sumo"), "-c", str(SCENARIO), "--no-step-log", "true",
                 "--no-warnings", "true"])
    out: dict[str, list] = {}
    try:
        while traci.simulation.getTime() < until + 1 and traci.simulation.getMinExpectedNumber() > 0:
            traci.simulationStep()
            t = traci.simulation.getTime()
            for p in traci.person.getIDList():
                x, y = traci.person.getPosition(p)
                out.setdefault(p, []).append((t, x, y, traci.person.getAngle(p)))
    finally:
        traci.close()
    return {p: np.array(v) for p, v in out.items()}


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    d = tmp_path_factory.mktemp("sumo")
    r = _vinn("sumo", str(SCENARIO), "--model", "vinn-crowd", "--until", str(UNTIL), "--out", str(d / "bvh"),
              "--glb", str(d / "scene.glb"), "--report", str(d / "report.json"), "--plot", str(d / "top.png"),
              "--styles", "normal=2,elderly=1")
    assert r.returncode == 0, r.stderr[-3000:]
    return d, json.loads((d / "report.json").read_text())


def test_avatars_track_their_persons_and_stand_where_they_wait(in_process):
    """Root within 10 cm of the person's path at p95 over every frame (the bridge's own
    figures, from the frames the crowd sent), standing persons' avatars still."""
    _, rep = in_process
    tr = rep["tracking"]
    assert rep["persons"] == 8 and rep["bvh"] == 8
    assert tr["p95_m"] <= 0.10, tr
    assert tr["stand_speed_max"] < 0.05 and tr["stand_path_max_m"] < 0.2, tr  # no creep, no circling
    assert sum(r["stands"] for r in tr["persons"]) >= 3  # waits at red lights were seen
    # one seed's stand marks time on the spot (the model's, docs/simulators.md): bounded here
    assert tr["stand_steps"] <= 12, tr
    assert tr["skate_contact_median"] < 0.6, tr  # the capture's walks: 0.38 cm/frame


def test_each_persons_bvh_is_at_sumos_position_in_the_documented_axes(in_process):
    """Read by bvhio: frame k of <id>.bvh at SUMO time t0 + k / 60, its hips over
    (x, -y) of SUMO's position in metres, the feet on the floor at y = 0 (the lowest
    joint, a toe's, is its own height above it: 3 to 6 cm in the capture)."""
    bvhio = pytest.importorskip("bvhio")
    d, _ = in_process
    truth = _sumo_truth(UNTIL)
    for pid in ("p0", "p3"):
        root = bvhio.readAsHierarchy(str(d / "bvh" / f"{pid}.bvh"))
        joints = [j for j, _, _ in root.layout()]
        t = truth[pid]
        frames = len(root.Keyframes)
        assert abs(frames / 60 - min(UNTIL - t[0, 0], t[-1, 0] - t[0, 0])) < 0.2, (pid, frames)
        errs, feet = [], []
        for k in range(0, frames, 15):
            root.loadPose(k)
            pos = np.array([list(j.PositionWorld) for j in joints])
            x = np.interp(t[0, 0] + k / 60, t[:, 0], t[:, 1])
            y = np.interp(t[0, 0] + k / 60, t[:, 0], t[:, 2])
            errs.append(math.hypot(pos[0, 0] - x, pos[0, 2] + y))
            feet.append(pos[:, 1].min())
        assert np.percentile(errs, 90) < 0.15, (pid, np.percentile(errs, [50, 90, 100]))
        assert 0.0 < np.median(feet) < 0.08, (pid, np.median(feet))


@pytest.mark.external
def test_the_whole_scene_is_one_glb_each_person_shown_while_it_lives(in_process, tmp_path):
    """--glb: one GLB, a skin per person; each person's root translation keyed at its BVH's
    frames, at t0 + k / 60 less the scenario's begin time, equal to that BVH's hips;
    scaled to nothing before its t0; the Khronos validator passes it."""
    from gltf_fk import _accessor, _glb

    from vinn.motion.bvh import parse_bvh

    from third_party import validate_glb

    d, rep = in_process
    doc, blob = _glb((d / "scene.glb").read_bytes())
    assert rep["glb"].endswith("scene.glb") and len(doc["skins"]) == rep["persons"] == 8
    truth = _sumo_truth(UNTIL)
    start = rep["sumo_begin"]
    anim = doc["animations"][0]
    for pid in ("p0", "p3"):
        bvh = parse_bvh((d / "bvh" / f"{pid}.bvh").read_text())
        root = next(i for i, n in enumerate(doc["nodes"]) if n.get("name") == f"{pid}/{bvh.skeleton.names[0]}")
        by_path = {c["target"]["path"]: anim["samplers"][c["sampler"]] for c in anim["channels"]
                   if c["target"]["node"] == root}
        times = _accessor(doc, blob, by_path["translation"]["input"])[:, 0]
        assert len(times) == bvh.frames and abs(times[0] - (truth[pid][0, 0] - start)) < 1e-3
        assert np.allclose(np.diff(times), 1 / 60, atol=1e-4)
        hips = _accessor(doc, blob, by_path["translation"]["output"])
        assert np.abs(hips - bvh.positions[:, 0].numpy()).max() < 1e-4
        if times[0] > 0:
            keys = _accessor(doc, blob, by_path["scale"]["input"])[:, 0]
            scale = _accessor(doc, blob, by_path["scale"]["output"])
            assert keys[0] == 0 and scale[0, 0] == 0 and abs(keys[1] - times[0]) < 1e-4 and scale[1, 0] == 1
    report = validate_glb((d / "scene.glb").read_bytes(), tmp_path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]


def test_a_top_view_is_drawn(in_process):
    d, rep = in_process
    assert (d / "top.png").stat().st_size > 20_000 and rep["plot"].endswith("top.png")


@pytest.fixture(scope="module")
def tiny_server(tiny_model_dir):
    s = Server(tiny_model_dir)
    yield s
    s.terminate()


def test_the_bridge_drives_a_servers_crowd_stream(tiny_server, tmp_path):
    """--target: the same bridge over a real gRPC Crowd stream in lockstep (the tiny test
    model walks poorly; the pin still keeps it near its person)."""
    r = _vinn("sumo", str(SCENARIO), "--target", tiny_server.target, "--until", "12", "--out", str(tmp_path),
              "--report", str(tmp_path / "r.json"))
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["persons"] >= 5 and len(list(tmp_path.glob("*.bvh"))) == rep["persons"]
    assert rep["tracking"]["p50_m"] < 0.3, rep["tracking"]


def test_a_pinned_root_is_pulled_a_bounded_way_and_a_bad_position_is_refused(tiny_server):
    """Control.position: towards a point 5 m away the root moves by at most the pin's
    bound a frame; a position that is not finite is INVALID_ARGUMENT naming it."""
    s = Stream(tiny_server.stub.Avatar, pb.AvatarRequest(start=pb.Start(seed=3, clock=pb.CLOCK_LOCKSTEP)))
    next(s.responses)
    roots = []
    for _ in range(30):
        s.send(pb.AvatarRequest(control=pb.Control(position=pb.Vec2(x=5.0, z=0.0))))
        s.send(pb.AvatarRequest(advance=pb.Advance(frames=1)))
        f = next(s.responses).frame
        roots.append((f.root_position.x, f.root_position.z))
    step = np.linalg.norm(np.diff(np.array(roots), axis=0), axis=1)
    assert roots[-1][0] > 0.05 and step.max() < 0.2 / 60 + 0.4 * 0.05 + 1e-3, step.max()
    s.send(pb.AvatarRequest(control=pb.Control(position=pb.Vec2(x=float("nan"), z=0.0))))
    with pytest.raises(grpc.RpcError) as e:
        next(s.responses)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "position" in e.value.details()
    s.close()


def test_a_missing_scenario_is_a_clear_error(tmp_path):
    r = _vinn("sumo", str(tmp_path / "none.sumocfg"), "--model", "vinn-crowd")
    assert r.returncode != 0 and "none.sumocfg" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
