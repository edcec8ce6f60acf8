"""Levels of detail: a cheaper network beside the default, picked per avatar and switched
live, in the controller and over gRPC and REST (a real server of two tiny models)."""
from __future__ import annotations

import io

import grpc
import httpx
import numpy as np
import pytest

from vinn.client import unpack_crowd
from vinn.config import ControllerConfig
from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.nets.checkpoint import load_checkpoint
from vinn.runtime.controller import Controller, lod_mismatch
from vinn.tools.bench_model import switch_jumps

from conftest import tiny_config
from serving import Server, Stream, advance, control, start


@pytest.fixture(scope="module")
def lite_dir(tmp_path_factory, small_data):
    """A narrower network on the same data: another level of detail of the tiny model."""
    from vinn.training.train import train
    out = tmp_path_factory.mktemp("tiny-lite")
    cfg = tiny_config("tiny-lite", variational=(1, 2))
    cfg.network.hidden = 16
    train(cfg, small_data, out, progress=False, log=lambda *_: None)
    return out


@pytest.fixture(scope="module")
def pair(tiny_model_dir, lite_dir):
    return load_checkpoint(tiny_model_dir), load_checkpoint(lite_dir)


def walk(ctl: Controller, ids, frames: int, switch_at: int | None = None, to: str = "") -> list:
    ctl.set_controls(ids, speed=1.2)
    out = []
    for t in range(frames):
        if t == switch_at:
            ctl.set_model(ids, to)
        out.append(ctl.tick())
    return out


def test_an_avatar_moves_the_same_on_its_network_alone_or_beside_others(pair):
    """Sharing a controller changes no bit of either network's avatars (eps is drawn at
    each network's own width), so a seed is the same person wherever it runs."""
    tiny, lite = pair
    assert lod_mismatch(tiny, lite) == ""
    cfg = ControllerConfig()
    alone_lite, alone_tiny, both = Controller(lite, cfg), Controller(tiny, cfg), Controller(tiny, cfg, (lite,))
    a = walk(alone_lite, alone_lite.add([3, 4]), 90)
    b = walk(alone_tiny, alone_tiny.add([3, 4]), 90)
    ids = both.add([3, 3, 4, 4], models=["tiny-lite", "", "tiny-lite", "tiny"])
    m = walk(both, ids, 90)
    for fa, fb, fm in zip(a, b, m):
        assert np.array_equal(fm.rotations[[0, 2]], fa.rotations)
        assert np.array_equal(fm.rotations[[1, 3]], fb.rotations)
    assert not np.array_equal(m[-1].rotations[0], m[-1].rotations[1])  # two networks, two walks


def test_a_switch_carries_the_motion_on_and_a_bad_one_changes_nothing(pair):
    tiny, lite = pair
    ctl = Controller(tiny, ControllerConfig(), (lite,))
    ids = ctl.add([9])
    before = ctl.snapshot(ids)
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        ctl.set_controls(ids, speed=1.0, model="nope")
    after = ctl.snapshot(ids)
    assert all(np.array_equal(before[k], after[k]) for k in before)
    fr = walk(ctl, ids, 120, switch_at=60, to="tiny-lite")
    assert ctl.state["net"][0] == 1
    # the code is the seed's place in the new network's spread, not the old one's
    assert np.array_equal(ctl.state["code"], Controller(lite).take_codes(np.array([9], np.uint64)))
    root = np.array([f.root_position[0] for f in fr])
    steps = np.linalg.norm(np.diff(root, axis=0), axis=1)
    assert steps[59] <= 3 * np.median(steps[30:]) + 1e-3  # the root goes on from where it was
    with pytest.raises(ValueError, match="cannot share avatars"):
        other = load_checkpoint("pfnn")
        Controller(tiny, ControllerConfig(), (other,))


@pytest.mark.parametrize("lod", ["vinn-crowd", "vinn-distilled"])
def test_the_shipped_crowd_models_switch_without_a_pop(lod):
    """Both ways: the joint jump at the switch (joints relative to the hips, largest over
    joints) is one of the walk's ordinary frames (no larger than that avatar's largest other
    frame: where the switch falls in the stride sets its size), and at the switch no joint
    is more than a third of an ordinary frame's move from where the unswitched walk has it."""
    main, crowd = load_checkpoint("vinn-var1n2n3"), load_checkpoint(lod)
    assert lod_mismatch(main, crowd) == ""
    for to_lod in (True, False):
        jump, pop = switch_jumps(main, crowd, avatars=7, to_lod=to_lod)
        ordinary = np.delete(jump[60:], 119 - 60, axis=0)  # each avatar's other settled frames
        assert (jump[119] <= ordinary.max(0)).all(), to_lod
        assert pop[120].max() < np.median(jump[60:]) / 3, (to_lod, pop[120].max())


@pytest.fixture(scope="module")
def lod_server(tiny_model_dir, lite_dir):
    s = Server(tiny_model_dir, "--models", str(lite_dir), "--max-sessions", "8")
    yield s
    s.terminate()


def test_models_list_their_level_of_detail_group(lod_server):
    models = httpx.get(lod_server.url + "/models").json()["models"]
    groups = {m["name"]: m["lod_group"] for m in models}
    assert groups == {"tiny": "tiny", "tiny-lite": "tiny"}
    cost = {m["name"]: m["mflop_per_frame"] for m in models}
    assert cost["tiny-lite"] < cost["tiny"]
    listed = lod_server.stub.ListModels(pb.ListModelsRequest()).models
    assert {m.name: m.lod_group for m in listed} == groups


def test_a_stream_starts_on_either_model_and_switches_live(lod_server):
    def frames(model: str, switch: str = "") -> list:
        st = Stream(lod_server.stub.Avatar, start(5, model=model))
        assert next(st.responses).WhichOneof("kind") == "header"
        st.send(control(speed=1.2))
        st.send(advance(60))
        out = [next(st.responses).frame for _ in range(60)]
        if switch:
            st.send(control(model=switch))
        st.send(advance(60))
        out += [next(st.responses).frame for _ in range(60)]
        st.close()
        assert list(st.responses) == []
        return out

    lite, full, switched = frames("tiny-lite"), frames(""), frames("", switch="tiny-lite")
    assert [f.rotations for f in switched[:60]] == [f.rotations for f in full[:60]]
    assert [f.rotations for f in switched[60:]] != [f.rotations for f in full[60:]]
    assert [f.rotations for f in lite] != [f.rotations for f in full]
    z = [f.root_position.z for f in switched]
    assert abs(z[60] - z[59]) < 0.1 and z[-1] > z[60]  # walks on from where it was

    st = Stream(lod_server.stub.Avatar, start(5))
    next(st.responses)
    st.send(control(model="pfnn"))
    with pytest.raises(grpc.RpcError) as e:
        next(st.responses)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "level-of-detail" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        next(iter(lod_server.stub.Avatar(iter([start(1, model="nope")]))))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_a_crowd_mixes_models_and_moves_avatars_between_them(lod_server):
    adds = [pb.CrowdAdd(id=i, seed=i, model="tiny-lite" if i % 2 else "") for i in range(6)]
    st = Stream(lod_server.stub.Crowd, pb.CrowdRequest(add=adds, frames=30, control=[
        pb.CrowdControl(id=i, control=pb.Control(speed=1.2)) for i in range(6)]))
    assert next(st.responses).WhichOneof("kind") == "header"
    for _ in range(30):
        unpack_crowd(next(st.responses).frames, 21, 4)
    st.send(pb.CrowdRequest(frames=30, control=[pb.CrowdControl(id=i, control=pb.Control(model="tiny"))
                                                  for i in range(1, 6, 2)]))
    last = [unpack_crowd(next(st.responses).frames, 21, 4) for _ in range(30)][-1]
    assert np.isfinite(last["positions"]).all() and len(last["ids"]) == 6
    st.send(pb.CrowdRequest(add=[pb.CrowdAdd(id=9, model="pfnn")]))
    with pytest.raises(grpc.RpcError) as e:
        next(st.responses)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "pfnn" in e.value.details()


def test_rest_clips_on_either_model(lod_server):
    bodies = {}
    for m in ("tiny", "tiny-lite"):
        r = httpx.post(lod_server.url + "/clips", json={"model": m, "seconds": 2, "gait": "walk", "seed": 4},
                       timeout=60)
        assert r.status_code == 200, r.text
        bodies[m] = r.text
        assert io.StringIO(r.text).readline().strip() == "HIERARCHY"
    assert bodies["tiny"] != bodies["tiny-lite"]
