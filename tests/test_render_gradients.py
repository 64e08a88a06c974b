"""Gradients of a rendered-image loss with respect to every spot-light parameter, against
float64 central finite differences, for both shading modes and all four lighting models.

The scene is a 3 x 3 wall (12 x 12 cells, 169 vertices) seen frontally by a 24 x 24 camera,
lit by one spot light (position (0.1, -1.5, 0.07), theta 29 deg, phi 70 deg, falloff 1.3,
attenuation (0.5, 0.3, 0.4)) whose penumbra covers about 50 vertices, so that theta, phi and
falloff all receive gradient. ``saturate=False`` keeps the final clamp from hiding gradients.
The loss is ``sum(image * W)`` with fixed random weights ``W``.

Finite differences: central, step ``H = 1e-6`` on every parameter, float64. Error budget per
derivative: truncation ``H^2/6 |L'''|`` plus round-off ``~ eps |L| / H`` (``|L|`` ~ 1e2, so
~2e-8; measured worst case 6e-8). The spot factors have kinks and, for falloff < 2,
unbounded third derivatives at the cone edges, so the light is placed such that no vertex and
no pixel sample (weight > 0) lies within 1e-4 in ``rho`` of a cone edge (checked in
``test_penumbra_is_sampled``); with position (0.1, -1.5, 0.05) and theta 30 deg a pixel sample
sits 1e-5 from the outer edge and the truncation error grows to 6e-6. The check is
``|grad - fd| <= RTOL |grad| + ATOL`` with ``RTOL = 1e-6`` and ``ATOL = 5e-7``: about 10x the
measured worst error, and six or more digits below the gradients (0.1 to 150).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

H = 1e-6
RTOL = 1e-6
ATOL = 5e-7

PARAM_NAMES = ("pos_x", "pos_y", "pos_z", "dir_x", "dir_y", "dir_z",
               "diffuse_r", "diffuse_g", "diffuse_b", "ambient_r", "ambient_g", "ambient_b",
               "theta", "phi", "falloff", "a0", "a1", "a2")
P0 = np.array([0.1, -1.5, 0.07, 0.05, 1.0, 0.02, 0.9, 0.8, 1.0, 0.1, 0.1, 0.1,
               math.radians(29.0), math.radians(70.0), 1.3, 0.5, 0.3, 0.4])
THETA, PHI, FALLOFF = (PARAM_NAMES.index(n) for n in ("theta", "phi", "falloff"))
# Parameters whose gradient must be exactly zero: those the model ignores (theta in opengl,
# falloff in gltf), and the OpenGL cutoff phi, which acts only through the hard cone edge
# (the factor is rho^F inside and 0 outside), so it has zero derivative almost everywhere.
ZERO_GRADIENT = {"opengl": (THETA, PHI), "gltf": (FALLOFF,)}


def light_from(p):
    """The spot light of the (18,) parameter vector ``p`` (order: PARAM_NAMES)."""
    return dl.SpotLight(position=p[0:3], direction=p[3:6], diffuse=p[6:9], ambient=p[9:12],
                        theta=p[12], phi=p[13], falloff=p[14], attenuation=p[15:18])


@pytest.fixture(scope="module")
def setup():
    material = dl.Material(diffuse=(0.7, 0.7, 0.7), ambient=(0.2, 0.2, 0.2))
    camera = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", 24, 24)
    mesh = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 12, material)
    scene = dl.Scene(camera=camera, mesh=mesh, lights=(light_from(P0),),
                     global_ambient=jnp.zeros(3), background=jnp.zeros(3))
    scene = dl.plan_scene(scene)
    frags = dl.rasterize_scene(scene)
    weights = jnp.asarray(np.random.default_rng(0).uniform(0.0, 1.0, (24, 24, 3)))
    return scene, frags, weights


def _loss(p, scene, frags, weights, model, shading):
    # frags=None: render() rasterizes inside the differentiated function (the uncached path).
    image = dl.render(scene, light_from(p), model=model, shading=shading, fragments=frags,
                      saturate=False)
    return jnp.sum(image * weights)


# One compiled function per (model, shading, cached or not): the gradient and all 18 central
# differences (the 36 perturbed losses are one vmapped evaluation).
@functools.partial(jax.jit, static_argnames=("model", "shading"))
def _grad_and_fd(p, scene, frags, weights, *, model, shading):
    def loss(q):
        return _loss(q, scene, frags, weights, model, shading)

    grad = jax.grad(loss)(p)
    steps = H * jnp.eye(p.shape[0])
    fd = (jax.vmap(loss)(p + steps) - jax.vmap(loss)(p - steps)) / (2 * H)
    return grad, fd


def _assert_grads_match(grad, fd, model, label):
    grad, fd = np.asarray(grad), np.asarray(fd)
    assert np.all(np.isfinite(grad)), f"{label}: non-finite gradient {grad}"
    for i in ZERO_GRADIENT.get(model, ()):
        assert grad[i] == 0.0, f"{label}: {PARAM_NAMES[i]} gradient {grad[i]} should be 0"
    bad = np.abs(grad - fd) > RTOL * np.abs(grad) + ATOL
    assert not np.any(bad), "\n".join(
        f"{label} {PARAM_NAMES[i]}: autodiff {grad[i]:.12g} vs central difference {fd[i]:.12g}"
        for i in np.flatnonzero(bad))


def test_penumbra_is_sampled(setup):
    """The checks below are only meaningful if theta/phi/falloff get gradient from many
    vertices, and if no vertex sits at a kink of the spot factor (where the finite
    difference would be wrong by O(1))."""
    scene, frags, _ = setup
    axis = P0[3:6] / np.linalg.norm(P0[3:6])
    c_theta, c_phi = math.cos(P0[THETA] / 2), math.cos(P0[PHI] / 2)

    def rho_of(points):
        offset = np.asarray(points).reshape(-1, 3) - P0[0:3]
        return offset @ axis / np.linalg.norm(offset, axis=1)

    rho = rho_of(scene.mesh.vertices)
    assert np.sum((rho > c_phi) & (rho <= c_theta)) >= 40
    assert np.sum(rho > c_theta) >= 4
    # Per-pixel shading lights the interpolated surface points of every slot with weight > 0.
    samples = dl.interpolate(frags, scene.mesh.faces, scene.mesh.vertices)
    rho_pix = rho_of(np.asarray(samples)[np.asarray(frags.weights) > 0])
    for r in (rho, rho_pix):
        assert np.min(np.abs(r - c_theta)) > 1e-4 and np.min(np.abs(r - c_phi)) > 1e-4


# Every model in vertex (Gouraud) mode; per-pixel lighting for d3d9 and the paper's model
# (the models differ only in spot_factor, which the vertex-mode cases already cover).
@pytest.mark.parametrize("model, shading", [(m, "vertex") for m in dl.MODELS]
                         + [("d3d9", "pixel"), ("paper", "pixel")])
def test_cached_fragments_gradients(setup, model, shading):
    scene, frags, weights = setup
    grad, fd = _grad_and_fd(jnp.asarray(P0), scene, frags, weights, model=model,
                            shading=shading)
    grad = np.asarray(grad)
    for i in (THETA, PHI, FALLOFF):
        if i not in ZERO_GRADIENT.get(model, ()):
            assert abs(grad[i]) > 1e-2, f"{PARAM_NAMES[i]} gets (almost) no gradient: {grad[i]}"
    _assert_grads_match(grad, fd, model, f"{model}/{shading}")


def test_uncached_path_gradients(setup):
    """``render(scene, light)`` rasterizing inside the differentiated function gives the same
    light gradients as the cached fragments, and matches finite differences."""
    scene, frags, weights = setup
    p0 = jnp.asarray(P0)
    grad, fd = _grad_and_fd(p0, scene, None, weights, model="d3d9", shading="pixel")
    _assert_grads_match(grad, fd, "d3d9", "d3d9/pixel/uncached")
    cached, _ = _grad_and_fd(p0, scene, frags, weights, model="d3d9", shading="pixel")
    # The same arithmetic up to the order of the sums (compact() drops and reorders slots):
    # agreement to float64 round-off.
    np.testing.assert_allclose(grad, cached, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("transpose", [True, False])
def test_vertex_map_gradients(setup, transpose):
    """The VertexMap path (the fitter's cache), with and without its vertex-grouped transpose
    (which only changes how reverse mode computes the colours' cotangent), against finite
    differences; and the same image as the fragments."""
    scene, frags, weights = setup
    vm = dl.vertex_map(frags, scene.mesh.faces, transpose=transpose)
    assert (vm.t_vertex is not None) == transpose
    p0 = jnp.asarray(P0)
    np.testing.assert_allclose(dl.render(scene, light_from(p0), fragments=vm, saturate=False),
                               dl.render(scene, light_from(p0), fragments=frags,
                                         saturate=False), rtol=1e-12, atol=1e-14)
    grad, fd = _grad_and_fd(p0, scene, vm, weights, model="d3d9", shading="vertex")
    _assert_grads_match(grad, fd, "d3d9", f"d3d9/vertex map/transpose={transpose}")


def test_slot_map_gradients(setup):
    """The SlotMap path (the fitter's cache for pixel shading: the live slots alone) gives
    the fragments' image and their gradients, against finite differences too."""
    scene, frags, weights = setup
    sm = dl.slot_map(frags)
    assert sm.slots.pix_to_face.shape[0] == int((np.asarray(frags.weights) > 0).sum())
    p0 = jnp.asarray(P0)
    np.testing.assert_allclose(
        dl.render(scene, light_from(p0), fragments=sm, shading="pixel", saturate=False),
        dl.render(scene, light_from(p0), fragments=frags, shading="pixel", saturate=False),
        rtol=1e-12, atol=1e-14)
    grad, fd = _grad_and_fd(p0, scene, sm, weights, model="d3d9", shading="pixel")
    _assert_grads_match(grad, fd, "d3d9", "d3d9/slot map")
    ref, _ = _grad_and_fd(p0, scene, frags, weights, model="d3d9", shading="pixel")
    np.testing.assert_allclose(grad, ref, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="pixel shading only"):
        dl.render(scene, light_from(p0), fragments=sm, shading="vertex")


def test_slot_map_with_silhouettes_and_a_sensor():
    """Where pixels hold several live slots (a box's silhouettes and creases over the
    background) and with 2 x 2 sub-pixels and an optical blur, the SlotMap renders the
    fragments' image, in forward and reverse mode."""
    material = dl.Material(diffuse=(0.6, 0.5, 0.4), ambient=(0.1, 0.1, 0.1))
    camera = dl.Camera.look_at((1.6, -2.4, 1.3), (0, 0, 0), (0, 0, 1), 45.0, "x", 20, 16)
    scene = dl.Scene(camera=camera, mesh=dl.box((0, 0, 0), (1.2, 1.0, 0.8), 3, material),
                     lights=(light_from(P0),), global_ambient=jnp.asarray([0.02] * 3),
                     background=jnp.asarray([0.05, 0.1, 0.02]),
                     raster=dl.RasterSettings(samples=2, psf_sigma_px=0.6, pixel_area=True))
    scene = dl.plan_scene(scene)
    frags = dl.rasterize_scene(scene)
    live = (np.asarray(frags.weights) > 0).sum(-1)
    assert live.max() >= 2 and (live == 0).any()  # several live slots, and background
    sm = dl.slot_map(frags)

    def image(p, f):
        return dl.render(scene, light_from(p), fragments=f, shading="pixel", saturate=False)

    p0 = jnp.asarray(P0)
    np.testing.assert_allclose(image(p0, sm), image(p0, frags), rtol=1e-12, atol=1e-14)
    for jac in (jax.jacfwd, jax.jacrev):
        a, b = jac(image)(p0, sm), jac(image)(p0, frags)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.abs(b).max()))


def test_vertex_map_transpose_in_every_mode(setup):
    """Forward mode, reverse mode, vmap of grad and the gradient with respect to the map's
    own coefficients agree between the transposed and the plain VertexMap."""
    import dataclasses

    scene, frags, weights = setup
    plain = dl.vertex_map(frags, scene.mesh.faces, transpose=False)
    fast = dl.vertex_map(frags, scene.mesh.faces, transpose=True)
    # Some vertex has more references than a row holds: rows of one vertex are summed.
    assert np.bincount(np.asarray(fast.t_vertex)).max() > 1

    def image(p, vm):
        return dl.render(scene, light_from(p), fragments=vm, saturate=False)

    p0 = jnp.asarray(P0)
    jr = jax.jacrev(image)(p0, fast)
    for other in (jax.jacfwd(image)(p0, fast), jax.jacrev(image)(p0, plain)):
        np.testing.assert_allclose(other, jr, rtol=1e-10, atol=1e-12 * float(jnp.abs(jr).max()))
    batch = jnp.stack([p0, p0 * 1.01])
    loss = lambda p, vm: jnp.sum(image(p, vm) * weights)  # noqa: E731
    np.testing.assert_allclose(jax.vmap(jax.grad(loss), (0, None))(batch, fast),
                               jax.vmap(jax.grad(loss), (0, None))(batch, plain), rtol=1e-10)

    def coef_loss(coef, vm):
        return loss(p0, dataclasses.replace(vm, coef=coef))

    g_fast = jax.grad(coef_loss)(fast.coef, fast)
    assert float(jnp.abs(g_fast).max()) > 0
    np.testing.assert_allclose(g_fast, jax.grad(coef_loss)(plain.coef, plain), rtol=1e-12)
