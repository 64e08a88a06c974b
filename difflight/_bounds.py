"""Attenuation at the edges of its domain (part of one fit, :func:`difflight._fit._fit_once`):
a free attenuation that stopped at a bound the loss would leave, or never left the corner
of its simplex that it started from, is solved again (by the ``fit_once`` it is given) from
inside the bound or from the other corners; the lowest is kept, and its message says so.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import numpy as np

from ._diagnostics import finish
from ._options import FitOptions
from ._refine import summed
from ._result import FitResult, FitStatus

__all__ = ["cornered", "leave_bounds", "other_corners", "still_inward"]


# A term under _CORNER of the attenuation's value at the reference distance: on a corner
# (an edge's end) of its simplex. On an 8-bit 64^2 frontal vertex-shaded wall a fit started
# and ended at the constant corner (the scene default), theta 3.4 sd off; from the inverse-
# square corner: the truth's theta, chi-square 1,206 lower. Realistic renders leave (1, 0, 0).
_CORNER = 1e-3
_NAMES = ("constant", "linear", "inverse-square")


def _terms(lt, ref) -> np.ndarray:
    """The attenuation's three terms at the reference distance (non-negative)."""
    return np.maximum(np.asarray(lt.attenuation, np.float64), 0.0) * float(ref) ** np.arange(3)


def _corner(lt, ref) -> int | None:
    """The term of the attenuation's simplex corner ``lt`` sits at, or None."""
    terms = _terms(lt, ref)
    if terms.sum() > 0 and terms.max() >= (1 - _CORNER) * terms.sum():
        return int(terms.argmax())
    return None


def cornered(result: FitResult, refs, start) -> dict[int, int]:
    """Lights whose free attenuation ended at the corner of its simplex that its ``start``
    light sits at (it never left it): index -> the corner's term."""
    out = {}
    for i, (lt, names) in enumerate(zip(result.lights, result.free)):
        if "attenuation" in names and getattr(lt, "attenuation", None) is not None:
            k = _corner(lt, refs[i])
            if k is not None and _corner(start[i], refs[i]) == k:
                out[i] = k
    return out


def other_corners(first: FitResult, corner: dict[int, int], refs, fit_once: Callable,
                  targets, scene, options: FitOptions, free, monitor) -> FitResult:
    """``first`` ended with an attenuation at the corner of its simplex it started from
    (``corner``, :func:`cornered`), where the attenuation's valley can hold another,
    lower basin. Solved again from each other corner (those lights moved there, with
    :data:`_INSIDE` of the value at the reference distance on each other term); the lowest
    is kept, and its message says so."""
    best, iterations, time_s, tried = first, first.iterations, dict(first.time_s), []
    for k in sorted({0, 1, 2} - set(corner.values())):
        lights = list(first.lights)
        for i in corner:
            lt, powers = lights[i], float(refs[i]) ** np.arange(3)
            terms = _terms(lt, refs[i]).sum() * np.where(np.arange(3) == k, 1 - 2 * _INSIDE,
                                                         _INSIDE)
            lights[i] = dataclasses.replace(lt, attenuation=jax.numpy.asarray(
                terms / powers, np.asarray(lt.attenuation).dtype))
        monitor.stage(f"attenuation still at its starting corner: solved again from the "
                      f"{_NAMES[k]} one")
        again = fit_once(targets, scene, options.replace(init="scene", multistart=1), free,
                         lights, monitor, leave_bounds=False)
        tried.append(_NAMES[k])
        iterations, time_s = iterations + again.iterations, summed(time_s, again.time_s)
        if again.status is FitStatus.INTERRUPTED:
            break
        if math.isfinite(again.rss) and again.rss < best.rss \
                and again.status in (FitStatus.CONVERGED, FitStatus.POOR_FIT):
            best = again
    how = ("; attenuation ended at its starting corner (" + ", ".join(
        f"light{i} {_NAMES[c]}" for i, c in corner.items()) + "): solved again from the "
        + " and ".join(tried) + (" corner" if len(tried) == 1 else " corners")
        + (" (no lower)" if best is first else ", the lower kept"))
    return dataclasses.replace(best, message=best.message + how, time_s=time_s,
                               iterations=iterations)


# Share of the attenuation at its reference distance given to a left bound. Measured on the
# Mitsuba and Cycles oblique renders (the answer 0.3-0.5% inside): from 20% inside the second
# solve took 17-20 iterations (its start's loss 27 times the first solve's), from 1% 4-5.
_INSIDE = 0.01
# Solves from inside at most, each from the best point so far, each further inside: on E3's
# tilted wall, dogleg and BFGS solves from 1% inside fell back to the bound three times over
# (attenuation[1] at 2e-7 against the truth's 0.2, every term 4 sd off; session 21).
_BOUND_SHARES = (_INSIDE, 0.05, 0.2)


def _inside(result: FitResult, refs, share: float = _INSIDE) -> list:
    """``result``'s lights with each ``Identifiability.inward`` term given ``share`` of the
    attenuation at the reference distance (the value there kept)."""
    lights = list(result.lights)
    for name in result.identifiability.inward:
        i, k = int(name[5:].split(".")[0]), int(name.split("[")[1][0])
        lt = lights[i]
        powers = float(refs[i]) ** np.arange(3)
        terms = _terms(lt, refs[i])
        terms = (1 - share) * terms + share * terms.sum() * (np.arange(3) == k)
        lights[i] = dataclasses.replace(lt, attenuation=jax.numpy.asarray(
            terms / powers, np.asarray(lt.attenuation).dtype))
    return lights


def leave_bounds(first: FitResult, refs, fit_once: Callable, targets, scene,
                 options: FitOptions, free, monitor) -> FitResult:
    """``first`` stopped with attenuation coefficients at their bound 0 where the loss falls
    moving inside (``Identifiability.inward``: the shape's sigmoid saturated on the way and
    its gradient vanished). Solved again from its lights moved inside (:func:`_inside`, by
    each of :data:`_BOUND_SHARES` in turn) while the loss falls and some bound is still
    left; the lowest is kept, and its message says so. These solves free every coordinate
    from their start (no stage with the shape held: the other parameters are at their
    optimum already; holding it cost 3-4 more iterations on those renders). A fit that
    ends with such a bound still left is no minimum: :func:`still_inward`."""
    best, iterations, time_s, left = first, first.iterations, dict(first.time_s), []
    for share in _BOUND_SHARES:
        if not best.identifiability.inward:
            break
        left += [n for n in best.identifiability.inward if n not in left]
        monitor.stage("attenuation left its bound: " + ", ".join(
            best.identifiability.inward) + " solved again from inside")
        again = fit_once(targets, scene, options.replace(init="scene"), free,
                         _inside(best, refs, share), monitor, leave_bounds=False)
        iterations, time_s = iterations + again.iterations, summed(time_s, again.time_s)
        if not (math.isfinite(again.rss) and again.rss < best.rss
                and again.status is not FitStatus.INTERRUPTED):
            break
        best = again
    how = ("; " + ", ".join(left) + " stopped at 0 where the loss falls inside: solved "
           "again from inside" + ("" if best is not first else " (no lower)"))
    if best is first:
        t0 = time.perf_counter()
        best = finish(first)
        time_s["diagnostics"] += time.perf_counter() - t0
        time_s["total"] += time.perf_counter() - t0
    return dataclasses.replace(best, message=best.message + how, time_s=time_s,
                               iterations=iterations)


# The share of the residual sum of squares that moving a coefficient inside its bound would
# remove (``Identifiability.inward_gain``), above which a fit's end at that bound is no
# minimum. Measured (session 21): E3's dogleg and BFGS ends at attenuation[1] = 0, 4 sd off,
# 0.999 and 0.089; the right Cycles fits of the coverage experiment whose end still had a
# bound the loss would leave (4 of 60, theta and phi within 1 sd), 0.0003-0.0017.
_TRAPPED = 0.01


def still_inward(result: FitResult) -> FitResult:
    """A fit's final ``result``, converged, whose attenuation the loss would still leave from
    a bound after every solve again (from inside the bound, the other corners, the image's
    guess, finer pixels), by more than :data:`_TRAPPED` of its sum of squares:
    ``local_minimum``, with a message saying so. (Session 21: E3's dogleg and BFGS ends 4
    sd off with attenuation[1] at its bound had ended ``converged``, some of them kept from
    the other corners or a second look.)"""
    gains = result.identifiability.inward_gain
    trapped = sorted(k for k, v in gains.items() if v > _TRAPPED)
    if result.status is not FitStatus.CONVERGED or not trapped:
        return result
    what = ("the solver met its tolerance, but the loss still falls moving "
            + ", ".join(f"{k} (by {gains[k]:.0%} to first order)" for k in trapped)
            + " inside its bound 0 after "
            "solving again from inside: this is no minimum; try --solver lm, or a first "
            "guess with that term well inside")
    return dataclasses.replace(result, status=FitStatus.LOCAL_MINIMUM,
                               message=what + result.message[len(FitStatus.CONVERGED.message):])
