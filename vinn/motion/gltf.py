"""glTF 2.0: motion as a binary .glb (a skin, an animation channel per joint, and
optionally a simple body), and a client's skinned rig read from .gltf or .glb.

glTF is metres, +Y up, the front facing +Z, quaternions (x, y, z, w): a motion's own
units are divided out and its (w, x, y, z) reordered here, nowhere else.
"""
from __future__ import annotations

import base64
import json
import struct

import numpy as np
import torch

from .bvh import default_channels
from .clip import Motion
from .rotations import matrix_to_quat, normalize, quat_mul, quat_rotate, quat_to_matrix
from .skeleton import Skeleton, forward_kinematics

GLB_MAGIC, JSON_CHUNK, BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
FLOAT, UBYTE, USHORT, UINT = 5126, 5121, 5123, 5125
MAX_JOINTS = 512  # a rig's joints (BVH and glTF readers refuse more as they read)
MAX_NODES = 65536  # a glTF's nodes (meshes, lights and cameras are nodes too)
MAX_ABOVE = 64  # nodes above a skin's root joint (an armature, an axis change): folded into its rest
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


class GLTFError(ValueError):  # a RetargetError's kind: the rig cannot be read
    """A file that is not a glTF 2.0 rig this service can read; the message says why."""


class _Buffer:
    """One binary buffer of aligned views and their accessors."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, target: int | None = None, bounds: bool = False) -> int:
        comp = {np.float32: FLOAT, np.uint8: UBYTE, np.uint16: USHORT, np.uint32: UINT}[array.dtype.type]
        while len(self.data) % 4:
            self.data.append(0)
        raw = np.ascontiguousarray(array).tobytes()
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target:
            view["target"] = target
        self.views.append(view)
        self.data += raw
        count = array.shape[0]
        acc = {"bufferView": len(self.views) - 1, "componentType": comp, "count": count, "type": kind}
        if bounds:
            flat = array.reshape(count, -1)
            acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _xyzw(q: torch.Tensor) -> np.ndarray:
    q = normalize(q.double())
    return q[..., [1, 2, 3, 0]].numpy().astype(np.float32)


def _box(a: np.ndarray, b: np.ndarray, width: float) -> np.ndarray:
    """(8, 3) corners of a box from a to b, `width` across."""
    d = b - a
    n = np.linalg.norm(d)
    if n < 1e-9:
        d, n = np.array([0.0, 1.0, 0.0]), width
    d = d / n
    side = np.cross(d, [0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.cross(d, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    up = np.cross(d, side)
    h = width / 2
    return np.array([a + s * h * side + u * h * up + t * (b - a) for t in (0, 1) for s in (-1, 1) for u in (-1, 1)])


_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.uint16)


def _body(skel: Skeleton, rest_pos: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box along each bone (leaf bones to their End Site), skinned rigidly to the bone's
    parent joint: enough for a viewer to show a body. Positions in the rest pose."""
    verts, joints, faces = [], [], []
    for j, p in enumerate(skel.parents):
        if p < 0:
            continue
        corners = _box(rest_pos[p], rest_pos[j], width)
        faces.append(_BOX_FACES + 8 * len(verts))
        verts.append(corners)
        joints.append(np.full(8, p))
    return (np.concatenate(verts).astype(np.float32), np.concatenate(joints).astype(np.uint16),
            np.concatenate(faces).astype(np.uint16))


def motion_to_glb(motion: Motion, units_per_metre: float, rest: torch.Tensor | None = None,
                  body: bool = True) -> bytes:
    """A binary glTF of the motion: one node per joint (rest translation and rotation),
    a skin over them, an animation of every joint's rotation and the root's translation,
    and (with `body`) a box per bone skinned to it."""
    return scene_to_glb([(motion, 0.0)], units_per_metre, rest, body, motion.name or "motion")


def scene_to_glb(characters: list[tuple[Motion, float]], units_per_metre: float,
                 rest: torch.Tensor | None = None, body: bool = True, name: str = "scene") -> bytes:
    """Many motions (each with the time in seconds of its first frame) as one binary glTF
    and one animation: each its own joints, skin and (with `body`) boxes, its joints named
    after its motion where there are several. A character that starts late or ends early
    is scaled to nothing outside its frames, so a viewer shows each only while it lives."""
    buf, doc = _Buffer(), {"asset": {"version": "2.0", "generator": "vinn motion service"}, "scene": 0,
                           "scenes": [{"nodes": []}], "nodes": [], "skins": []}
    samplers, channels = [], []
    end = max(start + (m.frames - 1) * m.frame_time for m, start in characters)
    for motion, start in characters:
        prefix = f"{motion.name}/" if len(characters) > 1 else ""
        _add_character(doc, buf, samplers, channels, motion, start, end, units_per_metre, rest, body, prefix)
    doc["animations"] = [{"name": name, "samplers": samplers, "channels": channels}]
    doc["buffers"] = [{"byteLength": len(buf.data)}]
    doc["bufferViews"], doc["accessors"] = buf.views, buf.accessors
    return _glb(doc, bytes(buf.data))


def _add_character(doc: dict, buf: _Buffer, samplers: list, channels: list, motion: Motion, start: float,
                   end: float, units_per_metre: float, rest: torch.Tensor | None, body: bool, prefix: str) -> None:
    """One motion's nodes, skin, channels and body into doc and buf (scene_to_glb)."""
    skel, nodes = motion.skeleton, doc["nodes"]
    J, F, base = len(skel), motion.frames, len(nodes)
    rest = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).expand(J, 4) if rest is None else rest.double()
    off = torch.tensor(skel.offsets, dtype=torch.float64) / units_per_metre
    off[0] = motion.positions[0, 0].double() / units_per_metre
    for j in range(J):
        node = {"name": prefix + skel.names[j], "translation": off[j].tolist(), "rotation": _xyzw(rest[j]).tolist()}
        kids = skel.children(j)
        if kids:
            node["children"] = [base + k for k in kids]
        nodes.append(node)
    doc["scenes"][0]["nodes"].append(base)
    g, p = forward_kinematics(skel.parents, rest.unsqueeze(0), off.unsqueeze(0))
    g, p = g[0], p[0]
    bind = np.zeros((J, 4, 4))
    bind[:, :3, :3] = quat_to_matrix(g).numpy()
    bind[:, :3, 3] = p.numpy()
    bind[:, 3, 3] = 1
    inv = np.linalg.inv(bind).transpose(0, 2, 1).astype(np.float32)  # column-major
    doc["skins"].append({"joints": list(range(base, base + J)), "skeleton": base,
                         "inverseBindMatrices": buf.add(inv.reshape(J, 16), "MAT4")})
    times = (start + np.arange(F) * motion.frame_time).astype(np.float32)
    t_acc = buf.add(times, "SCALAR", bounds=True)

    def channel(node: int, path: str, values: np.ndarray, kind: str, inp: int = t_acc, how: str = "LINEAR"):
        samplers.append({"input": inp, "output": buf.add(values, kind), "interpolation": how})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    for j in range(J):
        channel(base + j, "rotation", _xyzw(motion.rotations[:, j]), "VEC4")
    channel(base, "translation", (motion.positions[:, 0].double() / units_per_metre).numpy().astype(np.float32), "VEC3")
    last = float(times[-1])
    late, early = start > 0.5 * motion.frame_time, last < end - 0.5 * motion.frame_time
    keys = ([0.0] if late else []) + [float(times[0])] + ([last + motion.frame_time] if early else [])
    if len(keys) > 1:  # shown only while it lives
        shown = np.ones((len(keys), 3), np.float32)
        if late:
            shown[0] = 0.0
        if early:
            shown[-1] = 0.0
        channel(base, "scale", shown, "VEC3", buf.add(np.array(keys, np.float32), "SCALAR", bounds=True), "STEP")
    if body:
        ends = [e for e in _end_points(skel, p.numpy(), g, units_per_metre)]
        full = skel if not ends else Skeleton(skel.names + tuple(n for n, _, _ in ends),
                                              skel.parents + tuple(j for _, j, _ in ends),
                                              skel.offsets + tuple((0.0, 0.0, 0.0) for _ in ends))
        pts = np.concatenate([p.numpy(), np.array([e for _, _, e in ends]).reshape(-1, 3)])
        verts, vjoints, faces = _body(full, pts, 0.06)
        mesh_prim = {"attributes": {
            "POSITION": buf.add(verts, "VEC3", ARRAY_BUFFER, bounds=True),
            "JOINTS_0": buf.add(np.pad(vjoints[:, None], ((0, 0), (0, 3))).astype(np.uint16), "VEC4", ARRAY_BUFFER),
            "WEIGHTS_0": buf.add(np.tile(np.array([1, 0, 0, 0], np.float32), (len(verts), 1)), "VEC4", ARRAY_BUFFER)},
            "indices": buf.add(faces.reshape(-1), "SCALAR", ELEMENT_ARRAY_BUFFER), "mode": 4}
        doc.setdefault("meshes", []).append({"name": prefix + "body", "primitives": [mesh_prim]})
        nodes.append({"name": prefix + "body", "mesh": len(doc["meshes"]) - 1, "skin": len(doc["skins"]) - 1})
        doc["scenes"][0]["nodes"].append(len(nodes) - 1)


def _end_points(skel: Skeleton, pos: np.ndarray, g: torch.Tensor, units_per_metre: float):
    """(name, leaf joint, rest position) of each leaf's End Site, for the body's boxes."""
    for j, e in sorted(skel.end_sites.items()):
        v = torch.tensor(e, dtype=torch.float64) / units_per_metre
        if float(v.norm()) > 1e-9:
            yield f"{skel.names[j]}_end", j, pos[j] + quat_rotate(g[j], v).numpy()


def _glb(doc: dict, binary: bytes) -> bytes:
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<II", len(js), JSON_CHUNK) + js + struct.pack("<II", len(binary), BIN_CHUNK) + binary
    return struct.pack("<III", GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def _node_matrix(node: dict) -> np.ndarray:
    """A node's local transform, scale included, as a 4x4 (column vectors)."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    m[:3, :3] = quat_to_matrix(torch.tensor([w, x, y, z], dtype=torch.float64)).numpy() * node.get("scale", [1, 1, 1])
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


_COMPONENTS = {FLOAT: "<f4", UBYTE: "u1", USHORT: "<u2", UINT: "<u4"}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _accessor(doc: dict, buffers: list[bytes], i: int) -> np.ndarray:
    """An accessor's values (count, width) from whichever buffer its view is in; normalized
    integers as floats in 0..1 (weights may be stored so)."""
    a = doc["accessors"][i]
    view = doc["bufferViews"][a["bufferView"]]
    dt, w = np.dtype(_COMPONENTS[a["componentType"]]), _WIDTHS[a["type"]]
    start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
    stride = view.get("byteStride", dt.itemsize * w)
    data = _view_buffer(buffers, view)
    if a["count"] and start + stride * (a["count"] - 1) + dt.itemsize * w > len(data):
        raise GLTFError(f"accessor {i} reads past the end of its buffer")
    rows = np.lib.stride_tricks.as_strided(np.frombuffer(data, np.uint8, offset=start),
                                           (a["count"], dt.itemsize * w), (stride, 1))
    out = np.ascontiguousarray(rows).view(dt).reshape(a["count"], w)
    if a.get("normalized") and dt.kind == "u":
        return out.astype(np.float64) / np.iinfo(dt).max
    return out


def _view_buffer(buffers: list[bytes], view: dict) -> bytes:
    b = view.get("buffer", 0)
    if not isinstance(b, int) or not 0 <= b < len(buffers):
        raise GLTFError(f"a buffer view names buffer {b!r}; the file has {len(buffers)}")
    return buffers[b]


def _image(doc: dict, buffers: list[bytes], texture: dict | None) -> tuple[bytes, str] | None:
    """A texture's image bytes and its extension (png or jpg), from a buffer view or a
    data: URI; None for none, or for an image in a separate file."""
    if texture is None or not 0 <= texture.get("index", -1) < len(doc.get("textures", [])):
        return None
    src = doc["textures"][texture["index"]].get("source")
    if src is None or not 0 <= src < len(doc.get("images", [])):
        return None
    img = doc["images"][src]
    ext = {"image/png": "png", "image/jpeg": "jpg"}
    if "bufferView" in img:
        view = doc["bufferViews"][img["bufferView"]]
        start = view.get("byteOffset", 0)
        data = _view_buffer(buffers, view)[start:start + view["byteLength"]]
        kind = img.get("mimeType", "")
    elif str(img.get("uri", "")).startswith("data:"):
        data, kind = _data_uri(img["uri"], f"image {src}"), img["uri"][5:].split(",")[0].split(";")[0]
    else:
        return None
    return (data, ext[kind]) if kind in ext else None


def material(doc: dict, buffers: list[bytes], index: int | None) -> dict | None:
    """A primitive's glTF material as UsdPreviewSurface takes it: base colour (RGBA),
    metallic, roughness, emissive and the base colour texture (bytes, extension) or None."""
    mats = doc.get("materials", [])
    if index is None or not 0 <= index < len(mats):
        return None
    m = mats[index]
    pbr = m.get("pbrMetallicRoughness", {})
    return {"name": str(m.get("name") or f"material_{index}"),
            "color": [float(v) for v in pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])],
            "metallic": float(pbr.get("metallicFactor", 1.0)), "roughness": float(pbr.get("roughnessFactor", 1.0)),
            "emissive": [float(v) for v in m.get("emissiveFactor", [0.0, 0.0, 0.0])],
            "texture": _image(doc, buffers, pbr.get("baseColorTexture"))}


def _rig_weights(joints: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A vertex's weights on joints outside the rig (-1, control bones) dropped and the
    rest renormalised; a vertex only those move follows the rig's root."""
    weights = np.where(joints >= 0, weights, 0.0)
    total = weights.sum(1, keepdims=True)
    none = total[:, 0] <= 1e-9
    weights = np.where(none[:, None], np.eye(1, weights.shape[1]), weights / np.maximum(total, 1e-9))
    return np.where(joints >= 0, joints, 0), weights


def skinned_meshes(source: bytes, joint_nodes: tuple[int, ...]) -> tuple[list[dict], np.ndarray | None]:
    """The triangle meshes skinned to the file's first skin, for USD: each one's name,
    points (N, 3), triangles (T, 3), joint indices into joint_nodes' order and weights
    (N, 4), normals and texture coordinates (None where absent), its material (`material`)
    and that material's index; and the joints' bind matrices (J, 4, 4, column vectors: the
    inverses of the skin's inverse bind matrices), None without them."""
    doc, buffers = parse_gltf(source)
    skin = doc["skins"][0]
    index = {n: k for k, n in enumerate(joint_nodes)}
    rig_of = np.array([index.get(n, -1) for n in skin["joints"]])  # -1: a joint outside the rig (gltf_rig)
    inside = rig_of >= 0
    bind = None
    if "inverseBindMatrices" in skin:
        ibm = _accessor(doc, buffers, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
        bind = np.empty((len(joint_nodes), 4, 4))
        bind[rig_of[inside]] = np.linalg.inv(ibm[inside])
        bind[:, :3, :3] /= np.linalg.norm(bind[:, :3, :3], axis=1, keepdims=True)  # the rig's joints: unscaled
    meshes = []
    for mesh, k, prim in _skinned_primitives(doc):
        att = prim["attributes"]
        if prim.get("mode", 4) != 4 or not {"POSITION", "JOINTS_0", "WEIGHTS_0"} <= set(att):
            continue
        read = lambda key: _accessor(doc, buffers, att[key]) if key in att else None
        points = read("POSITION").astype(np.float64)
        tris = (_accessor(doc, buffers, prim["indices"]).reshape(-1, 3) if "indices" in prim
                else np.arange(len(points)).reshape(-1, 3))
        joints, weights = _rig_weights(rig_of[read("JOINTS_0").astype(np.int64)], read("WEIGHTS_0").astype(np.float64))
        meshes.append({"name": f"{mesh.get('name') or 'mesh'}_{k}", "points": points, "triangles": tris,
                       "joints": joints, "weights": weights, "normals": read("NORMAL"),
                       "uv": read("TEXCOORD_0"), "material_index": prim.get("material"),
                       "material": material(doc, buffers, prim.get("material"))})
    return meshes, bind


def _skinned_primitives(doc: dict):
    """(mesh, its primitive's number, the primitive) of every mesh skinned to the first skin."""
    for node in doc.get("nodes", []):
        if node.get("skin") == 0 and isinstance(node.get("mesh"), int):
            mesh = doc["meshes"][node["mesh"]]
            for k, prim in enumerate(mesh.get("primitives", [])):
                yield mesh, k, prim


def _one_buffer(doc: dict, buffers: list[bytes]) -> bytes:
    """The buffers end to end, each from a 4-byte boundary, and every view pointed into
    that one (a GLB's data is its binary chunk: a buffer left as a URI is a warning there)."""
    starts, out = [], bytearray()
    for b in buffers:
        out.extend(b"\0" * (-len(out) % 4))
        starts.append(len(out))
        out.extend(b)
    for v in doc.get("bufferViews", []):
        v["byteOffset"] = v.get("byteOffset", 0) + starts[v.get("buffer", 0)]
        v["buffer"] = 0
    doc["buffers"] = doc.get("buffers", [{}])[:1] or [{}]
    return bytes(out)


def animate_gltf(source: bytes, joint_nodes: tuple[int, ...], motion: Motion) -> bytes:
    """The client's own glTF or GLB, as a GLB with the motion as its first animation:
    every node, mesh, skin, material, texture, image and animation of the upload kept, the
    bytes of its buffers unchanged, the motion's data after them. `motion` is on the rig
    read from it (joint k is node joint_nodes[k]), in the file's units; each joint node's
    animated transform is relative to its own parent node, through any nodes between (a
    joint node given by a matrix is given the same transform as TRS, as glTF asks of an
    animated node)."""
    doc, buffers = parse_gltf(source)
    binary = _one_buffer(doc, buffers)
    nodes = doc["nodes"]
    parent_of = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    joint_of = {n: k for k, n in enumerate(joint_nodes)}
    g, p = forward_kinematics(motion.skeleton.parents, motion.rotations.double(), motion.positions.double())
    F = motion.frames
    world = np.zeros((F, len(joint_nodes), 4, 4))
    world[..., :3, :3] = quat_to_matrix(g).numpy()
    world[..., :3, 3] = p.numpy()
    world[..., 3, 3] = 1.0

    def parent_world(n: int) -> np.ndarray:
        chain, q = np.eye(4), parent_of.get(n)
        while q is not None and q not in joint_of:
            chain = _node_matrix(nodes[q]) @ chain
            q = parent_of.get(q)
        return (world[:, joint_of[q]] if q is not None else np.eye(4)) @ chain

    buf = _Buffer()
    times = (np.arange(F) * motion.frame_time).astype(np.float32)
    t_acc = buf.add(times, "SCALAR", bounds=True)
    samplers, channels = [], []
    for k, n in enumerate(joint_nodes):
        local = np.linalg.solve(parent_world(n), world[:, k])
        r = local[:, :3, :3] / np.linalg.norm(local[:, :3, :3], axis=1, keepdims=True)
        q = normalize(matrix_to_quat(torch.from_numpy(r)))
        paths = [("rotation", _xyzw(q), "VEC4")]
        if k == 0:
            paths.append(("translation", local[:, :3, 3].astype(np.float32), "VEC3"))
        for path, values, kind in paths:
            samplers.append({"input": t_acc, "output": buf.add(values, kind), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": n, "path": path}})
    # the upload's buffers (a GLB's own, a .gltf's data: URIs, decoded) are the output's
    # binary chunk, the motion's data after their bytes
    base = len(binary) + (-len(binary) % 4)
    shift = len(doc.get("bufferViews", []))
    for v in buf.views:
        v["byteOffset"] += base
    data = binary + b"\0" * (base - len(binary)) + bytes(buf.data)
    doc["buffers"] = doc.get("buffers") or [{}]
    doc["buffers"][0] = {k: v for k, v in doc["buffers"][0].items() if k != "uri"} | {"byteLength": len(data)}
    doc["bufferViews"] = doc.get("bufferViews", []) + buf.views
    acc0 = len(doc.get("accessors", []))
    for a in buf.accessors:
        a["bufferView"] += shift
    for s in samplers:
        s["input"] += acc0
        s["output"] += acc0
    doc["accessors"] = doc.get("accessors", []) + buf.accessors
    doc["animations"] = [{"name": motion.name or "motion", "samplers": samplers, "channels": channels}] + \
        doc.get("animations", [])
    for n in joint_nodes:  # an animated node may not carry a matrix (glTF 2.0, 5.25): the same transform as TRS
        if "matrix" in nodes[n]:
            (t, q), s = _node_trs(nodes[n]), _node_scale(nodes[n])  # uniform: gltf_rig read it
            del nodes[n]["matrix"]
            nodes[n].update({"translation": t.tolist(), "rotation": _xyzw(q).astype(float).tolist(),
                             **({"scale": [s] * 3} if abs(s - 1.0) > 1e-9 else {})})
    doc.setdefault("asset", {"version": "2.0"})
    return _glb(doc, data)


# ---------------------------------------------------------------- reading a rig

def parse_gltf(data: bytes) -> tuple[dict, list[bytes]]:
    """The JSON document and its binary buffers, from .glb bytes (the first buffer the
    binary chunk, any others data: URIs) or .gltf text (every buffer a data: URI; a file
    that points to others cannot be read here)."""
    binary = None  # a GLB's binary chunk
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise GLTFError("a GLB file shorter than its header")
        _, version, length = struct.unpack_from("<III", data, 0)
        if version != 2:
            raise GLTFError(f"glTF version {version}; this service reads 2.0")
        n, kind = struct.unpack_from("<II", data, 12)
        if kind != JSON_CHUNK:
            raise GLTFError("the GLB's first chunk is not JSON")
        doc = json.loads(data[20:20 + n])
        rest = data[20 + n:]
        if len(rest) >= 8:
            m, kind = struct.unpack_from("<II", rest, 0)
            binary = rest[8:8 + m] if kind == BIN_CHUNK else None
    else:
        try:
            doc = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise GLTFError(f"neither GLB nor glTF JSON: {e}") from None
    buffers = doc.get("buffers", [])
    if not isinstance(buffers, list) or not all(isinstance(b, dict) for b in buffers):
        raise GLTFError("the file's buffers are not a list of objects")
    out = []
    for k, b in enumerate(buffers):
        uri = b.get("uri", "")
        if k == 0 and binary is not None and not uri:
            out.append(binary)
        elif isinstance(uri, str) and uri.startswith("data:"):
            out.append(_data_uri(uri, f"buffer {k}"))
        elif uri:
            raise GLTFError(f"buffer {k} ({str(uri)[:80]!r}) is a separate file: send a .glb, or a .gltf with "
                            "embedded buffers")
        else:
            raise GLTFError(f"buffer {k} has no data: only a GLB's first buffer may be its binary chunk")
    return doc, out or [b""]


def _data_uri(uri: str, what: str) -> bytes:
    try:
        return base64.b64decode(uri.split(",", 1)[1], validate=True)
    except (IndexError, ValueError):
        raise GLTFError(f"{what}'s data: URI is not base64") from None


def _node_trs(node: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """A node's local translation and rotation (w, x, y, z); a matrix is decomposed (its
    scale apart: _node_scale)."""
    if "matrix" in node:
        m = torch.tensor(node["matrix"], dtype=torch.float64).reshape(4, 4).T
        r = m[:3, :3] / m[:3, :3].norm(dim=0, keepdim=True)
        return m[:3, 3].clone(), matrix_to_quat(r)
    t = torch.tensor(node.get("translation", [0.0, 0.0, 0.0]), dtype=torch.float64)
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    return t, torch.tensor([w, x, y, z], dtype=torch.float64)


def _node_scale(node: dict) -> float:
    """A node's uniform scale (an armature exported at 0.01 holds a rig in centimetres); a
    rig's joints and what is above them may not stretch one axis more than another."""
    s = np.linalg.norm(_node_matrix(node)[:3, :3], axis=0)
    if not (np.all(np.isfinite(s)) and s.min() > 0 and s.max() <= s.min() * 1.001):
        raise GLTFError(f"node {node.get('name', '')!r} has the scale {s.tolist()}: a rig's nodes need one "
                        "scale for all three axes")
    return float(s.mean())


def _joint_weights(doc: dict, buffers: list[bytes], joints: list[int]) -> dict[int, float]:
    """Each joint node's total vertex weight over the meshes skinned to the first skin."""
    total = np.zeros(len(joints))
    for _, _, prim in _skinned_primitives(doc):
        att = prim.get("attributes", {})
        if "JOINTS_0" in att and "WEIGHTS_0" in att:
            j = _accessor(doc, buffers, att["JOINTS_0"]).astype(np.int64)
            w = _accessor(doc, buffers, att["WEIGHTS_0"]).astype(np.float64)
            ok = (j >= 0) & (j < len(joints))
            np.add.at(total, j[ok], w[ok])
    return {n: float(t) for n, t in zip(joints, total)}


def _parent_first(roots: list[int], kids: dict[int, list[int]]) -> list[int]:
    """The joints of the trees from `roots`, each after its parent, children in order."""
    out, stack = [], list(reversed(roots))
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(kids[j]))
    return out


def gltf_rig(data: bytes) -> tuple[Skeleton, torch.Tensor, tuple, str, tuple[int, ...]]:
    """A skinned glTF's first skin (the tree of its joints that its meshes are weighted to)
    as a rig's skeleton, rest rotations, BVH channels, name and each joint's node (rig.Rig's
    fields): its joints in a parent-first order, their node names, the nodes' translations
    and rotations as the rest pose (any nodes above the topmost joint folded into it), metres."""
    doc, buffers = parse_gltf(data)
    nodes, skins = doc.get("nodes", []), doc.get("skins", [])
    if not isinstance(nodes, list) or len(nodes) > MAX_NODES:
        raise GLTFError(f"a file of {len(nodes)} nodes; at most {MAX_NODES}")
    if not skins:
        raise GLTFError("the file has no skin: a rig needs its joints in a skin")
    joints = list(skins[0].get("joints", []))
    if not joints or any(not isinstance(j, int) or not 0 <= j < len(nodes) for j in joints):
        raise GLTFError("the skin's joints are missing or name nodes that do not exist")
    if len(joints) > MAX_JOINTS or len(set(joints)) != len(joints):
        raise GLTFError(f"a skin of {len(joints)} joints (at most {MAX_JOINTS}, each once)")
    parent_of = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    in_skin = set(joints)
    above: dict[int, int | None] = {}  # a node's nearest ancestor in the skin, found once per node

    def joint_parent(j: int) -> int | None:
        path, p = [], parent_of.get(j)
        while p is not None and p not in in_skin and p not in above:
            path.append(p)
            if len(path) > len(nodes):
                raise GLTFError("the nodes' children form a cycle")
            p = parent_of.get(p)
        found = above.get(p, p) if p is not None and p not in in_skin else p
        for q in path:
            above[q] = found
        return found

    kids: dict[int, list[int]] = {j: [] for j in joints}
    for c in joints:
        p = joint_parent(c)
        if p is not None:
            kids[p].append(c)
    # a DCC's skin often holds its control bones too (IK targets, poles, a control rig),
    # each a tree of its own beside the body's: the rig is the tree the mesh is skinned to
    # (the most vertex weight; without a mesh, the most joints), the others stay at rest
    deform = _joint_weights(doc, buffers, joints)
    weight, size = {}, {}
    for j in reversed(_parent_first([j for j in joints if joint_parent(j) is None], kids)):
        weight[j] = deform.get(j, 0.0) + sum(weight[c] for c in kids[j])
        size[j] = 1 + sum(size[c] for c in kids[j])
    roots = sorted((j for j in joints if joint_parent(j) is None), key=lambda j: (-weight[j], -size[j]))
    if len(roots) > 1 and (weight[roots[1]], size[roots[1]]) == (weight[roots[0]], size[roots[0]]):
        raise GLTFError(f"the skin's joints form {len(roots)} trees and the two first are alike "
                        f"({nodes[roots[0]].get('name')!r}, {nodes[roots[1]].get('name')!r}): which is the body?")
    order = _parent_first([roots[0]], kids)
    index = {n: i for i, n in enumerate(order)}
    # what sits above the root joint (an armature, a Z-up node) folds into the root's rest,
    # its scale too: the rig in the scene's units
    above, p = [], parent_of.get(order[0])
    while p is not None:
        above.append(p)
        if len(above) > MAX_ABOVE:
            raise GLTFError(f"more than {MAX_ABOVE} nodes above the skin's root joint")
        p = parent_of.get(p)
    trs = [_node_trs(nodes[j]) for j in order]
    t0, r0 = trs[0]
    outer = 1.0  # the scale of all that is above the root joint
    for q in above:
        (pt, pr), s = _node_trs(nodes[q]), _node_scale(nodes[q])
        t0, r0 = pt + quat_rotate(pr, s * t0), quat_mul(pr, r0)
        outer *= s
    trs[0] = (t0, r0)
    names = [str(nodes[j].get("name") or f"joint_{k}") for k, j in enumerate(order)]
    if len(set(names)) != len(names):
        raise GLTFError("two joints share a name; a rig's joints need names of their own")
    parents = tuple(-1 if k == 0 else index[joint_parent(j)] for k, j in enumerate(order))
    # each joint's translation is in its parent's space, scaled by every scale above it
    world_scale = []
    for k, j in enumerate(order):
        world_scale.append((outer if k == 0 else world_scale[parents[k]]) * _node_scale(nodes[j]))
        if k:
            trs[k] = (trs[k][0] * world_scale[parents[k]], trs[k][1])
    skel = Skeleton(tuple(names), parents, tuple(tuple(t.tolist()) for t, _ in trs))
    return (skel, torch.stack([r for _, r in trs]), default_channels(parents),
            doc.get("asset", {}).get("generator", "gltf"), tuple(order))
