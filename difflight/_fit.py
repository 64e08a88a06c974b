"""Fit light parameters to one or several target images: one pipeline,
``build_problem -> solve -> diagnose -> FitResult``.

* build the problem (:mod:`difflight._problem`): read and check the targets, lay out the free
  parameters, precondition at the first guess;
* solve (:mod:`difflight._solve`): every start, then the censored stage, the compiled loop
  (:mod:`difflight._solve_loop`) reused across fits of one problem structure;
* diagnose (:mod:`difflight._diagnostics`): uncertainties, identifiability, image metrics,
  the final status, as a :class:`~difflight.FitResult`.

:func:`fit_batch` runs the same stages with a leading batch axis (one vmapped solve), or is
a loop over :func:`fit`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import jax
import numpy as np

from . import _bounds
from ._cache import release_if_crowded
from ._diagnostics import diagnose, finish
from ._lights import SpotLight
from ._monitor import Monitor
from ._options import DEFAULT_FREE, FitOptions
from ._pool import host_map
from ._problem import build_problem, stack
from ._refine import finer_pixels, moved, pixel_shift, placed_again
from ._result import FitResult, FitStatus
from ._scene import Scene
from ._sharding import Shards
from ._solve import solve

__all__ = ["fit", "fit_batch", "recheck"]

RESTARTS = 4  # starts of a recheck: the image's first guess and three spread around it

Free = str | Sequence[str] | Sequence[Sequence[str]]


def _check_options(options, where: str) -> FitOptions:
    if options is None:
        return FitOptions()
    if not isinstance(options, FitOptions):
        raise ValueError(f"{where}: options must be a FitOptions (got "
                         f"{type(options).__name__}); e.g. {where}(target, scene, "
                         "dl.FitOptions(model='paper', max_steps=100))")
    return options


def fit(targets, scene, options: FitOptions = FitOptions(), *, free: Free = DEFAULT_FREE,
        lights: Sequence | None = None, monitor: Monitor | None = None) -> FitResult:
    """Fit the free parameters of the scene's lights to ``targets``.

    Arguments:
        targets: an image path (EXR, PNG, JPEG), an (H, W, 3) linear array, or a list of them
            (several images of the same light, fitted jointly).
        scene: a :class:`~difflight.Scene` (or one per target); its lights are the first
            guess.
        options: a :class:`~difflight.FitOptions` (model, solver, tolerances, mask, ...).
        free: names among ``theta, phi, falloff, attenuation, diffuse, position, direction``
            (a comma-separated string or a sequence), or one such sequence per light.
        lights: first guess replacing the scene's lights.
        monitor: receives progress and may stop the solve (:class:`~difflight.Monitor`;
            default: silent). The library prints nothing and installs no signal handler.

    Returns:
        A :class:`~difflight.FitResult`. A failed convergence never raises: look at
        ``status`` and ``message``. ``time_s`` splits the wall time into ``setup`` (reading,
        rasterizing, preconditioning), ``compile``, ``solve``, ``diagnostics`` and ``total``.
        With ``FitOptions.recheck``, a converged fit that integrating each pixel would move
        is solved again with finer pixels (:mod:`difflight._refine`), and one inconsistent
        with the image is solved again (:func:`recheck`), ending ``converged``,
        ``local_minimum`` or ``model_mismatch``.
    """
    options = _check_options(options, "fit")
    monitor = Monitor() if monitor is None else monitor
    result = _fit_once(targets, scene, options, free, lights, monitor)
    shift = pixel_shift(result) if options.recheck else {}  # finer pixels (difflight._refine)
    if shift:
        result = finer_pixels(result, shift, _fit_once, targets, scene, options, free, monitor)
    if options.recheck:
        result = _checked(result, targets, scene, options, free, lights, monitor)
    return _bounds.still_inward(result)


def _checked(result: FitResult, targets, scene, options, free, lights, monitor) -> FitResult:
    """``result`` guessed again from the image where the fit moved the light
    (:func:`~difflight._refine.placed_again`), then solved again where it is inconsistent
    with its image (:func:`recheck`), and the recheck's answer guessed again where it moved
    the light (E3's dogleg start 60 / 94: kept 1.0 / 1.9 degrees off, then the truth)."""
    def look(result: FitResult) -> FitResult:
        step = moved(result, options)
        return placed_again(result, step, _fit_once, targets, scene, options, free,
                            monitor) if step else result

    result = look(result)
    if _inconsistent(result):
        result = look(recheck(result, targets, scene, options, free=free, lights=lights,
                              monitor=monitor))
    return result


def _inconsistent(result: FitResult) -> bool:
    """A converged fit that does not explain its image, or a poor one (R^2 < 0.5)."""
    return result.goodness is not None and (
        result.status is FitStatus.POOR_FIT
        or (result.status is FitStatus.CONVERGED and not result.goodness.consistent))


def recheck(first: FitResult, targets, scene, options: FitOptions, *, free: Free = DEFAULT_FREE,
            lights: Sequence | None = None, monitor: Monitor | None = None) -> FitResult:
    """A converged fit ``first`` that is inconsistent with its image (``Goodness.consistent``
    False: far above the noise and the model-error floor, with structured residuals), or a
    poor one (``poor_fit``), solved again. Where a spot's cone collapsed (:func:`_reopened`)
    it is first solved again from its own point with the penumbra re-opened; if that is not
    consistent, from the image's first guess (``init="auto"``) and spread starts
    (``multistart`` at least :data:`RESTARTS`). The lowest is kept. If it is consistent it
    is returned ``converged``, its message saying so; otherwise it ends ``local_minimum``
    where the restarts found a point more than 1% lower (the loss has several minima) and
    ``model_mismatch`` where they did not (the scene, light type or model does not match).
    Stopped by the monitor during a second solve, the lowest ends ``interrupted``.
    ``time_s`` and ``iterations`` count every solve."""
    monitor = Monitor() if monitor is None else monitor
    g = first.goodness
    head = (f"first solve inconsistent with the image (chi2/dof {g.chi2_model:.3g} with the "
            f"{100 * g.model_error:g}% model-error floor, autocorrelation {g.autocorr:.2f})")
    runs, how, labels = [], [], []
    said = (f"inconsistent with the image (chi2/dof {g.chi2_model:.3g} with the model-error "
            f"floor, autocorrelation {g.autocorr:.2f}): solving again from ")
    reopened = _reopened(first)
    if reopened is not None:
        monitor.stage(said + "its own point with the cone's penumbra re-opened")
        runs.append(_fit_once(targets, scene, options.replace(init="scene", multistart=1),
                              free, reopened, monitor))
        how.append("from its own point with the collapsed penumbra re-opened (theta "
                   f"{_REOPEN:g} phi, falloff 1)")
        labels.append("the re-opened solve")
    if not runs or not (runs[-1].status is FitStatus.INTERRUPTED or _consistent(runs[-1])):
        monitor.stage(said + "the image's first guess and spread starts")
        starts = max(options.multistart, RESTARTS)
        runs.append(_fit_once(targets, scene, options.replace(init="auto", multistart=starts),
                              free, lights, monitor))
        how.append(f"from the image's first guess and {starts - 1} spread starts")
        labels.append("the restart from the image's first guess")
    time_s = {k: sum(r.time_s.get(k, 0.0) for r in [first, *runs])
              for k in set(first.time_s).union(*(r.time_s for r in runs))}
    iterations = first.iterations + sum(r.iterations for r in runs)
    lowest = min(runs, key=lambda r: r.rss if math.isfinite(r.rss) else math.inf)
    best = lowest if math.isfinite(lowest.rss) and lowest.rss < first.rss else first
    how = (f"{head}; solved again " + ", then ".join(how) + "; kept "
           + next((lb for r, lb in zip(runs, labels) if r is best), "the first solve (no lower)"))
    if any(r.status is FitStatus.INTERRUPTED for r in runs):
        return dataclasses.replace(best, status=FitStatus.INTERRUPTED, time_s=time_s,
                                   iterations=iterations,
                                   message=f"{FitStatus.INTERRUPTED.message}; {how}")
    if _consistent(best):
        return dataclasses.replace(best, message=f"{best.message}; {how}", time_s=time_s,
                                   iterations=iterations)
    if best is not first and best.status not in (FitStatus.CONVERGED, FitStatus.POOR_FIT):
        how += f" (but it ended {best.status.value}: the first solve kept)"
        best = first  # the restart ended worse in kind (max_steps, nonfinite): keep the first
    status = (FitStatus.LOCAL_MINIMUM if lowest.rss < first.rss * (1 - 0.01)
              else FitStatus.MODEL_MISMATCH)
    g = best.goodness
    tail = best.message[len(best.status.message):]  # at-bound and undetermined notes
    return dataclasses.replace(
        best, status=status, time_s=time_s, iterations=iterations,
        message=f"{status.message} (chi2/dof {g.chi2_model:.3g} with the model-error floor, "
                f"residual autocorrelation {g.autocorr:.2f}){tail}; {how}")


def _consistent(result: FitResult) -> bool:
    return result.status is FitStatus.CONVERGED and not _inconsistent(result)


# A spot whose cone collapsed (theta under _COLLAPSED of phi, at the transform's floor, or
# over 1 - _COLLAPSED of it: no penumbra, or no inner cone) is solved again with theta
# _REOPEN phi and falloff 1. E3's LM failures (16 of 21) ended at theta 0.16 or theta = phi
# with the position 0.1-0.3 m off; from their own points re-opened, 6 of 6 probed reached
# the truth (from the image's first guess and spread starts: 0 of 6).
_COLLAPSED = 0.1
_REOPEN = 0.6


def _reopened(result: FitResult) -> list | None:
    """``result``'s lights with each collapsed spot's penumbra re-opened (theta and falloff
    where free), or None where no free cone collapsed."""
    lights, changed = list(result.lights), False
    for i, (lt, names) in enumerate(zip(lights, result.free)):
        if not (isinstance(lt, SpotLight) and "theta" in names):
            continue
        theta, phi = float(lt.theta), float(lt.phi)
        if _COLLAPSED * phi < theta < (1 - _COLLAPSED) * phi:
            continue
        dtype = np.asarray(lt.theta).dtype
        lights[i] = dataclasses.replace(
            lt, theta=np.asarray(_REOPEN * phi, dtype),
            falloff=np.asarray(1.0, dtype) if "falloff" in names else lt.falloff)
        changed = True
    return lights if changed else None


def _fit_once(targets, scene, options: FitOptions, free, lights, monitor,
              leave_bounds: bool = True) -> FitResult:
    """One fit: build the problem, solve, diagnose (no recheck); then again from inside the
    attenuation's bounds that the loss would leave, or from its other corners
    (:mod:`difflight._bounds`; ``leave_bounds`` False: such a solve from inside itself,
    every coordinate free from the start)."""
    t_start = time.perf_counter()
    release_if_crowded()  # a long run over many problem structures: free old programs
    setup = build_problem(targets, scene, options, free=free, lights=lights)
    problem = setup.problem(setup.targets)
    t_setup = time.perf_counter() - t_start
    solution = solve(problem, options, monitor, censored=setup.censored,
                     hold_shape=leave_bounds)
    t0 = time.perf_counter()
    result = diagnose(setup, solution, 0, setup.targets, solver=options.solver,
                      settings=setup.settings(options), metrics=False)
    again = (leave_bounds and bool(result.identifiability.inward)
             and result.status is not FitStatus.INTERRUPTED)
    if not again:
        result = finish(result)  # else only if it stays the best (difflight._bounds)
    result.time_s = {"setup": t_setup, "compile": solution.compile_s,
                     "solve": solution.solve_s, "diagnostics": time.perf_counter() - t0,
                     "total": time.perf_counter() - t_start}
    if again:
        result = _bounds.leave_bounds(result, problem.refs, _fit_once, targets, scene, options,
                                      free, monitor)
    corner = (_bounds.cornered(result, problem.refs, setup.base) if leave_bounds and math.isfinite(
        result.rss) and result.status is not FitStatus.INTERRUPTED else {})
    if corner:
        result = _bounds.other_corners(result, corner, problem.refs, _fit_once, targets, scene,
                                       options, free, monitor)
    return result


def fit_batch(targets: Sequence, scene: Scene, options: FitOptions = FitOptions(), *,
              free: Free = DEFAULT_FREE, lights: Sequence | None = None,
              monitor: Monitor | None = None, errors: str = "raise") -> list:
    """Fit many images of one scene, each on its own.

    Each target (a path or an (H, W, 3) array, all of the camera's size) gets the fit
    ``fit(target, scene, options, ...)`` would give: its own first guess (``init="auto"``
    reads each image), the same residuals, preconditioning and stopping rules. Returns one
    :class:`~difflight.FitResult` per target, in order.

    ``options.vectorize``: ``True`` runs one vmapped solve (the results' ``time_s`` then
    share the batch's compile and solve times); ``False`` fits the images one after another
    (sharing the fragments and the compiled solve); ``None`` (default) vectorizes where there
    is an accelerator or more than one local device, and with ``multistart`` 1. Vectorized on
    more than one local device (``jax.local_devices()``: GPUs, or CPU devices forced with
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``), the batch is sharded over them
    (a 1-D :class:`jax.sharding.Mesh` over a ``batch`` axis), padded to a multiple of the
    device count by repeating its last image (the padding's results are dropped). A
    vectorized batch's per-target setup and diagnostics run in threads over the host's cores
    (:mod:`difflight._pool`). Measured throughputs: ``docs/performance.md``.

    ``errors="return"``: a target that is bad input (unreadable, wrong size, lit nowhere)
    gets the exception in its place instead of raising, so the others are still fitted; and
    once ``monitor`` asks to stop, the targets not yet started get ``None`` (``--batch``
    uses this).
    """
    t_start = time.perf_counter()
    options = _check_options(options, "fit_batch")
    if errors not in ("raise", "return"):
        raise ValueError(f"fit_batch: errors must be 'raise' or 'return', got {errors!r}")
    targets = list(targets)
    if not targets:
        raise ValueError("fit_batch: no targets")
    if not isinstance(scene, Scene):
        raise ValueError("fit_batch: the images of a batch share one scene")
    monitor = Monitor() if monitor is None else monitor
    vectorize = options.vectorize
    if vectorize is None:
        vectorize = options.multistart == 1 and (
            jax.default_backend() != "cpu" or jax.local_device_count() > 1)
    keep = errors == "return"
    if not vectorize:
        return _fit_each(targets, scene, options, free, lights, monitor, keep)
    release_if_crowded()
    def setup_of(t):  # each its own first guess, as fit() would make it
        try:  # (threads over the host's cores, as the diagnostics below)
            return build_problem([t], scene, options, free=free, lights=lights)
        except (ValueError, OSError) as e:
            if not keep:
                raise
            return e
    setups: list = host_map(setup_of, targets)
    good = [i for i, s in enumerate(setups) if not isinstance(s, Exception)]
    if not good:
        return setups
    problems = [setups[i].problem(setups[i].targets) for i in good]
    shards = Shards(jax.local_devices()) if jax.local_device_count() > 1 else None
    if shards:
        problems = shards.pad(problems)  # the padding's results are never read
    batch = stack(problems)
    t_setup = time.perf_counter() - t_start
    censored = any(setups[i].censored for i in good)
    solution = solve(batch, options, monitor, censored=censored, batched=True, shards=shards)

    def diagnosed(k: int) -> FitResult:
        t0, setup = time.perf_counter(), setups[good[k]]
        res = diagnose(setup, solution, k, setup.targets, solver=options.solver,
                       settings=setup.settings(options))
        res.time_s = {"setup": t_setup, "compile": solution.compile_s,
                      "solve": solution.solve_s, "diagnostics": time.perf_counter() - t0}
        return res

    done = dict(zip(good, host_map(diagnosed, range(len(good)))))
    results: list = [done.get(i, s) for i, s in enumerate(setups)]
    total = time.perf_counter() - t_start
    for k, i in enumerate(good):
        results[i].time_s["total"] = total
        if results[i].identifiability.inward and solution.status[k].value != "interrupted":
            results[i] = _bounds.leave_bounds(results[i], problems[k].refs, _fit_once,
                                              [targets[i]], scene, options, free, monitor)
    if options.recheck:
        results = [_checked(r, [t], scene, options, free, lights, monitor)
                   if isinstance(r, FitResult) else r for r, t in zip(results, targets)]
    return [_bounds.still_inward(r) if isinstance(r, FitResult) else r for r in results]


def _fit_each(targets, scene, options, free, lights, monitor, keep: bool) -> list:
    """fit_batch one target after another; with ``keep`` (``errors="return"``) bad input
    gives its exception and the targets after a stop request ``None``."""
    if not keep:
        return [fit(t, scene, options, free=free, lights=lights, monitor=monitor)
                for t in targets]
    out: list = []
    for t in targets:
        if out and monitor.should_stop():
            out.append(None)
            continue
        try:
            out.append(fit(t, scene, options, free=free, lights=lights, monitor=monitor))
        except (ValueError, OSError) as e:
            out.append(e)
    return out
