"""Per-vertex lighting (difflight._lighting): closed-form cases, the naive float64 reference
(tests/reference_lighting.py) on random configurations, the paper/D3D9 identity of reference
section 2, domain errors (eager and under jit), finite values and gradients on the boundaries
of the domain, and jit / vmap / retracing behaviour."""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_lighting import (
    from_difflight,
    reference_attenuation,
    reference_shade,
    reference_spot,
)

import difflight as dl

MODELS = dl.MODELS
DEG = math.pi / 180

# Random configurations are compared at rtol 1e-10: both sides are float64 and differ only in
# the order of operations (a few ulp, ~1e-15 relative), but the spot ramp divides
# (rho - cos(phi/2)) by (cos(theta/2) - cos(phi/2)); configurations keep rho at least
# EDGE_MARGIN = 1e-5 away from every cone edge (and d from the Range, N.L from 0), so the
# cancellation amplifies ulp errors by at most ~1e5 (times falloff <= 3): ~1e-10 in the worst
# case. Measured worst relative difference over all models: 3e-13.
RTOL = 1e-10
ATOL = 1e-12
EDGE_MARGIN = 1e-5
N_CONFIGS = 200  # per model
N_VERTS = 16


def material_dict(material: dl.Material) -> dict:
    return {name: np.asarray(getattr(material, name))
            for name in ("diffuse", "ambient", "emissive", "specular", "power")}


def reference(positions, normals, material, lights, **kw):
    lights = [lights] if not isinstance(lights, (list, tuple)) else lights
    return reference_shade(positions, normals, material_dict(material),
                           [from_difflight(lt) for lt in lights], **kw)


def shade(positions, normals, material, lights, **kw):
    return np.asarray(dl.shade_vertices(jnp.asarray(positions, jnp.float64),
                                        jnp.asarray(normals, jnp.float64), material, lights,
                                        **kw))


# ---------------------------------------------------------------------------------------
# Closed-form cases
# ---------------------------------------------------------------------------------------

ORIGIN = np.zeros((1, 3))
UP = np.array([[0.0, 0.0, 1.0]])
WHITE = dl.Material(diffuse=(1.0, 1.0, 1.0))


@pytest.mark.parametrize("model", MODELS)
def test_directional_light_at_45_degrees(model):
    material = dl.Material(diffuse=(0.8, 0.6, 0.4))
    light = dl.DirectionalLight((0.0, 0.0, -3.0), diffuse=(1.0, 0.5, 0.25))
    normal = np.array([[0.0, 1.0, 1.0]])  # not unit: shade_vertices normalises it
    got = shade(ORIGIN, normal, material, light, model=model, saturate=False)
    np.testing.assert_allclose(got[0], np.array([0.8, 0.3, 0.1]) / math.sqrt(2), rtol=1e-14)


@pytest.mark.parametrize("model", MODELS)
def test_point_light_attenuation(model):
    inverse_square = dl.PointLight((0.0, 0.0, 2.0), attenuation=(0.0, 0.0, 1.0))
    got = shade(ORIGIN, UP, WHITE, inverse_square, model=model, saturate=False)
    np.testing.assert_allclose(got[0], 0.25, rtol=1e-14)
    general = dl.PointLight((0.0, 0.0, 2.0), attenuation=(1.0, 0.5, 0.25))
    got = shade(ORIGIN, UP, WHITE, general, model=model, saturate=False)
    np.testing.assert_allclose(got[0], 1.0 / 3.0, rtol=1e-14)
    np.testing.assert_allclose(
        dl.attenuation_factor(jnp.array([2.0]), jnp.array([1.0, 0.5, 0.25]), jnp.inf, model),
        [1.0 / 3.0], rtol=1e-14)


THETA, PHI, FALLOFF = 40 * DEG, 80 * DEG, 1.7


def _cones(theta=THETA, phi=PHI):
    # The cosines exactly as spot_factor computes them, so that rho can sit exactly on an edge.
    return float(jnp.cos(jnp.float64(theta) / 2)), float(jnp.cos(jnp.float64(phi) / 2))


def _spot(rho, model, theta=THETA, phi=PHI, falloff=FALLOFF):
    return float(dl.spot_factor(jnp.float64(rho), jnp.float64(theta), jnp.float64(phi),
                                jnp.float64(falloff), model))


def test_d3d9_spot_cone_edges():
    ct, cp = _cones()
    ramp = lambda rho: ((rho - cp) / (ct - cp)) ** FALLOFF  # noqa: E731
    assert _spot(np.nextafter(ct, 2.0), "d3d9") == 1.0  # just inside the inner cone
    assert _spot(ct, "d3d9") == 1.0  # on the inner edge (the ramp is 1 there: continuous)
    just_out = np.nextafter(ct, -2.0)
    assert _spot(just_out, "d3d9") < 1.0
    np.testing.assert_allclose(_spot(just_out, "d3d9"), ramp(just_out), rtol=1e-13)
    inner_penumbra = ct - 1e-3
    np.testing.assert_allclose(_spot(inner_penumbra, "d3d9"), ramp(inner_penumbra), rtol=1e-13)
    assert _spot(cp, "d3d9") == 0.0  # on the outer edge: rho <= cos(phi/2)
    assert _spot(np.nextafter(cp, 2.0), "d3d9") > 0.0
    assert _spot(cp - 0.1, "d3d9") == 0.0
    np.testing.assert_allclose(_spot((ct + cp) / 2, "d3d9"), 0.5**FALLOFF, rtol=1e-13)
    assert _spot(1.0, "d3d9") == 1.0


@pytest.mark.parametrize("model", ["paper", "opengl", "gltf"])
def test_other_spot_models_at_the_edges(model):
    ct, cp = _cones()
    mid = (ct + cp) / 2
    if model == "paper":
        # No clamp inside the inner cone: keeps rising to ((1 - cp)/(ct - cp))^F on the axis.
        expected = {ct: 1.0, cp: 0.0, cp - 0.1: 0.0, mid: 0.5**FALLOFF,
                    1.0: ((1 - cp) / (ct - cp)) ** FALLOFF}
    elif model == "opengl":
        # rho^F inside the cutoff phi/2 (>=: the edge itself is inside), 0 outside.
        expected = {ct: ct**FALLOFF, cp: cp**FALLOFF, np.nextafter(cp, -2.0): 0.0,
                    mid: mid**FALLOFF, 1.0: 1.0}
    else:
        expected = {ct: 1.0, cp: 0.0, cp - 0.1: 0.0, mid: 0.25, 1.0: 1.0}
    for rho, want in expected.items():
        np.testing.assert_allclose(_spot(rho, model), want, rtol=1e-13, atol=0,
                                   err_msg=f"rho={rho!r}")
    if model == "gltf":
        # KHR_lights_punctual floors cos(inner) - cos(outer) at 1e-3.
        cp_narrow = math.cos(0.5 * 10 * DEG)
        got = _spot(cp_narrow + 5e-4, model, theta=10 * DEG, phi=10 * DEG)
        np.testing.assert_allclose(got, 0.25, rtol=1e-9)


def test_spot_falloff_zero():
    ct, cp = _cones()
    pen = (ct + cp) / 2
    for model in ("d3d9", "paper"):
        assert _spot(pen, model, falloff=0.0) == 1.0
        # [paper fix 6]: no 0^0 = 1 leak outside the outer cone.
        assert _spot(cp, model, falloff=0.0) == 0.0
        assert _spot(cp - 0.2, model, falloff=0.0) == 0.0
    assert _spot(pen, "opengl", falloff=0.0) == 1.0
    assert _spot(cp - 0.2, "opengl", falloff=0.0) == 0.0


@pytest.mark.parametrize("model", MODELS)
def test_spot_light_geometry_halfway_in_cosine(model):
    """A vertex placed at the half-way cosine through shade_vertices (not spot_factor)."""
    ct, cp = _cones()
    rho = (ct + cp) / 2
    alpha = math.acos(rho)
    light_pos = np.array([0.3, -0.2, 1.5])
    # Spot axis (0, 0, -1); the vertex 2 units from the light at angle alpha off the axis,
    # its normal facing the light (N.L = 1); no distance attenuation.
    vertex = light_pos + 2.0 * np.array([math.sin(alpha), 0.0, -math.cos(alpha)])
    normal = (light_pos - vertex)[None]
    light = dl.SpotLight(light_pos, (0.0, 0.0, -2.0), diffuse=(0.5, 1.0, 2.0), theta=THETA,
                         phi=PHI, falloff=FALLOFF)
    got = shade(vertex[None], normal, WHITE, light, model=model, saturate=False)[0]
    factor = {"d3d9": 0.5**FALLOFF, "paper": 0.5**FALLOFF, "gltf": 0.25,
              "opengl": rho**FALLOFF}[model]
    # rho is rebuilt from trigonometry (error ~1e-16), amplified by 1/(ct - cp) ~ 5.
    np.testing.assert_allclose(got, factor * np.array([0.5, 1.0, 2.0]), rtol=1e-12)


@pytest.mark.parametrize("model", MODELS)
def test_range(model):
    material = dl.Material(diffuse=(0.6, 0.6, 0.6), ambient=(0.5, 0.4, 0.3),
                           emissive=(0.05, 0.1, 0.0))
    ga = np.array([0.2, 0.2, 0.2])
    base = np.asarray(material.emissive) + np.asarray(material.ambient) * ga
    light = dl.PointLight((0.0, 0.0, 2.0), ambient=(0.3, 0.3, 0.3), range=1.5)
    positions = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # d = 2 > range, d = 1 < range
    got = shade(positions, np.repeat(UP, 2, 0), material, light, model=model,
                global_ambient=ga, saturate=False)
    full = np.asarray(material.ambient) * 0.3 + 0.6 * 1.0
    if model == "paper":
        full = 0.3 + 0.6 * 1.0
    if model in ("d3d9", "gltf"):
        np.testing.assert_array_equal(got[0], base)  # beyond Range: emissive + global ambient
    else:
        np.testing.assert_allclose(got[0], base + full, rtol=1e-14)  # no Range in the model
    window = (1 - (1 / 1.5) ** 4) ** 2 if model == "gltf" else 1.0
    np.testing.assert_allclose(got[1], base + full * window, rtol=1e-14)


@pytest.mark.parametrize("model", MODELS)
def test_saturate(model):
    light = dl.PointLight((0.0, 0.0, 1.0), diffuse=(5.0, 0.5, 2.0))
    material = dl.Material(diffuse=(0.5, 0.5, 0.5))
    np.testing.assert_array_equal(shade(ORIGIN, UP, material, light, model=model)[0],
                                  [1.0, 0.25, 1.0])
    np.testing.assert_allclose(shade(ORIGIN, UP, material, light, model=model,
                                     saturate=False)[0], [2.5, 0.25, 1.0], rtol=1e-14)


def _mixed_lights():
    return (dl.DirectionalLight((0.3, -0.2, -1.0), diffuse=(0.3, 0.2, 0.1),
                                ambient=(0.05, 0.1, 0.0), specular=(0.4, 0.4, 0.4)),
            dl.PointLight((0.5, 0.5, 2.0), diffuse=(0.2, 0.4, 0.6), ambient=(0.1, 0.0, 0.1),
                          attenuation=(0.5, 0.2, 0.1), range=10.0),
            dl.SpotLight((-0.5, 0.2, 2.5), (0.2, -0.1, -1.0), diffuse=(0.9, 0.8, 0.7),
                         ambient=(0.02, 0.02, 0.02), theta=20 * DEG, phi=60 * DEG, falloff=1.5,
                         attenuation=(1.0, 0.1, 0.05)))


@pytest.mark.parametrize("model", MODELS)
def test_mixed_lights_sum(model):
    rng = np.random.default_rng(1)
    positions = rng.uniform(-1, 1, (12, 3)) * [1, 1, 0.2]
    normals = rng.normal(size=(12, 3)) * 0.2 + [0, 0, 1]
    material = dl.Material(diffuse=(0.7, 0.6, 0.5), ambient=(0.3, 0.3, 0.3),
                           emissive=(0.01, 0.02, 0.03), specular=(0.5, 0.5, 0.5), power=8.0)
    kw = dict(model=model, global_ambient=(0.1, 0.1, 0.1), eye=(0.0, -1.0, 3.0),
              saturate=False, specular=True)
    lights = _mixed_lights()
    base = np.asarray(material.emissive) + np.asarray(material.ambient) * 0.1

    def only(k):
        # Light k alone: the others keep their place (same compiled code) but are black.
        black = lambda lt: eqx.tree_at(  # noqa: E731
            lambda x: (x.diffuse, x.ambient, x.specular), lt, (jnp.zeros(3),) * 3)
        return tuple(lt if i == k else black(lt) for i, lt in enumerate(lights))

    together = shade(positions, normals, material, lights, **kw)
    alone = [shade(positions, normals, material, only(k), **kw) - base for k in range(3)]
    np.testing.assert_allclose(together, base + sum(alone), rtol=1e-13, atol=1e-15)
    # Every light contributes (the test would not notice a dropped light otherwise).
    assert all(np.any(a > 1e-2) for a in alone)


@pytest.mark.parametrize("model", MODELS)
def test_light_ambient(model):
    """D3D9 (and the OpenGL / glTF variants) multiply the light's ambient by the material
    ambient; the paper does not ([paper fix 2]). Both attenuate it and apply the spot."""
    material = dl.Material(diffuse=(0.9, 0.9, 0.9), ambient=(0.5, 0.25, 1.0))
    la = np.array([0.3, 0.2, 0.1])
    light = dl.SpotLight((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), diffuse=(1.0, 1.0, 1.0),
                         ambient=la, attenuation=(0.0, 1.0, 0.0), theta=10 * DEG,
                         phi=30 * DEG)
    down = -UP  # facing away from the light: only the light's ambient term remains
    # Vertex 0 on the axis (spot 1); vertex 1 outside the outer cone (spot 0).
    positions = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]])
    got = shade(positions, np.repeat(down, 2, 0), material, light, model=model,
                saturate=False)
    atten = 1.0 / 2.0
    spot = 1.0
    if model == "paper":  # no clamp on the axis: ((1 - cos 15)/(cos 5 - cos 15))^1
        spot = (1 - math.cos(15 * DEG)) / (math.cos(5 * DEG) - math.cos(15 * DEG))
    ca = 1.0 if model == "paper" else np.asarray(material.ambient)
    want = ca * la * atten * spot
    np.testing.assert_allclose(got[0], want, rtol=1e-14)
    np.testing.assert_array_equal(got[1], 0.0)


@pytest.mark.parametrize("model", MODELS)
def test_specular_blinn_phong(model):
    material = dl.Material(diffuse=(0.0, 0.0, 0.0), specular=(1.0, 0.5, 0.25), power=10.0)
    light = dl.DirectionalLight((-1.0, 0.0, -1.0), diffuse=(0.0, 0.0, 0.0),
                                specular=(1.0, 1.0, 1.0))
    # Light from 45 degrees, eye straight above: H is 22.5 degrees off the normal.
    kw = dict(model=model, saturate=False, specular=True)
    got = shade(ORIGIN, UP, material, light, eye=(0.0, 0.0, 5.0), **kw)[0]
    np.testing.assert_allclose(got, math.cos(22.5 * DEG) ** 10 * np.array([1.0, 0.5, 0.25]),
                               rtol=1e-13)
    # Light below the surface (N.L < 0): no highlight even though N.H > 0.
    below = dl.DirectionalLight((-1.0, 0.0, 0.2), diffuse=(0.0, 0.0, 0.0))
    assert np.all(shade(ORIGIN, UP, material, below, eye=(-3.0, 0.0, 1.0), **kw) == 0.0)
    with pytest.raises(ValueError, match="eye"):
        dl.shade_vertices(ORIGIN, UP, material, light, specular=True)


# ---------------------------------------------------------------------------------------
# Random configurations against the naive reference
# ---------------------------------------------------------------------------------------

def _attenuation(rng):
    a = rng.uniform(0.0, 1.0, 3) * (rng.random(3) < 0.7)
    if not np.any(a):
        a[rng.integers(3)] = rng.uniform(0.2, 1.0)
    return a


def _range(rng):
    return math.inf if rng.random() < 0.5 else rng.uniform(1.5, 4.5)


def _spot_light(rng):
    position = rng.normal(size=3)
    position *= rng.uniform(1.5, 3.0) / np.linalg.norm(position)
    target = rng.uniform(-0.5, 0.5, 3)
    phi = rng.uniform(10.0, 175.0) * DEG
    theta = 0.0 if rng.random() < 0.1 else phi * rng.uniform(0.0, 0.95)
    falloff = rng.choice([0.0, 1.0, rng.uniform(0.2, 3.0), rng.uniform(0.2, 3.0)])
    return dl.SpotLight(position, (target - position) * rng.uniform(0.5, 2.0),
                        diffuse=rng.uniform(0, 0.8, 3), ambient=rng.uniform(0, 0.3, 3),
                        specular=rng.uniform(0, 0.8, 3), theta=theta, phi=phi,
                        falloff=falloff, attenuation=_attenuation(rng), range=_range(rng))


def _point_light(rng):
    position = rng.normal(size=3)
    position *= rng.uniform(1.0, 3.0) / np.linalg.norm(position)
    return dl.PointLight(position, diffuse=rng.uniform(0, 0.8, 3),
                         ambient=rng.uniform(0, 0.3, 3), specular=rng.uniform(0, 0.8, 3),
                         attenuation=_attenuation(rng), range=_range(rng))


def _directional_light(rng):
    return dl.DirectionalLight(rng.normal(size=3), diffuse=rng.uniform(0, 0.8, 3),
                               ambient=rng.uniform(0, 0.3, 3), specular=rng.uniform(0, 0.8, 3))


def _near_discontinuity(config, model) -> bool:
    """True if any vertex is within EDGE_MARGIN of a place where some model's colour jumps or
    kinks: a cone edge, the Range, N.L = 0 (specular on/off)."""
    pos, nrm = config["positions"], config["normals"]
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    for light in config["lights"]:
        if isinstance(light, dl.DirectionalLight):
            to_light = np.broadcast_to(-np.asarray(light.direction), pos.shape)
            to_light = to_light / np.linalg.norm(to_light, axis=1, keepdims=True)
        else:
            offset = np.asarray(light.position) - pos
            d = np.linalg.norm(offset, axis=1)
            to_light = offset / d[:, None]
            if model == "d3d9" and np.any(np.abs(d - float(light.range)) < EDGE_MARGIN):
                return True
            if isinstance(light, dl.SpotLight):
                axis = np.asarray(light.direction) / np.linalg.norm(light.direction)
                rho = -to_light @ axis
                for angle in (float(light.theta), float(light.phi)):
                    if np.any(np.abs(rho - math.cos(angle / 2)) < EDGE_MARGIN):
                        return True
        if config["specular"] and np.any(np.abs(np.sum(nrm * to_light, 1)) < EDGE_MARGIN):
            return True
    return False


def _random_config(rng, index, model):
    """Configuration ``index``: alternates a single spot light with a mixture of all three
    types (two spots), and D3D9's defaults (saturate, no specular) with unclamped
    Blinn-Phong; per-vertex materials for the mixtures, one shared material otherwise."""
    while True:
        mixed = index % 2 == 1
        saturate, specular = ((True, False), (False, True))[(index // 2) % 2]
        if mixed:
            lights = (_directional_light(rng), _point_light(rng), _spot_light(rng),
                      _spot_light(rng))
            shape = (N_VERTS, 3)
        else:
            lights = (_spot_light(rng),)
            shape = (3,)
        material = dl.Material(diffuse=rng.uniform(0, 1, shape), ambient=rng.uniform(0, 1, shape),
                               emissive=rng.uniform(0, 0.2, shape) * (rng.random() < 0.5),
                               specular=rng.uniform(0, 1, shape),
                               power=rng.uniform(1.0, 40.0, shape[:-1]))
        eye = rng.normal(size=3)
        config = dict(positions=rng.uniform(-1, 1, (N_VERTS, 3)),
                      normals=rng.normal(size=(N_VERTS, 3)), material=material, lights=lights,
                      global_ambient=rng.uniform(0, 0.3, 3) * (rng.random() < 0.7),
                      eye=eye * rng.uniform(3.0, 4.0) / np.linalg.norm(eye),
                      saturate=saturate, specular=specular)
        if not _near_discontinuity(config, model):
            return config


def _kwargs(config, model):
    return dict(model=model, global_ambient=config["global_ambient"], eye=config["eye"],
                saturate=config["saturate"], specular=config["specular"])


@pytest.mark.parametrize("model", MODELS)
def test_against_reference_random(model):
    rng = np.random.default_rng(100 + MODELS.index(model))
    lit = 0
    for index in range(N_CONFIGS):
        c = _random_config(rng, index, model)
        args = (c["positions"], c["normals"], c["material"], c["lights"])
        got = shade(*args, **_kwargs(c, model))
        want = reference(*args, **_kwargs(c, model))
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL, err_msg=f"config {index}")
        base = reference(*args[:3], [], **_kwargs(c, model))
        lit += np.sum(np.abs(want - base) > 1e-3)
    # The lights must actually light a good share of the vertices for the test to bite.
    assert lit > 0.3 * N_CONFIGS * N_VERTS * 3


@pytest.mark.parametrize("model", MODELS)
def test_spot_factor_against_reference(model):
    rng = np.random.default_rng(7)
    n = 2000
    phi = rng.uniform(0.0, 179.0, n) * DEG
    theta = phi * rng.uniform(0.0, 1.0, n) * (rng.random(n) < 0.9)
    falloff = rng.uniform(0.0, 4.0, n) * (rng.random(n) < 0.9)
    # Half the rho values in the penumbra, the rest anywhere in [-1, 1].
    ct, cp = np.cos(theta / 2), np.cos(phi / 2)
    rho = np.where(rng.random(n) < 0.5, cp + (ct - cp) * rng.uniform(-0.2, 1.2, n),
                   rng.uniform(-1.0, 1.0, n))
    ok = (np.abs(rho - ct) > EDGE_MARGIN) & (np.abs(rho - cp) > EDGE_MARGIN)
    if model == "paper":
        ok &= ct - cp > 1e-4  # the paper divides by cos(theta/2) - cos(phi/2)
    rho, theta, phi, falloff = rho[ok], theta[ok], phi[ok], falloff[ok]
    got = np.asarray(dl.spot_factor(jnp.asarray(rho), jnp.asarray(theta), jnp.asarray(phi),
                                    jnp.asarray(falloff), model))
    want = np.array([reference_spot(*args, model) for args in zip(rho, theta, phi, falloff)])
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    assert np.sum((want > 0) & (want < 1)) > 200  # the penumbra is exercised


@pytest.mark.parametrize("model", MODELS)
def test_attenuation_against_reference(model):
    rng = np.random.default_rng(8)
    d = rng.uniform(0.0, 5.0, 500)
    a = np.stack([_attenuation(rng) for _ in range(500)])
    r = np.where(rng.random(500) < 0.3, np.inf, rng.uniform(0.5, 5.0, 500))
    keep = np.abs(d - r) > EDGE_MARGIN
    d, a, r = d[keep], a[keep], r[keep]
    got = np.asarray(dl.attenuation_factor(jnp.asarray(d), jnp.asarray(a), jnp.asarray(r),
                                           model))
    want = np.array([reference_attenuation(*args, model) for args in zip(d, a, r)])
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)


@pytest.mark.parametrize("specular", [False, True])
def test_paper_is_d3d9_without_inner_cone_times_a_gain(specular):
    """Reference section 2: paper(theta) = d3d9(theta = 0) * ((1 - cPhi)/(cTheta - cPhi))^F
    where no clamp is active (no saturate, light ambient 0, vertices inside the outer
    cone; no emissive or global ambient, which the gain does not scale)."""
    rng = np.random.default_rng(3)
    material = dl.Material(diffuse=(0.8, 0.7, 0.6), ambient=(0.5, 0.5, 0.5),
                           specular=(0.3, 0.3, 0.3), power=12.0)
    kw = dict(saturate=False, specular=specular, eye=(0.0, 0.0, 4.0))
    for _ in range(25):
        light = _spot_light(rng)
        theta = float(light.theta)
        light = eqx.tree_at(lambda lt: lt.ambient, light, jnp.zeros(3))
        light = eqx.tree_at(lambda lt: lt.range, light, jnp.asarray(math.inf))
        # Vertices inside the outer cone: along random directions within phi/2 of the axis.
        cp = math.cos(float(light.phi) / 2)
        axis = np.asarray(light.direction) / np.linalg.norm(light.direction)
        rho = rng.uniform(cp + 1e-3 * (1 - cp), 1.0, N_VERTS)
        perp = np.cross(axis, rng.normal(size=(N_VERTS, 3)))
        perp /= np.linalg.norm(perp, axis=1, keepdims=True)
        dirs = rho[:, None] * axis + np.sqrt(1 - rho**2)[:, None] * perp
        positions = np.asarray(light.position) + rng.uniform(0.5, 3.0, (N_VERTS, 1)) * dirs
        normals = -dirs + rng.normal(size=(N_VERTS, 3)) * 0.3
        paper = shade(positions, normals, material, light, model="paper", **kw)
        flat = eqx.tree_at(lambda lt: lt.theta, light, jnp.asarray(0.0))
        d3d9 = shade(positions, normals, material, flat, model="d3d9", **kw)
        gain = ((1 - cp) / (math.cos(theta / 2) - cp)) ** float(light.falloff)
        # The cancellation in rho - cos(phi/2) is common to both sides: a few ulp apart.
        np.testing.assert_allclose(paper, d3d9 * gain, rtol=1e-11, atol=1e-15)
        assert np.mean(np.max(d3d9, axis=1) > 0) > 0.9  # the vertices are lit


# ---------------------------------------------------------------------------------------
# Domain errors
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("make, match", [
    (lambda: dl.SpotLight((0, 0, 1), (0, 0, -1), theta=0.8, phi=0.5), "must not exceed"),
    (lambda: dl.SpotLight((0, 0, 1), (0, 0, -1), falloff=-0.5), "falloff"),
    (lambda: dl.SpotLight((0, 0, 1), (0, 0, -1), phi=math.pi), "theta <= phi < pi"),
    (lambda: dl.SpotLight((0, 0, 1), (0, 0, -1), attenuation=(0, 0, 0)), "not be all zero"),
    (lambda: dl.PointLight((0, 0, 1), attenuation=(0, 0, 0)), "not be all zero"),
    (lambda: dl.PointLight((0, 0, 1), attenuation=(1, -1, 0)), ">= 0"),
    (lambda: dl.SpotLight((0, 0, 1), (0, 0, 0)), "zero length"),
    (lambda: dl.DirectionalLight((0, 0, 0)), "zero length"),
    (lambda: dl.PointLight((0, 0, 1), range=0.0), "range"),
])
def test_invalid_lights_raise_at_construction(make, match):
    with pytest.raises(ValueError, match=match):
        make()


P2 = jnp.array([[0.0, 0.0, 0.0], [0.4, -0.3, 0.1]])
N2 = jnp.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
MAT2 = dl.Material(diffuse=(0.8, 0.8, 0.8), ambient=(0.2, 0.2, 0.2))


@eqx.filter_jit
def _traced_spot(theta, phi, falloff, attenuation, direction):
    light = dl.SpotLight((0.0, 0.0, 2.0), direction, ambient=(0.1, 0.1, 0.1), theta=theta,
                         phi=phi, falloff=falloff, attenuation=attenuation)
    return dl.shade_vertices(P2, N2, MAT2, light)


# jnp arrays, not Python floats: eqx.filter_jit would treat floats as static, and the
# constructor would then check them eagerly at trace time.
GOOD = dict(theta=jnp.asarray(0.3), phi=jnp.asarray(0.8), falloff=jnp.asarray(1.0),
            attenuation=jnp.array([1.0, 0.0, 0.0]), direction=jnp.array([0.0, 0.0, -1.0]))


def test_traced_valid_spot_is_fine():
    out = _traced_spot(**GOOD)
    assert np.all(np.isfinite(out)) and np.all(np.asarray(out)[0] > 0.5)


@pytest.mark.parametrize("bad, match", [
    (dict(theta=jnp.asarray(0.9)), "theta must not exceed phi"),
    (dict(phi=jnp.asarray(3.2), theta=jnp.asarray(0.1)), "phi < pi"),
    (dict(theta=jnp.asarray(-0.1)), "0 <= theta"),
    (dict(falloff=jnp.asarray(-1.0)), "falloff must be >= 0"),
    (dict(attenuation=jnp.zeros(3)), "attenuation"),
    (dict(attenuation=jnp.array([1.0, -0.5, 0.0])), "attenuation"),
])
def test_traced_invalid_spot_raises(bad, match):
    """Inside jit the constructor cannot check traced values; eqx.error_if must raise at
    run time instead of silently returning garbage or NaN."""
    with pytest.raises(Exception, match=match):
        jax.block_until_ready(_traced_spot(**{**GOOD, **bad}))


@eqx.filter_jit
def _traced_directional(direction):
    light = dl.DirectionalLight(direction, ambient=(0.1, 0.1, 0.1))
    return dl.shade_vertices(P2, N2, MAT2, light)


@pytest.mark.parametrize("kind", ["spot", "directional"])
def test_traced_zero_direction_raises(kind):
    with pytest.raises(Exception, match="(?i)direction"):
        if kind == "spot":
            jax.block_until_ready(_traced_spot(**{**GOOD, "direction": jnp.zeros(3)}))
        else:
            jax.block_until_ready(_traced_directional(jnp.zeros(3)))


def test_traced_nonpositive_range_raises():
    @eqx.filter_jit
    def f(light_range):
        light = dl.PointLight((0.0, 0.0, 2.0), range=light_range)
        return dl.shade_vertices(P2, N2, MAT2, light)

    with pytest.raises(Exception, match="(?i)range"):
        jax.block_until_ready(f(jnp.asarray(-1.0)))


# ---------------------------------------------------------------------------------------
# Finite values and gradients on the boundaries of the domain
# ---------------------------------------------------------------------------------------

# A light at (3, 0, 4) from a vertex at the origin, spot axis (0, 0, -1): every step of
# rho = -dot(normalize(axis), (3, 0, 4) / 5) is exact, so rho == fl(0.8) exactly.
RHO_EXACT = 0.8
EDGE_LIGHT_POS = (3.0, 0.0, 4.0)


def _angle_with_cosine(c):
    """A full cone angle whose half-angle cosine, as XLA computes it, is exactly ``c``."""
    cos_half = jax.jit(lambda t: jnp.cos(t / 2))
    guess = 2 * math.acos(c)
    for k in range(200):
        for t in (guess + k * np.spacing(guess), guess - k * np.spacing(guess)):
            if float(cos_half(t)) == c:
                return t
    raise AssertionError("no angle found")


def _boundary_cases():
    edge = _angle_with_cosine(RHO_EXACT)
    generic = [0.4, -0.3, 0.0]

    def edge_case(theta, phi, falloff):
        lights = (dl.DirectionalLight((0.2, 0.1, -1.0)),
                  dl.PointLight(EDGE_LIGHT_POS, attenuation=(0.5, 0.3, 0.4), range=10.0),
                  dl.SpotLight(EDGE_LIGHT_POS, (0.0, 0.0, -1.0), ambient=(0.1, 0.1, 0.1),
                               theta=theta, phi=phi, falloff=falloff,
                               attenuation=(0.5, 0.3, 0.4), range=10.0))
        return np.array([[0.0, 0.0, 0.0], generic]), np.array([[0, 0, 1.0], [0, 0, 1.0]]), lights

    cases = {
        "rho_on_inner_edge": edge_case(edge, edge + 0.4, 1.3),
        "rho_on_outer_edge": edge_case(edge - 0.4, edge, 1.3),
        "theta_equals_phi_on_edge": edge_case(edge, edge, 1.3),
        "theta_equals_phi_generic": edge_case(0.5, 0.5, 1.0),
        "falloff_half_at_zero_base": edge_case(edge - 0.4, edge, 0.5),
        "falloff_zero_at_zero_base": edge_case(edge - 0.4, edge, 0.0),
        "axis_with_theta_zero": edge_case(0.0, 0.0, 0.7),
    }
    # The lights in the plane of the surface: N.L == 0 exactly.
    grazing = (dl.DirectionalLight((-1.0, 0.0, 0.0)),
               dl.PointLight((1.0, 0.0, 0.0), attenuation=(0.0, 0.0, 1.0)),
               dl.SpotLight((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), ambient=(0.1, 0.1, 0.1),
                            theta=20 * DEG, phi=40 * DEG, falloff=1.0,
                            attenuation=(0.0, 0.0, 1.0)))
    cases["light_in_surface_plane"] = (np.array([[0.0, 0.0, 0.0], generic]),
                                       np.array([[0, 0, 1.0], [0, 0, 1.0]]), grazing)
    # A light 1e-6 from the vertex, with pure inverse-square attenuation.
    close = (dl.DirectionalLight((0.0, 0.0, -1.0)),
             dl.PointLight((0.0, 0.0, 1e-6), attenuation=(0.0, 0.0, 1.0)),
             dl.SpotLight((0.0, 0.0, 1e-6), (0.0, 0.0, -1.0), ambient=(0.1, 0.1, 0.1),
                          theta=20 * DEG, phi=40 * DEG, falloff=0.5,
                          attenuation=(0.0, 0.0, 1.0)))
    cases["light_1e-6_from_vertex"] = (np.array([[0.0, 0.0, 0.0], generic]),
                                       np.array([[0, 0, 1.0], [0, 0, 1.0]]), close)
    return cases


BOUNDARY = _boundary_cases()
BOUNDARY_MAT = dl.Material(diffuse=(0.8, 0.7, 0.6), ambient=(0.3, 0.3, 0.3),
                           specular=(0.5, 0.5, 0.5), power=0.5)


@eqx.filter_jit
def _value_and_light_grads(lights, positions, normals, model):
    def loss(lts):
        colour = dl.shade_vertices(positions, normals, BOUNDARY_MAT, lts, model=model,
                                   eye=jnp.array([0.3, -0.5, 3.0]), saturate=False,
                                   specular=True)
        return jnp.sum(colour * jnp.array([1.0, 0.7, 0.4])), colour

    (_, colour), grads = eqx.filter_value_and_grad(loss, has_aux=True)(lights)
    return colour, grads


def test_boundary_cases_are_on_the_boundary():
    """The rho-on-edge cases really put rho exactly on the edge (as XLA computes it)."""
    edge = _angle_with_cosine(RHO_EXACT)
    assert float(jax.jit(lambda t: jnp.cos(t / 2))(edge)) == RHO_EXACT
    d = jnp.asarray(EDGE_LIGHT_POS) - 0.0
    to_light = d / jnp.sqrt(jnp.sum(d * d))
    assert float(-jnp.sum(jnp.array([0.0, 0.0, -1.0]) * to_light)) == RHO_EXACT
    # With rho == cos(theta/2) exactly the d3d9 factor is the ramp's top, 1; on the outer edge
    # it is exactly 0.
    for name, want in (("rho_on_inner_edge", 1.0), ("rho_on_outer_edge", 0.0)):
        positions, normals, lights = BOUNDARY[name]
        spot = lights[2]
        got = shade(positions[:1], normals[:1], WHITE, spot, saturate=False)
        n_dot_l, atten = 0.8, 1 / (0.5 + 0.3 * 5 + 0.4 * 25)
        np.testing.assert_allclose(got[0], want * n_dot_l * atten, rtol=1e-14)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("case", sorted(BOUNDARY))
def test_finite_values_and_gradients_at_boundaries(case, model):
    positions, normals, lights = BOUNDARY[case]
    colour, grads = _value_and_light_grads(lights, jnp.asarray(positions),
                                           jnp.asarray(normals), model)
    assert np.all(np.isfinite(colour)), colour
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    assert len(leaves) == 4 + 6 + 10  # every field of the three lights is differentiated
    for path, g in leaves:
        assert np.all(np.isfinite(g)), f"{case}/{model}: gradient {jax.tree_util.keystr(path)}"


def _spot_factor_value_and_grads(model):
    grad = jax.value_and_grad(dl.spot_factor, argnums=(0, 1, 2, 3))
    return jax.jit(jax.vmap(functools.partial(grad, model=model)))


SPOT_EDGE_ANGLES = ((0.6, 1.2), (0.9, 0.9), (0.0, 0.0), (0.0, 1.0), (1.3, 3.0))


@pytest.mark.parametrize("model", MODELS)
def test_spot_factor_gradients_exactly_on_edges(model):
    """spot_factor with rho exactly equal to cos(theta/2) or cos(phi/2) (the same XLA cos),
    theta == phi, theta == 0, and falloff 0 / 0.5 at a zero base: finite value and
    gradients with respect to rho, theta, phi and falloff."""
    cos_half = jax.jit(lambda t: jnp.cos(t / 2))
    cases = []
    for theta, phi in SPOT_EDGE_ANGLES:
        c_theta, c_phi = float(cos_half(theta)), float(cos_half(phi))
        for rho in (c_theta, c_phi, (c_theta + c_phi) / 2, 1.0, -1.0):
            for falloff in (0.0, 0.5, 1.0, 2.5):
                cases.append((rho, theta, phi, falloff))
    rho, theta, phi, falloff = (jnp.asarray(x) for x in np.array(cases).T)
    value, grads = _spot_factor_value_and_grads(model)(rho, theta, phi, falloff)
    assert np.all(np.isfinite(value))
    for name, g in zip(("rho", "theta", "phi", "falloff"), grads):
        assert np.all(np.isfinite(g)), (name, np.array(cases)[~np.isfinite(g)])
    # rho really is on the outer edge inside the compiled code: d3d9 says rho <= cos(phi/2)
    # (0), OpenGL says rho >= cos(phi/2) (rho^F > 0).
    on_outer = np.isclose(np.asarray(rho), np.cos(np.asarray(phi) / 2), rtol=0, atol=1e-15)
    on_outer &= np.asarray(theta) < np.asarray(phi)
    if model == "d3d9":
        assert np.all(np.asarray(value)[on_outer] == 0.0)
    if model == "opengl":
        assert np.all(np.asarray(value)[on_outer] > 0.0)


# ---------------------------------------------------------------------------------------
# jit, vmap, retracing
# ---------------------------------------------------------------------------------------

def _some_configs(model, n=6):
    rng = np.random.default_rng(11)
    return [_random_config(rng, i, model) for i in range(n)]


@pytest.mark.parametrize("model", MODELS)
def test_jit_and_eager_agree(model):
    configs = _some_configs(model, 4)
    for c in (configs[0], configs[3]):  # a single spot with saturate; a mixture, specular
        args = (c["positions"], c["normals"], c["material"], c["lights"])
        jitted = shade(*args, **_kwargs(c, model))
        with jax.disable_jit():
            eager = shade(*args, **_kwargs(c, model))
        # Same float64 formulas; XLA may fuse and reorder: a few ulp.
        np.testing.assert_allclose(jitted, eager, rtol=1e-12, atol=1e-15)


def _spot_of(theta, phi=70 * DEG, falloff=1.3):
    return dl.SpotLight((0.1, -1.5, 0.4), (0.05, 1.0, -0.2), diffuse=(0.9, 0.8, 1.0),
                        ambient=(0.1, 0.1, 0.1), theta=theta, phi=phi, falloff=falloff,
                        attenuation=(0.5, 0.3, 0.4))


WALL = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 6,
               dl.Material(diffuse=(0.7, 0.7, 0.7), ambient=(0.2, 0.2, 0.2)))


@pytest.mark.parametrize("model", MODELS)
def test_vmap_over_lights_matches_loop(model):
    def image(theta):
        return dl.shade_vertices(WALL.vertices, WALL.normals, WALL.material, _spot_of(theta),
                                 model=model, saturate=False)

    def image_and_grad(theta):
        # The colours and the gradient of a weighted sum of them, both as functions of theta.
        return image(theta), jax.grad(lambda t: jnp.sum(image(t) * WALL.vertices))(theta)

    thetas = jnp.linspace(5 * DEG, 65 * DEG, 7)
    batched = jax.jit(jax.vmap(image_and_grad))(thetas)
    one = jax.jit(image_and_grad)
    looped = [np.stack(x) for x in zip(*(one(t) for t in thetas))]
    for b, lp in zip(batched, looped):
        np.testing.assert_allclose(b, lp, rtol=1e-13, atol=1e-15)
    if model != "opengl":  # opengl ignores theta
        assert np.ptp(np.asarray(batched[0]).sum(axis=(1, 2))) > 1e-2
        assert np.all(np.abs(np.asarray(batched[1])) > 1e-3)


def test_filter_vmap_over_a_batched_light():
    """vmap over a light whose every field carries a leading batch dimension."""
    lights = [_spot_of(t, phi=p, falloff=f) for t, p, f in
              zip(np.linspace(5, 65, 5) * DEG, np.linspace(70, 90, 5) * DEG,
                  np.linspace(0.5, 2, 5))]
    lights = [eqx.tree_at(lambda lt: lt.position, lt, lt.position + jnp.array([0.1 * k, 0.0, 0.0]))
              for k, lt in enumerate(lights)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *lights)

    def shade_one(light):
        return dl.shade_vertices(WALL.vertices, WALL.normals, WALL.material, light,
                                 model="d3d9")

    np.testing.assert_allclose(eqx.filter_jit(eqx.filter_vmap(shade_one))(stacked),
                               np.stack([shade_one(lt) for lt in lights]),
                               rtol=1e-13, atol=1e-15)


def test_no_retracing_for_new_light_values():
    def shade_lights(lights, model):
        return dl.shade_vertices(WALL.vertices, WALL.normals, WALL.material, lights,
                                 model=model, global_ambient=(0.1, 0.1, 0.1), saturate=False)

    counted = eqx.debug.assert_max_traces(shade_lights, max_traces=1)
    render_lights = eqx.filter_jit(counted)

    outs = []
    for k, theta in enumerate((10.0, 20.0, 33.3)):
        # New Python-float values each call: the constructors turn them into arrays, so they
        # are traced, not baked in as static constants.
        lights = (_spot_of(theta * DEG, falloff=1.0 + k),
                  dl.PointLight((0.0, -2.0, k * 0.5), attenuation=(1.0, 0.1 * k, 0.0)),
                  dl.DirectionalLight((0.0, 1.0, -0.1 * k)))
        outs.append(render_lights(lights, "d3d9"))
    assert eqx.debug.get_num_traces(counted) == 1
    assert not np.allclose(outs[0], outs[1])


def test_lights_print_in_degrees():
    light = dl.SpotLight((0, -1.2, 0), (0, 1, 0), theta=math.radians(25), phi=math.radians(50))
    text = repr(light)
    assert "theta_deg=25," in text and "phi_deg=50," in text and "[]" not in text
    assert "position=(0, -1.2, 0)" in text
    assert "[2,3]" in repr(jax.tree.map(lambda x: jnp.stack([x, x]), light))  # batched
