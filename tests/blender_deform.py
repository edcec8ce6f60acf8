"""Run by Blender's Python (bpy): import a skinned GLB as a user would, play its first
action and print, for each sampled frame, one vertex's world position (the deformed mesh,
as Blender evaluates it) and one bone's world head, as JSON, for tests/test_rigs.py."""
import json
import sys

import bpy

path, vertex, bone = sys.argv[1], int(sys.argv[2]), sys.argv[3]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
scene = bpy.context.scene
arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
mesh = next(o for o in bpy.data.objects if o.type == "MESH")
start, end = (int(v) for v in arm.animation_data.action.frame_range)
out = {"action": arm.animation_data.action.name, "frames": [], "vertex": [], "bone": [],
       "materials": [m.name for m in bpy.data.materials], "images": [i.name for i in bpy.data.images],
       "shape_keys": len(mesh.data.shape_keys.key_blocks) if mesh.data.shape_keys else 0}
for f in range(start, end + 1, max(1, (end - start) // 12)):
    scene.frame_set(f)
    graph = bpy.context.evaluated_depsgraph_get()
    ev = mesh.evaluated_get(graph)
    data = ev.to_mesh()
    out["frames"].append(f)
    out["vertex"].append(list(ev.matrix_world @ data.vertices[vertex].co))
    ev.to_mesh_clear()
    out["bone"].append(list(arm.matrix_world @ arm.pose.bones[bone].head))
print("RESULT " + json.dumps(out))
