"""The least-squares problem (difflight._problem): the one-pass Jacobian against jax.jacfwd."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl


@pytest.mark.parametrize("tobit, sensor", [(False, False), (True, False), (False, True)])
def test_fast_jacobian_matches_jacfwd(tobit, sensor):
    """The fitter's one-pass Jacobian (tangents through the vertex lighting, one VertexMap
    gather) against jax.jacfwd of the residuals, with two targets, a background, specular
    light, an exposure gain and (tobit) censored rows."""
    import dataclasses

    from difflight import _problem

    base = _scene(TRUE, res=24, subdiv=8)
    scene = dataclasses.replace(base, background=jnp.asarray([0.05, 0.1, 0.02]), specular=True)
    mat = dl.Material(diffuse=(0.7,) * 3, specular=(0.3,) * 3, power=12.0)
    scene = dataclasses.replace(scene, mesh=dataclasses.replace(scene.mesh, material=mat))
    other = dataclasses.replace(scene, camera=dl.Camera.look_at(
        (0.4, -3, 0.3), (0, 0, 0), (0, 0, 1), 39.6, "x", 24, 24), raster=dl.RasterSettings(
        samples=2 if sensor else 1, psf_sigma_px=0.7 if sensor else 0.0, pixel_area=sensor))
    other = dl.plan_scene(other)
    imgs = [np.asarray(dl.render(s, TRUE)) for s in (scene, other)]
    setup = _problem.build_problem(
        imgs, [scene, other], dl.FitOptions(shading="vertex", exposure=True,
                                            levels=(0.002, 10.0) if tobit else None),
        free="theta,phi,falloff,attenuation,diffuse,position,direction", lights=[GUESS])
    problem = setup.problem(setup.targets)
    problem = dataclasses.replace(problem, tobit=jnp.asarray(float(tobit)),
                                  sigma=jnp.asarray(0.01))
    assert problem.is_censored() == tobit and (not tobit or np.asarray(problem.censored[0]).any())
    u = problem.u0 + 0.05 * jnp.arange(problem.u0.size) / problem.u0.size
    r, jac = problem.residuals_and_jac(u)
    np.testing.assert_allclose(r, problem.residuals(u), rtol=1e-10, atol=1e-12)
    ref = jax.jacfwd(problem.residuals)(u)
    assert jac.shape == ref.shape and float(jnp.max(jnp.abs(ref))) > 0
    np.testing.assert_allclose(jac, ref, rtol=1e-9, atol=1e-11 * float(jnp.max(jnp.abs(ref))))




def test_float_zeros_censored_only_where_they_are_clipped_noise(tmp_path):
    """A float target's exact zeros are censored ("at most 0") where noise was clipped at 0
    (zeros interleaved with positive values, nothing below 0), not where they are a dark
    region of a noise-free render, nor where the noise kept its negative values; an EXR file
    is read the same way."""
    from difflight._targets import prepare_targets

    scene = _scene(TRUE, res=48, subdiv=16)
    clean = np.asarray(dl.render(scene), np.float32)
    (t,) = prepare_targets(clean, scene)
    assert (clean <= 0).sum() > 100 and not t.censored.any()  # dark, not censored
    rng = np.random.default_rng(0)
    noisy = np.maximum(clean + rng.normal(0, 0.01 * clean.max(), clean.shape), 0)
    noisy = noisy.astype(np.float32)
    (t,) = prepare_targets(noisy, scene)
    zeros = (noisy <= 0) & t.mask[..., None]
    assert zeros.sum() > 100 and np.array_equal(t.censored, zeros) and t.black == 0.0
    path = str(tmp_path / "noisy.exr")
    dl.write_image(path, noisy)
    (t_exr,) = prepare_targets(path, scene)
    assert np.array_equal(t_exr.censored, zeros)
    (t_lv,) = prepare_targets(noisy, scene, levels=(-1.0, 10.0))  # levels given: theirs
    assert not t_lv.censored.any()
    kept = (clean + rng.normal(0, 0.01 * clean.max(), clean.shape)).astype(np.float32)
    kept[:4] = 0.0  # some exact zeros, but negative values too: the noise was not clipped
    (t_neg,) = prepare_targets(kept, scene)
    assert (kept < 0).any() and not t_neg.censored.any()
