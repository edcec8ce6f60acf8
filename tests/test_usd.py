"""USD out (UsdSkel): clips on the model's skeleton and on rigs, read back with usd-core's
own UsdSkel and checked by its validators; over REST and the CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from vinn.motion.bvh import parse_bvh
from vinn.nets.checkpoint import load_checkpoint
from vinn.runtime.export import Output, clip_file, retargeter, rig_units
from vinn.runtime.retarget import read_rig
from vinn.runtime.synthesis import ClipSpec, clip_motion, generate

pytest.importorskip("pxr")
import pxr.Vt  # noqa: E402
from pxr import Usd, UsdGeom, UsdSkel, UsdValidation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RIGS = ROOT / "tests" / "fixtures" / "rigs"


@pytest.fixture(scope="module")
def model():
    return load_checkpoint("vinn-var1n2n3")


@pytest.fixture(scope="module")
def walk(model):
    return clip_motion(model, generate(model, [ClipSpec(frames=150, gait="walk", seed=5)])[0])


def assert_valid(stage: Usd.Stage) -> None:
    """USD's own validators, all of them, find nothing."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert not errors, [e.GetMessage() for e in errors]


def _joint_positions(path: Path) -> tuple[Usd.Stage, np.ndarray]:
    """Every joint's position at every time code (F, J, 3), as UsdSkel computes it."""
    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    root = next(UsdSkel.Root(p) for p in stage.Traverse() if p.IsA(UsdSkel.Root))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    skel = next(UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    query = cache.GetSkelQuery(skel)
    frames = int(stage.GetEndTimeCode() - stage.GetStartTimeCode()) + 1
    return stage, np.array([[list(m.ExtractTranslation()) for m in query.ComputeJointSkelTransforms(Usd.TimeCode(f))]
                            for f in range(frames)])


RIG_CASES = {"model": None, "cmu": ("cmu-subject-01.bvh", None),
             "cesium": ("cesium-man-skeleton.gltf", "cesium-man-skeleton.mapping.json")}


@pytest.mark.parametrize("fmt", ["usda", "usd", "usdz"])
@pytest.mark.parametrize("case", list(RIG_CASES))
def test_usd_round_trips_through_usdskel_to_the_bvh_fk(model, walk, case, fmt, tmp_path):
    """UsdSkel's joint transforms equal the FK of the BVH of the same clip within 1 mm, in
    metres, Y up, 60 time codes a second; usd-core's validators find nothing."""
    out = Output(fmt) if RIG_CASES[case] is None else Output(
        fmt, read_rig((RIGS / RIG_CASES[case][0]).read_bytes(), case), case,
        json.loads((RIGS / RIG_CASES[case][1]).read_text()) if RIG_CASES[case][1] else {})
    f = tmp_path / f"walk.{fmt}"
    f.write_bytes(clip_file(model, walk, out))
    stage, got = _joint_positions(f)
    bvh_out = Output("bvh", out.rig, out.rig_id, out.mapping)
    bvh = parse_bvh(clip_file(model, walk, bvh_out).decode())
    per_metre = (
        model.features.units_per_metre if out.rig is None else rig_units(model, bvh_out, retargeter(model, bvh_out))
    )
    want = bvh.global_positions().numpy() / per_metre
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 1e-3
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 60
    assert_valid(stage)


@pytest.mark.slow
def test_usd_over_rest_and_the_cli(server, tmp_path):
    for fmt, media in (("usdz", "model/vnd.usdz+zip"), ("usda", "model/vnd.usda")):
        r = httpx.post(server.url + "/clips", json={"seconds": 1, "format": fmt}, timeout=120)
        assert r.status_code == 200 and r.headers["content-type"] == media, r.text[:300]
        f = tmp_path / f"clip.{fmt}"
        f.write_bytes(r.content)
        assert _joint_positions(f)[1].shape[0] == 60
    doc = httpx.get(server.url + "/openapi.json").json()
    assert {"usda", "usd", "usdz"} <= set(doc["components"]["schemas"]["ClipRequest"]["properties"]["format"]["enum"])
    out = tmp_path / "walk.usd"
    done = subprocess.run([sys.executable, "-m", "vinn", "clip", "--seconds", "1", "-o", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert _joint_positions(out)[1].shape[0] == 60


@pytest.mark.parametrize("centimetres", [False, True])
def test_a_skinned_characters_mesh_in_usd_deforms_as_its_glb_does(model, walk, tmp_path, centimetres):
    """A rig uploaded with its skinned mesh: the USD carries the mesh bound to the skeleton,
    and UsdSkel's skinned points equal the glTF's own skinning of the GLB of the same clip
    (weights x joint matrices x inverse binds, by the tests' own reader) within 1 mm."""
    sys.path.insert(0, str(ROOT / "tests"))
    from gltf_fk import skinned_points

    from skinned_character import skinned_character

    mapping = json.loads((RIGS / "cesium-man-skeleton.mapping.json").read_text())
    rig = read_rig(skinned_character(centimetres), "hero")
    f = tmp_path / "hero.usd"
    f.write_bytes(clip_file(model, walk, Output("usd", rig, "hero", mapping)))
    glb = clip_file(model, walk, Output("glb", rig, "hero", mapping))
    stage = Usd.Stage.Open(str(f))
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/Character")), Usd.PrimDefaultPredicate)
    skel = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Character/Skeleton")))
    mesh = next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    skinning = cache.GetSkinningQuery(mesh)
    rest = UsdGeom.Mesh(mesh).GetPointsAttr().Get()
    moved = []
    for frame in (0, 75, 149):
        points = pxr.Vt.Vec3fArray(rest)
        assert skinning.ComputeSkinnedPoints(skel.ComputeSkinningTransforms(Usd.TimeCode(frame)), points,
                                             Usd.TimeCode(frame))
        got, want = np.array(points), skinned_points(glb, frame)
        assert np.abs(got - want).max() < 1e-3, np.abs(got - want).max()
        moved.append(got)
    assert np.linalg.norm(moved[-1] - moved[0], axis=1).min() > 0.5  # the whole body walks
    assert_valid(stage)


def test_meshes_whose_safe_names_clash_stay_apart(walk, tmp_path):
    """Two meshes "a b" and "a-b" (both "a_b" made safe), and one named as the skeleton's
    prim, are three meshes, each with its own points."""
    from vinn.motion.usd import motion_to_usd
    mesh = {"points": np.zeros((3, 3)), "triangles": np.array([[0, 1, 2]]), "joints": np.zeros((3, 4), int),
            "weights": np.full((3, 4), 0.25)}
    path = tmp_path / "clash.usda"
    path.write_bytes(
        motion_to_usd(walk, 100.0, "usda", meshes=[dict(mesh, name=n) for n in ("a b", "a-b", "Skeleton")])
    )
    stage = Usd.Stage.Open(str(path))
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == 3 and len({p.GetPath() for p in meshes}) == 3
    assert UsdSkel.Skeleton(stage.GetPrimAtPath("/Character/Skeleton"))


@pytest.mark.external
@pytest.mark.timeout(1800)  # bpy is installed on first use
def test_a_skinned_characters_material_and_texture_come_with_it(model, walk, tmp_path):
    """The character's glTF material as a UsdPreviewSurface bound to its mesh (metallic,
    roughness as uploaded), its texture coordinates as the mesh's st (glTF's v flipped); a
    USDZ packs the base colour texture (the upload's PNG, read back through the package),
    a .usda carries the material's factors alone. usd-core's validators find nothing, and
    Blender imports the USDZ with its textured material, UV map and animation."""
    sys.path.insert(0, str(ROOT / "tests"))
    from pxr import Ar, UsdShade

    from vinn.motion.gltf import parse_gltf, skinned_meshes

    from skinned_character import skinned_character

    mapping = json.loads((RIGS / "cesium-man-skeleton.mapping.json").read_text())
    src = skinned_character()
    rig = read_rig(src, "hero")
    (mesh_in,), _ = skinned_meshes(src, rig.nodes)
    doc, buffers = parse_gltf(src)
    view = doc["bufferViews"][doc["images"][0]["bufferView"]]
    png = buffers[0][view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
    for fmt in ("usdz", "usda"):
        f = tmp_path / f"hero.{fmt}"
        f.write_bytes(clip_file(model, walk, Output(fmt, rig, "hero", mapping)))
        stage = Usd.Stage.Open(str(f))
        mesh = UsdGeom.Mesh(next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)))
        material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
        assert material, fmt
        surface = material.ComputeSurfaceSource()[0]
        assert surface.GetIdAttr().Get() == "UsdPreviewSurface"
        assert surface.GetInput("metallic").Get() == 0.0 and abs(surface.GetInput("roughness").Get() - 0.8) < 1e-6
        st = np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").Get())
        assert np.allclose(st, np.c_[mesh_in["uv"][:, 0], 1 - mesh_in["uv"][:, 1]])
        source = surface.GetInput("diffuseColor").GetConnectedSources()[0]
        if fmt == "usdz":
            texture = UsdShade.Shader(source[0].source.GetPrim())
            path = texture.GetInput("file").Get().resolvedPath
            asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(path))
            assert bytes(asset.GetBuffer()) == png
        else:
            assert not source  # no file beside a single .usda to hold the image
        assert_valid(stage)
    from third_party import blender_python
    py = blender_python()
    if py is None:
        pytest.skip("Blender's bpy could not be installed or imported here")
    f = tmp_path / "hero.usdz"
    done = subprocess.run([str(py), str(ROOT / "tests" / "blender_import.py"), str(f)], capture_output=True, text=True,
                          timeout=300)
    got = json.loads(next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))[7:])[str(f)]
    assert got["meshes"] == 1 and got["textured_materials"] == ["skin"] and got["uv_maps"] == ["st"], got
    assert got["frames"] == [0.0, float(walk.frames - 1)] and got["curves"] > 0, got
