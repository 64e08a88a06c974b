"""A fit that does not explain its image is solved again, and never ends `converged` with a
structured misfit far above the noise (difflight._fit.recheck, Goodness.consistent)."""

import math

import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl
from difflight._result import AUTOCORR_MAX, CHI2_MODEL_MAX


@pytest.fixture(scope="module")
def photo():
    """An 8-bit sRGB photo of the fit scenes' spot with 1% noise in code values."""
    rng = np.random.default_rng(0)
    scene = _scene(TRUE, res=48, subdiv=16)
    img = np.asarray(dl.render(scene))
    codes = np.round(np.clip(dl.linear_to_srgb(img) + rng.normal(0, 0.01, img.shape), 0, 1)
                     * 255)
    return scene, dl.srgb_to_linear(codes / 255).astype(np.float32)


OPTIONS = dl.FitOptions(init="scene", levels=(0.0, 1.0))


def _spot(**kw):
    args = dict(position=GUESS.position, direction=GUESS.direction, theta=GUESS.theta,
                phi=GUESS.phi, falloff=1.0, attenuation=GUESS.attenuation) | kw
    return dl.SpotLight(args.pop("position"), args.pop("direction"), **args)


def test_a_right_fit_is_consistent(photo):
    scene, target = photo
    r = dl.fit(target, scene, OPTIONS, lights=[GUESS])
    assert r.status is dl.FitStatus.CONVERGED and r.goodness.consistent
    assert "solved again" not in r.message
    assert abs(math.degrees(float(r.lights[0].phi)) - 50.0) < 0.5


def test_a_far_start_is_solved_again_from_the_image(photo):
    """From theta 2 / phi 150 the solve ends far off; the recheck's restart from the
    image's first guess finds the spot."""
    scene, target = photo
    far = _spot(theta=math.radians(2.0), phi=math.radians(150.0))
    plain = dl.fit(target, scene, OPTIONS.replace(recheck=False), lights=[far])
    assert plain.status is not dl.FitStatus.CONVERGED or not plain.goodness.consistent
    r = dl.fit(target, scene, OPTIONS, lights=[far])
    assert r.status is dl.FitStatus.CONVERGED and r.goodness.consistent
    assert "then from the image's first guess" in r.message  # the re-opened cone did not do
    assert "kept the restart from the image's first guess" in r.message
    assert abs(math.degrees(float(r.lights[0].phi)) - 50.0) < 0.5
    assert abs(math.degrees(float(r.lights[0].theta)) - 25.0) < 1.0
    assert r.time_s["total"] > plain.time_s["total"] * 0.5  # both solves counted


def test_a_light_held_in_the_wrong_place_is_a_model_mismatch(photo):
    """Position held 5 cm off: no start explains the image; the fit says so (not
    `converged`, exit 1 on the command line) and names what to try."""
    scene, target = photo
    off = _spot(position=(0.05, -1.2, 0.0))
    r = dl.fit(target, scene, OPTIONS, lights=[off])
    assert r.status is dl.FitStatus.MODEL_MISMATCH, r.message
    assert not r.converged and not r.goodness.consistent
    assert "free position and direction" in r.message
    doc = r.to_json()
    assert doc["status"] == "model_mismatch" and doc["goodness"]["consistent"] is False
    # Without the second solves the held check alone says so: it leaves the position
    # unscored (difflight._held.UNSCORED), but the held direction would explain the misfit.
    plain = dl.fit(target, scene, OPTIONS.replace(recheck=False), lights=[off])
    assert plain.status is dl.FitStatus.MODEL_MISMATCH, plain.message
    assert plain.message.startswith("the solver met its tolerance")
    assert "light0.direction" in plain.message
    assert "light0.position" not in plain.identifiability.held


def test_consistency_rule():
    def g(chi2, ac):
        return dl.Goodness(chi2_red=chi2, dof=10, autocorr=ac, blob_fraction=0.0,
                           noise_sd=(0.01,), noise_method=("m",), floor_fraction=(0.0,),
                           chi2_model=chi2)
    assert g(CHI2_MODEL_MAX * 2, AUTOCORR_MAX / 2).consistent  # unstructured: noise misjudged
    assert g(CHI2_MODEL_MAX / 2, 0.99).consistent  # structured but within noise + floor
    assert not g(CHI2_MODEL_MAX * 2, 0.99).consistent
    assert g(math.nan, math.nan).consistent  # nothing to judge by


def test_options_check_recheck_and_model_error():
    with pytest.raises(ValueError, match="recheck"):
        dl.FitOptions(recheck="yes")
    with pytest.raises(ValueError, match="model_error"):
        dl.FitOptions(model_error=-0.1)


class _StopAtSecondSolve(dl.Monitor):
    """Asks to stop once the recheck's second solve has begun."""

    def __init__(self):
        self.second = False

    def stage(self, name):
        self.second = self.second or name.startswith("inconsistent with the image")

    def should_stop(self):
        return self.second


def test_stopped_during_the_second_solve_ends_interrupted(photo):
    scene, target = photo
    off = _spot(position=(0.05, -1.2, 0.0))
    r = dl.fit(target, scene, OPTIONS, lights=[off], monitor=_StopAtSecondSolve())
    assert r.status is dl.FitStatus.INTERRUPTED
    assert "solved again" in r.message


def test_only_a_collapsed_free_cone_is_reopened():
    """_reopened: theta at the floor or at phi gets 0.6 phi and falloff 1 (where free); an
    open cone, or one whose theta is held, is left alone."""
    from difflight._fit import _reopened

    def result(theta_deg, free=("theta", "phi", "falloff")):
        lt = _spot(theta=math.radians(theta_deg), phi=math.radians(50.0), falloff=0.3)
        return dl.FitResult(model="d3d9", status=dl.FitStatus.CONVERGED, message="",
                            iterations=1, loss_history=[1.0], time_s={}, lights=[lt],
                            gain=1.0, std=[{}], identifiability=None, metrics=None,
                            n_residuals=1, rss=1.0, solver="lm", free=(free,))
    for collapsed in (0.16, 4.9, 45.1, 50.0):
        (lt,) = _reopened(result(collapsed))
        assert math.degrees(float(lt.theta)) == pytest.approx(30.0, rel=1e-6)
        assert float(lt.falloff) == 1.0 and math.degrees(float(lt.phi)) == pytest.approx(50.0)
    assert _reopened(result(25.0)) is None
    assert _reopened(result(0.16, free=("phi", "falloff"))) is None
    (lt,) = _reopened(result(0.16, free=("theta", "phi")))
    assert float(lt.falloff) == pytest.approx(0.3)  # held: kept
