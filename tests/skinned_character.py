"""A skinned character for the tests, made from the Cesium Man skeleton fixture: a box
mesh skinned to its bones, a textured material, a morph target, the skeleton file's own
nodes, all in one GLB, as a studio's exported character is."""
from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
from gltf_fk import node_matrix

SKELETON = Path(__file__).resolve().parent / "fixtures" / "rigs" / "cesium-man-skeleton.gltf"


def _png(rgba: np.ndarray) -> bytes:
    """A PNG of an (h, w, 4) uint8 image."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    h, w = rgba.shape[:2]
    raw = b"".join(b"\0" + rgba[y].tobytes() for y in range(h))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _world(nodes: list[dict]) -> list[np.ndarray]:
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    out: dict[int, np.ndarray] = {}

    def get(i: int) -> np.ndarray:
        if i not in out:
            out[i] = (get(parent[i]) if i in parent else np.eye(4)) @ node_matrix(nodes[i])
        return out[i]
    return [get(i) for i in range(len(nodes))]


def skinned_character(centimetres: bool = False) -> bytes:
    """centimetres: its armature node scaled 0.01 and every joint's translation in
    centimetres, as characters exported from Mixamo through Blender often are."""
    doc = json.loads(SKELETON.read_text())
    nodes, joints = doc["nodes"], doc["skins"][0]["joints"]
    if centimetres:
        arm = next(i for i, n in enumerate(nodes) if n.get("name") == "Armature")
        if "matrix" in nodes[arm]:
            m = np.array(nodes[arm]["matrix"], dtype=np.float64).reshape(4, 4).T
            m[:3, :3] *= 0.01
            nodes[arm]["matrix"] = m.T.ravel().tolist()
        else:
            nodes[arm]["scale"] = [0.01, 0.01, 0.01]
        for j in joints:
            if "translation" in nodes[j]:
                nodes[j]["translation"] = [100.0 * v for v in nodes[j]["translation"]]
    world = _world(nodes)
    nodes.append({"name": "body", "mesh": 0, "skin": 0})  # at the scene's root, as glTF asks of a skinned mesh
    doc["scenes"][doc.get("scene", 0)]["nodes"].append(len(nodes) - 1)
    verts, vjoints, faces = [], [], []
    box = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64) - 0.5
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    for k, j in enumerate(joints):
        kids = [c for c in nodes[j].get("children", []) if c in joints]
        a = world[j][:3, 3]
        up = world[j][:3, :3] @ np.array([0, 1.0, 0])
        b = world[kids[0]][:3, 3] if kids else a + 0.05 * up / np.linalg.norm(up)
        d = b - a
        length = max(float(np.linalg.norm(d)), 0.04)
        d = d / length
        side = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        axes = np.stack([side * 0.07, d * length, np.cross(d, side) * 0.07])  # a box along the bone
        corners = (a + b) / 2 + box @ axes
        base = len(verts) * 8
        faces += [(base + q[0], base + q[1], base + q[2]) for q in quads] + [
            (base + q[0], base + q[2], base + q[3]) for q in quads
        ]
        verts.append(corners)
        vjoints.append(np.full(8, k))
    pos = np.concatenate(verts).astype(np.float32)
    n = len(pos)
    uv = np.tile(np.array([[0, 0], [1, 0], [0, 1], [1, 1]] * 2, np.float32), (len(joints), 1))
    ibm = np.stack([np.linalg.inv(world[j]) for j in joints]).transpose(0, 2, 1).astype(np.float32)
    png = _png(np.array([[[200, 120, 60, 255], [60, 120, 200, 255]], [[60, 200, 120, 255], [240, 240, 240, 255]]],
                        np.uint8))
    blob, views, accessors = bytearray(), [], []

    def add(data: bytes, target: int | None = None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(
            {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), **({"target": target} if target else {})}
        )
        blob.extend(data)
        return len(views) - 1

    def accessor(a: np.ndarray, kind: str, comp: int, target: int, bounds: bool = False) -> int:
        acc = {"bufferView": add(np.ascontiguousarray(a).tobytes(), target), "componentType": comp,
               "count": len(a), "type": kind}
        if bounds:
            acc["min"], acc["max"] = a.min(0).tolist(), a.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1
    attributes = {"POSITION": accessor(pos, "VEC3", 5126, 34962, True),
                  "TEXCOORD_0": accessor(uv, "VEC2", 5126, 34962),
                  "JOINTS_0": accessor(np.pad(np.concatenate(vjoints)[:, None], ((0, 0), (0, 3))).astype(np.uint16),
                                       "VEC4", 5123, 34962),
                  "WEIGHTS_0": accessor(np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), "VEC4", 5126, 34962)}
    bulge = np.zeros_like(pos)
    bulge[:, 2] = 0.02
    target = {"POSITION": accessor(bulge, "VEC3", 5126, 34962, True)}
    indices = accessor(np.array(faces, np.uint16).reshape(-1), "SCALAR", 5123, 34963)
    ibm_acc = {"bufferView": add(ibm.tobytes()), "componentType": 5126, "count": len(joints), "type": "MAT4"}
    accessors.append(ibm_acc)
    image_view = add(png)
    doc["skins"][0]["inverseBindMatrices"] = len(accessors) - 1
    doc.update({
        "meshes": [{"name": "body", "primitives": [{"attributes": attributes, "indices": indices, "material": 0,
                                                    "targets": [target]}], "weights": [0.0]}],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                               "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "textures": [{"sampler": 0, "source": 0}], "samplers": [{"magFilter": 9728, "minFilter": 9728}],
        "images": [{"bufferView": image_view, "mimeType": "image/png", "name": "swatch"}],
        "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": len(blob)}]})
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    blob.extend(b"\0" * (-len(blob) % 4))
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\0") + bytes(blob)
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def as_gltf(glb: bytes, joint_matrices: bool = False) -> bytes:
    """The same character as .gltf JSON, its buffer a data: URI; with joint_matrices, each
    joint node's transform given as a matrix instead of TRS (as some exporters write)."""
    import base64

    n = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + n])
    blob = glb[20 + n + 8:]
    doc["buffers"] = [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
                       + base64.b64encode(blob).decode()}]
    if joint_matrices:
        for j in doc["skins"][0]["joints"]:
            node = doc["nodes"][j]
            m = node_matrix(node)
            for k in ("translation", "rotation", "scale"):
                node.pop(k, None)
            node["matrix"] = m.T.ravel().tolist()
    return json.dumps(doc).encode()


def with_control_rig(glb: bytes, bones: int = 30) -> bytes:
    """The same character with a control rig in its skin, as a DCC's export holds one: a
    chain of `bones` control joints (more than the body's) and an IK target, each a tree of
    its own under the armature beside the body's, no vertex weighted to them."""
    n = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + n])
    blob = glb[20 + n + 8:]
    nodes, skin = doc["nodes"], doc["skins"][0]
    first = len(nodes)
    for k in range(bones):
        nodes.append({"name": f"Ctrl_{k}", "translation": [0.0, 0.05, 0.0],
                      **({"children": [first + k + 1]} if k < bones - 1 else {})})
    nodes.append({"name": "IK_Foot_Target", "translation": [0.1, 0.0, 0.2]})
    arm = next(i for i, nd in enumerate(nodes) if nd.get("name") == "Armature")  # glTF: the joints' common root
    nodes[arm]["children"] = nodes[arm].get("children", []) + [first, first + bones]
    skin["skeleton"] = arm
    added = list(range(first, first + bones + 1))
    skin["joints"] = skin["joints"] + added
    ibm = np.frombuffer(blob, np.float32, 16 * (len(skin["joints"]) - len(added)),
                        doc["bufferViews"][doc["accessors"][skin["inverseBindMatrices"]]["bufferView"]]["byteOffset"])
    more = np.tile(np.eye(4, dtype=np.float32).ravel(), len(added))
    data = bytearray(blob)
    data.extend(b"\0" * (-len(data) % 4))
    start = len(data)
    data.extend(np.concatenate([ibm, more]).tobytes())
    doc["bufferViews"].append({"buffer": 0, "byteOffset": start, "byteLength": len(data) - start})
    doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126,
                             "count": len(skin["joints"]), "type": "MAT4"})
    skin["inverseBindMatrices"] = len(doc["accessors"]) - 1
    doc["buffers"][0]["byteLength"] = len(data)
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(data), b"BIN\0") + bytes(data)
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def two_buffers(glb: bytes, second_uri: str | None = None) -> bytes:
    """The same character as .gltf JSON with two buffers, as some exporters write: the
    first holds all but the mesh's vertex attributes, which sit in the second (a data:
    URI, or `second_uri` where given: a file beside it)."""
    import base64

    doc = json.loads(as_gltf(glb))
    blob = base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])
    views = {doc["accessors"][a]["bufferView"] for a in doc["meshes"][0]["primitives"][0]["attributes"].values()}
    second = bytearray()
    for v in sorted(views):
        view = doc["bufferViews"][v]
        start = view.get("byteOffset", 0)
        second.extend(b"\0" * (-len(second) % 4))
        chunk = blob[start:start + view["byteLength"]]
        view.update({"buffer": 1, "byteOffset": len(second)})
        second.extend(chunk)
    uri = second_uri or "data:application/octet-stream;base64," + base64.b64encode(bytes(second)).decode()
    doc["buffers"].append({"byteLength": len(second), "uri": uri})
    return json.dumps(doc).encode()


if __name__ == "__main__":  # python tests/skinned_character.py hero.glb: the file, for trying it by hand
    import sys
    Path(sys.argv[1]).write_bytes(skinned_character())
