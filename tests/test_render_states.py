"""D3D9 render states against Wine's conformance tests, and the states' own rules.

The expected colours are transcribed in ``wine_d3d9_cases.py`` from Wine's
``dlls/d3d9/tests/visual.c`` (functions ``test_specular_lighting``, ``lighting_test``,
``test_color_vertex``); that module names the commit. Every checked pixel lies on a vertex
(Wine's own layout), so the expected colour is the lit vertex colour: it is compared here
with :func:`difflight.shade_vertices` at that vertex, in Wine's view space (identity world,
view and projection: the eye at the origin looking along +z).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import wine_d3d9_cases as wine

import difflight as dl


def _rgb(colour: int) -> np.ndarray:
    return np.array([(colour >> 16) & 255, (colour >> 8) & 255, colour & 255])


def _bytes(colour) -> np.ndarray:
    return np.round(np.asarray(colour, np.float64) * 255.0).astype(int)


def _pixel_to_vertex(x: int, y: int, z: float) -> tuple:
    """Wine's 640x480 viewport with identity transforms: screen (x, y) -> (X, Y, z)."""
    return (x / 320.0 - 1.0, 1.0 - y / 240.0, z)


def _light(spec: dict):
    kind = spec["Type"]
    colours = dict(diffuse=spec["Diffuse"][:3], specular=spec["Specular"][:3],
                   ambient=spec["Ambient"][:3])
    if kind == "D3DLIGHT_DIRECTIONAL":
        return dl.DirectionalLight(spec["Direction"], **colours)
    att = (spec["Attenuation0"], spec["Attenuation1"], spec["Attenuation2"])
    if kind == "D3DLIGHT_POINT":
        return dl.PointLight(spec["Position"], attenuation=att, range=spec["Range"], **colours)
    return dl.SpotLight(spec["Position"], spec["Direction"], theta=spec["Theta"],
                        phi=spec["Phi"], falloff=spec["Falloff"], attenuation=att,
                        range=spec["Range"], **colours)


@pytest.mark.parametrize("case", wine.SPECULAR_TESTS, ids=lambda c: f"case{c['case']}")
def test_specular_lighting_matches_wine(case):
    grid, mat = wine.SPECULAR_GRID, wine.SPECULAR_MATERIAL
    expected = wine.SPECULAR_EXPECTED[case["expected"]]
    points = jnp.asarray([_pixel_to_vertex(x, y, grid["position_z"]) for x, y, _ in expected])
    normals = jnp.broadcast_to(jnp.asarray(grid["normal"]), points.shape)
    material = dl.Material(diffuse=mat["Diffuse"][:3], ambient=mat["Ambient"][:3],
                           specular=mat["Specular"][:3], emissive=mat["Emissive"][:3],
                           power=case["specular_power"])
    colour = dl.shade_vertices(points, normals, material, [_light(wine.SPECULAR_LIGHTS[
        case["light"]])], specular=True, eye=(0.0, 0.0, 0.0),
        local_viewer=case["local_viewer"], view_direction=(0.0, 0.0, 1.0),
        normalize_normals=False)  # D3D9's default; the normals are unit anyway
    got = _bytes(colour)
    want = np.stack([_rgb(c) for _, _, c in expected])
    assert np.all(np.abs(got - want) <= wine.SPECULAR_TOLERANCE), (got, want)


def test_local_viewer_changes_the_highlight():
    # Cases 0 and 1 differ only in D3DRS_LOCALVIEWER, and so do their expected tables.
    a, b = wine.SPECULAR_TESTS[0], wine.SPECULAR_TESTS[1]
    assert a["light"] == b["light"] and a["local_viewer"] != b["local_viewer"]
    assert wine.SPECULAR_EXPECTED[a["expected"]] != wine.SPECULAR_EXPECTED[b["expected"]]


def test_default_light_lights_the_quad_as_in_wine():
    # lighting_test part 2, identity world matrix: D3D9's default light (directional along
    # +z, white diffuse) on the quad with normal (0, 0, -1); the diffuse colour comes from the
    # vertex (D3DRS_COLORVERTEX with its default source COLOR1), blue.
    case = wine.LIGHTING_TEST["part2_cases"][0]
    assert case["world"] == "mat"
    quad = wine.LIGHTING_TEST["vertices_normal"][case["quad"]]
    points = jnp.asarray([p for p, _, _ in quad])
    normals = jnp.asarray([n for _, n, _ in quad])
    blue = _rgb(quad[0][2]) / 255.0
    colour = dl.shade_vertices(points, normals, dl.Material(diffuse=tuple(blue)),
                               [dl.DirectionalLight((0.0, 0.0, 1.0))],
                               normalize_normals=False)
    assert np.all(_bytes(colour) == _rgb(case["expected"]))


@pytest.mark.parametrize("case", [c for c in wine.COLOR_VERTEX_TESTS if c["case"] <= 5],
                         ids=lambda c: f"case{c['case']}")
def test_ambient_and_emissive_match_wine(case):
    # test_color_vertex with both vertex colours present (cases 0-5): no light, D3DRS_AMBIENT
    # white, so the colour is ambient source + emissive source, saturated. The sources map to
    # difflight's per-vertex material: COLOR1 is the vertex's diffuse colour (red), COLOR2 its
    # specular colour (green), MATERIAL the material's own; D3DRS_COLORVERTEX off means all
    # come from the material.
    state = wine.COLOR_VERTEX_STATE
    _, red, green = wine.COLOR_VERTEX_QUAD[0]
    sources = {"D3DMCS_COLOR1": _rgb(red) / 255.0, "D3DMCS_COLOR2": _rgb(green) / 255.0}
    own = {"ambient": state["material"]["Ambient"][:3],
           "emissive": state["material"]["Emissive"][:3]}
    pick = {k: own[k] if not case["color_vertex"] or case[k] == "D3DMCS_MATERIAL"
            else tuple(sources[case[k]]) for k in own}
    material = dl.Material(diffuse=(0.0,) * 3, ambient=pick["ambient"],
                           emissive=pick["emissive"])
    colour = dl.shade_vertices(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, -1.0]]), material,
                               [], global_ambient=_rgb(state["D3DRS_AMBIENT"]) / 255.0)
    assert np.all(np.abs(_bytes(colour[0]) - _rgb(case["result"])) <= state["tolerance"])


def test_diffuse_and_specular_are_saturated_separately():
    # saturate(saturate(D) + saturate(S)): a negative light colour darkens the diffuse part
    # only; one shared clamp would let it cancel the highlight (0.5 off here).
    light = dl.PointLight((0.0, 0.0, -1.0), diffuse=(-1.0, -1.0, -1.0),
                          specular=(0.5, 0.5, 0.5))
    material = dl.Material(diffuse=(1.0,) * 3, specular=(1.0,) * 3, power=1.0)
    args = (jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, -1.0]]), material, [light])
    kw = dict(specular=True, eye=(0.0, 0.0, -2.0))
    np.testing.assert_allclose(dl.shade_vertices(*args, **kw), 0.5, atol=1e-12)
    np.testing.assert_allclose(dl.shade_vertices(*args, saturate=False, **kw), -0.5,
                               atol=1e-12)
    # Both parts over 1: each clamps to 1, and so does their sum.
    bright = dl.PointLight((0.0, 0.0, -1.0), diffuse=(3.0,) * 3, specular=(3.0,) * 3)
    np.testing.assert_allclose(dl.shade_vertices(*args[:3], [bright], **kw), 1.0, atol=1e-12)


@pytest.mark.parametrize("length", [0.5, 2.0])
def test_normalize_normals(length):
    light = dl.DirectionalLight((0.0, 0.0, 1.0))
    material = dl.Material(diffuse=(0.4,) * 3)
    normal = jnp.asarray([[0.0, 0.0, -length]])
    kw = dict(saturate=False)
    plain = dl.shade_vertices(jnp.zeros((1, 3)), normal, material, [light],
                              normalize_normals=False, **kw)
    unit = dl.shade_vertices(jnp.zeros((1, 3)), normal, material, [light], **kw)
    np.testing.assert_allclose(plain, 0.4 * length, atol=1e-12)  # N.L scaled by |N|
    np.testing.assert_allclose(unit, 0.4, atol=1e-12)


def test_non_local_viewer_needs_the_view_direction():
    with pytest.raises(ValueError, match="view_direction"):
        dl.shade_vertices(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, -1.0]]), dl.Material(),
                          [dl.DirectionalLight((0.0, 0.0, 1.0))], specular=True,
                          local_viewer=False)


def test_render_states_reach_the_renderer(tmp_path):
    # [render] normalize_normals / local_viewer from a scene file, and render's camera axis.
    text = open("data/demo_scene.toml").read().replace("width = 256", "width = 24").replace(
        "height = 256", "height = 24").replace("subdivisions = 64", "subdivisions = 4")
    base = tmp_path / "s.toml"
    assert text.count("[render]") == 1
    base.write_text(text.replace("[render]", "[render]\nspecular = true"))
    far = tmp_path / "far.toml"
    far.write_text(text.replace("[render]", "[render]\nspecular = true\nlocal_viewer = false\n"
                                "normalize_normals = false"))
    a, b = dl.load_scene(str(base)), dl.load_scene(str(far))
    assert (a.local_viewer, a.normalize_normals) == (True, True)
    assert (b.local_viewer, b.normalize_normals) == (False, False)
    lights = [dl.SpotLight((0.4, -1.0, 0.3), (0.0, 1.0, 0.0), specular=(1.0,) * 3,
                           theta=math.radians(40), phi=math.radians(80))]
    mat = dl.Material(diffuse=(0.3,) * 3, specular=(1.0,) * 3, power=8.0)
    a, b = (dl.Scene(camera=s.camera, mesh=dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 4,
                                                    mat),
                     lights=tuple(lights), global_ambient=jnp.zeros(3), background=jnp.zeros(3),
                     specular=True, local_viewer=s.local_viewer) for s in (a, b))
    ia, ib = np.asarray(dl.render(a)), np.asarray(dl.render(b))
    assert np.abs(ia - ib).max() > 0.01  # the highlight moved
    # The non-local viewer is the camera's forward axis: the same image as shade_vertices
    # with view_direction = -rotation[2] at the vertices (pixel shading, hard edges).
    mesh = b.mesh
    ref = dl.shade_vertices(mesh.vertices, mesh.normals, mesh.material, lights, specular=True,
                            local_viewer=False, view_direction=-b.camera.rotation[2])
    frags = dl.rasterize_scene(b)
    np.testing.assert_allclose(dl.render(b, fragments=frags),
                               dl.blend(frags, dl.interpolate(frags, mesh.faces, ref)),
                               atol=1e-12)
