"""Second looks after diagnose (see :mod:`difflight._fit`): finer pixels, and the image's
first guess made again where the fit moved the light.

Finer pixels: a converged fit whose cone
angles the exact pixel integral would move by more than :data:`SHIFT_DEG` is solved again,
from its own solution, with 2 x 2 sub-pixels and the pixel-area correction.

The model samples each pixel at its centre (or at N x N sub-pixels); a camera, or another
renderer, integrates it over its area. Where the cone's edge is sharp on the pixel grid the
two part: on the exact room of ``tests/test_sensor.py`` (theta 60, phi 66, 80 x 64 pixels,
noise-free) a fit at pixel centres ended converged with phi 1.10 degrees off, which issue
15 calls a wrong answer. The diagnostics estimate that shift (``pixel_integral_shift``,
:func:`difflight._diagnostics._pixel_integral_move`): there -0.48 degrees for phi; with
the pixel-area correction -0.24, with 2 x 2 sub-pixels and the correction -0.10, and that
fit's phi is 0.08 degrees off. On the coverage experiment's 240 fits of independent
Mitsuba, Cycles and numpy targets the shift never exceeded 0.09 degrees, so none would be
solved again. The refinement runs once and only where the scene has fewer than 2 x 2
sub-pixels or no pixel-area correction, where the residuals stand above the target's own
noise (a fit at the noise floor has nothing finer pixels could explain: its sd carries the
shift), and the refit is kept only where it lowers the residuals' sum of squares: a
point-sampled target (difflight's own render, a rasterizer's without antialiasing) fits
its pixel centres better, and keeps that fit.

The image's first guess (``init="auto"``, :mod:`difflight._init`) reads the cone from the
target at the light position the scene gives. Where that position is free and the fit moved
it by more than :data:`MOVED` of its distance to the geometry, with the residuals above the
target's noise, the guess is made again at the fitted position and solved once more; the
refit is kept where it lowers the residuals' sum of squares, and looked at again (up to
:data:`LOOKS` solves) while it still moves the light by that much. On E3's maps
(``experiments/stability.py``: position free, guessed 0.1-0.4 m off) three starts ended
``converged`` 3.8-6.7 degrees off in phi (4-5.5 reported sd), their residuals 0.1-0.6 of
the model-error floor, so no goodness check could name them; guessed again at the fitted
position, all three reached the truth (phi 50.000) in one more solve (0.4-0.5 s), where
four spread starts from the user's guess found it in one of three seeds. With the dogleg
solver one look lowered the residuals but left five starts 1.9-11 degrees off (the light
moved again by 0.08-0.39); a second reached the truth in each of three probed, and a
start guessed 0.6 m off needed four.

``FitOptions.recheck`` False turns both off.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from ._renderer import with_sensor
from ._result import FitResult, FitStatus
from ._scene import Scene

__all__ = ["ABOVE_NOISE", "LOOKS", "MOVED", "SHIFT_DEG", "finer_pixels", "moved", "pixel_shift",
           "placed_again", "summed"]

SHIFT_DEG = 0.2  # degrees of a cone angle: a fifth of issue 15's "wrong" for phi
ABOVE_NOISE = 2.0  # reduced chi-square against the target's own noise estimate
_SAMPLES = 2
MOVED = 0.01  # of the first guess's distance to the geometry's centre
LOOKS = 5  # solves from the image's guess made again, at most


def pixel_shift(result: FitResult) -> dict[str, float]:
    """The cone angles (name: degrees) that the exact pixel integral would move by more than
    :data:`SHIFT_DEG`, where finer pixels are still to be tried and the residuals stand
    above the target's noise (reduced chi-square over :data:`ABOVE_NOISE`; measured: the
    exact room 2.4e6, the 64^2 numpy wall 2,178, difflight's own noise-free render 2e-11);
    empty otherwise."""
    if result.status is not FitStatus.CONVERGED or not result.targets:
        return {}
    raster = result.targets[0].scene.raster
    if raster.samples >= _SAMPLES and raster.pixel_area:
        return {}
    if result.goodness is None or not result.goodness.chi2_red > ABOVE_NOISE:
        return {}  # the residuals are at the image's noise: finer pixels cannot show better
    shift = (result.identifiability.covariance or {}).get("pixel_integral_shift") or {}
    return {k: float(v) for k, v in shift.items()
            if k.endswith(("theta_deg", "phi_deg")) and abs(v) > SHIFT_DEG}


def summed(a: dict, b: dict) -> dict:
    """Two fits' ``time_s`` added up."""
    return {k: a.get(k, 0.0) + b.get(k, 0.0) for k in set(a) | set(b)}


def _finer(scene):
    if isinstance(scene, Scene):
        return with_sensor(scene, samples=max(_SAMPLES, scene.raster.samples), pixel_area=True)
    return [_finer(s) for s in scene]


def finer_pixels(first: FitResult, shift: dict[str, float], fit_once: Callable, targets,
                 scene, options, free, monitor) -> FitResult:
    """``first`` solved again by ``fit_once(targets, scene, options, free, lights,
    monitor)`` with finer pixels, from its lights. The refit is kept where it converged and
    explains the same pixels better (a lower residual sum of squares: the target does
    integrate its pixels); else ``first``, with a note (a point-sampled target, such as
    difflight's own render, fits its pixel centres better)."""
    moved = ", ".join(f"{k} {v:+.2f} deg" for k, v in shift.items())
    fine = _finer(scene)
    again = fit_once(targets, fine, dataclasses.replace(options, init="scene"), free,
                     list(first.lights), monitor)
    time_s = summed(first.time_s, again.time_s)
    samples = (fine if isinstance(fine, Scene) else fine[0]).raster.samples
    finer = f"{samples}x{samples} sub-pixels and the pixel-area correction"
    if again.status is FitStatus.CONVERGED and again.rss < first.rss:
        how = (f"; solved again with {finer}: integrating each pixel would have moved "
               f"{moved}, and the residuals' sum of squares fell from {first.rss:.4g} to "
               f"{again.rss:.4g}")
        return dataclasses.replace(again, message=again.message + how, time_s=time_s,
                                   iterations=first.iterations + again.iterations)
    outcome = (f"fitted no better (sum of squares {again.rss:.4g} against {first.rss:.4g})"
               if again.status is FitStatus.CONVERGED else
               f"did not converge ({again.status.value})")
    return dataclasses.replace(first, time_s=time_s, message=(
        f"{first.message}; integrating each pixel would move {moved}, but {finer} {outcome}:"
        " kept the scene's sensor settings"))


def moved(result: FitResult, options) -> float:
    """How far (scene units) a converged fit above its target's noise moved a free light
    position from where its solve began, where that is more than :data:`MOVED` of its
    distance to the geometry's centre and the cone was guessed from the image
    (``init="auto"``); 0 otherwise."""
    if (options.init != "auto" or result.status is not FitStatus.CONVERGED
            or not result.targets or result.goodness is None
            or not result.goodness.chi2_red > ABOVE_NOISE):
        return 0.0
    centre = np.asarray(result.targets[0].scene.mesh.vertices, np.float64).mean(axis=0)
    most = 0.0
    for lt, first, names in zip(result.lights, result.initial_lights, result.free):
        if "position" not in names:
            continue
        start = np.asarray(first.position, np.float64)
        step = float(np.linalg.norm(np.asarray(lt.position, np.float64) - start))
        if step > MOVED * float(np.linalg.norm(centre - start)):
            most = max(most, step)
    return most


def placed_again(first: FitResult, step: float, fit_once: Callable, targets, scene, options,
                 free, monitor) -> FitResult:
    """``first`` solved again by ``fit_once`` from its own lights with the image's first
    guess made again there (the light moved ``step``, :func:`moved`), and again from each
    kept refit that still moves the light (:func:`moved` since the last), up to
    :data:`LOOKS` solves; a refit is kept where it lowers the residuals' sum of squares,
    else the last kept one with a note."""
    best, time_s, iterations, looks = first, first.time_s, first.iterations, 0
    first_step = step
    while step and looks < LOOKS:
        monitor.stage(f"the fit moved the light {step:.3g}: guessing its cone from the image "
                      "again at the fitted position")
        again = fit_once(targets, scene, options, free, list(best.lights), monitor)
        time_s, iterations = summed(time_s, again.time_s), iterations + again.iterations
        if again.status is not FitStatus.CONVERGED or not again.rss < best.rss:
            break
        best, looks = again, looks + 1
        step = moved(again, options)  # from where this solve began: the last kept fit
    what = (f"the light moved {first_step:.3g} from its first guess, so the image's "
            "first guess was made again at the fitted position and solved again")
    if looks:
        times = f" ({looks} times)" if looks > 1 else ""
        return dataclasses.replace(
            best, time_s=time_s, iterations=iterations, initial_lights=first.initial_lights,
            message=f"{best.message}; {what}{times}: the residuals' sum of squares fell from "
                    f"{first.rss:.4g} to {best.rss:.4g}")
    return dataclasses.replace(first, time_s=time_s, iterations=iterations,
                               message=f"{first.message}; {what}, fitting no better "
                               f"({again.status.value}, sum of squares {again.rss:.4g} "
                               f"against {first.rss:.4g}): kept the first solve")
