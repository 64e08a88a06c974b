"""Fit light parameters to one or several target images (optimistix least squares).

Pipeline: read and check the targets (:mod:`difflight._targets`), build the least-squares
problem (:mod:`difflight._problem`) and precondition it, solve (:mod:`difflight._solve`:
compiled once per problem structure, run in chunks), then the diagnostics at the solution
(:mod:`difflight._diagnostics`: uncertainties, identifiability, image metrics).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._cache import release_if_crowded
from ._diagnostics import identifiability, image_metrics, single_threaded_blas
from ._lighting import MODELS
from ._lights import SpotLight
from ._params import ParamLayout, parse_free
from ._problem import _Problem, _stack, _unstack
from ._scene import Scene
from ._shading import SHADINGS, vertex_map
from ._solve import (
    _COLUMN_NORM,
    SOLVERS,
    _check_solver_args,
    _compile_solve,
    _config,
    _Interrupt,
    _interrupt_handler,
    _run,
)
from ._targets import Target, prepare_targets, scene_extra

__all__ = ["fit", "fit_batch", "FitResult", "FitStatus", "SOLVERS", "Target", "prepare_targets"]

_RANK_RTOL = 1e-4
_MIN_R2 = 0.5  # a converged fit explaining less of the target's variance is "poor_fit"



class FitStatus(enum.Enum):
    """How a fit ended; ``message`` tells the user what to do next."""

    CONVERGED = "converged"
    MAX_STEPS = "max_steps"
    NONFINITE = "nonfinite"
    DIVERGED = "diverged"
    UNDETERMINED = "undetermined"
    POOR_FIT = "poor_fit"
    INTERRUPTED = "interrupted"

    @property
    def message(self) -> str:
        return {
            "converged": "the solver met its tolerance",
            "max_steps": "the solver stopped at max_steps before meeting its tolerance; raise "
                         "--max-steps, start closer (edit the scene's first guess) or free fewer "
                         "parameters",
            "nonfinite": "the solve produced a non-finite loss or parameter; check the target "
                         "for NaN/inf and start from a first guess that lights the wall",
            "diverged": "the solver failed to reduce the loss (it diverged or stalled); try "
                        "--solver lm, a better first guess or fewer free parameters",
            "undetermined": "the image determines none of the free parameters: check that the "
                            "scene matches the photo (camera, wall, light roughly in place) "
                            "and that the light's cone and penumbra fall on the geometry",
            "poor_fit": "the solver converged but the fit explains less than half of the "
                        "target's variation (R^2 < 0.5): the scene, the light type or the "
                        "model does not match the image",
            "interrupted": "interrupted by the user; the result is the best point so far",
        }[self.value]


@dataclasses.dataclass
class FitResult:
    """Everything a fit reports. ``lights`` are the fitted lights (radians); ``std`` the
    standard deviations keyed like the JSON result (degrees for angles, ``None`` where the
    data cannot determine the parameter); ``identifiability`` rank, condition number and the
    undetermined combinations; ``metrics`` image errors of the fit; ``images`` the fitted
    renders (one per target)."""

    model: str
    status: FitStatus
    message: str
    iterations: int
    loss_history: list[float]
    time_s: dict[str, float]
    lights: list
    gain: float
    std: list[dict]
    identifiability: dict
    correlation: dict
    metrics: dict
    n_residuals: int
    rss: float
    solver: str
    free: tuple[tuple[str, ...], ...]
    gauges: tuple[str, ...]
    images: list[np.ndarray] = dataclasses.field(repr=False)
    targets: list[Target] = dataclasses.field(repr=False)

    @property
    def converged(self) -> bool:
        return self.status is FitStatus.CONVERGED


def _with_censoring(problem: _Problem, u) -> _Problem:
    """The problem with censored residuals switched on, the noise level estimated from the
    plain residuals at ``u`` where the fit is clearly above black, and ``u`` as the start."""
    r, imgs = _evaluate(problem, u)
    r = np.asarray(r)
    fit_vals = np.concatenate([np.asarray(x).reshape(-1) for x in imgs])
    used = np.concatenate([np.asarray(m).reshape(-1) for m in problem.masks]) > 0
    rough = math.sqrt(float(np.mean(r[used] ** 2)))
    ok = used & (fit_vals > 3 * rough)
    sigma = math.sqrt(float(np.mean(r[ok] ** 2))) if ok.sum() > 10 else rough
    return dataclasses.replace(problem, tobit=True, u0=u,
                               sigma=jnp.asarray(max(sigma, 1e-6), u.dtype))


def _at_bounds(lights, free_per) -> list[str]:
    """Free parameters that ended on (or numerically at) the edge of their range: a
    stationary point there is often the data asking for a different model."""
    out = []
    for i, (lt, names) in enumerate(zip(lights, free_per)):
        if not isinstance(lt, SpotLight):
            continue
        th, ph = math.degrees(float(lt.theta)), math.degrees(float(lt.phi))
        if "phi" in names and ph > 179.5:
            out.append(f"light{i}.phi_deg = {ph:.2f} (180: the beam is wider than a cone)")
        if "theta" in names and th < 0.05:
            out.append(f"light{i}.theta_deg = {th:.3f} (0: no inner cone)")
        if ("theta" in names or "phi" in names) and ph - th < 0.05:
            out.append(f"light{i}: theta = phi (a hard-edged cone)")
        if "falloff" in names and not (0.01 < float(lt.falloff) < 50.0):
            out.append(f"light{i}.falloff = {float(lt.falloff):.3g} (extreme)")
    return out


def _cache(target: Target, shading: str):
    """Fixed-geometry render cache: the VertexMap for Gouraud, else the fragments (which
    prepare_targets already rasterized)."""
    frags = target.fragments
    if shading != "vertex":
        return frags
    return scene_extra(target.scene, "vertex_map",
                       lambda: vertex_map(frags, target.scene.mesh.faces, transpose=False,
                                          samples=target.scene.raster.samples))


def _json_light(light) -> dict:
    d: dict = {"type": {"SpotLight": "spot", "PointLight": "point",
                        "DirectionalLight": "directional"}[type(light).__name__]}
    for k in ("position", "direction", "diffuse", "ambient"):
        if hasattr(light, k):
            d[k] = [float(x) for x in np.asarray(getattr(light, k))]
    if isinstance(light, SpotLight):
        d["theta_deg"] = math.degrees(float(light.theta))
        d["phi_deg"] = math.degrees(float(light.phi))
        d["falloff"] = float(light.falloff)
    if hasattr(light, "attenuation"):
        d["attenuation"] = [float(x) for x in np.asarray(light.attenuation)]
        r = float(light.range)
        d["range"] = None if math.isinf(r) else r
    return d


@eqx.filter_jit
def _first_look(problem: _Problem, u0):
    """At the first guess: the brightest fitted pixel of each target's render, and the
    Jacobian's column norms (one compiled call; cacheable)."""
    peaks = jnp.stack([jnp.max(img * m) for img, m in zip(problem.renders(u0), problem.masks)])
    return peaks, jnp.linalg.norm(problem.residuals_and_jac(u0)[1], axis=0)


@eqx.filter_jit
def _evaluate(problem: _Problem, u):
    """(residuals, renders) at ``u``."""
    imgs = problem.renders(u)
    return problem.residuals_of(imgs), imgs


@eqx.filter_jit
def _at_solution(problem: _Problem, u):
    """Renders, natural values, residuals and Jacobian in natural coordinates at ``u``."""
    layout = problem.layout
    nat = layout.natural(u, problem.base)
    r, jac = problem.residuals_and_jac(nat, lambda v: layout.from_natural(v, problem.base))
    return problem.renders(u), nat, r, jac


def _setup(targets, scene, *, model, free, shading, mask, lights, exposure, saturate, levels):
    """Read and check the targets and build the (unpreconditioned) problem of each one:
    (prepared targets, problems, layout, base lights, free lists). ``problems`` holds one
    problem per target group (all targets jointly), see :func:`fit` and :func:`fit_batch`."""
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {', '.join(MODELS)}")
    prepared = prepare_targets(targets, scene, mask, levels)
    first_scene = prepared[0].scene
    shading = first_scene.shading if shading is None else shading
    if shading not in SHADINGS:
        raise ValueError(f"unknown shading {shading!r}; expected 'vertex' or 'pixel'")
    base = list(first_scene.lights if lights is None else lights)
    if not base:
        raise ValueError("the scene has no [[lights]]: give a first guess of the light to fit")
    if isinstance(free, str) or (free and isinstance(free[0], str)):
        free_per = [parse_free(free)] * len(base)
    else:
        free_per = [parse_free(f) for f in free]
        if len(free_per) != len(base):
            raise ValueError(f"free lists {len(free_per)} lights but there are {len(base)}")
    layout = ParamLayout.build(base, free_per, exposure)
    saturate = first_scene.saturate if saturate is None else saturate
    caches: dict = {}  # targets of one scene share its fragments: one render cache

    def cache_of(t):
        key = id(t.fragments)
        if key not in caches:
            caches[key] = _cache(t, shading)
        return caches[key]

    def problem_of(group):
        u0 = layout.initial(base)
        return _Problem(
            u0=u0, scale=jnp.ones_like(u0), scenes=tuple(t.scene.content() for t in group),
            fragments=tuple(cache_of(t) for t in group),
            targets=tuple(jnp.asarray(t.image) for t in group),
            masks=tuple(jnp.asarray(t.mask[..., None] & ~t.censored, jnp.float32)
                        for t in group),
            censored=tuple(jnp.asarray(t.censored, jnp.float32) for t in group),
            black=tuple(jnp.asarray(t.black, jnp.float32) for t in group),
            sigma=jnp.asarray(1.0), base=tuple(base), layout=layout, model=model,
            shading=shading, saturate=bool(saturate))

    return prepared, problem_of, layout, base, free_per


def _precondition(problem: _Problem, sources) -> _Problem:
    """Jacobi preconditioning: scale each coordinate so the Jacobian's columns have equal norm
    at the first guess (Marquardt's scaling; optimistix damps with the identity). The norm
    _COLUMN_NORM sets optimistix LM's initial damping (lambda = 1) to 1 / _COLUMN_NORM^2 of
    the Gauss-Newton curvature, so the first steps are close to Gauss-Newton steps."""
    peaks, col = _first_look(problem, problem.u0)
    if float(jnp.max(peaks)) <= 1e-6:
        where = "" if len(sources) != 1 else f"{sources[0]}: "
        raise ValueError(f"{where}the first-guess light lights none of the fitted pixels: it "
                         "points away, is outside the view, or its cone falls between the "
                         "vertices of a coarse mesh (more subdivisions or --shading pixel)")
    fallback = jnp.where(jnp.max(col) > 0, jnp.max(col), 1.0)  # no gradient at all: unit scale
    col = jnp.where(col > 1e-8 * jnp.max(col), col, fallback) / _COLUMN_NORM
    return dataclasses.replace(problem, scale=col)


def _status_of(final, u, done, first_loss) -> FitStatus:
    if not (math.isfinite(final) and bool(np.all(np.isfinite(np.asarray(u))))):
        return FitStatus.NONFINITE
    if final > first_loss * (1 + 1e-6):
        return FitStatus.DIVERGED
    if not done:
        return FitStatus.MAX_STEPS
    return FitStatus.CONVERGED


def fit(targets, scene, *, model: str = "d3d9",
        free: str | Sequence[str] | Sequence[Sequence[str]] = ("theta", "phi", "falloff",
                                                               "attenuation"),
        solver: str = "lm", shading: str | None = None, mask="auto", max_steps: int = 100,
        rtol: float = 1e-6, atol: float = 1e-9, ftol: float | None = None,
        exposure: bool = False,
        lights: Sequence | None = None, multistart: int = 1, learning_rate: float = 0.05,
        saturate: bool | None = None, levels: tuple[float, float] | None = None,
        verbose: bool = False, seed: int = 0) -> FitResult:
    """Fit the free parameters of the scene's lights to ``targets``.

    Arguments:
        targets: an image path (EXR, PNG, JPEG), an (H, W, 3) linear array, or a list of them
            (several images of the same light, fitted jointly).
        scene: a :class:`Scene` (or one per target); its lights are the first guess.
        model: ``"d3d9"``, ``"paper"``, ``"opengl"`` or ``"gltf"``.
        free: names among ``theta, phi, falloff, attenuation, diffuse, position, direction``
            (a comma-separated string or a sequence), or one such sequence per light.
        solver: ``"lm"`` (optimistix LevenbergMarquardt), ``"gn"`` (GaussNewton),
            ``"dogleg"``, ``"bfgs"`` or ``"adam"`` (optax, a baseline).
        shading: ``"vertex"`` or ``"pixel"`` (default: the scene's).
        mask: ``"auto"``, ``"none"``, a mask image path or an (H, W) array.
        levels: (black, white) censoring levels for array targets (linear); image files
            know their own (8/16-bit: code 0 and the top code).
        exposure: also fit an exposure gain (a nuisance parameter; fixes intensity gauges).
        lights: first guess replacing the scene's lights.
        multistart: number of starts (the first guess plus perturbed cone angles); the best
            final loss wins.
        rtol, atol: optimistix's step tolerances; ftol: also stop when the loss fell by less
            than this fraction over the last 5 accepted steps (default 1e-6 in float32, 1e-10
            in float64). LM, GN and Dogleg also stop at a stationary point: when the
            Gauss-Newton step left is under 0.01 standard errors of the parameters or under
            16 float ulps of every coordinate.
        verbose: print iteration and loss on stderr while solving.

    Returns:
        A :class:`FitResult`. The solve never raises for a failed convergence: look at
        ``status`` and ``message``. ``time_s`` splits the wall time into ``setup`` (reading,
        rasterizing, preconditioning), ``compile``, ``solve``, ``diagnostics`` and ``total``.
    """
    t_start = time.perf_counter()
    release_if_crowded()  # a long run over many problem structures: free old programs
    _check_solver_args(solver, max_steps)
    prepared, problem_of, layout, base, free_per = _setup(
        targets, scene, model=model, free=free, shading=shading, mask=mask, lights=lights,
        exposure=exposure, saturate=saturate, levels=levels)
    problem = _precondition(problem_of(prepared), [t.source for t in prepared])
    u0, col = problem.u0, problem.scale
    starts = [jnp.zeros_like(u0)]
    rng = np.random.default_rng(seed)
    for _ in range(max(multistart, 1) - 1):
        starts.append(jnp.asarray(rng.normal(0.0, 0.5, u0.shape), u0.dtype) * col)
    cfg = _config(u0, solver, max_steps, rtol, atol, ftol, learning_rate)
    t_setup = time.perf_counter() - t_start

    t0 = time.perf_counter()
    compiled = _compile_solve(problem, u0, cfg)
    t_compile = time.perf_counter() - t0
    best = None
    t0 = time.perf_counter()
    status = FitStatus.CONVERGED
    stage_start = None
    with _interrupt_handler():
        for us in starts:
            u, steps, done, hist = _run(compiled, problem, us, cfg, verbose)
            final = float(hist[int(steps)])
            if best is None or (math.isfinite(final) and final < best[4]) or not math.isfinite(
                    best[4]):
                best = (u, int(steps), bool(done), np.asarray(hist), final)
            if _Interrupt.requested:
                break
        if (not _Interrupt.requested and any(t.censored.any() for t in prepared)
                and math.isfinite(best[4])):
            # Stage 2: with the noise level from stage 1, refit with the channels at the
            # black level as censored observations (without them, noise clipped at 0 biases
            # the cone edges outward).
            stage1 = problem
            problem = _with_censoring(problem, problem.to_u(best[0]))
            t1 = time.perf_counter()
            compiled2 = _compile_solve(problem, jnp.zeros_like(u0), cfg)
            t_compile += time.perf_counter() - t1
            u, steps, done, hist = _run(compiled2, problem, jnp.zeros_like(u0), cfg, verbose)
            h1 = best[3][: best[1] + 1]
            hist2 = np.asarray(hist)[: int(steps) + 1]
            if _Interrupt.requested and not np.isfinite(hist2[-1]):
                problem = stage1  # keep stage 1's point
            else:
                best = (u, best[1] + int(steps), bool(done), np.concatenate([h1, hist2[1:]]),
                        float(hist2[-1]))
                stage_start = float(hist2[0])  # stage 2 minimises its own objective
        if _Interrupt.requested:
            status = FitStatus.INTERRUPTED
    t_solve = time.perf_counter() - t0
    z, steps, done, hist, final = best
    u = problem.to_u(z)
    history = [float(x) for x in hist[: steps + 1]]
    first_loss = history[0] if stage_start is None else stage_start
    if status is not FitStatus.INTERRUPTED:
        status = _status_of(final, u, done, first_loss)
    t0 = time.perf_counter()
    result = _finish(problem, prepared, layout, u, status, steps, history, solver, model,
                     free_per)
    result.time_s = {"setup": t_setup, "compile": t_compile, "solve": t_solve,
                     "diagnostics": time.perf_counter() - t0,
                     "total": time.perf_counter() - t_start}
    return result


def fit_batch(targets: Sequence, scene, *, model: str = "d3d9",
              free: str | Sequence[str] | Sequence[Sequence[str]] = ("theta", "phi", "falloff",
                                                                     "attenuation"),
              solver: str = "lm", shading: str | None = None, mask="auto",
              max_steps: int = 100, rtol: float = 1e-6, atol: float = 1e-9,
              ftol: float | None = None, exposure: bool = False, lights: Sequence | None = None,
              learning_rate: float = 0.05, saturate: bool | None = None,
              levels: tuple[float, float] | None = None, verbose: bool = False,
              vectorize: bool | None = None) -> list[FitResult]:
    """Fit many images of one scene at once, each on its own: one ``vmap``-ed solve.

    Each target (a path or an (H, W, 3) array, all of the camera's size) gets its own
    independent fit from the same first guess, exactly as ``fit(target, scene, ...)`` would
    give (the same residuals, preconditioning and stopping rules); the solves run side by side
    in one compiled loop, which amortises compilation and per-iteration overheads. The scene's
    fragments are computed once. Returns one :class:`FitResult` per target, in order; their
    ``time_s`` share the batch's compile and solve times. Arguments as :func:`fit` (no
    ``multistart``).

    ``vectorize``: ``True`` runs the one vmapped solve; ``False`` fits the images one after
    another (sharing the fragments and the compiled solve); ``None`` (default) vectorizes on
    an accelerator and not on the CPU. Measured (``experiments/results/bench*.md``): on an
    H200 the vmapped solve gave 1.85x the images per second at batch 8 and 2.0x at 32 (256^2);
    on a 2-core CPU, which one fit already keeps busy, it gave 0.23-0.85x (every member waits
    for the slowest, and XLA's batched gathers are slower there).
    """
    t_start = time.perf_counter()
    targets = list(targets)
    if not targets:
        raise ValueError("fit_batch: no targets")
    if not isinstance(scene, Scene):
        raise ValueError("fit_batch: the images of a batch share one scene")
    release_if_crowded()
    _check_solver_args(solver, max_steps)
    if vectorize is None:
        vectorize = jax.default_backend() != "cpu"
    if not vectorize:
        return [fit(t, scene, model=model, free=free, solver=solver, shading=shading, mask=mask,
                    max_steps=max_steps, rtol=rtol, atol=atol, ftol=ftol, exposure=exposure,
                    lights=lights, learning_rate=learning_rate, saturate=saturate,
                    levels=levels, verbose=verbose) for t in targets]
    prepared, problem_of, layout, base, free_per = _setup(
        targets, scene, model=model, free=free, shading=shading, mask=mask, lights=lights,
        exposure=exposure, saturate=saturate, levels=levels)
    problems = [_precondition(problem_of([t]), [t.source]) for t in prepared]
    batch = _stack(problems)
    z0 = jnp.zeros_like(batch.u0)
    cfg = _config(batch.u0, solver, max_steps, rtol, atol, ftol, learning_rate)
    t_setup = time.perf_counter() - t_start

    t0 = time.perf_counter()
    compiled = _compile_solve(batch, z0, cfg, batched=True)
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    stage_start: list = [None] * len(prepared)
    with _interrupt_handler():
        z, steps, done, hist = _run(compiled, batch, z0, cfg, verbose)
        z, steps, done, hist = np.asarray(z), np.asarray(steps), np.asarray(done), hist
        finals = hist[np.arange(len(prepared)), steps]
        if (not _Interrupt.requested and any(t.censored.any() for t in prepared)
                and np.all(np.isfinite(finals))):
            # Stage 2 (as in fit): censored residuals at the black level, for every image.
            problems = [_with_censoring(_unstack(batch, i), _unstack(batch, i).to_u(
                jnp.asarray(z[i]))) for i in range(len(prepared))]
            batch2 = _stack(problems)
            t1 = time.perf_counter()
            compiled2 = _compile_solve(batch2, z0, cfg, batched=True)
            t_compile += time.perf_counter() - t1
            z2, steps2, done2, hist2 = _run(compiled2, batch2, z0, cfg, verbose)
            steps2 = np.asarray(steps2)
            hist = [np.concatenate([hist[i][: steps[i] + 1], hist2[i][1: steps2[i] + 1]])
                    for i in range(len(prepared))]
            stage_start = [float(hist2[i][0]) for i in range(len(prepared))]
            z, steps, done, batch = np.asarray(z2), steps + steps2, np.asarray(done2), batch2
        else:
            hist = [hist[i][: steps[i] + 1] for i in range(len(prepared))]
    t_solve = time.perf_counter() - t0
    results = []
    for i, t in enumerate(prepared):
        problem = _unstack(batch, i)
        u = problem.to_u(jnp.asarray(z[i]))
        history = [float(x) for x in hist[i]]
        first_loss = history[0] if stage_start[i] is None else stage_start[i]
        status = (FitStatus.INTERRUPTED if _Interrupt.requested else
                  _status_of(history[-1], u, bool(done[i]), first_loss))
        t0 = time.perf_counter()
        res = _finish(problem, [t], layout, u, status, int(steps[i]), history, solver, model,
                      free_per)
        res.time_s = {"setup": t_setup, "compile": t_compile, "solve": t_solve,
                      "diagnostics": time.perf_counter() - t0}
        results.append(res)
    total = time.perf_counter() - t_start
    for res in results:
        res.time_s["total"] = total
    return results


def _finish(*args) -> FitResult:
    """Diagnostics at the solution (eager: Jacobians, Gram matrix, metrics), with numpy's
    BLAS on one thread (see :func:`~difflight._diagnostics.single_threaded_blas`)."""
    with single_threaded_blas():
        return _diagnose(*args)


def _diagnose(problem, prepared, layout, u, status, steps, history, solver, model, free_per
              ) -> FitResult:
    lights, gain = layout.lights(u, problem.base)
    finite = bool(jnp.all(jnp.isfinite(u)))
    if finite:
        imgs, nat, r, J = _at_solution(problem, u)
        images = [np.asarray(x) for x in imgs]
    else:
        images = [np.full_like(t.image, np.nan) for t in prepared]
    rows = [np.asarray(m).reshape(-1) > 0 for m in problem.masks]
    if problem.tobit:
        rows += [np.asarray(c).reshape(-1) > 0 for c in problem.censored]
    keep = np.concatenate(rows)
    n_plain = sum(int(np.asarray(m).size) for m in problem.masks)
    nat_keys = layout.natural_names()
    nat_names = [f"light{i}.{k}" + ("" if c is None else f"[{c}]") if i >= 0 else k
                 for i, k, c in nat_keys]
    std_lists: list[dict] = [{} for _ in problem.base]
    if finite:
        r = np.asarray(r)[keep]
        J = np.asarray(J)[keep]
        finite = bool(np.all(np.isfinite(J)) and np.all(np.isfinite(r)))
    if finite:
        # Directions weaker than _RANK_RTOL of the strongest count as undetermined, in float32
        # and float64 alike: it is the data, not the arithmetic, that cannot fix them (with
        # 8-bit noise they would need ~1e4 times the signal of the best-determined one).
        rtol = _RANK_RTOL
        # Estimate the noise from plain residuals where the fit is clearly above black.
        fit_all = np.concatenate([np.asarray(x).reshape(-1) for x in images])
        plain = np.arange(keep.size) < n_plain
        rough = math.sqrt(float(np.mean(r[plain[keep]] ** 2)))
        fit_rows = np.concatenate([fit_all, np.zeros(keep.size - n_plain)])[keep]
        noise_mask = plain[keep] & (fit_rows > 3 * rough)
        ident = identifiability(J, layout.gauge_vectors(np.asarray(nat, np.float64)), r,
                                nat_names, model, rtol, noise_mask=noise_mask)
    else:
        n = int(keep.sum())
        ident = {"rank": 0, "n_free": layout.size, "condition_number": math.inf,
                 "singular_values": [], "unidentified": ["the solve did not finish finite"],
                 "undetermined": list(range(len(nat_names))),
                 "std": np.full(len(nat_names), np.nan), "correlation":
                     np.full((len(nat_names),) * 2, np.nan), "rss": math.inf, "n": n,
                 "noise_sigma": math.nan}
    for j, (i, k, c) in enumerate(nat_keys):
        val = None if j in ident["undetermined"] or not finite else float(ident["std"][j])
        target = std_lists[i] if i >= 0 else std_lists[0]
        if c is None:
            target[k] = val
        else:
            target.setdefault(k, [None, None, None])[c] = val
    if status is FitStatus.CONVERGED and not finite:
        status = FitStatus.NONFINITE
    if status is FitStatus.CONVERGED and ident["rank"] == 0:
        status = FitStatus.UNDETERMINED
    if finite:
        tgt = np.concatenate([t.image[t.mask].reshape(-1) for t in prepared])
        fit_px = np.concatenate([img[t.mask].reshape(-1) for img, t in zip(images, prepared)])
        tss = float(np.sum((tgt - tgt.mean()) ** 2))
        r2 = 1.0 - float(np.sum((fit_px - tgt) ** 2)) / max(tss, 1e-300)
        metrics_r2 = r2
        if status is FitStatus.CONVERGED and r2 < _MIN_R2:
            status = FitStatus.POOR_FIT
    else:
        metrics_r2 = math.nan
    metrics = {}
    if finite:
        per = [image_metrics(img, t.image, t.mask) for img, t in zip(images, prepared)]
        metrics = {k: float(np.mean([p[k] for p in per])) for k in per[0]}
        metrics["r2"] = metrics_r2
        if len(per) > 1:
            metrics["per_target"] = per
    corr = {"names": nat_names,
            "matrix": [[None if not np.isfinite(x) else float(x) for x in row]
                       for row in np.asarray(ident["correlation"])]}
    at_bound = _at_bounds(lights, free_per) if finite else []
    message = status.message
    if at_bound:
        message += "; at a bound: " + "; ".join(at_bound)
    if ident.get("unidentified"):
        message += "; undetermined: " + "; ".join(ident["unidentified"])
    return FitResult(
        model=model, status=status, message=message, iterations=int(steps),
        loss_history=history, time_s={}, lights=lights, gain=float(gain),
        std=std_lists, identifiability={k: ident[k] for k in (
            "rank", "n_free", "condition_number", "unidentified", "singular_values",
            "noise_sigma")} | {"undetermined": [nat_names[j] for j in ident["undetermined"]],
                               "gauges": list(layout.gauges), "at_bound": at_bound},
        correlation=corr, metrics=metrics, n_residuals=int(ident["n"]), rss=float(ident["rss"]),
        solver=solver, free=tuple(free_per), gauges=layout.gauges, images=images,
        targets=prepared)


def result_to_json(result: FitResult, *, timings: bool = True) -> dict:
    """The JSON-ready dictionary of a result (angles in degrees). ``timings=False`` leaves
    out ``time_s``, the one part that differs between runs on the same inputs."""
    doc = {
        "model": result.model, "status": result.status.value, "message": result.message,
        "iterations": result.iterations, "solver": result.solver,
        "time_s": {k: round(v, 4) for k, v in result.time_s.items()},
        "lights": [_json_light(lt) for lt in result.lights],
        "std": result.std,
        "exposure_gain": result.gain,
        "identifiability": result.identifiability,
        "correlation": result.correlation,
        "metrics": result.metrics,
        "loss_history": result.loss_history,
        "free": [list(f) for f in result.free],
        "targets": [t.source for t in result.targets],
        "fitted_pixels": [int(t.mask.sum()) for t in result.targets],
        "clipped_pixels": [t.clipped for t in result.targets],
    }
    if not timings:
        del doc["time_s"]
    return doc
