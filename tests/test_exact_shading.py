"""Default renders against the exact image: an independent float64 numpy evaluation of the
D3D9 formula at the surface point each pixel centre's ray hits (reference section 1).

Nothing here comes from difflight but the camera's pose: the rays are built from the pixel
grid (centres at +0.5, row 0 at the top, pinhole), intersected with the wall's plane or the
room's box, and lit by a spot with a sharp cone edge, close to the surface. Before the
rasterizer stopped blending faces across their shared edges, per-pixel shading was up to 20%
off (p99 5%) in a band along the cone's edge; the bound is p99 <= 1e-4 in float32.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

LIGHT = dict(diffuse=(1.0, 0.9, 0.8), ambient=(0.05, 0.05, 0.05), theta=math.radians(30),
             phi=math.radians(34), falloff=1.5, attenuation=(0.3, 0.4, 0.5))
DIFFUSE, AMBIENT, GLOBAL = np.array([0.7, 0.6, 0.5]), np.array([0.2, 0.2, 0.2]), 0.02


def _float32(tree):
    return jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if isinstance(x, jax.Array)
        and jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _rays(cam):
    """World-space ray origin and (unnormalised) directions through the pixel centres."""
    h, w, f = cam.height, cam.width, float(cam.focal)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5, indexing="xy")
    d_cam = np.stack([(jj - w / 2) / f, -(ii - h / 2) / f, -np.ones_like(jj)], -1)
    return np.asarray(cam.eye, np.float64), d_cam @ np.asarray(cam.rotation, np.float64)


def _d3d9(points, normals, pos, axis, cone):
    """D3D9 fixed-function colour (section 1 of the reference), float64, saturated."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    to_light = np.asarray(pos, np.float64) - points
    d = np.linalg.norm(to_light, axis=-1, keepdims=True)
    to_light = to_light / d
    a0, a1, a2 = LIGHT["attenuation"]
    atten = 1.0 / (a0 + a1 * d + a2 * d * d)
    rho = np.sum(-to_light * axis, -1, keepdims=True)
    c_theta, c_phi = math.cos(cone[0] / 2), math.cos(cone[1] / 2)
    ramp = np.clip((rho - c_phi) / (c_theta - c_phi), 0.0, 1.0) ** LIGHT["falloff"]
    spot = np.where(rho > c_theta, 1.0, np.where(rho <= c_phi, 0.0, ramp))
    lambert = np.maximum(np.sum(normals * to_light, -1, keepdims=True), 0.0)
    colour = AMBIENT * GLOBAL + atten * spot * (AMBIENT * np.asarray(LIGHT["ambient"])
                                                + DIFFUSE * np.asarray(LIGHT["diffuse"])
                                                * lambert)
    return np.clip(colour, 0.0, 1.0)


def _wall_case():
    """A frontal-ish wall y = 0, 3 x 3, 16 x 16 cells, spot 1.0 in front of it."""
    cam = dl.Camera.look_at((0.3, -2.2, 0.2), (0, 0, 0), (0, 0, 1), 60.0, "x", 96, 96)
    mesh = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 16,
                   dl.Material(diffuse=tuple(DIFFUSE), ambient=tuple(AMBIENT)))
    pos, axis = (0.1, -1.0, 0.05), (-0.05, 1.0, 0.02)
    eye, d = _rays(cam)
    t = -eye[1] / d[..., 1]
    hit = eye + t[..., None] * d
    # Fully covered: the hit lies on the wall, 0.1 (more than 2 pixels) from its border.
    full = (np.abs(hit[..., 0]) < 1.4) & (np.abs(hit[..., 2]) < 1.4) & (t > 0)
    normals = np.broadcast_to([0.0, -1.0, 0.0], hit.shape)
    return cam, mesh, (pos, axis, LIGHT["theta"], LIGHT["phi"]), hit, normals, full


def _room_case(samples: int = 1):
    """Inside a 4 x 4 x 3 box room (8 x 8 cells a side), a spot aimed into a corner so that
    the cone's edge crosses the creases between walls, floor and ceiling. The rays, hits and
    normals are those of ``samples`` x ``samples`` sub-pixels per pixel."""
    lo, hi = np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 3.0])
    cam = dl.Camera.look_at((-1.2, -1.5, 1.4), (2.0, 2.0, 2.0), (0, 0, 1), 60.0, "x", 80, 64)
    mesh = dl.box(tuple((lo + hi) / 2), tuple(hi - lo), 8,
                  dl.Material(diffuse=tuple(DIFFUSE), ambient=tuple(AMBIENT)), inward=True)
    pos, axis = (0.6, 0.8, 1.5), (1.0, 1.0, 0.35)
    eye, d = _rays(cam.subsampled(samples))
    bound = np.where(d > 0, hi, lo)
    t_axis = (bound - eye) / d
    k = np.argmin(t_axis, -1)
    t = np.take_along_axis(t_axis, k[..., None], -1)
    hit = eye + t * d
    normals = -np.sign(np.take_along_axis(d, k[..., None], -1)) * np.eye(3)[k]
    full = np.ones(k.shape, bool)  # a closed room: no silhouettes
    return cam, mesh, (pos, axis, math.radians(60), math.radians(66)), hit, normals, full


@pytest.mark.parametrize("case", [_wall_case, _room_case], ids=["wall", "room"])
def test_default_pixel_render_is_exact(case):
    cam, mesh, (pos, axis, theta, phi), hit, normals, full = case()
    light = dl.SpotLight(pos, axis, **dict(LIGHT, theta=theta, phi=phi))
    scene = _float32(dl.Scene(camera=cam, mesh=mesh, lights=(light,),
                              global_ambient=jnp.full(3, GLOBAL), background=jnp.zeros(3)))
    image = np.asarray(dl.render(scene, shading="pixel"), np.float64)  # default RasterSettings
    assert scene.mesh.vertices.dtype == jnp.float32
    exact = _d3d9(hit, normals, pos, axis, (theta, phi))
    lit = full & (exact.max(-1) > 0.05)
    # The test has a sharp cone edge to get wrong: many lit pixels in its penumbra.
    to_hit = hit - np.asarray(pos)
    rho = np.sum(to_hit * np.asarray(axis), -1) / (np.linalg.norm(to_hit, axis=-1)
                                                   * np.linalg.norm(axis))
    penumbra = lit & (rho < math.cos(theta / 2)) & (rho > math.cos(phi / 2))
    assert lit.sum() > 300 and penumbra.sum() > 40
    rel = (np.abs(image - exact) / np.maximum(exact, 1e-3)).max(-1)[lit]
    assert np.percentile(rel, 99) <= 1e-4, (np.percentile(rel, 99), rel.max())


def test_float32_grid_wall_has_no_holes():
    """A frontal grid wall puts pixel centres exactly on the faces' shared diagonals; in
    float32 both faces' barycentric tests can round such a pixel to outside. The shared edge's
    line, computed from the same numbers for both faces, gives it to exactly one face."""
    jax.config.update("jax_enable_x64", True)
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", 64, 64)
    wall = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 16, dl.Material(diffuse=(0.7,) * 3))
    light = dl.SpotLight((0, -1.2, 0), (0, 1, 0), theta=0.4, phi=0.9)
    scene = dl.Scene(camera=cam, mesh=wall, lights=(light,), global_ambient=jnp.zeros(3),
                     background=jnp.zeros(3))
    low = _float32(scene)
    for hard in (False, True):
        raster = dl.RasterSettings(hard=hard)
        a = dl.render(dl.Scene(**{**vars(scene), "raster": raster}))
        b = dl.render(dl.Scene(**{**vars(low), "raster": raster}))
        frags = dl.rasterize(low.mesh.vertices, low.mesh.faces, low.camera, raster,
                             partners=low.mesh.partners)
        assert float(frags.background.max()) < 1e-6  # the wall fills the view: no holes
        np.testing.assert_allclose(np.asarray(b, np.float64), a, atol=1e-5)
