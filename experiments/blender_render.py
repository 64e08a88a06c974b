"""Render one target with Blender Cycles through ``bpy`` (run by make_blender_targets.py in a
Python that has ``bpy``; this file imports nothing of difflight).

    python blender_render.py SPEC.json OUT.exr

SPEC: ``camera`` (eye, target, up, fov_deg, horizontal fov), ``res``, ``samples``, ``seed``,
``max_bounces`` (0: direct light only), ``quads`` (center, normal, up, size, reflectance: the
same frame as ``difflight.quad``, right = up x normal) and ``light`` (``spot`` or ``point``:
position, direction, spot_size_deg (full cone), spot_blend, power in W). Writes a linear
float32 RGB OpenEXR (box pixel filter, no denoising, Standard view transform, black world).
"""

import json
import math
import sys
import time

import bpy
import mathutils


def _frame(q):
    n = mathutils.Vector(q["normal"]).normalized()
    up = mathutils.Vector(q["up"])
    up = (up - up.dot(n) * n).normalized()
    return up.cross(n), up, n  # right, up, normal (right x up = normal)


def _quad(q, index):
    right, up, _ = _frame(q)
    c = mathutils.Vector(q["center"])
    hw, hh = q["size"][0] / 2, q["size"][1] / 2
    verts = [c - right * hw - up * hh, c + right * hw - up * hh, c + right * hw + up * hh,
             c - right * hw + up * hh]  # counter-clockwise seen from the normal's side
    mesh = bpy.data.meshes.new(f"quad{index}")
    mesh.from_pydata([tuple(v) for v in verts], [], [(0, 1, 2, 3)])
    mesh.update()
    obj = bpy.data.objects.new(f"quad{index}", mesh)
    mat = bpy.data.materials.new(f"diffuse{index}")
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (q["reflectance"],) * 3 + (1.0,)
    bsdf.inputs["Roughness"].default_value = 0.0
    out = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    mesh.materials.append(mat)
    bpy.context.scene.collection.objects.link(obj)


def _light(spec):
    kind = spec["type"].upper()
    data = bpy.data.lights.new("light", type=kind)
    data.energy = spec["power"]
    data.shadow_soft_size = 0.0  # a point source, as D3D9's
    if hasattr(data, "use_soft_falloff"):
        data.use_soft_falloff = False  # Blender 4+: else a smoothed falloff near the light
    if kind == "SPOT":
        data.spot_size = math.radians(spec["spot_size_deg"])
        data.spot_blend = spec["spot_blend"]
    obj = bpy.data.objects.new("light", data)
    obj.location = spec["position"]
    d = mathutils.Vector(spec.get("direction", (0.0, 1.0, 0.0))).normalized()
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = d.to_track_quat("-Z", "Y")  # a spot shines along its -Z
    bpy.context.scene.collection.objects.link(obj)


def _camera(cam, res):
    data = bpy.data.cameras.new("camera")
    data.sensor_fit = "HORIZONTAL"
    data.angle = math.radians(cam["fov_deg"])
    data.clip_start = 0.01
    obj = bpy.data.objects.new("camera", data)
    eye = mathutils.Vector(cam["eye"])
    obj.location = eye
    look = (mathutils.Vector(cam["target"]) - eye).normalized()
    up = mathutils.Vector(cam["up"])
    # A camera looks along its -Z with +Y up: build that rotation from look and up.
    z = -look
    x = up.cross(z).normalized()
    y = z.cross(x)
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = mathutils.Matrix((x, y, z)).transposed().to_quaternion()
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.scene.camera = obj
    r = bpy.context.scene.render
    r.resolution_x = r.resolution_y = res
    r.resolution_percentage = 100


def main(spec_path, out_path):
    with open(spec_path) as fh:
        spec = json.load(fh)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cyc = scene.cycles
    cyc.device = "CPU"
    cyc.samples = spec["samples"]
    cyc.use_adaptive_sampling = False
    cyc.use_denoising = False
    cyc.seed = spec.get("seed", 0)
    cyc.max_bounces = spec["max_bounces"]
    for name in ("diffuse_bounces", "glossy_bounces", "transmission_bounces"):
        setattr(cyc, name, spec["max_bounces"])
    cyc.pixel_filter_type = "BOX"
    cyc.filter_width = 1.0
    # A black world, through its node tree: Blender 5 renders the world's nodes (a grey
    # background by default) whatever use_nodes says, which lit the walls by 0.05.
    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    nodes = world.node_tree.nodes
    nodes.clear()
    bg = nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bg.inputs["Strength"].default_value = 0.0
    out = nodes.new("ShaderNodeOutputWorld")
    world.node_tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    for i, q in enumerate(spec["quads"]):
        _quad(q, i)
    _light(spec["light"])
    _camera(spec["camera"], spec["res"])
    img = scene.render.image_settings
    img.file_format = "OPEN_EXR"
    img.color_mode = "RGB"
    img.color_depth = "32"
    scene.render.filepath = out_path
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(json.dumps({"render_seconds": round(time.perf_counter() - t0, 3),
                      "blender_version": bpy.app.version_string}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
