"""Run by Blender's Python (the bpy module): import BVH, GLB and USD files as a user would
and print what Blender made of them, as JSON, for tests/test_rigs.py and tests/test_usd.py."""
import json
import sys

import bpy

out = {}
for path in sys.argv[1:]:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.endswith(".bvh"):
        bpy.ops.import_anim.bvh(filepath=path)
    elif path.endswith((".usd", ".usda", ".usdz")):
        bpy.ops.wm.usd_import(filepath=path)
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    act = arm.animation_data.action if arm.animation_data else None
    bones = arm.data.bones
    out[path] = {"bones": [b.name for b in bones], "zero_length": [b.name for b in bones if b.length < 1e-4],
                 "frames": list(act.frame_range) if act else None, "curves": len(act.fcurves) if act else 0,
                 "meshes": sum(o.type == "MESH" for o in bpy.data.objects),
                 "textured_materials": [m.name for m in bpy.data.materials if m.use_nodes and any(
                     n.type == "TEX_IMAGE" and n.image is not None and n.image.size[0] > 0 for n in m.node_tree.nodes)],
                 "uv_maps": sorted({k for o in bpy.data.objects if o.type == "MESH" for k in o.data.uv_layers.keys()})}
print("RESULT " + json.dumps(out))
