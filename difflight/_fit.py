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

import time
from collections.abc import Sequence

import jax

from ._cache import release_if_crowded
from ._diagnostics import diagnose
from ._monitor import Monitor
from ._options import DEFAULT_FREE, FitOptions
from ._problem import build_problem, stack
from ._result import FitResult
from ._scene import Scene
from ._solve import solve

__all__ = ["fit", "fit_batch"]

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
    """
    t_start = time.perf_counter()
    options = _check_options(options, "fit")
    monitor = Monitor() if monitor is None else monitor
    release_if_crowded()  # a long run over many problem structures: free old programs
    setup = build_problem(targets, scene, options, free=free, lights=lights)
    problem = setup.problem(setup.targets)
    t_setup = time.perf_counter() - t_start
    solution = solve(problem, options, monitor, censored=setup.censored)
    t0 = time.perf_counter()
    result = diagnose(setup, solution, 0, setup.targets, solver=options.solver,
                      settings=setup.settings(options))
    result.time_s = {"setup": t_setup, "compile": solution.compile_s,
                     "solve": solution.solve_s, "diagnostics": time.perf_counter() - t0,
                     "total": time.perf_counter() - t_start}
    return result


def fit_batch(targets: Sequence, scene: Scene, options: FitOptions = FitOptions(), *,
              free: Free = DEFAULT_FREE, lights: Sequence | None = None,
              monitor: Monitor | None = None) -> list[FitResult]:
    """Fit many images of one scene, each on its own, from the same first guess.

    Each target (a path or an (H, W, 3) array, all of the camera's size) gets exactly the fit
    ``fit(target, scene, options, ...)`` would give (the same residuals, preconditioning
    and stopping rules). Returns one :class:`~difflight.FitResult` per target, in order.

    ``options.vectorize``: ``True`` runs one vmapped solve (their ``time_s`` then share the
    batch's compile and solve times); ``False`` fits the images one after another (sharing
    the fragments and the compiled solve); ``None`` (default) vectorizes on an accelerator
    and not on the CPU. Measured (``experiments/results/bench*.md``): on an H200 the vmapped
    solve gave 1.85x the images per second at batch 8 and 2.0x at 32 (256^2); on a 2-core
    CPU, which one fit already keeps busy, it gave 0.23-0.85x (every member waits for the
    slowest, and XLA's batched gathers are slower there).
    """
    t_start = time.perf_counter()
    options = _check_options(options, "fit_batch")
    targets = list(targets)
    if not targets:
        raise ValueError("fit_batch: no targets")
    if not isinstance(scene, Scene):
        raise ValueError("fit_batch: the images of a batch share one scene")
    vectorize = options.vectorize
    if vectorize is None:
        vectorize = jax.default_backend() != "cpu"
    if not vectorize:
        return [fit(t, scene, options, free=free, lights=lights, monitor=monitor)
                for t in targets]
    monitor = Monitor() if monitor is None else monitor
    release_if_crowded()
    setup = build_problem(targets, scene, options, free=free, lights=lights)
    batch = stack([setup.problem([t]) for t in setup.targets])
    t_setup = time.perf_counter() - t_start
    solution = solve(batch, options, monitor, censored=setup.censored, batched=True)
    settings = setup.settings(options)
    results = []
    for i, t in enumerate(setup.targets):
        t0 = time.perf_counter()
        res = diagnose(setup, solution, i, [t], solver=options.solver, settings=settings)
        res.time_s = {"setup": t_setup, "compile": solution.compile_s,
                      "solve": solution.solve_s, "diagnostics": time.perf_counter() - t0}
        results.append(res)
    total = time.perf_counter() - t_start
    for res in results:
        res.time_s["total"] = total
    return results
