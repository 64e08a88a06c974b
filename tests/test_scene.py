"""TOML scene files: ``load_scene`` values, defaults, errors, mesh files and rendering."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import difflight as dl
from difflight._scene_file import SceneError

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo_scene.toml"

# A small valid scene with only the keys the error cases below need to edit.
BASE = """\
[camera]
eye = [0.0, -3.0, 0.0]
target = [0.0, 0.0, 0.0]
fov_deg = 40.0
width = 16
height = 12

[[materials]]
name = "wall"
diffuse = [0.5, 0.6, 0.7]

[[meshes]]
kind = "quad"
normal = [0.0, -1.0, 0.0]
up = [0.0, 0.0, 1.0]
size = [2.0, 2.0]
material = "wall"

[[lights]]
type = "spot"
position = [0.0, -1.0, 0.0]
direction = [0.0, 1.0, 0.0]
theta_deg = 20.0
phi_deg = 40.0
falloff = 1.0
attenuation = [1.0, 0.0, 0.0]

[render]
model = "d3d9"
shading = "vertex"
"""


def write(tmp_path: Path, text: str, name: str = "scene.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def edit(old: str, new: str) -> str:
    """BASE with ``old`` replaced by ``new`` (``old`` must occur exactly once)."""
    assert BASE.count(old) == 1, old
    return BASE.replace(old, new)


def load_error(path: Path) -> str:
    with pytest.raises(SceneError) as info:
        dl.load_scene(path)
    message = str(info.value)
    assert "\n" not in message
    assert isinstance(info.value, ValueError)
    assert message.startswith(str(path) + ": ")
    return message


# ------------------------------------------------------------------------------------------
# The demo scene
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo() -> dl.Scene:
    return dl.load_scene(DEMO)


def test_demo_camera(demo):
    cam = demo.camera
    assert (cam.width, cam.height) == (256, 256)
    np.testing.assert_allclose(cam.eye, [0.0, -3.0, 0.0])
    # fov_axis "x": focal = (W / 2) / tan(fov / 2).
    assert float(cam.focal) == pytest.approx(128 / math.tan(math.radians(39.6) / 2), rel=1e-6)
    # Looking along +y with z up: right = +x, up = +z, backward = -y.
    np.testing.assert_allclose(cam.rotation, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-7)
    assert (cam.near, cam.far) == (0.01, 100.0)


def test_demo_light_in_radians(demo):
    (light,) = demo.lights
    assert isinstance(light, dl.SpotLight)
    np.testing.assert_allclose(light.position, [0.0, -1.2, 0.0], rtol=1e-6)
    np.testing.assert_allclose(light.direction, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(light.diffuse, [1.0, 1.0, 1.0])
    assert float(light.theta) == pytest.approx(math.radians(25.0), rel=1e-6)
    assert float(light.phi) == pytest.approx(math.radians(50.0), rel=1e-6)
    assert float(light.falloff) == 1.0
    np.testing.assert_allclose(light.attenuation, [0.2, 0.0, 1.0], rtol=1e-6)
    assert float(light.range) == math.inf
    np.testing.assert_allclose(light.ambient, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(light.specular, [1.0, 1.0, 1.0])


def test_demo_mesh_and_material(demo):
    mesh = demo.mesh
    assert mesh.num_vertices == 65 * 65
    assert mesh.num_faces == 2 * 64 * 64
    np.testing.assert_allclose(mesh.material.diffuse, np.full((65 * 65, 3), 0.7), rtol=1e-6)
    for name in ("ambient", "emissive", "specular"):
        np.testing.assert_array_equal(getattr(mesh.material, name), 0.0)
    np.testing.assert_array_equal(mesh.material.power, 0.0)
    np.testing.assert_allclose(mesh.normals, np.broadcast_to([0.0, -1.0, 0.0], (4225, 3)))
    lo, hi = np.min(mesh.vertices, 0), np.max(mesh.vertices, 0)
    np.testing.assert_allclose(lo, [-1.5, 0.0, -1.5], atol=1e-6)
    np.testing.assert_allclose(hi, [1.5, 0.0, 1.5], atol=1e-6)


def test_demo_render_settings(demo):
    assert (demo.model, demo.shading) == ("d3d9", "vertex")
    assert demo.saturate is True and demo.specular is False
    np.testing.assert_array_equal(demo.global_ambient, 0.0)
    np.testing.assert_array_equal(demo.background, 0.0)
    assert demo.source == str(DEMO)
    # plan_scene sized the bins.
    assert demo.raster.max_faces_per_tile is not None
    assert demo.raster.max_tile_pairs is not None


def test_demo_renders(demo):
    image = np.asarray(dl.render(demo))
    assert image.shape == (256, 256, 3)
    assert np.all(np.isfinite(image))
    centre, corner = image[128, 128], image[0, 0]
    assert np.all(centre > corner)
    # Inside the inner cone at distance ~1.2: 0.7 / (0.2 + 1.2^2) per channel.
    np.testing.assert_allclose(centre, 0.7 / (0.2 + 1.44), rtol=2e-3)


# ------------------------------------------------------------------------------------------
# Defaults and the other mesh and light kinds
# ------------------------------------------------------------------------------------------


def test_defaults(tmp_path):
    text = """\
[camera]
eye = [0.0, -3.0, 0.0]
target = [0.0, 0.0, 0.0]
fov_deg = 40.0
width = 16
height = 12

[[meshes]]
kind = "quad"
normal = [0.0, -1.0, 0.0]
up = [0.0, 0.0, 1.0]
size = [2.0, 2.0]

[[lights]]
type = "spot"
position = [0.0, -1.0, 0.0]
direction = [0.0, 1.0, 0.0]
"""
    scene = dl.load_scene(write(tmp_path, text))
    cam = scene.camera
    # up defaults to +z, fov_axis to "x", near/far to 0.01/100.
    np.testing.assert_allclose(cam.rotation[1], [0.0, 0.0, 1.0], atol=1e-7)
    assert float(cam.focal) == pytest.approx(8 / math.tan(math.radians(20.0)), rel=1e-6)
    assert (cam.near, cam.far) == (0.01, 100.0)
    # No [ambient], no [render].
    np.testing.assert_array_equal(scene.global_ambient, 0.0)
    np.testing.assert_array_equal(scene.background, 0.0)
    assert (scene.model, scene.shading, scene.saturate, scene.specular) == (
        "d3d9", "vertex", True, False)
    ref = dl.RasterSettings()
    assert (scene.raster.sigma, scene.raster.gamma, scene.raster.hard) == (
        ref.sigma, ref.gamma, ref.hard)
    assert (scene.raster.faces_per_pixel, scene.raster.tile_size) == (8, 8)
    # A mesh without material is white diffuse, black elsewhere.
    mat = scene.mesh.material
    np.testing.assert_array_equal(mat.diffuse, 1.0)
    for name in ("ambient", "emissive", "specular", "power"):
        np.testing.assert_array_equal(getattr(mat, name), 0.0)
    # Light defaults (D3D9).
    (light,) = scene.lights
    np.testing.assert_array_equal(light.diffuse, 1.0)
    np.testing.assert_array_equal(light.ambient, 0.0)
    np.testing.assert_array_equal(light.specular, 1.0)
    np.testing.assert_array_equal(light.attenuation, [1.0, 0.0, 0.0])
    assert float(light.range) == math.inf
    assert float(light.theta) == pytest.approx(math.radians(20.0), rel=1e-6)
    assert float(light.phi) == pytest.approx(math.radians(40.0), rel=1e-6)
    assert float(light.falloff) == 1.0


def test_all_optional_keys(tmp_path):
    text = edit('fov_deg = 40.0\n', 'fov_deg = 30.0\nfov_axis = "y"\nnear = 0.5\nfar = 20.0\n'
                'up = [0.0, 0.0, 2.0]\n')
    text = text.replace('[[materials]]', '[ambient]\ncolour = [0.1, 0.2, 0.3]\n\n[[materials]]')
    text = text.replace('diffuse = [0.5, 0.6, 0.7]\n', 'diffuse = [0.5, 0.6, 0.7]\n'
                        'ambient = [0.1, 0.0, 0.0]\nemissive = [0.0, 0.2, 0.0]\n'
                        'specular = [0.0, 0.0, 0.3]\npower = 8\n')
    text = text.replace('falloff = 1.0\n', 'falloff = 2.0\nambient = [0.01, 0.02, 0.03]\n'
                        'specular = [0.5, 0.5, 0.5]\nrange = 7.5\ndiffuse = [2.0, 1.0, 0.5]\n')
    text = text.replace('shading = "vertex"\n', 'shading = "pixel"\nbackground = [0.0, 0.0, 1.0]\n'
                        'saturate = false\nspecular = true\nsigma = 2e-5\ngamma = 3e-4\n'
                        'hard = false\nfaces_per_pixel = 4\ntile_size = 16\n')
    text = text.replace('model = "d3d9"', 'model = "gltf"')
    scene = dl.load_scene(write(tmp_path, text))
    cam = scene.camera
    assert float(cam.focal) == pytest.approx(6 / math.tan(math.radians(15.0)), rel=1e-6)
    assert (cam.near, cam.far) == (0.5, 20.0)
    np.testing.assert_allclose(scene.global_ambient, [0.1, 0.2, 0.3], rtol=1e-6)
    mat = scene.mesh.material
    np.testing.assert_allclose(mat.ambient[0], [0.1, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(mat.emissive[0], [0.0, 0.2, 0.0], rtol=1e-6)
    np.testing.assert_allclose(mat.specular[0], [0.0, 0.0, 0.3], rtol=1e-6)
    np.testing.assert_array_equal(mat.power, 8.0)
    (light,) = scene.lights
    assert float(light.falloff) == 2.0
    assert float(light.range) == 7.5
    np.testing.assert_allclose(light.ambient, [0.01, 0.02, 0.03], rtol=1e-6)
    np.testing.assert_allclose(light.specular, [0.5, 0.5, 0.5])
    np.testing.assert_allclose(light.diffuse, [2.0, 1.0, 0.5])
    assert (scene.model, scene.shading, scene.saturate, scene.specular) == (
        "gltf", "pixel", False, True)
    np.testing.assert_array_equal(scene.background, [0.0, 0.0, 1.0])
    r = scene.raster
    assert (r.sigma, r.gamma, r.hard, r.faces_per_pixel, r.tile_size) == (2e-5, 3e-4, False, 4, 16)
    assert r.max_faces_per_tile is not None


def test_light_types_box_and_merge(tmp_path):
    text = edit('[render]', """\
[[meshes]]
kind = "box"
center = [0.0, 2.0, 0.0]
size = [1.0, 2.0, 3.0]
subdivisions = 2
inward = true

[[lights]]
type = "directional"
direction = [0.0, 1.0, -1.0]
diffuse = [0.2, 0.3, 0.4]

[[lights]]
type = "point"
position = [1.0, -2.0, 3.0]
attenuation = [0.0, 0.0, 1.0]
range = inf

[render]""")
    scene = dl.load_scene(write(tmp_path, text))
    kinds = [type(light) for light in scene.lights]
    assert kinds == [dl.SpotLight, dl.DirectionalLight, dl.PointLight]
    np.testing.assert_allclose(scene.lights[1].direction, [0.0, 1.0, -1.0])
    np.testing.assert_allclose(scene.lights[1].diffuse, [0.2, 0.3, 0.4], rtol=1e-6)
    np.testing.assert_allclose(scene.lights[2].position, [1.0, -2.0, 3.0])
    np.testing.assert_allclose(scene.lights[2].attenuation, [0.0, 0.0, 1.0])
    mesh = scene.mesh
    assert mesh.num_vertices == 4 + 6 * 9
    assert mesh.num_faces == 2 + 6 * 8
    faces = np.asarray(mesh.faces)
    assert faces[:2].max() < 4 and faces[2:].min() >= 4  # merged: box faces offset
    mat = np.asarray(mesh.material.diffuse)
    np.testing.assert_allclose(mat[:4], np.full((4, 3), [0.5, 0.6, 0.7]), rtol=1e-6)
    np.testing.assert_array_equal(mat[4:], 1.0)
    # inward box: normals point towards the box centre.
    box_v, box_n = np.asarray(mesh.vertices[4:]), np.asarray(mesh.normals[4:])
    assert np.all(np.sum((box_v - [0.0, 2.0, 0.0]) * box_n, -1) < 0)


def test_zero_lights_allowed(tmp_path):
    start, end = BASE.index("[[lights]]"), BASE.index("[render]")
    scene = dl.load_scene(write(tmp_path, BASE[:start] + BASE[end:]))
    assert scene.lights == ()


def test_obj_mesh_relative_to_scene_file(tmp_path, monkeypatch):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "tri.obj").write_text(
        "# one triangle facing -y\nv -1 0 -1\nv 0 0 1\nv 1 0 -1\nf 1 3 2\n")
    text = edit('kind = "quad"\nnormal = [0.0, -1.0, 0.0]\nup = [0.0, 0.0, 1.0]\n'
                'size = [2.0, 2.0]\n', 'kind = "file"\npath = "meshes/tri.obj"\n')
    path = write(tmp_path, text)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # resolution must not depend on the working directory
    scene = dl.load_scene(path)
    mesh = scene.mesh
    np.testing.assert_allclose(mesh.vertices, [[-1, 0, -1], [0, 0, 1], [1, 0, -1]])
    np.testing.assert_array_equal(mesh.faces, [[0, 2, 1]])
    np.testing.assert_allclose(mesh.normals, np.broadcast_to([0.0, -1.0, 0.0], (3, 3)),
                               atol=1e-6)
    np.testing.assert_allclose(mesh.material.diffuse, np.full((3, 3), [0.5, 0.6, 0.7]),
                               rtol=1e-6)


def test_obj_without_faces_is_an_error(tmp_path):
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    text = edit('kind = "quad"\nnormal = [0.0, -1.0, 0.0]\nup = [0.0, 0.0, 1.0]\n'
                'size = [2.0, 2.0]\n', 'kind = "file"\npath = "points.obj"\n')
    message = load_error(write(tmp_path, text))
    assert "[[meshes]][0]" in message and "no faces" in message


# ------------------------------------------------------------------------------------------
# Errors: each (BASE edit) must raise a one-line SceneError naming the file and the key.
# ------------------------------------------------------------------------------------------

Q = 'kind = "quad"\nnormal = [0.0, -1.0, 0.0]\nup = [0.0, 0.0, 1.0]\nsize = [2.0, 2.0]\n'
ERRORS = [
    # camera
    ("camera-missing-eye", "eye = [0.0, -3.0, 0.0]\n", "",
     ["[camera]", "missing required key 'eye'"]),
    ("camera-missing-width", "width = 16\n", "", ["[camera]", "'width'"]),
    ("width-string", "width = 16", 'width = "abc"',
     ["[camera]", "'width' must be a positive integer", '"abc"']),
    ("width-zero", "width = 16", "width = 0", ["[camera]", "'width'", "positive integer"]),
    ("width-float", "width = 16", "width = 16.5", ["[camera]", "'width'", "positive integer"]),
    ("width-bool", "width = 16", "width = true", ["[camera]", "'width'", "positive integer"]),
    ("fov-string", "fov_deg = 40.0", 'fov_deg = "40"', ["[camera]", "'fov_deg'", "number"]),
    ("fov-bool", "fov_deg = 40.0", "fov_deg = true", ["[camera]", "'fov_deg'", "number"]),
    ("fov-nan", "fov_deg = 40.0", "fov_deg = nan", ["[camera]", "'fov_deg'", "finite"]),
    ("fov-range", "fov_deg = 40.0", "fov_deg = 180.0", ["[camera]", "fov_deg", "180"]),
    ("eye-short", "eye = [0.0, -3.0, 0.0]", "eye = [0.0, -3.0]",
     ["[camera]", "'eye'", "list of 3 numbers"]),
    ("eye-strings", "eye = [0.0, -3.0, 0.0]", 'eye = ["0", "-3", "0"]',
     ["[camera]", "'eye'", "list of 3 numbers"]),
    ("eye-bools", "eye = [0.0, -3.0, 0.0]", "eye = [true, false, true]",
     ["[camera]", "'eye'", "list of 3 numbers"]),
    ("eye-is-target", "eye = [0.0, -3.0, 0.0]", "eye = [0.0, 0.0, 0.0]",
     ["[camera]", "eye and target coincide"]),
    ("up-parallel", "fov_deg", "up = [0.0, 2.0, 0.0]\nfov_deg", ["[camera]", "parallel"]),
    ("fov-axis", "fov_deg", 'fov_axis = "z"\nfov_deg', ["[camera]", "'fov_axis'", "x, y"]),
    ("near-far", "fov_deg", "near = 5.0\nfar = 1.0\nfov_deg", ["[camera]", "near", "far"]),
    ("camera-unknown", "fov_deg", "fov = 40\nfov_deg",
     ["[camera]", "unknown key 'fov'", "did you mean 'fov_deg'?"]),
    # top level
    ("unknown-section", "[render]", "[rendering]", ["unknown top-level", "'rendering'",
                                                    "camera, ambient"]),
    ("misspelt-camera", "[camera]", "[cameras]", ["unknown top-level", "'cameras'"]),
    ("meshes-not-array", "[[meshes]]", "[meshes]", ["'meshes'", "[[meshes]]"]),
    ("syntax", "width = 16", "width = = 16", ["TOML syntax error"]),
    # ambient
    ("ambient-unknown", "[[materials]]", "[ambient]\ncolor = [0.1, 0.1, 0.1]\n\n[[materials]]",
     ["[ambient]", "unknown key 'color'", "colour"]),
    ("ambient-short", "[[materials]]", "[ambient]\ncolour = [0.1]\n\n[[materials]]",
     ["[ambient]", "'colour'", "list of 3 numbers"]),
    # materials
    ("material-undefined", 'material = "wall"', 'material = "walls"',
     ["[[meshes]][0]", "material 'walls' is not defined (defined: wall)"]),
    ("material-name-missing", 'name = "wall"\n', "", ["[[materials]][0]", "'name'"]),
    ("material-name-number", 'name = "wall"', "name = 3", ["[[materials]][0]", "'name'",
                                                          "string"]),
    ("material-duplicate", '[[meshes]]', '[[materials]]\nname = "wall"\n\n[[meshes]]',
     ["[[materials]][1]", "'wall'", "twice"]),
    ("material-unknown", "diffuse = [0.5, 0.6, 0.7]", "difuse = [0.5, 0.6, 0.7]",
     ["[[materials]][0]", "unknown key 'difuse'", "diffuse"]),
    ("material-power", "diffuse = [0.5, 0.6, 0.7]", "diffuse = [0.5, 0.6, 0.7]\npower = -1",
     ["[[materials]][0]", "power", ">= 0"]),
    # meshes
    ("no-meshes", "[[meshes]]\n" + Q + 'material = "wall"\n', "", ["[[meshes]]"]),
    ("mesh-kind-missing", 'kind = "quad"\n', "", ["[[meshes]][0]", "'kind'"]),
    ("mesh-kind-unknown", 'kind = "quad"', 'kind = "sphere"',
     ["[[meshes]][0]", "'kind'", "quad, box, file", '"sphere"']),
    ("mesh-unknown-key", 'kind = "quad"', 'kind = "quad"\ninward = true',
     ["[[meshes]][0]", "unknown key 'inward'", "allowed: kind, center"]),
    ("mesh-file-missing", Q, 'kind = "file"\npath = "missing.obj"\n',
     ["[[meshes]][0]", "mesh file 'missing.obj' not found"]),
    ("mesh-file-no-path", Q, 'kind = "file"\n', ["[[meshes]][0]", "'path'"]),
    ("quad-zero-normal", "normal = [0.0, -1.0, 0.0]", "normal = [0.0, 0.0, 0.0]",
     ["[[meshes]][0]", "normal", "zero length"]),
    ("quad-up-parallel", "up = [0.0, 0.0, 1.0]", "up = [0.0, 3.0, 0.0]",
     ["[[meshes]][0]", "up", "parallel"]),
    ("quad-size", "size = [2.0, 2.0]", "size = [2.0, 0.0]", ["[[meshes]][0]", "size"]),
    ("quad-size-3", "size = [2.0, 2.0]", "size = [2.0, 2.0, 2.0]",
     ["[[meshes]][0]", "'size'", "list of 2 numbers"]),
    ("quad-subdivisions", "size = [2.0, 2.0]", "size = [2.0, 2.0]\nsubdivisions = 0",
     ["[[meshes]][0]", "'subdivisions'", "positive integer"]),
    ("box-size", Q, 'kind = "box"\nsize = [1.0, 2.0]\n', ["[[meshes]][0]", "'size'",
                                                          "list of 3 numbers"]),
    ("box-inward", Q, 'kind = "box"\ninward = 1\n', ["[[meshes]][0]", "'inward'",
                                                      "true or false"]),
    ("box-subdivisions", Q, 'kind = "box"\nsubdivisions = 2.5\n',
     ["[[meshes]][0]", "'subdivisions'", "positive integer"]),
    # lights
    ("light-unknown-key", "theta_deg = 20.0", "thetadeg = 20.0",
     ["[[lights]][0]", "unknown key 'thetadeg' (allowed: ", "did you mean 'theta_deg'?"]),
    ("light-type-missing", 'type = "spot"\n', "", ["[[lights]][0]", "'type'"]),
    ("light-type-unknown", 'type = "spot"', 'type = "area"',
     ["[[lights]][0]", "'type'", "directional, point, spot"]),
    ("light-missing-position", "position = [0.0, -1.0, 0.0]\n", "",
     ["[[lights]][0]", "missing required key 'position'"]),
    ("theta-gt-phi", "theta_deg = 20.0", "theta_deg = 50.0",
     ["[[lights]][0]", "theta_deg (50) must not exceed phi_deg (40)"]),
    ("theta-negative", "theta_deg = 20.0", "theta_deg = -1.0", ["[[lights]][0]", "theta_deg"]),
    ("phi-180", "phi_deg = 40.0", "phi_deg = 180.0", ["[[lights]][0]", "phi_deg", "180"]),
    ("falloff", "falloff = 1.0", "falloff = -1.0", ["[[lights]][0]", "falloff must be >= 0"]),
    ("attenuation-zero", "attenuation = [1.0, 0.0, 0.0]", "attenuation = [0.0, 0.0, 0.0]",
     ["[[lights]][0]", "attenuation must not be all zero"]),
    ("attenuation-negative", "attenuation = [1.0, 0.0, 0.0]", "attenuation = [1.0, -1.0, 0.0]",
     ["[[lights]][0]", "attenuation", ">= 0"]),
    ("attenuation-type", "attenuation = [1.0, 0.0, 0.0]", 'attenuation = "inverse square"',
     ["[[lights]][0]", "'attenuation'", "list of 3 numbers"]),
    ("direction-zero", "direction = [0.0, 1.0, 0.0]", "direction = [0.0, 0.0, 0.0]",
     ["[[lights]][0]", "direction has zero length"]),
    ("range-zero", "falloff = 1.0", "falloff = 1.0\nrange = 0.0",
     ["[[lights]][0]", "range must be > 0"]),
    ("range-string", "falloff = 1.0", 'falloff = 1.0\nrange = "far"',
     ["[[lights]][0]", "'range'", "number"]),
    ("light-colour-nan", "falloff = 1.0", "falloff = 1.0\ndiffuse = [1.0, nan, 1.0]",
     ["[[lights]][0]", "'diffuse'", "finite"]),
    ("directional-position", 'type = "spot"', 'type = "directional"',
     ["[[lights]][0]", "unknown key 'position'"]),
    ("lights-not-array", "[[lights]]", "[lights]", ["'lights'", "[[lights]]"]),
    # render
    ("model", 'model = "d3d9"', 'model = "d3d10"',
     ["[render]", "'model'", "d3d9, paper, opengl, gltf", '"d3d10"']),
    ("shading", 'shading = "vertex"', 'shading = "flat"', ["[render]", "'shading'",
                                                           "vertex, pixel"]),
    ("render-unknown", 'shading = "vertex"', 'shading = "vertex"\nblur = 1',
     ["[render]", "unknown key 'blur'"]),
    ("saturate-type", 'shading = "vertex"', 'shading = "vertex"\nsaturate = "yes"',
     ["[render]", "'saturate'", "true or false"]),
    ("sigma-type", 'shading = "vertex"', 'shading = "vertex"\nsigma = true',
     ["[render]", "'sigma'", "number"]),
    ("sigma-zero", 'shading = "vertex"', 'shading = "vertex"\nsigma = 0.0',
     ["[render]", "sigma"]),
    ("faces-per-pixel", 'shading = "vertex"', 'shading = "vertex"\nfaces_per_pixel = 0',
     ["[render]", "'faces_per_pixel'", "positive integer"]),
]


@pytest.mark.parametrize("old, new, expected", [c[1:] for c in ERRORS],
                         ids=[c[0] for c in ERRORS])
def test_errors(tmp_path, old, new, expected):
    message = load_error(write(tmp_path, edit(old, new)))
    assert "scene.toml" in message
    for fragment in expected:
        assert fragment in message, (fragment, message)


def test_missing_camera_section(tmp_path):
    message = load_error(write(tmp_path, BASE[BASE.index("[[materials]]"):]))
    assert "missing required section [camera]" in message


def test_camera_not_a_table(tmp_path):
    message = load_error(write(tmp_path, "camera = 3\n" + BASE[BASE.index("[[materials]]"):]))
    assert "[camera] must be a table" in message


def test_file_not_found(tmp_path):
    message = load_error(tmp_path / "scene.toml")
    assert message.endswith("scene.toml: file not found")


def test_syntax_error_quotes_tomllib(tmp_path):
    import tomllib

    text = "[camera]\neye = = [0.0]\n\n[render]\n"
    with pytest.raises(tomllib.TOMLDecodeError) as info:
        tomllib.loads(text)
    message = load_error(write(tmp_path, text))
    assert message.endswith(f"scene.toml: TOML syntax error: {info.value}")
    assert "line 2" in message


def test_scene_error_is_exported():
    assert issubclass(SceneError, ValueError)
    import difflight._scene_file as scene_module

    assert "SceneError" in scene_module.__all__
