"""The identifiability diagnostics against a plain SVD reference (they work on the Gram
matrix, falling back to the SVD of J near singularity); the goodness of fit against the
target's own noise, on known residuals and on a right and a deliberately wrong fit."""

import math

import numpy as np
import pytest
from common import EIGHT_BIT, photo
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl
from difflight._diagnostics import identifiability
from difflight._goodness import goodness
from difflight._noise import NoiseEstimate
from difflight._targets import Target

NAMES = [f"p{i}" for i in range(5)]


def _reference(J, r):
    """Column-scaled SVD and the Gauss-Newton covariance of a full-rank J, no gauge."""
    cb = np.linalg.norm(J, axis=0)
    s = np.linalg.svd(J / cb, compute_uv=False)
    n, q = J.shape
    sigma2 = float(np.sum(r**2)) / (n - q)
    return s, np.sqrt(np.diag(sigma2 * np.linalg.inv(J.T @ J)))


@pytest.mark.parametrize("spread", [1.0, 1e-3, 3e-5])
def test_identifiability_matches_the_svd(spread):
    """Well conditioned, and with a weak direction (singular values down to 3e-5 of the
    largest: Gram path above 1e-6, still resolved)."""
    rng = np.random.default_rng(3)
    n, q = 4000, 5
    u, _ = np.linalg.qr(rng.normal(size=(n, q)))
    v, _ = np.linalg.qr(rng.normal(size=(q, q)))
    J = (u * np.geomspace(1.0, spread, q)) @ v.T * np.array([1.0, 30.0, 0.01, 2.0, 5.0])
    r = rng.normal(0.0, 0.01, n)
    out = identifiability(J.astype(np.float32), np.zeros((q, 0)), r, NAMES, "d3d9", 1e-6)
    s_ref, std_ref = _reference(J.astype(np.float32).astype(np.float64), r)
    assert out["rank"] == q and not out["undetermined"]
    np.testing.assert_allclose(out["singular_values"], s_ref, rtol=1e-6)
    np.testing.assert_allclose(out["std"], std_ref, rtol=1e-5)


def test_identifiability_rank_deficient_falls_back_to_the_svd():
    rng = np.random.default_rng(4)
    J = rng.normal(size=(3000, 5))
    J[:, 4] = J[:, 0] - 2.0 * J[:, 1]  # an exact null direction through p0, p1, p4
    out = identifiability(J, np.zeros((5, 0)), rng.normal(size=3000), NAMES, "d3d9", 1e-4)
    assert out["rank"] == 4
    assert out["undetermined"] == [0, 1, 4]
    # The SVD resolves the null singular value to rounding (the Gram matrix only to ~1e-8).
    assert out["condition_number"] > 1e12
    assert np.isfinite(out["std"][[2, 3]]).all() and out["std"][2] > 0


def _known(sd, level=0.0, shape=(96, 96, 3)):
    """A flat target at ``level`` with a noise estimate of ``sd`` everywhere, for known
    residuals."""
    target = Target(image=np.full(shape, level, np.float32), mask=np.ones(shape[:2], bool),
                    scene=None, source="<array>", clipped=0,
                    censored=np.zeros(shape, bool), black=0.0)
    noise = NoiseEstimate(sd=np.full(shape, sd, np.float32),
                          level=np.full(shape, level, np.float32),
                          encoding="float", bit_depth=32, model="level", highpass="3x3",
                          terms=((sd**2, 0.0, math.nan),) * 3,
                          floor=np.zeros(shape, bool), blocks=0)
    return target, noise


def test_goodness_of_known_residuals():
    """White residuals of the noise's sd: chi2_red 1 (to its sampling error, here 1%), no
    autocorrelation, only specks beyond 2 sd. A smooth bump of 1 sd over a third of the
    image: autocorrelation near 1 and one blob of about that size. Doubling the residuals
    quadruples chi2_red; the rank counts against the degrees of freedom."""
    target, noise = _known(0.01, 0.5)
    rng = np.random.default_rng(0)
    white = rng.normal(0.0, 0.01, target.image.shape).astype(np.float32)
    g = goodness([0.5 + white], [target], 0, noise=[noise])
    assert g.chi2_red == pytest.approx(1.0, abs=0.03) and abs(g.autocorr) < 0.03
    assert g.blob_fraction < 0.01 and g.dof == white.size
    assert g.noise_sd == (pytest.approx(0.01),) and g.floor_fraction == (0.0,)
    assert goodness([0.5 + 2 * white], [target], 0, noise=[noise]).chi2_red == pytest.approx(
        4 * g.chi2_red, rel=1e-4)
    assert goodness([0.5 + white], [target], 5, noise=[noise]).dof == white.size - 5
    yy, xx = np.mgrid[0:96, 0:96]
    bump = np.where(np.hypot(xx - 30, yy - 40) < 31, 0.01, 0.0)[..., None]
    g = goodness([(0.5 + white + bump).astype(np.float32)], [target], 0, noise=[noise])
    share = float(np.mean(bump > 0))  # 0.33
    assert g.chi2_red == pytest.approx(1.0 + share, abs=0.03)
    # neighbours' products: the bump's share of 1 sd^2 each, over the mean square 1 + share
    assert g.autocorr == pytest.approx(share / (1 + share), abs=0.03)
    assert share - 0.05 < g.blob_fraction < share + 0.03


def test_goodness_pools_targets_and_skips_dark_channels():
    """Two targets pool into one chi2_red with one per target; where both target and fit
    are darker than 3 sd above black the residuals are left out (one-sided there)."""
    target, noise = _known(0.01)
    lit, lit_noise = _known(0.01, 0.5)
    rng = np.random.default_rng(1)
    a = rng.normal(0.0, 0.01, target.image.shape).astype(np.float32)
    g = goodness([a, 0.5 + 2 * a], [target, lit], 0, noise=[noise, lit_noise])
    # the dark target: only the channels whose fit is above 0.03 count
    used = int((a >= 0.03).sum())
    assert g.dof == used + a.size
    assert g.chi2_red_per_target[1] == pytest.approx(4.0, rel=0.05)
    assert len(g.noise_sd) == 2 and len(g.noise_method) == 2
    assert "chi2_red_per_target" in g.to_json() and "goodness: chi2/dof" in g.line()


@pytest.fixture(scope="module")
def photo_fits():
    """A right fit of an 8-bit photo-like render (1% noise) and a wrong one (phi held 10
    degrees wide), 128^2 (at 64^2 the level function has too few blocks to bin)."""
    scene = _scene(TRUE, res=128)
    target = photo(np.asarray(dl.render(scene)), np.random.default_rng(7))
    opts = dl.FitOptions(levels=EIGHT_BIT)
    right = dl.fit(target, scene, opts, lights=[GUESS])
    wide = dl.SpotLight(TRUE.position, TRUE.direction, theta=TRUE.theta,
                        phi=TRUE.phi + math.radians(10), falloff=TRUE.falloff,
                        attenuation=TRUE.attenuation)
    wrong = dl.fit(target, scene, opts, lights=[wide], free="theta,falloff,attenuation")
    return right, wrong


def test_goodness_tells_a_wrong_fit_from_a_right_one(photo_fits):
    """The right fit's residuals are the noise: chi2_red 1 within 10%, autocorrelation
    within 0.05 of 0, no blob over 2% of the pixels. The wrong one's solve converges too,
    with R^2 above 0.99, but chi2_red > 2, autocorrelation > 0.5 and a blob over a tenth of
    the pixels (measured: 4.0, 0.74, 0.19; the right one 1.00, 0.01, 0.003); and setting
    its held phi free would explain much of that, so it ends ``model_mismatch`` naming phi
    (difflight._held), while the right one's held groups score far below the line."""
    from difflight._held import HELD_GAIN_MAX

    right, wrong = photo_fits
    assert right.converged and wrong.metrics.r2 > 0.99
    assert max(right.identifiability.held.values()) < 0.2 * HELD_GAIN_MAX
    assert wrong.status is dl.FitStatus.MODEL_MISMATCH and "light0.phi_deg" in wrong.message
    assert wrong.identifiability.held["light0.phi_deg"] > 2 * HELD_GAIN_MAX
    assert "light0.phi_deg" in wrong.identifiability.held_above
    assert right.identifiability.held_above == ()
    g = right.goodness
    assert g.chi2_red == pytest.approx(1.0, abs=0.1), g
    assert abs(g.autocorr) < 0.05 and g.blob_fraction < 0.02, g
    assert g.noise_method == ("8-bit srgb codes, 3x3 high-pass, level",)
    assert g.noise_sd[0] == pytest.approx(0.01 * float(right.targets[0].image.max()), rel=0.2)
    w = wrong.goodness
    assert w.chi2_red > 2 and w.autocorr > 0.5 and w.blob_fraction > 0.1, w


def test_a_theta_held_near_zero_is_scored_by_trial_steps():
    """Theta held at its floor (0.16 degrees; the truth 25) moves the image only as the
    brightness does to first order, so its score test gives nothing; the trial steps (theta
    moved part of the way to phi, the free parameters refitted to first order) do, and name
    theta (here the goodness check's model_mismatch comes first). Held at the truth, the
    trials score nothing."""
    from difflight._held import HELD_GAIN_MAX

    scene = _scene(TRUE, res=128)
    target = photo(np.asarray(dl.render(scene)), np.random.default_rng(7))
    opts = dl.FitOptions(levels=EIGHT_BIT)
    free = "phi,falloff,attenuation"
    for theta, wrong in ((math.radians(0.163), True), (TRUE.theta, False)):
        held = dl.SpotLight(TRUE.position, TRUE.direction, theta=theta, phi=TRUE.phi,
                            falloff=TRUE.falloff, attenuation=TRUE.attenuation)
        r = dl.fit(target, scene, opts, lights=[held], free=free)
        score = r.identifiability.held["light0.theta_deg"]
        if wrong:
            assert r.status is dl.FitStatus.MODEL_MISMATCH, r.message
            assert "light0.theta_deg" in r.identifiability.held_above
            assert score > 2 * HELD_GAIN_MAX
        else:
            assert r.converged, r.message
            assert score < 0.2 * HELD_GAIN_MAX


def _spot(theta=25.0, phi=50.0, falloff=1.0):
    return dl.SpotLight((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), theta=math.radians(theta),
                        phi=math.radians(phi), falloff=falloff)


def test_loose_parameters_are_reported_undetermined():
    """The rules of _loose.loose, each alone: a cone angle with an sd beyond 45
    degrees; a falloff with an sd beyond its value, and then theta too (its penumbra is not
    fixed), or phi where theta is the loose angle (a coarse vertex grid: phi's sd is only
    its local curvature); an extreme falloff ties phi to it (only F / (ct - cp) shows) but
    leaves theta; a near-zero falloff drops theta and keeps phi (the hard edge fixes it); a
    cone angle with an sd over a degree tied (correlation > 0.99) to an undetermined falloff
    goes with it, and the other angle stays.
    Well-determined values are left alone."""
    from difflight._loose import loose as _loose

    names = ["light0.theta_deg", "light0.phi_deg", "light0.falloff"]
    free = [("theta", "phi", "falloff")]

    def run(light, std, correlation=None):
        und: set[int] = set()
        msgs = _loose([light], free, names, np.asarray(std, float), und, correlation)
        return sorted(names[j].split(".")[1] for j in und), msgs

    assert run(_spot(), [0.3, 0.5, 0.05]) == ([], [])
    got, msgs = run(_spot(), [0.3, 310.0, 0.05])
    assert got == ["phi_deg"] and "quarter of its range" in msgs[0]
    got, msgs = run(_spot(phi=179.99, falloff=41.0), [0.7, 310.0, 243.0])
    assert got == ["falloff", "phi_deg", "theta_deg"] and "not even its scale" in msgs[1]
    assert "penumbra" in msgs[2]
    got, msgs = run(_spot(phi=72.0, falloff=74.5), [0.05, 0.9, 20.0])
    assert got == ["falloff", "phi_deg"] and "falloff / (cos(theta/2) - cos(phi/2))" in msgs[0]
    got, _ = run(_spot(falloff=0.005), [3.0, 0.5, 0.001])
    assert got == ["falloff", "theta_deg"]
    got, msgs = run(_spot(), [50.0, 1.0, 2.0])
    assert got == ["falloff", "phi_deg", "theta_deg"]
    assert "placed against a penumbra (theta, falloff)" in msgs[2]
    tied = np.array([[1.0, 0.998, 0.999], [0.998, 1.0, 0.9999], [0.999, 0.9999, 1.0]])
    got, msgs = run(_spot(falloff=14.4), [0.08, 14.9, 19.3], tied)  # E3's falloff 30
    assert got == ["falloff", "phi_deg"] and "comes from the falloff" in msgs[1]
    assert run(_spot(falloff=14.4), [0.08, 0.9, 19.3], tied)[0] == ["falloff"]
    assert run(_spot(falloff=14.4), [0.08, 14.9, 19.3], tied * 0.98 + 0.02 * np.eye(3))[0] \
        == ["falloff"]


def test_a_coarse_vertex_grid_photo_is_not_silently_wrong(tmp_path):
    """bench's streaming photo 1 at 32^2 (8-bit, 1% noise, a frontal 8x8 vertex-shaded wall,
    the rough guess): the fit lands phi 9 degrees off (64.3 against 55.0) with theta,
    falloff and the attenuation undetermined; phi's sd (2.3 degrees, its local curvature at
    a vertex ring) once made it a silent failure. Right, or phi named undetermined."""
    import os

    from bench_fits import _photo_targets

    truths: dict = {}
    paths, guess = _photo_targets(str(tmp_path), 32, 8, 2, truths)
    theta, phi = truths[os.path.normpath(paths[1])]
    res = dl.fit(dl.read_image(paths[1]), dl.load_scene(guess))
    lt = res.light_dicts()[0]
    if abs(lt["phi_deg"] - phi) > 1.0:
        assert "light0.phi_deg" in res.identifiability.undetermined, res.message
        assert res.std[0]["phi_deg"] is None
    if abs(lt["theta_deg"] - theta) > 2.0:
        assert "light0.theta_deg" in res.identifiability.undetermined, res.message
