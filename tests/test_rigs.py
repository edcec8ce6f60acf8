"""The user's own character: motion retargeted onto two real rigs that no one here made
(CMU's subject 01 as BVH, Cesium Man as glTF), BVH and GLB out, over REST."""
from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import bvhio
import httpx
import numpy as np
import pytest
import torch

from vinn.motion.bvh import parse_bvh
from vinn.motion.rotations import largest_turn
from vinn.motion.skeleton import Skeleton, side_and_base
from vinn.nets.checkpoint import load_checkpoint
from vinn.runtime.controller import standing_pose
from vinn.runtime.export import Output, clip_file, retargeter, rig_units
from vinn.runtime.retarget import Retargeter, RetargetError, map_rig, read_rig, roles
from vinn.runtime.synthesis import ClipSpec, clip_motion, generate
from vinn.training.motion_report import SKATE_H, foot_skate

from serving import Server
from third_party import blender_python, npm_modules, validate_glb

ROOT = Path(__file__).resolve().parents[1]
RIGS = ROOT / "tests" / "fixtures" / "rigs"
CMU = RIGS / "cmu-subject-01.bvh"
CESIUM = RIGS / "cesium-man-skeleton.gltf"
# Cesium Man's joints follow no naming convention: its mapping is given, as a client would
CESIUM_MAP = json.loads((RIGS / "cesium-man-skeleton.mapping.json").read_text())
FEET = {"cmu": ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase"),
        "cesium": ("leg_joint_L_3", "leg_joint_R_3", "leg_joint_L_5", "leg_joint_R_5")}
SOURCE_FEET = ("Foot_L", "Foot_R", "Toes_L", "Toes_R")


@pytest.fixture(scope="module")
def model():
    return load_checkpoint("vinn-var1n2n3")


@pytest.fixture(scope="module")
def rigs():
    return {
        "cmu": (read_rig(CMU.read_bytes(), "cmu"), None),
        "cesium": (read_rig(CESIUM.read_bytes(), "cesium"), CESIUM_MAP),
    }


@pytest.fixture(scope="module")
def clips(model):
    return {g: clip_motion(model, generate(model, [ClipSpec(frames=360, gait=g, seed=11)])[0]) for g in ("walk", "run")}


def test_names_of_the_common_conventions_find_their_roles():
    for name, want in (("mixamorig:LeftUpLeg", ("L", "upleg")), ("thigh_r", ("R", "thigh")),
                       ("DEF-upper_arm.L", ("L", "upperarm")), ("LHipJoint", ("L", "hipjoint")),
                       ("RightForeArm", ("R", "forearm")), ("calf_l", ("L", "calf")), ("Toes_R", ("R", "toes"))):
        assert side_and_base(name) == want, name
    mixamo = Skeleton(("mixamorig:Hips", "mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Neck", "mixamorig:Head",
                       "mixamorig:LeftShoulder", "mixamorig:LeftArm", "mixamorig:RightShoulder", "mixamorig:RightArm",
                       "mixamorig:LeftUpLeg", "mixamorig:LeftLeg", "mixamorig:LeftFoot",
                       "mixamorig:RightUpLeg", "mixamorig:RightLeg", "mixamorig:RightFoot"),
                      (-1, 0, 1, 2, 3, 2, 5, 2, 7, 0, 9, 10, 0, 12, 13), tuple((0.0, 1.0, 0.0) for _ in range(15)))
    r = {k: mixamo.names[v] for k, v in roles(mixamo).items()}
    assert r["hips"] == "mixamorig:Hips" and r["chest"] == "mixamorig:Spine1" and r["neck"] == "mixamorig:Neck"
    assert (
        r["spine"] == "mixamorig:Spine"
        and r["lowerleg_R"] == "mixamorig:RightLeg"
        and r["upperarm_L"] == "mixamorig:LeftArm"
    )


def test_the_cmu_rig_maps_by_name_and_a_rig_without_legs_is_refused(model, rigs):
    m = map_rig(rigs["cmu"][0].skeleton, model.skeleton)
    assert m["LeftUpLeg"] == "UpperLeg_L" and m["Spine1"] == "Chest" and m["LeftToeBase"] == "Toes_L"
    assert "LHipJoint" not in m and "LeftHandIndex1" not in m  # no counterpart: rest pose
    legless = Skeleton(("pelvis", "spine_01", "head"), (-1, 0, 1), ((0, 90, 0), (0, 10, 0), (0, 50, 0)))
    with pytest.raises(RetargetError, match="left upperleg.*right foot"):
        map_rig(legless, model.skeleton)
    with pytest.raises(RetargetError, match="do not exist: nope"):
        map_rig(rigs["cmu"][0].skeleton, model.skeleton, {"nope": "Hips"})


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cmu", "cesium"])
@pytest.mark.parametrize("gait", ["walk", "run"])
def test_motion_on_a_rig_keeps_feet_on_the_ground_slides_no_more_and_does_not_flip(model, rigs, clips, name, gait):
    """Read back from the BVH written in the rig's own layout: the rig's feet come as low
    as the source's (per leg length), slide no more than the source's (per leg length),
    and no joint turns between frames by much more than the source's joints do (a flip, or
    a toe lock letting go at once)."""
    rig, mapping = rigs[name]
    src = clips[gait]
    out = parse_bvh(clip_file(model, src, Output("bvh", rig, name, mapping or {})).decode())
    assert out.skeleton.names == rig.skeleton.names and out.file_channels == rig.channels
    rt = Retargeter(rig, model.skeleton, standing_pose(model), mapping)
    tp, sp = out.global_positions().numpy(), src.global_positions().numpy()
    t_feet = tp[:, [out.skeleton.index(j) for j in FEET[name]]]
    s_feet = sp[:, [model.skeleton.index(j) for j in SOURCE_FEET]]
    leg_t = float(tp[0, 0, 1] - tp[0, :, 1].min()) / rt.scale  # in source units
    for k in range(4):  # heights above y = 0, the floor of both
        t_low = t_feet[:, k, 1].min() / rt.scale
        s_low = s_feet[:, k, 1].min()
        assert abs(t_low - s_low) < 0.03 * leg_t, (k, t_low, s_low)
    t_skate = np.array(foot_skate(t_feet, SKATE_H * rt.scale)) / rt.scale  # per leg length, as the source's
    s_skate = np.array(foot_skate(s_feet))
    # no worse than the source's, within 4 %: the source's own feet are held through a
    # wavering contact (pose.hold) and a rig's toes let go at 0.5 (held longer, they slid more)
    assert (t_skate <= 1.04 * s_skate).all(), (t_skate, s_skate)
    turn, src_turn = largest_turn(out.rotations), largest_turn(src.rotations)
    assert turn <= 1.3 * src_turn, (turn, src_turn)
    assert np.isfinite(tp).all() and np.linalg.norm(tp[-1, 0, [0, 2]] - tp[0, 0, [0, 2]]) > 0.5 * rt.scale * 100


def test_a_tick_of_avatars_on_a_rig_holds_their_toes_as_their_clips_do(model, rigs):
    """The toe locks of a tick's avatars (each its own row, as Controller.rig_locks gives
    them) give each avatar the frames of its clip retargeted whole: a stream on a rig is the
    clip on it. The locks hold: in contact, the rig's toes slide less than without them."""
    from vinn.runtime.export import retargeter
    from vinn.runtime.retarget import new_locks
    rig, mapping = rigs["cesium"]
    rt = retargeter(model, Output("bvh", rig, "cesium", mapping))
    cl = [clip_motion(model, c) for c in generate(model, [ClipSpec(frames=150, gait=g, seed=s)
                                                         for g, s in (("run", 3), ("walk", 5))])]
    whole = [rt.frames(c.rotations.numpy(), c.positions[:, 0].numpy(), c.contacts) for c in cl]
    locks, got = new_locks(2), []
    for f in range(150):  # a tick: the two avatars' frame f, in rows 1 and 0 of the locks
        rot = np.stack([c.rotations[f].numpy() for c in cl])
        hips = np.stack([c.positions[f, 0].numpy() for c in cl])
        got.append(rt.frames(rot, hips, np.stack([c.contacts[f] for c in cl]), locks, np.array([1, 0]))[0])
    for k, c in enumerate(cl):
        assert np.allclose(np.stack([g[k] for g in got]), whole[k][0], atol=1e-9)
    toes = [rig.skeleton.index(j) for j in FEET["cesium"][2:]]
    loose = rt.frames(cl[0].rotations.numpy(), cl[0].positions[:, 0].numpy())[2]
    slide = lambda p: np.linalg.norm(np.diff(p[:, toes][:, :, [0, 2]], axis=0), axis=-1)
    touching = (cl[0].contacts[1:, [1, 3]] > 0.5) & (cl[0].contacts[:-1, [1, 3]] > 0.5)
    assert slide(whole[0][2])[touching].sum() < 0.95 * slide(loose)[touching].sum()


@pytest.mark.external
@pytest.mark.timeout(900)  # the first installs the validator with npm
@pytest.mark.parametrize("rig", [None, "cmu", "cesium"])
def test_glb_passes_the_khronos_validator(model, rigs, clips, rig, tmp_path):
    out = Output("glb") if rig is None else Output("glb", rigs[rig][0], rig, rigs[rig][1] or {})
    report = validate_glb(clip_file(model, clips["walk"], out), tmp_path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    assert report["info"]["animationCount"] == 1 and report["info"]["hasSkins"]


@pytest.fixture(scope="module")
def server():
    s = Server("vinn-var1n2n3", "--max-skeletons", "6")
    yield s
    s.terminate()


def test_post_a_rig_then_clips_on_it_as_bvh_and_glb(server, tmp_path):
    url = server.url
    r = httpx.post(url + "/skeletons", params={"name": "cmu"}, content=CMU.read_bytes(), timeout=60)
    assert r.status_code == 201, r.text
    cmu = r.json()
    assert cmu["mapping"]["LeftUpLeg"] == "UpperLeg_L" and "LHipJoint" in cmu["unmapped"]
    assert httpx.get(f"{url}/skeletons/{cmu['id']}").json() == cmu
    r = httpx.post(url + "/skeletons", params={"name": "cesium", "mapping": json.dumps(CESIUM_MAP)},
                   files={"file": ("cesium.gltf", CESIUM.read_bytes())}, timeout=60)
    assert r.status_code == 201, r.text
    cesium = r.json()
    assert cesium["mapping"] == CESIUM_MAP
    for rig, want in ((cmu, "LeftToeBase"), (cesium, "leg_joint_L_5")):
        r = httpx.post(
            url + "/clips", json={"seconds": 4, "gait": "walk", "seed": 3, "skeleton": rig["id"]}, timeout=120
        )
        assert r.status_code == 200, r.text
        f = tmp_path / f"{rig['name']}.bvh"
        f.write_bytes(r.content)
        other = bvhio.readAsHierarchy(str(f))  # an independent parser
        assert want in [j.Name for j, _, _ in other.layout()]
        assert len(parse_bvh(r.text).rotations) == 240
    r = httpx.post(url + "/clips", json={"seconds": 2, "gait": "run", "skeleton": cesium["id"], "format": "glb",
                                         "count": 2}, timeout=120)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
    assert names == ["clip_000_seed0.glb", "clip_001_seed1.glb"]
    r = httpx.post(url + "/clips", json={"seconds": 2, "format": "glb"}, timeout=120)
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary" and r.content[:4] == b"glTF"
    assert httpx.delete(f"{url}/skeletons/{cmu['id']}").status_code == 204
    assert httpx.get(f"{url}/skeletons/{cmu['id']}").status_code == 404
    r = httpx.post(url + "/clips", json={"seconds": 2, "skeleton": cmu["id"]})
    assert r.status_code == 404 and r.json()["detail"][0]["loc"] == ["body", "skeleton"]


def test_a_rig_that_cannot_be_used_gets_a_message(server):
    url = server.url
    legless = (
        b"HIERARCHY\nROOT pelvis\n{\n OFFSET 0 0 0\n"
        b" CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        b" JOINT head\n {\n  OFFSET 0 60 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
        b"  End Site\n  {\n   OFFSET 0 10 0\n  }\n }\n}\n"
        b"MOTION\nFrames: 1\nFrame Time: 0.0333\n0 90 0 0 0 0 0 0 0\n"
    )
    for body, params, words in ((legless, {}, "left upperleg"), (b"hello", {}, "not a rig file"),
                                (CMU.read_bytes(), {"mapping": "{"}, "not JSON"),
                                (CMU.read_bytes(), {"mapping": '{"Nope": "Hips"}'}, "do not exist")):
        r = httpx.post(url + "/skeletons", content=body, params=params, timeout=30)
        assert r.status_code == 422 and words in r.json()["detail"][0]["msg"], r.text
    r = httpx.post(url + "/skeletons", files={"other": ("x", b"1")})
    assert r.status_code == 415
    doc = json.loads(CESIUM.read_text())
    broken = [{**doc, "nodes": [{**n, "matrix": "abc"} if "matrix" in n else n for n in doc["nodes"]]},
              {**doc, "skins": [{"joints": list(range(3, 22)) * 2}]}, {**doc, "skins": [{"joints": [999]}]},
              {**doc, "nodes": [{**n, "translation": [0, 0, 0]} if "translation" in n else n for n in doc["nodes"]]},
              {**doc, "nodes": [{**n, "scale": [1, 2, 1]} if "translation" in n else n for n in doc["nodes"]]},
              {"asset": {"version": "2.0"}}]
    for bad in broken:  # each a 422 with its reason, never a 500
        r = httpx.post(
            url + "/skeletons", content=json.dumps(bad), params={"mapping": json.dumps(CESIUM_MAP)}, timeout=30
        )
        assert r.status_code == 422, (r.status_code, r.text)
    assert httpx.delete(url + "/skeletons/nope").status_code == 404


def test_streams_on_a_rig_over_grpc(server):
    """An avatar and a crowd on the CMU rig: the Header carries the rig, the frames its
    joints, and the positions are the FK of the rotations sent with the Header's offsets."""
    import grpc

    from vinn.client import unpack_crowd
    from vinn.gen.vinn.v1 import vinn_pb2 as pb

    from serving import Stream, advance, control, start

    rig = httpx.post(
        server.url + "/skeletons", params={"name": "cmu-stream"}, content=CMU.read_bytes(), timeout=60
    ).json()
    st = Stream(server.stub.Avatar, start(4, skeleton=rig["id"]))
    head = next(st.responses).header.skeleton
    assert list(head.joint_names) == rig["joints"] and list(head.foot_contacts)[:2] == ["LeftFoot", "LeftToeBase"]
    st.send(control(speed=1.3))
    st.send(advance(90))
    frames = [next(st.responses).frame for _ in range(90)]
    st.close()
    J = len(rig["joints"])
    for f in frames[::30]:
        assert_fk(head, np.array(f.rotations).reshape(J, 4), np.array(f.positions).reshape(J, 3))
    assert frames[-1].root_position.z > 0.5
    crowd = Stream(
        server.stub.Crowd,
        pb.CrowdRequest(skeleton=rig["id"], frames=3, add=[pb.CrowdAdd(id=i, seed=i) for i in range(5)]),
    )
    assert len(next(crowd.responses).header.skeleton.joint_names) == J
    arrays = unpack_crowd(next(crowd.responses).frames, J, 4)
    assert arrays["rotations"].shape == (5, J, 4) and np.isfinite(arrays["positions"]).all()
    crowd.close()
    with pytest.raises(grpc.RpcError) as e:
        next(iter(server.stub.Avatar(iter([start(1, skeleton="nope")]))))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "POST /skeletons" in e.value.details()


def assert_fk(head, rot: np.ndarray, pos: np.ndarray) -> None:
    """The positions sent are the FK of the rotations sent, with the Header's offsets."""
    from vinn.motion.rotations import quat_mul, quat_rotate
    rot, pos = torch.tensor(rot, dtype=torch.float64), torch.tensor(pos, dtype=torch.float64)
    off = torch.tensor(list(head.offsets), dtype=torch.float64).reshape(-1, 3)
    g, p = [rot[0]], [pos[0]]
    for j, par in enumerate(head.parents[1:], 1):
        p.append(p[par] + quat_rotate(g[par], off[j]))
        g.append(quat_mul(g[par], rot[j]))
    assert torch.allclose(torch.stack(p), pos, atol=2e-4)


def test_a_crowd_with_avatars_on_rigs_of_their_own(server):
    """Avatars of one crowd on the model's skeleton, CMU and Cesium Man: each rig's header
    comes before the frames that hold it, and each avatar moves as it does in a crowd all
    on its skeleton; a rig added mid-stream is announced; an unknown one is refused."""
    import grpc

    from vinn.client import unpack_crowd
    from vinn.gen.vinn.v1 import vinn_pb2 as pb

    from serving import Stream

    up = lambda f, **params: httpx.post(
        server.url + "/skeletons", params=params, content=f.read_bytes(), timeout=60
    ).json()["id"]
    cmu, cesium = up(CMU, name="cmu-crowd"), up(CESIUM, name="cesium-crowd", mapping=json.dumps(CESIUM_MAP))
    adds = [pb.CrowdAdd(id=10, seed=1), pb.CrowdAdd(id=11, seed=2, skeleton=cmu),
            pb.CrowdAdd(id=12, seed=3, skeleton=cesium), pb.CrowdAdd(id=13, seed=4, skeleton=cmu)]
    crowd = Stream(server.stub.Crowd, pb.CrowdRequest(frames=30, add=adds))
    heads, r = {}, next(crowd.responses)
    while r.HasField("header"):
        heads[r.header.skeleton_index] = r.header.skeleton
        r = next(crowd.responses)
    assert sorted(heads) == [0, 1, 2] and [heads[k].id for k in range(3)] == ["", cmu, cesium]
    joints = [len(heads[k].joint_names) for k in range(3)]
    assert joints == [21, 31, 19]
    for _ in range(29):
        r = next(crowd.responses)
    a = unpack_crowd(r.frames, joints, 4)
    assert a["ids"].tolist() == [10, 11, 13, 12] and a["skeleton"].tolist() == [0, 1, 1, 2]
    for k in range(3):
        for rot, pos in zip(a["rotations"][k], a["positions"][k]):
            assert_fk(heads[k], rot, pos)
    for k, rig, seeds in ((0, "", [1]), (1, cmu, [2, 4]), (2, cesium, [3])):
        alone = Stream(
            server.stub.Crowd, pb.CrowdRequest(skeleton=rig, frames=30, add=[pb.CrowdAdd(id=i, seed=i) for i in seeds])
        )
        next(alone.responses)
        for _ in range(30):
            f = next(alone.responses).frames
        alone.close()
        b = unpack_crowd(f, joints[k], 4)
        assert np.allclose(b["positions"], a["positions"][k], atol=1e-4)
        assert np.allclose(b["rotations"], a["rotations"][k], atol=1e-4)
    crowd.send(pb.CrowdRequest(frames=1, add=[pb.CrowdAdd(id=14, seed=5, skeleton="tpose")]))
    r = next(crowd.responses)
    assert r.header.skeleton_index == 3 and r.header.skeleton.id == "tpose"
    a = unpack_crowd(next(crowd.responses).frames, joints + [21], 4)
    assert a["skeleton"].tolist() == [0, 1, 1, 2, 3] and a["rotations"][3].shape == (1, 21, 4)
    crowd.send(pb.CrowdRequest(frames=1, add=[pb.CrowdAdd(id=15, skeleton="nope")]))
    with pytest.raises(grpc.RpcError) as e:
        while True:
            next(crowd.responses)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "POST /skeletons" in e.value.details()


@pytest.mark.external
@pytest.mark.timeout(1800)  # bpy is installed on first use
def test_blender_imports_the_bvh_and_glb_with_their_animation(model, rigs, clips, tmp_path):
    py = blender_python()
    if py is None:
        pytest.skip("Blender's bpy could not be installed or imported here")
    files = {"walk.bvh": Output("bvh"), "walk.glb": Output("glb"), "cmu.bvh": Output("bvh", rigs["cmu"][0], "cmu"),
             "cesium.glb": Output("glb", rigs["cesium"][0], "cesium", CESIUM_MAP)}
    for name, out in files.items():
        (tmp_path / name).write_bytes(clip_file(model, clips["walk"], out))
    r = subprocess.run([str(py), str(ROOT / "tests" / "blender_import.py"), *[str(tmp_path / n) for n in files]],
                       capture_output=True, text=True, timeout=300)
    got = json.loads(next(line for line in r.stdout.splitlines() if line.startswith("RESULT "))[7:])
    for name, out in files.items():
        b = got[str(tmp_path / name)]
        joints = (out.rig.skeleton if out.rig else model.skeleton).names
        # every joint a bone (a glTF rig's in its own file's order), none of zero length (End Sites of real length)
        assert sorted(b["bones"]) == sorted(joints) and b["zero_length"] == [], (name, b)
        long_enough = b["frames"][1] > b["frames"][0] + 100 * (name.endswith(".bvh"))
        assert b["curves"] >= 3 * len(joints) and long_enough, (name, b)
    assert got[str(tmp_path / "walk.glb")]["meshes"] >= 1  # the body


def test_the_tpose_skeleton_is_the_same_motion_with_a_tpose_rest(server, model):
    """`"skeleton": "tpose"`: the model's own joints, at rest (all rotations zero) a T-pose
    (arms level out to the sides, legs straight down), posed as the model's own clip."""
    body = {"seconds": 3, "gait": "walk", "seed": 5}
    own = parse_bvh(httpx.post(server.url + "/clips", json=body, timeout=120).text)
    r = httpx.post(server.url + "/clips", json={**body, "skeleton": "tpose"}, timeout=120)
    assert r.status_code == 200, r.text
    t = parse_bvh(r.text)
    assert t.skeleton.names == own.skeleton.names
    rest = torch.zeros(1, len(t.skeleton), 4, dtype=torch.float64)
    rest[..., 0] = 1
    from vinn.motion.skeleton import forward_kinematics
    _, p = forward_kinematics(t.skeleton.parents, rest, t.skeleton.offsets_tensor()[None])
    p, n = p[0], t.skeleton.names
    for side in "LR":
        arm = p[n.index(f"Hand_{side}")] - p[n.index(f"UpperArm_{side}")]
        leg = p[n.index(f"Foot_{side}")] - p[n.index(f"UpperLeg_{side}")]
        assert abs(float(arm[1])) < 0.02 * arm.norm() and abs(float(arm[0])) > 0.98 * arm.norm()
        assert float(leg[1]) < -0.98 * leg.norm()
    gap = (t.global_positions() - own.global_positions()).norm(dim=-1)
    # cm: the straight-legged rest stands a little taller than the standing pose (the scale
    # is the hips height ratio, about 1.02) and the legs are solved by IK; nothing else moves
    assert float(gap.median()) < 2.0 and float(gap.max()) < 8.0, (float(gap.median()), float(gap.max()))
    assert httpx.delete(server.url + "/skeletons/tpose").status_code == 403


def test_get_skeleton_and_the_bvh_agree_on_every_offset_and_end_site(server):
    """The model's own skeleton as a client reads it, two ways: GET /skeleton (metres) and
    a clip's BVH (centimetres), root OFFSET zero in both, End Sites of real length."""
    skel = httpx.get(server.url + "/skeleton").json()
    bvh = parse_bvh(httpx.post(server.url + "/clips", json={"seconds": 1}, timeout=60).text)
    assert list(bvh.skeleton.names) == skel["joint_names"]
    assert np.allclose(np.array(bvh.skeleton.offsets) / 100, skel["offsets"], atol=1e-6)
    ends = {bvh.skeleton.names[j]: np.array(e) / 100 for j, e in bvh.skeleton.end_sites.items()}
    assert ends.keys() == skel["end_sites"].keys() == {"Head", "Hand_L", "Hand_R", "Toes_L", "Toes_R"}
    for name, e in ends.items():
        assert np.allclose(e, skel["end_sites"][name], atol=1e-6) and 0.049 < np.linalg.norm(e) < 0.151, name


def test_names_bvh_cannot_carry_and_units_at_their_bounds_give_readable_finite_files(server, tmp_path):
    """A glTF rig whose joint names hold spaces, a newline and braces: the BVH written for
    it reads in bvhio and this parser, its names as POST /skeletons' bvh_names says. Units
    at the bounds give finite BVH, GLB and gRPC frames; past them, or a rig whose legs come
    to units past them, a 422 that names units_per_metre."""
    from serving import Stream, advance, control, start

    doc = json.loads(CESIUM.read_text())
    renamed = {"leg_joint_L_1": "Skeleton leg L1", "leg_joint_R_1": "leg\nR1 {x}"}
    for n in doc["nodes"]:
        n["name"] = renamed.get(n.get("name"), n.get("name"))
    mapping = {renamed.get(k, k): v for k, v in CESIUM_MAP.items()}
    for units in (1e-3, 1e4):
        r = httpx.post(server.url + "/skeletons", content=json.dumps(doc), timeout=60,
                       params={"name": "spaced", "mapping": json.dumps(mapping), "units_per_metre": units})
        assert r.status_code == 201, r.text
        rig = r.json()
        assert rig["bvh_names"] == {"Skeleton leg L1": "Skeleton_leg_L1", "leg\nR1 {x}": "leg_R1__x_"}, rig["bvh_names"]
        bvh = httpx.post(server.url + "/clips", json={"seconds": 2, "skeleton": rig["id"], "seed": 4}, timeout=120)
        assert bvh.status_code == 200, bvh.text
        f = tmp_path / "spaced.bvh"
        f.write_bytes(bvh.content)
        written = [j.Name for j, _, _ in bvhio.readAsHierarchy(str(f)).layout()]
        assert written == [rig["bvh_names"].get(n, n) for n in rig["joints"]]
        assert np.isfinite(parse_bvh(bvh.text).global_positions().numpy()).all()
        glb = httpx.post(
            server.url + "/clips", json={"seconds": 2, "skeleton": rig["id"], "format": "glb"}, timeout=120
        )
        assert glb.status_code == 200 and b"nan" not in glb.content.lower() and b"inf" not in glb.content.lower()
        st = Stream(server.stub.Avatar, start(7, skeleton=rig["id"]))
        assert next(st.responses).HasField("header")
        st.send(control(speed=1.3))
        st.send(advance(30))
        frames = [next(st.responses).frame for _ in range(30)]
        st.close()
        assert all(np.isfinite(f.positions).all() and np.isfinite(f.rotations).all() for f in frames)
        httpx.delete(f"{server.url}/skeletons/{rig['id']}")
    for units in (1e-300, 1e5, 0):
        r = httpx.post(server.url + "/skeletons", content=json.dumps(doc), timeout=60,
                       params={"mapping": json.dumps(mapping), "units_per_metre": units})
        assert r.status_code == 422 and "units_per_metre" in json.dumps(r.json()["detail"]), r.text
    lines = []  # the CMU rig, a ten-millionth of its size
    for line in CMU.read_text().splitlines():
        head, _, rest = line.strip().partition(" ")
        lines.append(
            f"OFFSET {' '.join(f'{float(v) * 1e-7:.12g}' for v in rest.split())}" if head == "OFFSET" else line
        )
    r = httpx.post(server.url + "/skeletons", content="\n".join(lines).encode(), timeout=60)
    assert r.status_code == 422 and "units_per_metre" in r.json()["detail"][0]["msg"], r.text


def _hips_at_origin(bvh: str) -> bytes:
    """The CMU rig with its rest frame's hips at the origin (its feet below y = 0), as rigs
    exported at their hips are."""
    lines = bvh.splitlines()
    row = lines[lines.index("MOTION") + 3].split()
    row[1] = "0.0"
    lines[lines.index("MOTION") + 3] = " ".join(row)
    return ("\n".join(lines) + "\n").encode()


@pytest.mark.timeout(900)  # the first installs three.js with npm
def _rest_height_in_offset(bvh: str) -> bytes:
    """The CMU rig with its rest hips' height in the root's OFFSET and its rest frame's
    position channels at 0: the convention of readers that add the two (three.js)."""
    lines = bvh.splitlines()
    at = lines.index("MOTION") + 3
    row = lines[at].split()
    height, row[1] = row[1], "0.0"
    lines[at] = " ".join(row)
    root = next(i for i, ln in enumerate(lines) if ln.strip().startswith("OFFSET"))
    lines[root] = f"    OFFSET 0.0 {height} 0.0"
    return ("\n".join(lines) + "\n").encode()


def _mixamo_names(text: str) -> str:
    """The CMU rig with a Mixamo prefix and Blender's duplicate suffix on every joint name
    ("mixamorig:LeftFoot.001"), as rigs exported through Blender from Mixamo are named."""
    return re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", r"\1mixamorig:\2.001", text, flags=re.M)


@pytest.mark.external
def test_names_with_colons_and_dots_animate_in_three_js(model, clips, tmp_path):
    """three.js's BVHLoader binds its animation by name and reads ":" and "." as paths: a
    rig named as Mixamo and Blender name joints walks in it as in this parser, feet on the
    floor, its names as bvh_names spells them."""
    from vinn.motion.bvh import bvh_names

    mods = npm_modules("three")
    if mods is None:
        pytest.skip("node and npm (for three.js) are not here")
    rig = read_rig(_mixamo_names(CMU.read_text()).encode(), "mixamo")
    out = Output("bvh", rig, "mixamo", {})
    per_metre = rig_units(model, out, retargeter(model, out))
    f = tmp_path / "rig.bvh"
    f.write_bytes(clip_file(model, clips["walk"], out))
    ours = parse_bvh(f.read_text())
    spelled = dict(zip(rig.skeleton.names, bvh_names(rig.skeleton.names)))
    feet = [spelled[f"mixamorig:{j}.001"] for j in FEET["cmu"]]
    assert feet[0] == "mixamorig_LeftFoot_001" and ours.skeleton.names == tuple(spelled.values())
    three = subprocess.run([shutil.which("node"), str(ROOT / "tests" / "bvh_three.mjs"), str(f), *feet],
                           capture_output=True, text=True, timeout=120,
                           env={"THREE_MODULES": str(mods), "PATH": str(Path(shutil.which("node")).parent)})
    assert three.returncode == 0, three.stderr
    low = min(json.loads(three.stdout)["lowest"].values()) / per_metre
    own = ours.global_positions().numpy()[:, [ours.skeleton.index(j) for j in feet], 1].min() / per_metre
    assert abs(low - own) < 0.005 and 0.0 < own < 0.03, (low, own)


@pytest.mark.external
@pytest.mark.parametrize("name", ["cmu", "cmu hips at origin", "cmu rest height in offset", "cesium"])
def test_the_floor_is_y_0_for_every_rig_in_every_reader(model, clips, name, tmp_path):
    """A walk on a rig: its lowest foot joint is as high above y = 0 as the model's own
    (the capture's toe joints stand about 2 cm up), within 0.5 cm and never 1 cm below, read
    by this parser, bvhio and three.js's BVHLoader (which adds the root's OFFSET to its
    position channels, where bvhio replaces it) and from the GLB by a glTF reader of the
    tests' own; for a rig whose rest pose has its hips at the origin too."""
    from gltf_fk import world_positions

    mods = npm_modules("three")
    if mods is None:
        pytest.skip("node and npm (for three.js) are not here")
    kind = name.split()[0]
    data = CESIUM.read_bytes() if kind == "cesium" else _hips_at_origin(CMU.read_text()) if "origin" in name else \
        _rest_height_in_offset(CMU.read_text()) if "offset" in name else CMU.read_bytes()
    mapping = CESIUM_MAP if kind == "cesium" else {}
    rig = read_rig(data, kind)
    walk = clips["walk"]
    own = parse_bvh(clip_file(model, walk, Output("bvh")).decode())
    own_low = own.global_positions().numpy()[:, [own.skeleton.index(j) for j in SOURCE_FEET], 1].min() / 100
    out = Output("bvh", rig, name.replace(" ", "-"), mapping)
    per_metre = rig_units(model, out, retargeter(model, out))  # what the GLB divides by
    bvh = clip_file(model, walk, out)
    f = tmp_path / "rig.bvh"
    f.write_bytes(bvh)
    ours = parse_bvh(bvh.decode())
    lows = {"this parser": ours.global_positions().numpy()[:, [ours.skeleton.index(j) for j in FEET[kind]], 1].min()}
    h = bvhio.readAsHierarchy(str(f))
    bvhio_low = np.inf
    for fr in range(0, ours.frames, 3):
        h.loadPose(fr)
        bvhio_low = min(bvhio_low, min(j.PositionWorld.y for j, _, _ in h.layout() if j.Name in FEET[kind]))
    lows["bvhio"] = bvhio_low
    three = subprocess.run([shutil.which("node"), str(ROOT / "tests" / "bvh_three.mjs"), str(f), *FEET[kind]],
                           capture_output=True, text=True, timeout=120,
                           env={"THREE_MODULES": str(mods), "PATH": str(Path(shutil.which("node")).parent)})
    assert three.returncode == 0, three.stderr
    lows["three.js"] = min(json.loads(three.stdout)["lowest"].values())
    lows = {k: v / per_metre for k, v in lows.items()}
    names, pos = world_positions(clip_file(model, walk, Output("glb", rig, name.replace(" ", "-"), mapping)))
    lows["glTF"] = pos[:, [names.index(j) for j in FEET[kind]], 1].min()  # metres
    for reader, low in lows.items():
        assert abs(low - own_low) < 0.005 and low > -0.01, (reader, low, own_low)


@pytest.mark.external
@pytest.mark.timeout(1800)  # bpy and the validator install on first use
@pytest.mark.parametrize("centimetres", [False, True])
def test_a_skinned_glb_comes_back_as_itself_walking(server, model, tmp_path, centimetres):
    """A skinned character uploaded as GLB (mesh, skin, textured material, morph target;
    in metres, or in centimetres under an armature scaled 0.01): its clip as GLB is that
    file with the walk as its first animation, every node, mesh, skin, material, texture
    and image as they came and its buffer's bytes unchanged; the Khronos validator passes
    it; its joints move as the BVH of the same clip says, in metres, feet on the floor;
    Blender imports it and the mesh deforms, a vertex going with its bone."""
    from gltf_fk import _glb, world_positions

    from skinned_character import skinned_character

    src = skinned_character(centimetres)
    r = httpx.post(server.url + "/skeletons", params={"name": "hero", "mapping": json.dumps(CESIUM_MAP)},
                   files={"file": ("hero.glb", src)}, timeout=60)
    assert r.status_code == 201, r.text
    rig = r.json()
    body = {"seconds": 4, "gait": "walk", "seed": 3, "skeleton": rig["id"]}
    glb = httpx.post(server.url + "/clips", json={**body, "format": "glb"}, timeout=120)
    assert glb.status_code == 200, glb.text
    (d0, b0), (d1, b1) = _glb(src), _glb(glb.content)
    for part in ("nodes", "meshes", "materials", "textures", "images", "samplers", "skins", "scenes"):
        assert d1[part] == d0[part], part
    assert b1[:len(b0)] == b0 and len(d1["animations"]) == 1
    animated = {d1["nodes"][c["target"]["node"]]["name"] for c in d1["animations"][0]["channels"]}
    assert set(CESIUM_MAP) <= animated
    report = validate_glb(glb.content, tmp_path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    names, pos = world_positions(glb.content)
    bvh = parse_bvh(httpx.post(server.url + "/clips", json=body, timeout=120).text)
    fk = bvh.global_positions().numpy()  # the rig's units: the scene's metres
    assert np.abs(pos[:, [names.index(n) for n in bvh.skeleton.names]] - fk).max() < 1e-3
    assert 0.0 < pos[:, [names.index(j) for j in FEET["cesium"]], 1].min() < 0.03  # on the floor, in metres
    py = blender_python()
    if py is None:
        pytest.skip("Blender's bpy could not be installed or imported here")
    f = tmp_path / "hero_walk.glb"
    f.write_bytes(glb.content)
    joints = json.loads(CESIUM.read_text())["skins"][0]["joints"]
    k = 7  # the fixture's box for skin joint k is its vertices 8k to 8k + 7, all skinned to it
    bone = json.loads(CESIUM.read_text())["nodes"][joints[k]]["name"]
    done = subprocess.run([str(py), str(ROOT / "tests" / "blender_deform.py"), str(f), str(8 * k), bone],
                          capture_output=True, text=True, timeout=300)
    got = json.loads(next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))[7:])
    v, b = np.array(got["vertex"]), np.array(got["bone"])
    assert np.linalg.norm(v[-1] - v[0]) > 1.0, v  # the mesh walks with the rig
    reach = np.linalg.norm(v - b, axis=1)
    assert np.ptp(reach) < 1e-3, reach  # rigidly with its bone
    assert got["images"] and got["materials"] and got["shape_keys"] >= 2


@pytest.mark.external
def test_a_gltf_json_character_with_joint_matrices_comes_back_animated_and_valid(model, clips, tmp_path):
    """The same character as .gltf JSON (its buffer a data: URI) with its joints given as
    matrices: the GLB carries that buffer's bytes as its own, gives the animated joints TRS
    (an animated node may not hold a matrix), validates clean, and moves every joint where
    the GLB upload's clip does."""
    from gltf_fk import _glb, world_positions

    from skinned_character import as_gltf, skinned_character

    glb = skinned_character()
    outs = {}
    for kind, data in (("glb", glb), ("gltf", as_gltf(glb, joint_matrices=True))):
        rig = read_rig(data, "hero")
        outs[kind] = clip_file(model, clips["walk"], Output("glb", rig, f"hero-{kind}", CESIUM_MAP))
    doc, blob = _glb(outs["gltf"])
    assert blob[:len(_glb(glb)[1])] == _glb(glb)[1] and "uri" not in doc["buffers"][0]
    assert not any("matrix" in doc["nodes"][j] for j in doc["skins"][0]["joints"])
    report = validate_glb(outs["gltf"], tmp_path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    (names, a), (_, b) = world_positions(outs["glb"]), world_positions(outs["gltf"])
    joints = [names.index(n) for n in read_rig(glb, "hero").skeleton.names]
    assert np.abs(a[:, joints] - b[:, joints]).max() < 1e-4


@pytest.mark.external
def test_a_character_whose_mesh_sits_in_a_second_buffer_is_read_and_kept(model, clips, tmp_path):
    """A .gltf whose mesh's vertex data sit in a second (data: URI) buffer: its GLB holds
    both buffers' bytes in its one binary chunk (the mesh reads as uploaded) and validates
    clean, and its skinned mesh reads as the one-buffer file's (the same points in USD's
    skinning input). A second buffer in a file beside the upload is refused, saying which."""
    from gltf_fk import _accessor, _glb

    from vinn.motion.gltf import skinned_meshes

    from skinned_character import skinned_character, two_buffers

    glb = skinned_character()
    split = two_buffers(glb)
    rig = read_rig(split, "hero")
    out = clip_file(model, clips["walk"], Output("glb", rig, "hero-two", CESIUM_MAP))
    doc, blob = _glb(out)
    assert len(doc["buffers"]) == 1
    attributes = doc["meshes"][0]["primitives"][0]["attributes"]
    (d0, b0) = _glb(glb)
    for a in attributes.values():
        assert np.array_equal(_accessor(doc, blob, a), _accessor(d0, b0, a))
    report = validate_glb(out, tmp_path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    (one, _), (two, _) = skinned_meshes(glb, rig.nodes), skinned_meshes(split, rig.nodes)
    assert len(one) == len(two) == 1
    for key in ("points", "triangles", "joints", "weights", "uv"):
        assert np.array_equal(one[0][key], two[0][key]), key
    with pytest.raises(RetargetError, match="buffer 1 .*separate file"):
        read_rig(two_buffers(glb, "mesh.bin"), "hero")


@pytest.mark.external
def test_a_skin_holding_a_control_rig_is_read_by_the_tree_its_mesh_is_skinned_to(model, clips, tmp_path):
    """A DCC's skin often holds control bones beside the body's (an IK target, a control
    rig larger than the body): the rig is the tree the mesh is weighted to, its clip moves
    the body as the plain character's does, the control joints keep their rest, and the GLB
    validates clean; USD's mesh still skins to the body. Two trees alike are refused."""
    from gltf_fk import world_positions

    from vinn.motion.gltf import skinned_meshes

    from skinned_character import skinned_character, with_control_rig

    plain, rigged = skinned_character(), with_control_rig(skinned_character())
    a, b = read_rig(plain, "hero"), read_rig(rigged, "hero")
    assert b.skeleton.names == a.skeleton.names and b.nodes == a.nodes
    out = clip_file(model, clips["walk"], Output("glb", b, "hero-ctrl", CESIUM_MAP))
    report = validate_glb(out, tmp_path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    (names, pa), (names_b, pb) = (
        world_positions(clip_file(model, clips["walk"], Output("glb", a, "hero", CESIUM_MAP))),
        world_positions(out),
    )
    body = [names.index(n) for n in a.skeleton.names]
    assert [names_b.index(n) for n in a.skeleton.names] == body
    assert np.abs(pa[:, body] - pb[:, body]).max() < 1e-5
    ctrl = names_b.index("Ctrl_5")
    assert np.ptp(pb[:, ctrl], axis=0).max() < 1e-6  # at rest
    (m,), _ = skinned_meshes(rigged, b.nodes)
    assert m["joints"].max() < len(b.skeleton) and np.allclose(m["weights"].sum(1), 1.0)
    twin = with_control_rig(plain, bones=len(a.skeleton))  # a control chain as long as the body
    n = int.from_bytes(twin[12:16], "little")
    doc = json.loads(twin[20:20 + n])
    for node in doc["nodes"]:  # no mesh: nothing tells the body from the control rig
        node.pop("mesh", None)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = twin[20 + n:]
    twin = b"glTF" + (2).to_bytes(4, "little") + (20 + len(js) + len(rest)).to_bytes(4, "little") + \
        len(js).to_bytes(4, "little") + b"JSON" + js + rest
    with pytest.raises(RetargetError, match="trees and the two first are alike"):
        read_rig(twin, "twin")
