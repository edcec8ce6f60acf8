"""A glTF reader of its own for the tests (none of the service's code): a GLB's node world
positions over its first animation's frames, as a glTF viewer places them."""
from __future__ import annotations

import json
import struct

import numpy as np

_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _glb(data: bytes) -> tuple[dict, bytes]:
    magic, _, _ = struct.unpack_from("<4sII", data)
    assert magic == b"glTF", "not a GLB"
    n, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    doc = json.loads(data[20:20 + n])
    at = 20 + n
    blob = b""
    if at < len(data):
        m, kind = struct.unpack_from("<I4s", data, at)
        blob = data[at + 8:at + 8 + m] if kind == b"BIN\0" else b""
    return doc, blob


def _accessor(doc: dict, blob: bytes, i: int) -> np.ndarray:
    a = doc["accessors"][i]
    dt = {5126: "<f4", 5123: "<u2", 5121: "u1", 5125: "<u4"}[a["componentType"]]
    view = doc["bufferViews"][a["bufferView"]]
    w = _WIDTH[a["type"]]
    start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
    stride = view.get("byteStride", np.dtype(dt).itemsize * w)
    rows = [np.frombuffer(blob, dt, w, start + k * stride) for k in range(a["count"])]
    return np.array(rows, dtype=np.float64).reshape(a["count"], w)


def _matrix(t, r, s) -> np.ndarray:
    x, y, z, w = r
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rot * np.asarray(s)
    m[:3, 3] = t
    return m


def node_matrix(node: dict) -> np.ndarray:
    """A node's own transform (its matrix, or its TRS), unanimated."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    return _matrix(node.get("translation", [0, 0, 0]), node.get("rotation", [0, 0, 0, 1]), node.get("scale", [1, 1, 1]))


def world_positions(data: bytes) -> tuple[list[str], np.ndarray]:
    """Every node's name and its world position at each frame of the first animation
    (F, N, 3), in the file's units (metres)."""
    names, m = world_matrices(data)
    return names, m[..., :3, 3]


def skinned_points(data: bytes, frame: int) -> np.ndarray:
    """The first skinned mesh's vertices at a frame, skinned as the glTF spec says:
    the sum over a vertex's joints of weight x joint world matrix x inverse bind matrix."""
    doc, blob = _glb(data)
    _, world = world_matrices(data)
    node = next(n for n in doc["nodes"] if "skin" in n and "mesh" in n)
    skin, prim = doc["skins"][node["skin"]], doc["meshes"][node["mesh"]]["primitives"][0]
    ibm = _accessor(doc, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    pos = _accessor(doc, blob, prim["attributes"]["POSITION"])
    pts = np.c_[pos, np.ones(len(pos))]
    joints = _accessor(doc, blob, prim["attributes"]["JOINTS_0"]).astype(int)
    weights = _accessor(doc, blob, prim["attributes"]["WEIGHTS_0"])
    mats = world[frame][skin["joints"]] @ ibm  # (J, 4, 4)
    out = np.einsum("vk,vkij,vj->vi", weights, mats[joints], pts)
    return out[:, :3]


def world_matrices(data: bytes) -> tuple[list[str], np.ndarray]:
    """Every node's name and its world matrix at each frame of the first animation
    (F, N, 4, 4), in the file's units."""
    doc, blob = _glb(data)
    nodes = doc["nodes"]
    anim = doc["animations"][0]
    samplers = anim["samplers"]
    tracks = {}
    frames = None
    for ch in anim["channels"]:
        s = samplers[ch["sampler"]]
        out = _accessor(doc, blob, s["output"])
        frames = len(_accessor(doc, blob, s["input"]))
        tracks[(ch["target"]["node"], ch["target"]["path"])] = out
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    order = []

    def visit(i):
        order.append(i)
        for c in nodes[i].get("children", []):
            visit(c)
    for i in range(len(nodes)):
        if i not in parent:
            visit(i)
    pos = np.zeros((frames, len(nodes), 4, 4))
    for f in range(frames):
        world = {}
        for i in order:
            n = nodes[i]
            if "matrix" in n:  # not animated (glTF animates TRS only)
                local = node_matrix(n)
            else:
                t = tracks.get((i, "translation"), [n.get("translation", [0, 0, 0])] * frames)[f]
                r = tracks.get((i, "rotation"), [n.get("rotation", [0, 0, 0, 1])] * frames)[f]
                s = tracks.get((i, "scale"), [n.get("scale", [1, 1, 1])] * frames)[f]
                local = _matrix(t, r, s)
            world[i] = world[parent[i]] @ local if i in parent else local
            pos[f, i] = world[i]
    return [n.get("name", "") for n in nodes], pos
