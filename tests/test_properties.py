"""Property tests (hypothesis) over random valid lights, materials, cameras and meshes:
finite values and gradients, linearity in light colour, invariance under rigid motions of the
whole scene, and the tiled rasterizer against the dense reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from naive_raster import naive_render_colours

import difflight as dl

# Fixed capacities: every example reuses the same compiled code.
RASTER = dl.RasterSettings(sigma=1e-4, gamma=1e-2, faces_per_pixel=12, max_faces_per_tile=64,
                           max_tile_pairs=8192)
SETTINGS = dict(max_examples=12, deadline=None)

unit = st.floats(-1.0, 1.0)
vec3 = st.tuples(unit, unit, unit)
colour = st.tuples(*[st.floats(0.0, 1.0)] * 3)


@st.composite
def spot_lights(draw):
    phi = draw(st.floats(0.05, math.pi - 0.05))
    theta = draw(st.floats(0.0, 1.0)) * phi
    pos = (draw(st.floats(-0.5, 0.5)), draw(st.floats(-2.0, -0.3)), draw(st.floats(-0.5, 0.5)))
    d = np.array([draw(st.floats(-0.4, 0.4)), 1.0, draw(st.floats(-0.4, 0.4))])
    att = np.array(draw(st.tuples(*[st.floats(0.0, 2.0)] * 3)))
    att[draw(st.integers(0, 2))] += 0.1  # never all zero
    return dl.SpotLight(pos, d, diffuse=draw(colour), ambient=draw(colour), theta=theta,
                        phi=phi, falloff=draw(st.floats(0.0, 4.0)), attenuation=att)


@st.composite
def scenes(draw):
    light = draw(spot_lights())
    mat = dl.Material(diffuse=draw(colour), ambient=draw(colour), emissive=draw(colour))
    n = np.array([draw(st.floats(-0.5, 0.5)), -1.0, draw(st.floats(-0.5, 0.5))])
    wall = dl.quad((0, 0, 0), n, (0, 0, 1), (2.5, 2.5), 6, mat)
    eye = (draw(st.floats(-1, 1)), -3.0 + draw(st.floats(-0.5, 0.5)), draw(st.floats(-1, 1)))
    cam = dl.Camera.look_at(eye, (0, 0, 0), (0, 0, 1), draw(st.floats(30, 70)), "x", 12, 10)
    return dl.Scene(camera=cam, mesh=wall, lights=(light,), global_ambient=jnp.array(
        draw(colour)) * 0.1, background=jnp.zeros(3), saturate=False, raster=RASTER)


def _params(light):
    return (light.position, light.direction, light.diffuse, light.ambient, light.theta,
            light.phi, light.falloff, light.attenuation)


def _with(light, p):
    return dl.SpotLight(*p[:2], diffuse=p[2], ambient=p[3], theta=p[4], phi=p[5],
                        falloff=p[6], attenuation=p[7])


@given(scenes(), st.sampled_from(["d3d9", "paper", "opengl", "gltf"]),
       st.sampled_from(["vertex", "pixel"]))
@settings(**SETTINGS)
def test_values_and_gradients_finite(scene, model, shading):
    light = scene.lights[0]

    def loss(p):
        return jnp.sum(dl.render(scene, _with(light, p), model=model, shading=shading) ** 2)

    value, grads = jax.value_and_grad(loss)(_params(light))
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


@given(scenes(), st.floats(0.1, 5.0), st.sampled_from(["d3d9", "paper"]))
@settings(**SETTINGS)
def test_linear_in_light_colour_without_saturate(scene, k, model):
    light = scene.lights[0]
    scaled = dl.SpotLight(light.position, light.direction, diffuse=k * light.diffuse,
                          ambient=k * light.ambient, theta=light.theta, phi=light.phi,
                          falloff=light.falloff, attenuation=light.attenuation)
    dark = dl.SpotLight(light.position, light.direction, diffuse=0 * light.diffuse,
                        ambient=0 * light.ambient, theta=light.theta, phi=light.phi,
                        falloff=light.falloff, attenuation=light.attenuation)
    base = dl.render(scene, dark, model=model)
    a = dl.render(scene, scaled, model=model) - base
    b = k * (dl.render(scene, light, model=model) - base)
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@given(scenes(), st.integers(0, 2**31 - 1), st.sampled_from(["vertex", "pixel"]))
@settings(**SETTINGS)
def test_rigid_motion_of_the_whole_scene_leaves_the_image(scene, seed, shading):
    rng = np.random.default_rng(seed)
    R, t = _rotation(rng), rng.normal(size=3)
    move = lambda p: np.asarray(p) @ R.T + t  # noqa: E731
    cam = scene.camera
    # Recover look-at inputs of the camera: eye, a point ahead, its up axis.
    eye = np.asarray(cam.eye)
    ahead = eye - np.asarray(cam.rotation[2])
    up = np.asarray(cam.rotation[1])
    fov = 2 * math.degrees(math.atan(cam.width / 2 / float(cam.focal)))
    cam2 = dl.Camera.look_at(move(eye), move(ahead), up @ R.T, fov, "x", cam.width,
                             cam.height)
    mesh = scene.mesh
    mesh2 = dl.Mesh(vertices=jnp.asarray(move(mesh.vertices)),
                    normals=jnp.asarray(np.asarray(mesh.normals) @ R.T), faces=mesh.faces,
                    material=mesh.material)
    lt = scene.lights[0]
    light2 = dl.SpotLight(move(lt.position), np.asarray(lt.direction) @ R.T, lt.diffuse,
                          lt.ambient, lt.theta, lt.phi, lt.falloff, lt.attenuation)
    scene2 = dl.Scene(camera=cam2, mesh=mesh2, lights=(light2,),
                      global_ambient=scene.global_ambient, background=scene.background,
                      saturate=False, raster=RASTER)
    a = dl.render(scene, shading=shading)
    b = dl.render(scene2, shading=shading)
    # float64; pixel positions move by ~1e-12 px, through a sigmoid of slope 1/sigma.
    np.testing.assert_allclose(a, b, atol=1e-7)


@given(st.integers(0, 2**31 - 1), st.integers(1, 6))
@settings(**SETTINGS)
def test_tiled_matches_dense_on_random_triangles(seed, n):
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-1.0, 1.0, (3 * n, 3)) * np.array([1.0, 0.6, 1.0])
    faces = np.arange(3 * n).reshape(n, 3)
    # Keep triangles reasonably shaped (no slivers at the edge of float precision).
    area = np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                                   verts[faces[:, 2]] - verts[faces[:, 0]]), axis=-1)
    faces = faces[area > 1e-3]
    if len(faces) == 0:
        return
    # Padded to 6 faces with triangles far outside the view (both renderers must ignore
    # them): one face count, so one compiled program for every example (the suite is bound
    # by compile time).
    off = np.array([[50.0, 0.0, 0.0], [50.5, 0.0, 0.0], [50.0, 0.0, 0.5]])
    verts = np.concatenate([verts] + [off] * (6 - len(faces)))
    faces = np.concatenate([faces, 3 * n + np.arange(3 * (6 - len(faces))).reshape(-1, 3)])
    cam = dl.Camera.look_at((0.2, -3, 0.1), (0, 0, 0), (0, 0, 1), 50.0, "x", 14, 11)
    colours = jnp.asarray(rng.uniform(0, 1, (len(verts), 3)))
    frags = dl.rasterize(jnp.asarray(verts), jnp.asarray(faces), cam,
                         dl.RasterSettings(sigma=1e-3, gamma=1e-2, faces_per_pixel=8,
                                           max_faces_per_tile=64, max_tile_pairs=8192))
    tiled = dl.blend(frags, dl.interpolate(frags, jnp.asarray(faces), colours))
    dense = naive_render_colours(jnp.asarray(verts), jnp.asarray(faces), cam, colours,
                                 (0.0, 0.0, 0.0), sigma=1e-3, gamma=1e-2)
    np.testing.assert_allclose(tiled, dense, atol=1e-9)
