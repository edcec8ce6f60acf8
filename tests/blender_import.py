"""Run by Blender's Python (the bpy module): import a BVH and a GLB as a user would and
print what Blender made of them, as JSON, for tests/test_rigs.py."""
import json
import sys

import bpy

out = {}
for path in sys.argv[1:]:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.endswith(".bvh"):
        bpy.ops.import_anim.bvh(filepath=path)
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    act = arm.animation_data.action if arm.animation_data else None
    bones = arm.data.bones
    out[path] = {"bones": [b.name for b in bones], "zero_length": [b.name for b in bones if b.length < 1e-4],
                 "frames": list(act.frame_range) if act else None, "curves": len(act.fcurves) if act else 0,
                 "meshes": sum(o.type == "MESH" for o in bpy.data.objects)}
print("RESULT " + json.dumps(out))
