"""The fit pipeline (difflight._fit): recovery on self-rendered targets from near guesses,
statuses, identifiability on known degenerate cases, every solver, and fit_batch against
fit."""

import math

import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl


@pytest.mark.parametrize("solver", ["lm", "bfgs"])
def test_recovers_cone_angles_noise_free(solver):
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    res = dl.fit(target, scene, dl.FitOptions(solver=solver, max_steps=300), lights=[GUESS],
                 free="theta,phi,falloff")
    assert res.status is dl.FitStatus.CONVERGED, res.message
    (lt,) = res.lights
    assert abs(math.degrees(float(lt.theta)) - 25) < 0.01
    assert abs(math.degrees(float(lt.phi)) - 50) < 0.01
    assert res.metrics.rmse < 1e-5 and res.identifiability.rank == 3
    assert res.loss_history[-1] < res.loss_history[0]


def test_max_steps_status_has_a_message():
    scene = _scene(TRUE)
    res = dl.fit(np.asarray(dl.render(scene)), scene, dl.FitOptions(max_steps=1), lights=[GUESS],
                 free="theta,phi")
    assert res.status is dl.FitStatus.MAX_STEPS and "max-steps" in res.message


def test_paper_theta_only_scales_brightness():
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene, model="paper", saturate=False))
    res = dl.fit(target, scene, dl.FitOptions(model="paper", saturate=False, max_steps=100),
                 free="theta,phi,diffuse", lights=[GUESS])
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
    res = dl.fit(np.asarray(dl.render(scene)), scene,
                 dl.FitOptions(solver="adam", max_steps=150, learning_rate=0.05), lights=[GUESS],
                 free="theta,phi")
    assert res.loss_history[-1] < 0.01 * res.loss_history[0]
    assert res.status in (dl.FitStatus.CONVERGED, dl.FitStatus.MAX_STEPS)


def test_exposure_gain_is_a_nuisance():
    scene = _scene(TRUE)
    target = 0.6 * np.asarray(dl.render(scene))
    res = dl.fit(target, scene, dl.FitOptions(exposure=True), lights=[GUESS],
                 free="theta,phi,falloff")
    assert res.converged, res.message
    assert abs(res.gain - 0.6) < 1e-3
    assert abs(math.degrees(float(res.lights[0].theta)) - 25) < 0.01



def test_fit_batch_matches_one_fit_per_image():
    """fit_batch (one vmapped solve) gives each image the fit that fit() gives it alone."""
    truths = [(22.0, 47.0), (25.0, 50.0), (28.0, 54.0)]
    scene = _scene(TRUE)
    targets = []
    for th, ph in truths:
        lt = dl.SpotLight(TRUE.position, TRUE.direction, theta=math.radians(th),
                          phi=math.radians(ph), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
        targets.append(np.asarray(dl.render(scene, lt)))
    batch = dl.fit_batch(targets, scene, dl.FitOptions(vectorize=True), free="theta,phi",
                         lights=[GUESS])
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
    seq = dl.fit_batch([img, img], _scene(TRUE), dl.FitOptions(vectorize=False), free="theta,phi",
                       lights=[GUESS])
    assert [r.status for r in seq] == [dl.FitStatus.CONVERGED] * 2


def test_fit_batch_censored_stage_matches_fit():
    """Targets with channels at the black level take the censored second stage in both."""
    scene = _scene(TRUE)
    rng = np.random.default_rng(0)
    clean = np.asarray(dl.render(scene, TRUE))
    targets = [np.maximum(clean + rng.normal(0.0, 0.004, clean.shape), 0.0).astype(np.float32)
               for _ in range(2)]
    levels = (0.001, 10.0)
    batch = dl.fit_batch(targets, scene, dl.FitOptions(levels=levels, vectorize=True),
                         free="theta,phi", lights=[GUESS])
    for b, t in zip(batch, targets):
        one = dl.fit(t, scene, dl.FitOptions(levels=levels), free="theta,phi", lights=[GUESS])
        assert b.targets[0].censored.any()
        assert b.iterations > 0 and b.status is one.status
        assert float(b.lights[0].phi) == pytest.approx(float(one.lights[0].phi), abs=1e-4)
        assert float(b.lights[0].theta) == pytest.approx(float(one.lights[0].theta), abs=1e-4)


