"""The sensor stage: N x N stratified sub-pixel samples, the pixel-area correction and the
Gaussian optical blur.

Checked against the exact image of ``test_exact_shading`` (float64 ray casts of the D3D9
formula), averaged over the same sub-pixel rays and blurred with scipy's Gaussian filter;
the cached paths (fragments, VertexMap) against the direct render; and in the fitter."""

import dataclasses
import math
import re

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from test_exact_shading import GLOBAL, LIGHT, _d3d9, _float32, _room_case

import difflight as dl
from difflight._sensor import area, resolve


def _exact_room(samples: int):
    """Exact room image at N x N sub-pixels, averaged per pixel, float64."""
    cam, mesh, (pos, axis, theta, phi), hit, normals, _ = _room_case(samples)
    img = _d3d9(hit, normals, pos, axis, (theta, phi))
    img = img.reshape(cam.height, samples, cam.width, samples, 3).mean(axis=(1, 3))
    light = dl.SpotLight(pos, axis, **dict(LIGHT, theta=theta, phi=phi))
    scene = dl.Scene(camera=cam, mesh=mesh, lights=(light,), global_ambient=jnp.full(3, GLOBAL),
                     background=jnp.zeros(3))
    return scene, img


@pytest.mark.parametrize("samples, psf", [(3, 0.0), (2, 1.3)])
def test_supersampled_render_matches_the_exact_average(samples, psf):
    scene, exact = _exact_room(samples)
    if psf:
        exact = np.stack([gaussian_filter(exact[..., c], psf, mode="nearest", truncate=4.0)
                          for c in range(3)], -1)
    got = np.asarray(dl.render(_float32(scene), shading="pixel", samples=samples,
                               psf_sigma_px=psf), np.float64)
    assert got.shape == exact.shape == (scene.camera.height, scene.camera.width, 3)
    lit = exact.max(-1) > 0.05
    assert lit.sum() > 300
    rel = (np.abs(got - exact) / np.maximum(exact, 1e-3)).max(-1)[lit]
    assert np.percentile(rel, 99) <= 1e-4, np.percentile(rel, 99)
    # And it is not the one-sample image: the cone's edge is antialiased.
    one = np.asarray(dl.render(scene, shading="pixel"))
    assert np.abs(one - got).max() > 0.02


@pytest.mark.parametrize("samples", [1, 2, 3])
def test_pixel_area_is_the_area_integral_of_a_quadratic(samples):
    """The midpoint average plus the stencil is exact for any quadratic, away from the border."""
    h, w = 9, 11
    coef = (0.3, -0.7, 0.05, 0.02, -0.04, 0.03)  # 1, x, y, x^2, y^2, x y

    def f(x, y):
        return (coef[0] + coef[1] * x + coef[2] * y + coef[3] * x * x + coef[4] * y * y
                + coef[5] * x * y)

    sub = (np.arange(samples * w) + 0.5) / samples
    x, y = np.meshgrid(sub, (np.arange(samples * h) + 0.5) / samples, indexing="xy")
    midpoint = resolve(jnp.asarray(f(x, y)), samples)
    # The exact integral over pixel [j, j+1] x [i, i+1]: f at the centre plus (f_xx + f_yy)/24.
    cx, cy = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5, indexing="xy")
    exact = f(cx, cy) + (2 * coef[3] + 2 * coef[4]) / 24
    got = np.asarray(area(midpoint, samples))
    np.testing.assert_allclose(got[1:-1, 1:-1], exact[1:-1, 1:-1], rtol=0, atol=1e-12)
    # And the midpoint rule alone is not: the correction is what closes the gap.
    assert np.abs(np.asarray(midpoint) - exact)[1:-1, 1:-1].min() > 1e-4 / samples**2


def test_pixel_area_brings_one_sample_toward_the_area_integral():
    """On the exact room (a cone edge, a kink at Theta), one sample with the correction is
    nearer the 8 x 8-sample integral than one sample alone."""
    scene, fine = _exact_room(8)
    lit = fine.max(-1) > 0.05
    errors = {}
    for pixel_area in (False, True):
        got = np.asarray(dl.render(_float32(scene), shading="pixel", samples=1,
                                   pixel_area=pixel_area), np.float64)
        errors[pixel_area] = np.sqrt(np.mean((got - fine)[1:-1, 1:-1][lit[1:-1, 1:-1]] ** 2))
    assert errors[True] < 0.6 * errors[False], errors


def test_cached_paths_match_the_direct_render():
    scene, _ = _exact_room(1)
    raster = dataclasses.replace(scene.raster, samples=2, psf_sigma_px=0.8, pixel_area=True)
    scene = dl.plan_scene(dataclasses.replace(scene, raster=raster))
    direct = dl.render(scene)
    frags = dl.rasterize_scene(scene)
    assert frags.background.shape == (2 * scene.camera.height, 2 * scene.camera.width)
    np.testing.assert_allclose(dl.render(scene, fragments=frags), direct, atol=1e-12)
    vmap = dl.vertex_map(frags, scene.mesh.faces, samples=2)
    np.testing.assert_allclose(dl.render(scene, fragments=vmap), direct, atol=1e-12)
    with pytest.raises(ValueError, match="samples=1"):
        dl.render(scene, fragments=vmap, samples=1)


def test_sensor_settings_are_checked():
    with pytest.raises(ValueError, match="samples"):
        dl.RasterSettings(samples=0)
    with pytest.raises(ValueError, match="psf_sigma_px"):
        dl.RasterSettings(psf_sigma_px=-1.0)
    with pytest.raises(ValueError, match="pixel_area must be true or false"):
        dl.RasterSettings(pixel_area=1)


def test_scene_file_sets_samples_and_blur(tmp_path):
    text = open("data/demo_scene.toml").read().replace("width = 256", "width = 16").replace(
        "height = 256", "height = 16").replace("subdivisions = 64", "subdivisions = 4")
    path = tmp_path / "s.toml"
    path.write_text(text.replace("[render]", "[render]\nsamples = 3\npsf_sigma_px = 0.5\n"
                                 "pixel_area = true"))
    scene = dl.load_scene(str(path))
    assert (scene.raster.samples, scene.raster.psf_sigma_px, scene.raster.pixel_area) == (
        3, 0.5, True)
    assert dl.render(scene).shape == (16, 16, 3)


@pytest.mark.parametrize("shading", ["vertex", "pixel"])
def test_fit_with_samples_and_blur(shading):
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", 32, 32)
    wall = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 16, dl.Material(diffuse=(0.7,) * 3))
    truth = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(25),
                         phi=math.radians(50), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
    guess = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(20),
                         phi=math.radians(55), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
    scene = dl.plan_scene(dl.Scene(
        camera=cam, mesh=wall, lights=(guess,), global_ambient=jnp.zeros(3),
        background=jnp.zeros(3), shading=shading,
        raster=dl.RasterSettings(samples=2, psf_sigma_px=0.8, pixel_area=True)))
    target = np.asarray(dl.render(scene, truth))
    result = dl.fit(target, scene, free="theta,phi")
    assert result.status.value == "converged", result.message
    assert float(result.lights[0].theta) == pytest.approx(float(truth.theta), abs=1e-3)
    assert float(result.lights[0].phi) == pytest.approx(float(truth.phi), abs=1e-3)




def _z_scores(result, truth: dict) -> dict:
    """(fitted - true) / reported sd of light 0, per parameter name."""
    lt, out = result.light_dicts()[0], {}
    for key, want in truth.items():
        for k, (x, t, sd) in enumerate(zip(np.atleast_1d(lt[key]), np.atleast_1d(want),
                                           np.atleast_1d(result.std[0][key]))):
            out[key + (f"[{k}]" if np.ndim(want) else "")] = (x - t) / sd
    return out


def test_the_pixel_integral_shift_makes_the_sd_cover_independent_targets(tmp_path):
    """Independent targets integrated over each pixel, noise-free, fitted with one sample
    per pixel: their bias never shows in the residuals' scatter (issue 15: the numpy
    target's phi 4-8 sd off in 8 of 240 coverage fits; the exact room's sharp cone edge 8 sd
    off with the pixel-area correction on). The robust sd counts the estimated shift that
    integrating each pixel exactly would make (``pixel_integral_shift``), and the truth lies
    within 2 of them on the smooth wall, 3 on the sharp edge; the shift points from the fit
    toward the truth."""
    from exact_photo import GUESSES, TRUTH, exact_image, scene_text

    path = tmp_path / "numpy.toml"
    path.write_text(scene_text(64, 16, GUESSES["rough"]))
    wall = dl.load_scene(str(path))
    target = exact_image(wall.camera, 4)  # the mean of 4 x 4 exact rays per pixel
    truth = {"theta_deg": TRUTH["theta"], "phi_deg": TRUTH["phi"], "falloff": TRUTH["falloff"],
             "attenuation": TRUTH["attenuation"]}
    for pixel_area in (False, True):
        r = dl.fit(target, dl.with_sensor(wall, pixel_area=pixel_area),
                   dl.FitOptions(shading="pixel"))
        assert r.status.value == "converged", r.message
        z = _z_scores(r, truth)
        assert "each pixel's area" in r.identifiability.covariance_line()
        if pixel_area:
            assert "sub-pixels" not in r.message  # a shift under 0.2 degrees
            assert max(abs(v) for v in z.values()) <= 2.0, (pixel_area, z)
            continue
        # at pixel centres phi ended 0.70 degrees off (shift -0.61): solved again with 2 x 2
        # sub-pixels and the pixel-area correction, phi 0.05 off (measured; its sd 0.06, the
        # largest z 2.45, on attenuation[0])
        assert "solved again with 2x2 sub-pixels" in r.message
        assert abs(r.light_dicts()[0]["phi_deg"] - TRUTH["phi"]) < 0.2
        assert max(abs(v) for v in z.values()) <= 3.0, (pixel_area, z)

    # theta 60, phi 66: a penumbra a few pixels wide. Fitted at pixel centres, phi ended 1.10
    # degrees off (a wrong answer by issue 15's definition) with a shift of -0.48 degrees;
    # so it is solved again with 2 x 2 sub-pixels and the pixel-area correction
    # (difflight._refine): 0.05 / 0.08 degrees off, measured.
    room, fine = _exact_room(8)
    room = dl.plan_scene(dataclasses.replace(room, shading="pixel"))
    r = dl.fit(fine, room, free="theta,phi")
    assert r.status.value == "converged", r.message
    assert re.search(r"solved again with 2x2 sub-pixels and the pixel-area correction: "
                     r"integrating each pixel would have moved .*light0.phi_deg -0.[3-6]",
                     r.message)
    assert r.settings["samples"] == 2 and r.settings["pixel_area"] is True
    light = room.lights[0]
    truth = {"theta_deg": math.degrees(float(light.theta)),
             "phi_deg": math.degrees(float(light.phi))}
    for key, value in truth.items():
        assert abs(r.light_dicts()[0][key] - value) < 0.2, (key, r.light_dicts()[0][key])
    z = _z_scores(r, truth)
    assert max(abs(v) for v in z.values()) <= 3.0, z
    shift = r.identifiability.covariance["pixel_integral_shift"]
    for key in ("theta", "phi"):
        assert np.sign(shift[f"light0.{key}_deg"]) == -np.sign(z[f"{key}_deg"]), (shift, z)


@pytest.mark.parametrize("samples, pixel_area", [(1, False), (1, True), (2, False)])
def test_integral_change_transpose_is_its_adjoint(samples, pixel_area):
    """<C x, y> = <x, C^T y> for the host-side change to the exact pixel integral (the
    covariance's shift uses C^T on the residuals instead of C on every Jacobian column),
    and C is the stencils it names."""
    from difflight._sensor import area_error, integral_change

    rng = np.random.default_rng(samples)
    x, y = rng.normal(size=(2, 9, 7, 3))
    cx = integral_change(x, samples, pixel_area)
    want = np.asarray(area_error(jnp.asarray(x), samples)) + (
        0.0 if pixel_area else np.asarray(area(jnp.asarray(x), samples)) - x)
    np.testing.assert_allclose(cx, want, atol=1e-12)
    lhs = np.sum(cx * y)
    rhs = np.sum(x * integral_change(y, samples, pixel_area, transpose=True))
    assert lhs == pytest.approx(rhs, rel=1e-12)


def test_a_point_sampled_target_keeps_its_pixel_centres():
    """difflight's own render samples pixel centres: on its sharp cone edge the estimated
    pixel-integral shift exceeds 0.2 degrees, but the fit sits at the image's noise, so it
    is not solved again with finer pixels (difflight._refine); nor is a refit that fits
    worse kept."""
    from fit_scenes import GUESS, TRUE, _scene

    from difflight._fit import _fit_once
    from difflight._refine import ABOVE_NOISE, SHIFT_DEG, finer_pixels

    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    r = dl.fit(target, scene, lights=[GUESS], free="theta,phi")
    assert r.status.value == "converged" and "sub-pixels" not in r.message, r.message
    shift = r.identifiability.covariance["pixel_integral_shift"]
    assert abs(shift["light0.theta_deg"]) > SHIFT_DEG and r.goodness.chi2_red < ABOVE_NOISE
    assert r.settings["samples"] == 1 and r.settings["pixel_area"] is False
    assert math.degrees(float(r.lights[0].theta)) == pytest.approx(25.0, abs=1e-4)
    again = finer_pixels(r, {"light0.theta_deg": shift["light0.theta_deg"]}, _fit_once,
                         target, scene, dl.FitOptions(), "theta,phi", dl.Monitor())
    assert re.search(r"but 2x2 sub-pixels and the pixel-area correction fitted no better "
                     r"\(sum of squares [\d.e-]+ against [\d.e-]+\): kept the scene's sensor",
                     again.message), again.message
    assert again.lights is r.lights and again.settings["samples"] == 1
