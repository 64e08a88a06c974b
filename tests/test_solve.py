"""The solve stage and its stopping tests (difflight._solve, difflight._solve_loop): the
stationary stop, the float32 rounding floor, stopping through a Monitor."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene, failing_solves

import difflight as dl
from difflight._solve_loop import StopRule


def _trailing_repeats(history):
    """Steps at the end of a loss history that did not lower the loss (rejected steps)."""
    h = np.asarray(history)
    k = 0
    while k + 1 < h.size and h[-1 - k] >= h[-2 - k]:
        k += 1
    return k


def test_stationary_stop_ends_the_solve_at_the_minimum():
    """With noise the solve stops once the Gauss-Newton step left would lower chi-square by
    less than StopRule.chi2_tol (0.1; checked here with an independent float64 Gauss-Newton
    step from jax.jacfwd, the noise variance from its residuals), not after a run of rejected
    steps at the precision floor (before: 5 to 10 of them)."""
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
    jac, r = np.asarray(jax.jacfwd(residuals)(at)), np.asarray(residuals(at))
    step = np.linalg.lstsq(jac, -r, rcond=None)[0]
    chi2_drop = np.sum((jac @ step) ** 2) / (np.sum(r**2) / r.size)
    assert chi2_drop < StopRule(max_steps=1, rtol=0, atol=0, ftol=0).chi2_tol, chi2_drop
    # ... which is far inside the reported uncertainty
    std = np.array([res.std[0]["theta_deg"], res.std[0]["phi_deg"]])
    assert np.all(np.abs(step) < 0.4 * std), (step, std)


def test_float32_fit_stops_at_the_rounding_floor(tmp_path):
    """In float32 (the library's default precision; the suite runs float64) a noise-free fit
    reaches the rounding floor and stops there: before, it took 10 rejected steps to stop."""
    import subprocess
    import sys

    code = (
        "import json, math\n"
        "import numpy as np, difflight as dl\n"
        "from fit_scenes import _scene, TRUE, GUESS\n"
        "scene = _scene(TRUE)\n"
        "target = np.asarray(dl.render(scene))\n"
        "assert target.dtype == np.float32\n"
        "res = dl.fit(target, scene, lights=[GUESS], free='theta,phi,diffuse')\n"
        "lt = res.lights[0]\n"
        "print(json.dumps({'status': res.status.value, 'history': res.loss_history,\n"
        "                  'theta': math.degrees(float(lt.theta)),\n"
        "                  'phi': math.degrees(float(lt.phi))}))\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.path.join(root, "tests")}
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["status"] == dl.FitStatus.CONVERGED.value
    assert abs(got["theta"] - 25) < 1e-3 and abs(got["phi"] - 50) < 1e-3
    assert _trailing_repeats(got["history"]) <= 2, got["history"]


def test_a_stage_that_starts_at_its_optimum_ends_after_one_evaluation():
    """The stationarity test runs at the start too (the solver's first step only evaluates
    there): a fit started from a converged fit stops after that one iteration."""
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    target = target + np.random.default_rng(2).normal(0.0, 0.01, target.shape)
    opts = dl.FitOptions(init="scene")
    first = dl.fit(target, scene, opts, lights=[GUESS], free="theta,phi")
    again = dl.fit(target, scene, opts, lights=first.lights, free="theta,phi")
    assert first.iterations > 2 and again.iterations == 1, (first.iterations, again.iterations)
    assert again.status is dl.FitStatus.CONVERGED


class _Jac:
    def __init__(self, m):
        self.m = m

    def as_matrix(self):
        return self.m


def _gauss_newton_step(info, saturated, side, tiles=None):
    """_solve_loop._step_left from a full Jacobian and residuals (and each row's tile)."""
    from difflight._solve_loop import _step_left

    jac, r = info.jac.as_matrix(), info.residual
    b = None
    if tiles is not None:
        scores = jax.ops.segment_sum(jac * r[:, None], tiles[0], num_segments=tiles[1])
        b = scores.T @ scores
    return _step_left(jac.T @ r, jac.T @ jac, b, saturated, side)


class _Info:
    def __init__(self, jac, residual):
        self.jac, self.residual = _Jac(jnp.asarray(jac)), jnp.asarray(residual)


def test_gauss_newton_test_leaves_out_a_coordinate_pushed_past_its_bound():
    """KKT at a bound: a saturated coordinate whose step points further out adds nothing to
    the predicted reduction; one whose step points back inside still counts."""
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(50, 2)).astype(np.float32)
    # residual along column 0 only: the whole predicted reduction comes from coordinate 0
    r = (2.0 * jac[:, 0]).astype(np.float32)
    full, x, _ = _gauss_newton_step(_Info(jac, r), jnp.array([False, False]), jnp.ones(2))
    assert float(full) > 0 and float(x[0]) > 0  # the step -x lowers u[0]
    # u[0] saturated on the negative side: the step -x (< 0) pushes it further out
    out, x_out, _ = _gauss_newton_step(_Info(jac, r), jnp.array([True, False]),
                                       jnp.array([-1.0, 1.0]))
    assert float(x_out[0]) == 0.0
    j1 = jac[:, 1].astype(np.float64)
    only_1 = 0.5 * float(j1 @ r) ** 2 / float(j1 @ j1)  # what column 1 alone explains
    np.testing.assert_allclose(float(out), only_1, rtol=1e-4)
    assert only_1 < 0.1 * float(full)
    # saturated on the positive side: the step moves it back inside, so it counts
    back, _, _ = _gauss_newton_step(_Info(jac, r), jnp.array([True, False]), jnp.ones(2))
    np.testing.assert_allclose(float(back), float(full), rtol=1e-6)


def test_sandwich_length_of_the_step_matches_the_reported_sandwich():
    """The stationarity test's robust length g^T B^-1 g is the Gauss-Newton step's squared
    length x^T C^-1 x in the tile sandwich C of difflight._covariance (float64 reference)."""
    from difflight import _covariance

    rng = np.random.default_rng(3)
    n, p, tiles = 600, 3, 40
    ids = rng.integers(0, tiles, size=n)
    # Jacobian rows and residuals both coherent within a tile, as an image's smooth columns
    # and a model mismatch make them, plus pixel noise
    jac = rng.normal(size=(tiles, p))[ids] + 0.1 * rng.normal(size=(n, p))
    r = rng.normal(size=tiles)[ids] + 0.1 * rng.normal(size=n) + jac @ [0.02, -0.01, 0.03]
    pred, x, robust = _gauss_newton_step(_Info(jac, r), jnp.zeros(p, bool), jnp.ones(p),
                                         (jnp.asarray(ids), tiles))
    a = jac.T @ jac
    cov, count = _covariance.sandwich(jac, r, ids, np.linalg.inv(a), 0)
    x_ref = np.linalg.solve(a, jac.T @ r)
    np.testing.assert_allclose(np.asarray(x), x_ref, rtol=1e-5)
    # _covariance.sandwich scales the meat by T / (T - rank); rank 0 leaves it as is
    np.testing.assert_allclose(float(robust), x_ref @ np.linalg.solve(cov, x_ref), rtol=1e-5)
    # coherent residuals: the sandwich's length is far shorter than the independent-pixel one
    sigma2 = float(r @ r) / n
    assert float(robust) < 0.2 * (2 * float(pred) / sigma2)


def test_a_stalled_end_is_solved_again_from_there(monkeypatch):
    """A plain stage that ends on a run of rejected steps (StopRule's "stuck") is restarted
    from its point, preconditioned again, at most _solve.UNSTICK times; a restart that ends
    otherwise ends the loop. (E3's one silent dogleg end stalled at phi 57 against 50; a
    solve started again there reached the truth.) Here the first plain stage is reported
    stuck, so exactly one restart runs, from where that stage ended, and the fit still
    converges to the truth."""
    import difflight._solve as solve_mod

    real_run, calls = solve_mod._run, []

    def run(compiled, problem, z0, cfg, monitor, batched):
        out, stopped = real_run(compiled, problem, z0, cfg, monitor, batched)
        calls.append(problem)
        if len(calls) == 2:  # stage 2 (every parameter free): say it stalled
            out = out[:4] + (np.ones_like(out[4]),)
        return out, stopped

    class Stages(dl.Monitor):
        def __init__(self):
            super().__init__()
            self.names = []

        def stage(self, name):
            self.names.append(name)

    monkeypatch.setattr(solve_mod, "_run", run)
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    mon = Stages()
    res = dl.fit(target, scene, lights=[GUESS], free="theta,phi,falloff,attenuation",
                 monitor=mon)
    assert res.status is dl.FitStatus.CONVERGED, res.message
    assert mon.names.count("solved again from where the steps stalled") == 1, mon.names
    assert mon.names.index("every parameter free") < mon.names.index(
        "solved again from where the steps stalled")
    assert len(calls) == 3
    (lt,) = res.lights
    assert abs(math.degrees(float(lt.phi)) - math.degrees(float(TRUE.phi))) < 0.01


def test_a_failing_device_raises_device_error_and_a_failing_step_ends_nonfinite(monkeypatch):
    """XLA's runtime error from the device (session 21, an H100 held by another process:
    cuSOLVER's handle could not be made) is no answer about the target: DeviceError, not a
    fit ending nonfinite (which a batch records as done). One of Equinox's checks inside the
    program (a numerically extreme step) still ends the fit nonfinite."""
    scene = _scene(TRUE)
    target = np.asarray(dl.render(scene))
    device = jax.errors.JaxRuntimeError(
        "INTERNAL: jaxlib/gpu/solver_handle_pool.cc:37: operation gpusolverDnCreate(&handle) "
        "failed: cuSolver internal error")
    failing_solves(monkeypatch, device)
    with pytest.raises(dl.DeviceError, match="the device failed .*cuSolver internal error"):
        dl.fit(target, scene, lights=[GUESS], free="theta,phi")
    numeric = jax.errors.JaxRuntimeError(
        "INTERNAL: CpuCallback error: _EquinoxRuntimeError: A linear solver returned "
        "non-finite output")
    failing_solves(monkeypatch, numeric)
    res = dl.fit(target, scene, dl.FitOptions(recheck=False), lights=[GUESS],
                 free="theta,phi")
    assert res.status is dl.FitStatus.NONFINITE


def test_a_stage_ends_diverged_only_beyond_its_dtypes_rounding():
    """A stage whose loss cannot move may end a little above its first value where the loss
    is summed in another order (a GPU's reductions: 3.4e-6 of itself on an H100, and 1 of
    12 demo fits ended diverged under a 1e-6 margin). In float32 the margin is 1,000 rounding
    units; in float64 it stays 1e-6; a clear rise is still diverged."""
    from difflight._solve import SolveStatus, _status_of

    u32, u64 = np.zeros(3, np.float32), np.zeros(3, np.float64)
    assert _status_of(0.13320865 * (1 + 3.4e-6), u32, True, 0.13320865) \
        is SolveStatus.CONVERGED
    assert _status_of(1.0 + 1e-3, u32, True, 1.0) is SolveStatus.DIVERGED
    assert _status_of(1.0 + 3.4e-6, u64, True, 1.0) is SolveStatus.DIVERGED
    assert _status_of(1.0 + 1e-7, u64, True, 1.0) is SolveStatus.CONVERGED
