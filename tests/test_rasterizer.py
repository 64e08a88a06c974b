"""Tiled rasterizer against the naive dense reference (values and gradients), plus its
contracts: weights sum to one, overflow is reported, barycentrics are perspective-correct."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from naive_raster import interior_edges, naive_render_colours

import difflight as dl

jax.config.update("jax_enable_x64", True)


def _scene_geometry():
    """A tilted wall with a box in front of it (occlusion, depth ordering, silhouettes)."""
    wall = dl.quad((0.0, 0.3, 0.0), (0.3, -1.0, 0.1), (0.0, 0.0, 1.0), (2.4, 2.0), 6)
    cube = dl.box((0.25, -0.4, -0.1), (0.5, 0.4, 0.6), 1)
    mesh = dl.merge_meshes([wall, cube])
    cam = dl.Camera.look_at((0.4, -3.0, 0.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 45.0, "x",
                            28, 21)
    return mesh, cam


def _tiled_colours(verts, faces, cam, colours, settings, partners=None):
    frags = dl.rasterize(verts, faces, cam, settings, partners=partners)
    return dl.blend(frags, dl.interpolate(frags, faces, colours), jnp.array([0.1, 0.2, 0.3]))


@pytest.fixture(scope="module")
def geometry():
    mesh, cam = _scene_geometry()
    rng = np.random.default_rng(0)
    colours = jnp.asarray(rng.uniform(0.0, 1.0, (mesh.num_vertices, 3)))
    return mesh, cam, colours


@pytest.mark.parametrize("sigma", [1e-4, 1e-3])
def test_soft_values_match_dense(geometry, sigma):
    mesh, cam, colours = geometry
    settings = dl.RasterSettings(sigma=sigma, gamma=1e-2, faces_per_pixel=24, tile_size=8)
    tiled = _tiled_colours(mesh.vertices, mesh.faces, cam, colours, settings)
    dense = naive_render_colours(mesh.vertices, mesh.faces, cam, colours, (0.1, 0.2, 0.3),
                                 sigma=sigma, gamma=1e-2)
    # Same arithmetic in a different order, float64: agreement to ~1e-12.
    np.testing.assert_allclose(tiled, dense, atol=1e-10)


def test_hard_values_match_dense(geometry):
    mesh, cam, colours = geometry
    settings = dl.RasterSettings(hard=True, faces_per_pixel=4, tile_size=4)
    tiled = _tiled_colours(mesh.vertices, mesh.faces, cam, colours, settings)
    dense = naive_render_colours(mesh.vertices, mesh.faces, cam, colours, (0.1, 0.2, 0.3),
                                 hard=True)
    np.testing.assert_allclose(tiled, dense, atol=1e-10)
    # The box occludes part of the wall and the background shows at the corners.
    assert np.any(np.all(np.asarray(tiled) == [0.1, 0.2, 0.3], axis=-1))


def test_gradients_wrt_vertices_match_dense(geometry):
    mesh, cam, colours = geometry
    sigma, gamma = 3e-4, 1e-2
    settings = dl.plan_raster(mesh.vertices, mesh.faces, cam,
                              dl.RasterSettings(sigma=sigma, gamma=gamma, faces_per_pixel=24))
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(cam.height, cam.width, 3)))

    def loss_tiled(v):
        return jnp.sum(weights * _tiled_colours(v, mesh.faces, cam, colours, settings))

    interior = interior_edges(mesh.vertices, mesh.faces, cam)  # discrete, no gradient
    assert interior.sum() > 0.5 * interior.size  # the wall's and the box's shared edges

    def loss_dense(v):
        img = naive_render_colours(v, mesh.faces, cam, colours, (0.1, 0.2, 0.3), sigma=sigma,
                                   gamma=gamma, interior=interior)
        return jnp.sum(weights * img)

    g_tiled = jax.jit(jax.grad(loss_tiled))(mesh.vertices)
    g_dense = jax.grad(loss_dense)(mesh.vertices)
    assert np.all(np.isfinite(g_tiled))
    assert np.abs(g_dense).max() > 1.0  # the test has something to compare
    np.testing.assert_allclose(g_tiled, g_dense, atol=1e-8 * np.abs(g_dense).max())


def test_vertex_gradient_matches_finite_differences(geometry):
    mesh, cam, colours = geometry
    settings = dl.plan_raster(mesh.vertices, mesh.faces, cam,
                              dl.RasterSettings(sigma=3e-4, gamma=1e-2, faces_per_pixel=24))
    weights = jnp.asarray(np.random.default_rng(2).normal(size=(cam.height, cam.width, 3)))

    def loss(v):  # the mesh's own topology, so that a moved vertex does not tear it
        return jnp.sum(weights * _tiled_colours(v, mesh.faces, cam, colours, settings,
                                                mesh.partners))

    g = jax.grad(loss)(mesh.vertices)
    # Central differences on a few box vertices (silhouette) along x; h small enough that
    # the discrete face selection does not change, float64 so truncation dominates (~h^2).
    f = jax.jit(loss)
    base = np.asarray(mesh.vertices)
    h = 1e-6
    for vi in (mesh.num_vertices - 1, mesh.num_vertices - 10, 5):
        for axis in range(3):
            plus, minus = base.copy(), base.copy()
            plus[vi, axis] += h
            minus[vi, axis] -= h
            fd = (float(f(jnp.asarray(plus))) - float(f(jnp.asarray(minus)))) / (2 * h)
            assert abs(fd - float(g[vi, axis])) <= 1e-5 * max(1.0, abs(fd)), (vi, axis)


def test_weights_partition_unity(geometry):
    mesh, cam, _ = geometry
    frags = dl.rasterize(mesh.vertices, mesh.faces, cam, dl.RasterSettings(sigma=1e-4))
    total = frags.weights.sum(-1) + frags.background
    np.testing.assert_allclose(total, 1.0, atol=1e-12)
    assert frags.pix_to_face.shape == (cam.height, cam.width, 8)
    assert int(frags.overflow) == 0
    assert np.all(np.asarray(frags.weights)[np.asarray(frags.pix_to_face) < 0] == 0)


def test_overflow_is_reported(geometry):
    mesh, cam, _ = geometry
    settings = dl.RasterSettings(sigma=1e-4, max_faces_per_tile=2, max_tile_pairs=4096)
    with pytest.warns(dl.RasterOverflowWarning, match="exceeded the bin capacity"):
        frags = dl.rasterize(mesh.vertices, mesh.faces, cam, settings)
    assert int(frags.overflow) > 0
    settings = dl.RasterSettings(sigma=1e-4, max_faces_per_tile=64, max_tile_pairs=8)
    with pytest.warns(dl.RasterOverflowWarning):
        frags = dl.rasterize(mesh.vertices, mesh.faces, cam, settings)
    assert int(frags.overflow) > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert int(dl.rasterize(mesh.vertices, mesh.faces, cam).overflow) == 0


def test_barycentrics_are_perspective_correct():
    # A strongly slanted wall: interpolated world positions must lie on the pixel's ray.
    wall = dl.quad((0.0, 0.0, 0.0), (0.8, -1.0, 0.0), (0.0, 0.0, 1.0), (2.0, 2.0), 1)
    cam = dl.Camera.look_at((0.0, -2.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 60.0, "x",
                            16, 16)
    frags = dl.rasterize(wall.vertices, wall.faces, cam, dl.RasterSettings(hard=True))
    pos = dl.interpolate(frags, wall.faces, wall.vertices)[..., 0, :]
    covered = np.asarray(frags.pix_to_face[..., 0] >= 0)
    assert covered.sum() > 50
    uv, _ = cam.project(pos)
    jj, ii = np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5, indexing="xy")
    np.testing.assert_allclose(np.asarray(uv)[covered], np.stack([jj, ii], -1)[covered],
                               atol=1e-9)
    # Screen-space (affine) interpolation would miss by many pixels on this slant.


def test_cached_equals_uncached_render():
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", 32, 32)
    mesh = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 16, dl.Material(diffuse=(0.7,) * 3))
    light = dl.SpotLight((0, -1.2, 0), (0, 1, 0), theta=0.4, phi=0.8)
    scene = dl.plan_scene(dl.Scene(camera=cam, mesh=mesh, lights=(light,),
                                   global_ambient=jnp.zeros(3), background=jnp.zeros(3)))
    frags = dl.rasterize_scene(scene)
    assert frags.pix_to_face.shape[-1] < 8  # compaction dropped always-empty slots
    for shading in ("vertex", "pixel"):
        a = dl.render(scene, shading=shading)
        b = dl.render(scene, shading=shading, fragments=frags)
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_faces_behind_camera_are_culled():
    wall = dl.quad((0.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (2.0, 2.0), 2)
    cam = dl.Camera.look_at((0.0, 1.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 1.0), 60.0, "x", 8, 8)
    frags = dl.rasterize(wall.vertices, wall.faces, cam)
    assert np.all(np.asarray(frags.pix_to_face) == -1)
    np.testing.assert_allclose(frags.background, 1.0)


def test_float32_matches_float64(geometry):
    mesh, cam, colours = geometry
    settings = dl.RasterSettings(sigma=1e-4, gamma=1e-2, faces_per_pixel=24)
    ref = _tiled_colours(mesh.vertices, mesh.faces, cam, colours, settings)
    cam32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), cam)
    low = _tiled_colours(mesh.vertices.astype(jnp.float32), mesh.faces, cam32,
                         colours.astype(jnp.float32), settings)
    assert low.dtype == jnp.float32
    # float32 rounding of pixel coordinates (~1e-6 px) through a sigmoid of slope 1/sigma.
    np.testing.assert_allclose(low, ref, atol=2e-3)
