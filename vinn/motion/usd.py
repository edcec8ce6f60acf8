"""USD (UsdSkel) writing: a motion as a Skeleton and its SkelAnimation under a SkelRoot.

What Omniverse, Isaac Sim and most DCC pipelines exchange animated characters in. Metres,
Y up, a time code per frame (60 a second for the model's clips). Written with usd-core
(`pip install 'vinn[usd]'`, imported here only): `usda` is the text form, `usd` the binary
crate, `usdz` the crate packed as USDZ.
"""
from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np
import torch

from .clip import Motion
from .rotations import normalize, quat_to_matrix
from .skeleton import forward_kinematics, unique_name

FORMATS = ("usda", "usd", "usdz")
_UNSAFE = re.compile(r"[^A-Za-z0-9_]")


class USDUnavailable(RuntimeError):
    """usd-core is not installed here."""


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdUtils, Vt
    except ImportError as e:
        raise USDUnavailable("USD output needs usd-core: pip install 'vinn[usd]'") from e
    return Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdUtils, Vt


def joint_paths(names, parents) -> list[str]:
    """Each joint's UsdSkel path ("Hips/Spine/Chest"): its name as a USD identifier (other
    characters as "_", a leading digit after "_"), unique among its siblings."""
    out: list[str] = []
    used: dict[int, set] = {}
    for j, (n, p) in enumerate(zip(names, parents)):
        safe = _safe(n, used.setdefault(p, set()), f"joint{j}")
        out.append(safe if p < 0 else f"{out[p]}/{safe}")
    return out


def _matrices(q: torch.Tensor, t: torch.Tensor) -> np.ndarray:
    """(..., 4, 4) row-vector matrices (USD's convention: translation in the last row)."""
    m = np.zeros(q.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(q).transpose(-1, -2).numpy()
    m[..., 3, :3] = t.numpy()
    m[..., 3, 3] = 1.0
    return m


def _skinned_mesh(stage, path: str, m: dict, skeleton, units_per_metre: float, material=None) -> None:
    """A triangle mesh whose points follow the skeleton's joints by their weights, with its
    normals, texture coordinates and material where the glTF has them."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdUtils, Vt = _pxr()
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy((m["points"] / units_per_metre).astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(m["triangles"])))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(m["triangles"].reshape(-1).astype(int).tolist()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    # glTF winds front faces counter-clockwise, as USD's default orientation (rightHanded)
    lo, hi = m["points"].min(0) / units_per_metre, m["points"].max(0) / units_per_metre
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]))
    if m.get("normals") is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(m["normals"].astype(np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    if m.get("uv") is not None:  # glTF's v runs down the image, USD's t up
        st = np.c_[m["uv"][:, 0], 1.0 - m["uv"][:, 1]].astype(np.float32)
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                UsdGeom.Tokens.vertex).Set(Vt.Vec2fArray.FromNumpy(st))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    width = m["joints"].shape[1]
    binding.CreateJointIndicesPrimvar(False, width).Set(Vt.IntArray(m["joints"].reshape(-1).astype(int).tolist()))
    binding.CreateJointWeightsPrimvar(False, width).Set(Vt.FloatArray(m["weights"].reshape(-1).tolist()))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    if material is not None:
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def _material(stage, path: str, mat: dict, folder: Path | None):
    """A glTF metallic-roughness material as a UsdPreviewSurface; its base colour texture
    written into `folder` (for a USDZ package to carry) and read through the mesh's st,
    scaled by the base colour as glTF multiplies them. Without a folder (a single .usda or
    .usd file carries no image) the base colour alone."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdUtils, Vt = _pxr()
    T = Sdf.ValueTypeNames
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, f"{path}/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    r, g, b, a = mat["color"]
    surface.CreateInput("diffuseColor", T.Color3f).Set(Gf.Vec3f(r, g, b))
    surface.CreateInput("opacity", T.Float).Set(a)
    surface.CreateInput("metallic", T.Float).Set(mat["metallic"])
    surface.CreateInput("roughness", T.Float).Set(mat["roughness"])
    surface.CreateInput("emissiveColor", T.Color3f).Set(Gf.Vec3f(*mat["emissive"]))
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    if mat["texture"] is not None and folder is not None:
        data, ext = mat["texture"]
        name = f"{path.rsplit('/', 1)[-1]}.{ext}"
        (folder / "textures").mkdir(exist_ok=True)
        (folder / "textures" / name).write_bytes(data)
        reader = UsdShade.Shader.Define(stage, f"{path}/TexCoords")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", T.String).Set("st")
        texture = UsdShade.Shader.Define(stage, f"{path}/BaseColor")
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", T.Asset).Set(Sdf.AssetPath(f"textures/{name}"))
        texture.CreateInput("st", T.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        texture.CreateInput("scale", T.Float4).Set(Gf.Vec4f(r, g, b, a))
        texture.CreateInput("sourceColorSpace", T.Token).Set("sRGB")
        surface.GetInput("diffuseColor").ConnectToSource(texture.ConnectableAPI(), "rgb")
    return material


def _safe(name: str, taken: set, fallback: str) -> str:
    """A USD identifier of `name` (other characters as "_", a leading digit after "_"),
    unique among `taken` (which it joins)."""
    name = _UNSAFE.sub("_", name) or fallback
    return unique_name(f"_{name}" if name[0].isdigit() else name, taken)


def _meshes(stage, meshes: list[dict], skeleton, units_per_metre: float, folder: Path | None) -> None:
    """Each skinned mesh under the SkelRoot, and each material once, under Materials."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdUtils, Vt = _pxr()
    taken = {"Skeleton", "Materials"}  # the prims beside the meshes: a mesh's safe name may clash with one
    made: dict[int, object] = {}  # by the glTF's material index: one USD material each
    used: set = set()
    for m in meshes:
        mat, k = m.get("material"), m.get("material_index")
        if mat is not None and k not in made:
            if not made:
                UsdGeom.Scope.Define(stage, "/Character/Materials")
            made[k] = _material(stage, f"/Character/Materials/{_safe(mat['name'], used, 'material')}", mat, folder)
        _skinned_mesh(stage, f"/Character/{_safe(m['name'], taken, 'mesh')}", m, skeleton, units_per_metre,
                      made.get(k))


def motion_to_usd(motion: Motion, units_per_metre: float, fmt: str = "usda",
                  rest: torch.Tensor | None = None, meshes: list[dict] = (),
                  bind: np.ndarray | None = None) -> bytes:
    """The motion as a USD file of `fmt` (usda, usd or usdz): joints at rest (`rest`, the
    rig's local rotations; identity for the model's skeleton) and every frame's local
    rotations and translations, in metres; with the rig's skinned `meshes` and their bind
    matrices (gltf.skinned_meshes, the file's units), each a skinned Mesh bound to it."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdUtils, Vt = _pxr()
    skel, F = motion.skeleton, motion.frames
    J = len(skel)
    rest = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).expand(J, 4) if rest is None else rest.double()
    off = torch.tensor(skel.offsets, dtype=torch.float64) / units_per_metre
    off[0] = motion.positions[0, 0].double() / units_per_metre
    g, p = forward_kinematics(skel.parents, rest.unsqueeze(0), off.unsqueeze(0))
    paths = joint_paths(skel.names, skel.parents)

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    fps = 1.0 / motion.frame_time
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(F - 1)
    root = UsdSkel.Root.Define(stage, "/Character")
    stage.SetDefaultPrim(root.GetPrim())
    sk = UsdSkel.Skeleton.Define(stage, "/Character/Skeleton")
    mat = lambda m: Vt.Matrix4dArray([Gf.Matrix4d(*row.ravel().tolist()) for row in m])
    sk.CreateJointsAttr(Vt.TokenArray(paths))
    sk.CreateJointNamesAttr(Vt.TokenArray(list(skel.names)))
    sk.CreateRestTransformsAttr(mat(_matrices(rest, off)))
    if bind is not None:  # the skin's own: its meshes were bound there
        rows = bind.transpose(0, 2, 1).copy()
        rows[:, 3, :3] /= units_per_metre
        sk.CreateBindTransformsAttr(mat(rows))
    else:
        sk.CreateBindTransformsAttr(mat(_matrices(g[0], p[0])))

    anim = UsdSkel.Animation.Define(stage, "/Character/Skeleton/Motion")
    anim.CreateJointsAttr(Vt.TokenArray(paths))
    trans = (motion.positions.double() / units_per_metre).numpy().astype(np.float32)
    quats = normalize(motion.rotations.double()).numpy().astype(np.float32)
    t_attr, r_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * J))
    for f in range(F):
        t_attr.Set(Vt.Vec3fArray.FromNumpy(trans[f]), Usd.TimeCode(f))
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(w), float(x), float(y), float(z)) for w, x, y, z in quats[f]]),
                   Usd.TimeCode(f))
    UsdSkel.BindingAPI.Apply(sk.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    UsdSkel.BindingAPI.Apply(root.GetPrim())
    with tempfile.TemporaryDirectory(prefix="vinn-usd-") as d:
        _meshes(stage, meshes, sk, units_per_metre, Path(d) if fmt == "usdz" else None)
        if fmt == "usda":
            return stage.GetRootLayer().ExportToString().encode()
        crate = Path(d) / "motion.usdc"
        stage.GetRootLayer().Export(str(crate))
        if fmt == "usd":
            return crate.read_bytes()
        package = Path(d) / "motion.usdz"
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(crate)), str(package)):
            raise RuntimeError("usd-core could not pack the USDZ")
        return package.read_bytes()
