"""The vertex-space normal equations (difflight._normal) against the pixel residuals'
Jacobian in float64, the compressed residuals' identities, and fits by both paths."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl
from difflight import _normal, _problem


def _problem_of(censor: bool, sensor: bool, tile=None):
    """Two targets (the second from another camera, with the sensor's sub-pixels, blur and
    pixel-area stencil when ``sensor``), a background, specular light, an exposure gain,
    and (``censor``) channels at the black level, so the masks differ per channel."""
    base = _scene(TRUE, res=40, subdiv=8)
    scene = dataclasses.replace(base, background=jnp.asarray([0.05, 0.1, 0.02]), specular=True)
    mat = dl.Material(diffuse=(0.7,) * 3, specular=(0.3,) * 3, power=12.0)
    scene = dataclasses.replace(scene, mesh=dataclasses.replace(scene.mesh, material=mat))
    other = dl.plan_scene(dataclasses.replace(scene, camera=dl.Camera.look_at(
        (0.4, -3, 0.3), (0, 0, 0), (0, 0, 1), 39.6, "x", 40, 32), raster=dl.RasterSettings(
        samples=2 if sensor else 1, psf_sigma_px=0.7 if sensor else 0.0, pixel_area=sensor)))
    rng = np.random.default_rng(3)
    imgs = [np.asarray(dl.render(s, TRUE)) + rng.normal(0, 0.01, (s.camera.height,
                                                                  s.camera.width, 3))
            for s in (scene, other)]
    setup = _problem.build_problem(
        imgs, [scene, other], dl.FitOptions(shading="vertex", exposure=True,
                                            levels=(0.004, 10.0) if censor else None,
                                            covariance_tile=tile),
        free="theta,phi,falloff,attenuation,diffuse,position,direction", lights=[GUESS])
    problem = setup.problem(setup.targets)
    assert problem.grams is not None
    if censor:
        assert np.asarray(problem.censored[0]).any()
    return problem


@pytest.mark.parametrize("censor, sensor", [(False, False), (True, False), (True, True)])
def test_normal_terms_match_the_pixel_jacobian(censor, sensor):
    """Loss, J^T r, J^T J and the tile scores from the vertex-space normal equations equal
    those of the pixel residuals' Jacobian (float64); with blur and the pixel-area stencil
    the scores still sum to J^T r (a reference counts in the tile of its sub-pixel image)."""
    problem = _problem_of(censor, sensor, tile=4)
    assert problem.stop_tile == 4
    keep = np.ones(problem.u0.size)
    keep[2] = 0.0  # a held coordinate: its column is zero in both
    problem = dataclasses.replace(problem, keep=jnp.asarray(keep))
    u = problem.u0 + 0.05 * jnp.arange(problem.u0.size) / problem.u0.size
    fast = [np.asarray(x) for x in problem.normal_terms(u)]
    ref = [np.asarray(x) for x in problem.pixel_terms(u)]
    assert fast[3].shape == ref[3].shape and fast[3].shape[0] > 4
    for name, a, b in zip(("loss", "g", "H"), fast[:3], ref[:3]):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max(),
                                   err_msg=name)
    assert np.all(fast[2][2] == 0) and fast[1][2] == 0
    np.testing.assert_allclose(fast[3].sum(0), ref[1], rtol=1e-10, atol=1e-12)
    if not sensor:
        np.testing.assert_allclose(fast[3], ref[3], rtol=1e-10, atol=1e-12 * np.abs(
            ref[3]).max())


def test_normal_terms_without_tiles():
    """Where the stop rule has no sandwich (too few tiles: stop_tile 0) the scores are one
    row, J^T r, by both paths."""
    problem = _problem_of(False, False, tile=16)
    assert problem.stop_tile == 0
    fast = problem.normal_terms(problem.u0)
    ref = problem.pixel_terms(problem.u0)
    assert fast[3].shape == ref[3].shape == (1, problem.u0.size)
    np.testing.assert_allclose(fast[3], ref[3], rtol=1e-10)


def test_optics_matrix_is_the_sensor_stencil():
    """The host's sparse optics (pixel-area stencil, then blur, edge-extended) equals
    difflight._sensor.optics on a random image."""
    from difflight._sensor import optics

    raster = dl.RasterSettings(samples=2, psf_sigma_px=0.9, pixel_area=True)
    img = np.random.default_rng(0).normal(size=(7, 11))
    mat = _normal.optics_matrix(7, 11, raster)
    np.testing.assert_allclose(mat @ img.reshape(-1), np.asarray(
        optics(jnp.asarray(img), 2, 0.9, True)).reshape(-1), rtol=1e-12, atol=1e-14)
    assert _normal.optics_matrix(7, 11, dl.RasterSettings()) is None


@pytest.mark.parametrize("singular", [False, True])
def test_compressed_residuals_keep_loss_gradient_and_curvature(singular):
    """0.5 |r|^2 = loss, J^T r = g and J^T J = H, also with a zero row and column in H (a
    held coordinate) and g in its range; and where rounding puts g^T H^+ g above 2 loss,
    the loss is kept and the gradient shortened, never lengthened."""
    rng = np.random.default_rng(1)
    jac = rng.normal(size=(50, 5))
    if singular:
        jac[:, 1] = 0.0
    res = rng.normal(size=50)
    h, g, loss = jac.T @ jac, jac.T @ res, 0.5 * res @ res
    r, j = (np.asarray(x) for x in _normal.compressed(jnp.asarray(loss), jnp.asarray(g),
                                                      jnp.asarray(h)))
    assert r.shape == (6,) and j.shape == (6, 5)
    np.testing.assert_allclose(0.5 * r @ r, loss, rtol=1e-12)
    np.testing.assert_allclose(j.T @ r, g, rtol=1e-9, atol=1e-10 * np.abs(g).max())
    np.testing.assert_allclose(j.T @ j, h, rtol=1e-9, atol=1e-10 * np.abs(h).max())
    # the residuals exactly in the Jacobian's range: the rest of the norm is 0; a loss
    # rounded below g^T H^+ g keeps 0.5 |r|^2 = loss with J^T r a shorter g
    inside = jac @ rng.normal(size=5)
    g2, full = jac.T @ inside, 0.5 * inside @ inside
    r2, j2 = (np.asarray(x) for x in _normal.compressed(jnp.asarray(full * 0.99),
                                                        jnp.asarray(g2), jnp.asarray(h)))
    np.testing.assert_allclose(0.5 * r2 @ r2, full * 0.99, rtol=1e-12)
    np.testing.assert_allclose(j2.T @ r2, np.sqrt(0.99) * g2, rtol=1e-8,
                               atol=1e-10 * np.abs(g2).max())


def test_fits_by_both_paths_agree():
    """dl.fit through the normal equations (the default) and through the pixel Jacobian
    (normal_equations=False) end alike: status, iterations, the light and its sd."""
    target = np.asarray(dl.render(_scene(TRUE)))
    target = target + np.random.default_rng(0).normal(0, 0.01, target.shape)
    out = {}
    for normal in (True, False):
        r = dl.fit(target, _scene(GUESS), dl.FitOptions(normal_equations=normal,
                                                        recheck=False),
                   free="theta,phi,falloff,attenuation")
        out[normal] = r
        assert r.settings["normal_equations"] is normal
    a, b = out[True], out[False]
    assert a.status == b.status == dl.FitStatus.CONVERGED
    assert abs(a.iterations - b.iterations) <= 1
    for name in ("theta_deg", "phi_deg", "falloff"):
        assert abs(a.light_dicts()[0][name] - b.light_dicts()[0][name]) < 1e-6, name
        assert a.std[0][name] == pytest.approx(b.std[0][name], rel=1e-4), name


def test_pixel_jacobian_flag():
    """--pixel-jacobian reaches FitOptions; bad values of the option are one clear error."""
    from difflight._cli import build_parser, fit_options

    args = build_parser().parse_args(["fit", "t.png", "--scene", "s.toml",
                                      "--pixel-jacobian"])
    assert fit_options(args).normal_equations is False
    with pytest.raises(ValueError, match="normal_equations must be True or False"):
        dl.FitOptions(normal_equations="yes")


def test_a_mesh_finer_than_the_pixels_solves_on_the_pixel_jacobian():
    """With many more vertices than pixels M would cost more than the pixel Jacobian: the
    problem has no normal equations and the result says so."""
    scene = _scene(TRUE, res=16, subdiv=32)
    target = np.asarray(dl.render(scene))
    setup = _problem.build_problem([target], scene, dl.FitOptions(), free="theta,phi")
    assert setup.problem(setup.targets).grams is None
    assert setup.settings(dl.FitOptions())["normal_equations"] is False
    assert dl.fit(target, scene, free="theta,phi").settings["normal_equations"] is False
    coarse = _problem.build_problem([np.asarray(dl.render(_scene(TRUE)))], _scene(TRUE),
                                    dl.FitOptions(), free="theta,phi")
    assert coarse.problem(coarse.targets).grams is not None
    assert coarse.settings(dl.FitOptions())["normal_equations"] is True
