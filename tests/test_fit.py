"""The fitter: transforms, recovery on self-rendered targets, statuses, identifiability on
known degenerate cases, and the fit CLI end to end with its bad inputs."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl
from difflight._cli import fit_light_params
from difflight._params import ParamLayout, parse_free


def _scene(light, res=40, subdiv=16, normal=(0.0, -1.0, 0.0)):
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", res, res)
    wall = dl.quad((0, 0, 0), normal, (0, 0, 1), (3, 3), subdiv, dl.Material(diffuse=(0.7,) * 3))
    return dl.plan_scene(dl.Scene(camera=cam, mesh=wall, lights=(light,),
                                  global_ambient=jnp.zeros(3), background=jnp.zeros(3)))


TRUE = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(25),
                    phi=math.radians(50), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
GUESS = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(18),
                     phi=math.radians(58), falloff=1.0, attenuation=(0.2, 0.0, 1.0))


def test_transforms_round_trip_and_stay_valid():
    layout = ParamLayout.build([TRUE], [parse_free("theta,phi,falloff,attenuation,direction")])
    u0 = layout.initial([TRUE])
    (back,), _ = layout.lights(u0, [TRUE])
    np.testing.assert_allclose(back.theta, TRUE.theta, rtol=1e-9)
    np.testing.assert_allclose(back.phi, TRUE.phi, rtol=1e-9)
    np.testing.assert_allclose(back.falloff, TRUE.falloff, rtol=1e-9)
    np.testing.assert_allclose(back.direction, [0, 1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):  # every point of the unconstrained space is a valid light
        (lt,), _ = layout.lights(jnp.asarray(rng.normal(0, 5, u0.shape)), [TRUE])
        assert 0 <= float(lt.theta) <= float(lt.phi) < math.pi
        assert float(lt.falloff) > 0 and np.all(np.asarray(lt.attenuation) >= 0)
        assert np.any(np.asarray(lt.attenuation) > 0)
        assert abs(float(jnp.linalg.norm(lt.direction)) - 1) < 1e-12


def test_gauge_fixed_when_intensity_and_attenuation_free():
    layout = ParamLayout.build([TRUE], [parse_free("attenuation,diffuse")])
    assert layout.size == 5 and layout.gauges
    (lt,), _ = layout.lights(jnp.asarray([1.0, -2.0, 0.3, 0.1, 0.2]), [TRUE])
    np.testing.assert_allclose(jnp.sum(lt.attenuation), jnp.sum(TRUE.attenuation), rtol=1e-12)


def test_unknown_parameter_name():
    with pytest.raises(ValueError, match="unknown parameter name 'thetta'"):
        parse_free("thetta,phi")


@pytest.mark.parametrize("solver", ["lm", "bfgs"])
def test_recovers_cone_angles_noise_free(solver):
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    res = dl.fit(target, scene, dl.FitOptions(solver=solver, max_steps=300), lights=[GUESS], free="theta,phi,falloff")
    assert res.status is dl.FitStatus.CONVERGED, res.message
    (lt,) = res.lights
    assert abs(math.degrees(float(lt.theta)) - 25) < 0.01
    assert abs(math.degrees(float(lt.phi)) - 50) < 0.01
    assert res.metrics.rmse < 1e-5 and res.identifiability.rank == 3
    assert res.loss_history[-1] < res.loss_history[0]


def test_max_steps_status_has_a_message():
    scene = _scene(TRUE)
    res = dl.fit(np.asarray(dl.render(scene)), scene, dl.FitOptions(max_steps=1), lights=[GUESS], free="theta,phi")
    assert res.status is dl.FitStatus.MAX_STEPS and "max-steps" in res.message


def test_paper_theta_only_scales_brightness():
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene, model="paper", saturate=False))
    res = dl.fit(target, scene, dl.FitOptions(model="paper", saturate=False, max_steps=100), free="theta,phi,diffuse", lights=[GUESS])
    ident = res.identifiability
    assert ident.rank < ident.n_free
    assert any("theta only scales brightness" in u for u in ident.unidentified)
    assert res.std[0]["theta_deg"] is None  # reported as undetermined, not a number


def test_opengl_has_no_inner_cone():
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene, model="opengl"))
    res = dl.fit(target, scene, dl.FitOptions(model="opengl"), free="theta,phi", lights=[GUESS])
    assert any("theta does not enter the opengl model" in u
               for u in res.identifiability.unidentified)
    assert res.std[0]["theta_deg"] is None
    # The OpenGL cutoff is a hard edge: phi has no gradient, and the report says so.
    assert any("hard edge" in u for u in res.identifiability.unidentified)


def test_bad_targets():
    scene = _scene(TRUE)
    with pytest.raises(ValueError, match="black"):
        dl.fit(np.zeros((40, 40, 3)), scene)
    with pytest.raises(ValueError, match="camera is 40x40"):
        dl.fit(np.ones((30, 40, 3)) * 0.5, scene)
    away = dl.SpotLight((0.0, -1.2, 0.0), (0.0, -1.0, 0.0))
    with pytest.raises(ValueError, match="lights none of the fitted pixels"):
        dl.fit(np.asarray(dl.render(scene)), scene, lights=[away])


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    text = open(os.path.join(os.path.dirname(__file__), "..", "data", "demo_scene.toml")).read()
    text = text.replace("width = 256", "width = 48").replace("height = 256", "height = 48")
    text = text.replace("subdivisions = 64", "subdivisions = 16")
    (d / "true.toml").write_text(text)
    (d / "guess.toml").write_text(text.replace("theta_deg = 25.0", "theta_deg = 18.0")
                                  .replace("phi_deg = 50.0", "phi_deg = 58.0"))
    from difflight._cli import main

    assert main(["render", str(d / "true.toml"), "--out", str(d / "target.png"), "--quiet"]) == 0
    return d


def test_cli_fit_end_to_end(demo_files, capsys):
    d = demo_files
    code = fit_light_params([str(d / "target.png"), "--scene", str(d / "guess.toml"),
                             "--free", "theta,phi,falloff", "--out", str(d / "r.json"),
                             "--report", str(d / "r.png"), "--quiet"])
    assert code == 0
    doc = json.loads((d / "r.json").read_text())
    assert doc["status"] == "converged" and doc["model"] == "d3d9"
    for key in ("message", "iterations", "time_s", "lights", "std", "identifiability",
                "metrics"):
        assert key in doc
    assert abs(doc["lights"][0]["theta_deg"] - 25) < 0.3  # 8-bit sRGB target
    assert abs(doc["lights"][0]["phi_deg"] - 50) < 0.3
    assert (d / "r.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("extra, needle", [
    (["--free", "theta,bogus"], "unknown parameter name"),
    (["--out", "/nonexistent-dir/r.json"], "does not exist"),
])
def test_cli_fit_bad_input(demo_files, extra, needle, capsys):
    d = demo_files
    code = fit_light_params([str(d / "target.png"), "--scene", str(d / "guess.toml"),
                             "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and len(err.splitlines()) == 1, err


def test_cli_fit_missing_target(demo_files, capsys):
    d = demo_files
    code = fit_light_params([str(d / "nope.png"), "--scene", str(d / "guess.toml"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "nope.png" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("solver", ["gn", "dogleg"])
def test_other_least_squares_solvers(solver):
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    near = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(23),
                        phi=math.radians(52), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
    res = dl.fit(target, scene, dl.FitOptions(solver=solver), lights=[near], free="theta,phi")
    assert res.status is dl.FitStatus.CONVERGED, res.message
    assert abs(math.degrees(float(res.lights[0].theta)) - 25) < 0.01
    assert abs(math.degrees(float(res.lights[0].phi)) - 50) < 0.01


def test_adam_baseline_reduces_the_loss():
    scene = _scene(TRUE)
    res = dl.fit(np.asarray(dl.render(scene)), scene, dl.FitOptions(solver="adam", max_steps=150, learning_rate=0.05), lights=[GUESS], free="theta,phi")
    assert res.loss_history[-1] < 0.01 * res.loss_history[0]
    assert res.status in (dl.FitStatus.CONVERGED, dl.FitStatus.MAX_STEPS)


def test_exposure_gain_is_a_nuisance():
    scene = _scene(TRUE)
    target = 0.6 * np.asarray(dl.render(scene))
    res = dl.fit(target, scene, dl.FitOptions(exposure=True), lights=[GUESS], free="theta,phi,falloff")
    assert res.converged, res.message
    assert abs(res.gain - 0.6) < 1e-3
    assert abs(math.degrees(float(res.lights[0].theta)) - 25) < 0.01


def test_model_selection_prefers_the_smallest_model_that_fits():
    scene = _scene(TRUE, res=32, subdiv=12)
    target = np.asarray(dl.render(scene))
    selection = dl.select_model(target, scene, free="theta,phi,falloff",
                                models=("d3d9", "opengl"))
    best, table = selection.best, selection.table()
    assert best.model == "d3d9"
    assert len(selection.candidates) == 4 and selection.get("opengl", 2).result.model == "opengl"
    assert (table[0]["model"], table[0]["lights"]) == ("d3d9", 1)
    assert [r["bic"] for r in table] == sorted(r["bic"] for r in table)


@pytest.fixture()
def clipped_png(tmp_path):
    path = tmp_path / "white.png"
    dl.write_image(path, np.ones((48, 48, 3)))
    return path


def test_cli_all_clipped_image(demo_files, clipped_png, capsys):
    code = fit_light_params([str(clipped_png), "--scene", str(demo_files / "guess.toml"),
                             "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "clipped" in err and len(err.splitlines()) == 1, err


def test_cli_wrong_size_and_bad_scene(demo_files, tmp_path, capsys):
    small = tmp_path / "small.png"
    dl.write_image(small, np.full((20, 30, 3), 0.3))
    assert fit_light_params([str(small), "--scene", str(demo_files / "guess.toml"),
                             "--quiet"]) == 2
    assert "30x20" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera\n")
    assert fit_light_params([str(demo_files / "target.png"), "--scene", str(bad),
                             "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.toml" in err and len(err.splitlines()) == 1


def test_fit_batch_matches_one_fit_per_image():
    """fit_batch (one vmapped solve) gives each image the fit that fit() gives it alone."""
    truths = [(22.0, 47.0), (25.0, 50.0), (28.0, 54.0)]
    scene = _scene(TRUE)
    targets = []
    for th, ph in truths:
        lt = dl.SpotLight(TRUE.position, TRUE.direction, theta=math.radians(th),
                          phi=math.radians(ph), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
        targets.append(np.asarray(dl.render(scene, lt)))
    batch = dl.fit_batch(targets, scene, dl.FitOptions(vectorize=True), free="theta,phi", lights=[GUESS])
    assert len(batch) == len(targets)
    for (th, ph), b, t in zip(truths, batch, targets):
        one = dl.fit(t, scene, free="theta,phi", lights=[GUESS])
        assert b.status is dl.FitStatus.CONVERGED, b.message
        assert math.degrees(float(b.lights[0].theta)) == pytest.approx(th, abs=1e-3)
        assert math.degrees(float(b.lights[0].phi)) == pytest.approx(ph, abs=1e-3)
        assert float(b.lights[0].theta) == pytest.approx(float(one.lights[0].theta), abs=1e-5)
        assert b.std[0]["theta_deg"] == pytest.approx(one.std[0]["theta_deg"], rel=0.05)
        assert b.targets[0].image is not None and b.rss >= 0


def test_fit_batch_bad_input():
    with pytest.raises(ValueError, match="no targets"):
        dl.fit_batch([], _scene(TRUE))
    img = np.asarray(dl.render(_scene(TRUE)))
    with pytest.raises(ValueError, match="camera is 40x40"):
        dl.fit_batch([img, img[:20]], _scene(TRUE), free="theta,phi", lights=[GUESS])
    seq = dl.fit_batch([img, img], _scene(TRUE), dl.FitOptions(vectorize=False), free="theta,phi", lights=[GUESS])
    assert [r.status for r in seq] == [dl.FitStatus.CONVERGED] * 2


def test_fit_batch_censored_stage_matches_fit():
    """Targets with channels at the black level take the censored second stage in both."""
    scene = _scene(TRUE)
    rng = np.random.default_rng(0)
    clean = np.asarray(dl.render(scene, TRUE))
    targets = [np.maximum(clean + rng.normal(0.0, 0.004, clean.shape), 0.0).astype(np.float32)
               for _ in range(2)]
    levels = (0.001, 10.0)
    batch = dl.fit_batch(targets, scene, dl.FitOptions(levels=levels, vectorize=True), free="theta,phi", lights=[GUESS])
    for b, t in zip(batch, targets):
        one = dl.fit(t, scene, dl.FitOptions(levels=levels), free="theta,phi", lights=[GUESS])
        assert b.targets[0].censored.any()
        assert b.iterations > 0 and b.status is one.status
        assert float(b.lights[0].phi) == pytest.approx(float(one.lights[0].phi), abs=1e-4)
        assert float(b.lights[0].theta) == pytest.approx(float(one.lights[0].theta), abs=1e-4)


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
        samples=2 if sensor else 1, psf_sigma_px=0.7 if sensor else 0.0))
    other = dl.plan_scene(other)
    imgs = [np.asarray(dl.render(s, TRUE)) for s in (scene, other)]
    setup = _problem.build_problem(
        imgs, [scene, other], dl.FitOptions(shading="vertex", exposure=True,
                                            levels=(0.002, 10.0) if tobit else None),
        free="theta,phi,falloff,attenuation,diffuse,position,direction", lights=[GUESS])
    problem = setup.problem(setup.targets)
    problem = dataclasses.replace(problem, tobit=tobit, sigma=jnp.asarray(0.01))
    u = problem.u0 + 0.05 * jnp.arange(problem.u0.size) / problem.u0.size
    r, jac = problem.residuals_and_jac(u)
    np.testing.assert_allclose(r, problem.residuals(u), rtol=1e-10, atol=1e-12)
    ref = jax.jacfwd(problem.residuals)(u)
    assert jac.shape == ref.shape and float(jnp.max(jnp.abs(ref))) > 0
    np.testing.assert_allclose(jac, ref, rtol=1e-9, atol=1e-11 * float(jnp.max(jnp.abs(ref))))


def _trailing_repeats(history):
    """Steps at the end of a loss history that did not lower the loss (rejected steps)."""
    h = np.asarray(history)
    k = 0
    while k + 1 < h.size and h[-1 - k] >= h[-2 - k]:
        k += 1
    return k


def test_stationary_stop_ends_the_solve_at_the_minimum():
    """With noise the solve stops once the Gauss-Newton step left is under 0.01 standard
    errors (checked here against an independent float64 Gauss-Newton step from jax.jacfwd),
    not after a run of rejected steps at the precision floor (before: 5 to 10 of them)."""
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    target = target + np.random.default_rng(1).normal(0.0, 0.01, target.shape)
    res = dl.fit(target, scene, lights=[GUESS], free="theta,phi")
    assert res.status is dl.FitStatus.CONVERGED, res.message
    assert _trailing_repeats(res.loss_history) <= 1, res.loss_history
    (lt,) = res.lights

    def residuals(angles_deg):
        light = dl.SpotLight(lt.position, lt.direction, diffuse=lt.diffuse,
                             theta=jnp.radians(angles_deg[0]), phi=jnp.radians(angles_deg[1]),
                             falloff=lt.falloff, attenuation=lt.attenuation)
        return (dl.render(scene, light) - target).reshape(-1)

    at = jnp.asarray([math.degrees(float(lt.theta)), math.degrees(float(lt.phi))])
    step = np.linalg.lstsq(np.asarray(jax.jacfwd(residuals)(at)),
                           -np.asarray(residuals(at)), rcond=None)[0]
    std = np.array([res.std[0]["theta_deg"], res.std[0]["phi_deg"]])
    assert np.all(np.abs(step) < 0.01 * std), (step, std)


def test_float32_fit_stops_at_the_rounding_floor(tmp_path):
    """In float32 (the library's default precision; the suite runs float64) a noise-free fit
    reaches the rounding floor and stops there: before, it took 10 rejected steps to stop."""
    import subprocess
    import sys

    code = (
        "import json, math, sys; sys.path.insert(0, 'tests')\n"
        "import numpy as np, difflight as dl\n"
        "from test_fit import _scene, TRUE, GUESS\n"
        "scene = _scene(TRUE)\n"
        "target = np.asarray(dl.render(scene))\n"
        "assert target.dtype == np.float32\n"
        "res = dl.fit(target, scene, lights=[GUESS], free='theta,phi,diffuse')\n"
        "lt = res.lights[0]\n"
        "print(json.dumps({'status': res.status.value, 'history': res.loss_history,\n"
        "                  'theta': math.degrees(float(lt.theta)),\n"
        "                  'phi': math.degrees(float(lt.phi))}))\n")
    env = {**os.environ, "JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["status"] == dl.FitStatus.CONVERGED.value
    assert abs(got["theta"] - 25) < 1e-3 and abs(got["phi"] - 50) < 1e-3
    assert _trailing_repeats(got["history"]) <= 2, got["history"]
