"""Draw a clip on your own skinned character as Blender shows it: run by Blender's Python
(`pip install bpy`), it imports a GLB from `POST /clips` (a glTF or GLB rig's clips are
that file, animated), and renders a few of its frames side by side, lit and shaded, into
one PNG.

    python render_character.py walk.glb walk.png [frames]

The frames shown are spread over the last two thirds of the clip (a clip starts from
standing).
"""
import math
import sys

import bpy

glb, png = sys.argv[1], sys.argv[2]
count = int(sys.argv[3]) if len(sys.argv) > 3 else 5
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=glb)
scene = bpy.context.scene
arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
start, end = (int(v) for v in arm.animation_data.action.frame_range)
mesh = next(o for o in bpy.data.objects if o.type == "MESH")

# one copy of the character per frame shown, each frozen at its frame, set side by side
first = start + (end - start) // 3
frames = [round(first + (end - first) * k / max(count - 1, 1)) for k in range(count)]
scene.render.engine = "BLENDER_WORKBENCH"
scene.display.shading.light = "STUDIO"
scene.display.shading.color_type = "TEXTURE"
scene.display.shading.show_shadows = True
scene.render.resolution_y = 480
scene.render.film_transparent = False
scene.world = bpy.data.worlds.new("sky")
scene.world.color = (0.93, 0.93, 0.95)
bpy.ops.mesh.primitive_plane_add(size=200, location=(0, 0, 0))
floor = bpy.context.object
floor.data.materials.append(bpy.data.materials.new("floor"))
floor.data.materials[0].diffuse_color = (0.75, 0.75, 0.72, 1)

copies = []
for f in frames:
    scene.frame_set(f)
    graph = bpy.context.evaluated_depsgraph_get()
    ev = mesh.evaluated_get(graph)
    data = bpy.data.meshes.new_from_object(ev)
    copy = bpy.data.objects.new(f"frame {f}", data)
    copy.matrix_world = ev.matrix_world.copy()
    scene.collection.objects.link(copy)
    copies.append(copy)
mesh.hide_render = True
for o in bpy.data.objects:
    if o.type == "ARMATURE":
        o.hide_render = True
# the copies stand where the walk took them; seen from the side, across the path
pts = [c.matrix_world @ v.co for c in copies for v in c.data.vertices]
lo = [min(p[i] for p in pts) for i in range(3)]
hi = [max(p[i] for p in pts) for i in range(3)]
along = 0 if hi[0] - lo[0] > hi[1] - lo[1] else 1  # the axis the walk went along
width, height = hi[along] - lo[along] + 0.6, hi[2] + 0.3
scene.render.resolution_x = int(480 * width / height)
cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
scene.collection.objects.link(cam)
scene.camera = cam
cam.data.type = "ORTHO"
cam.data.ortho_scale = max(width, height)
mid = [(a + b) / 2 for a, b in zip(lo, hi)]
if along == 1:
    cam.location, cam.rotation_euler = (mid[0] + 10, mid[1], height / 2 - 0.1), (math.radians(90), 0, math.radians(90))
else:
    cam.location, cam.rotation_euler = (mid[0], mid[1] - 10, height / 2 - 0.1), (math.radians(90), 0, 0)
scene.render.filepath = png
bpy.ops.render.render(write_still=True)
print(f"wrote {png}: frames {frames}")
