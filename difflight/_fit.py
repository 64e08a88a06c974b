"""Fit light parameters to one or several target images (optimistix least squares).

The residuals are ``gain * render(lights) - target`` in linear radiance over the fitted
pixels, with the fragments of each target's scene computed once (geometry and camera are
fixed), so one residual evaluation is per-vertex lighting plus a gather. The free parameters
are mapped through smooth bounded transforms (:mod:`difflight._params`). The whole solve (every
iteration, its loss history and the stopping test) runs inside one ``jit``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optax
import optimistix as optx
from jax.experimental import io_callback

from ._diagnostics import identifiability, image_metrics
from ._lighting import MODELS
from ._lights import SpotLight
from ._params import ParamLayout, parse_free
from ._renderer import render
from ._scene import Scene
from ._shading import SHADINGS, vertex_map
from ._targets import Target, prepare_targets

__all__ = ["fit", "FitResult", "FitStatus", "SOLVERS", "Target", "prepare_targets"]

SOLVERS: tuple[str, ...] = ("lm", "gn", "dogleg", "bfgs", "adam")
_COLUMN_NORM = 30.0
_FTOL_WINDOW = 5
_RANK_RTOL = 1e-4
_MIN_R2 = 0.5  # a converged fit explaining less of the target's variance is "poor_fit"
# The damped Gauss-Newton system [J; sqrt(lambda) I] dz = [r; 0] is solved through its normal
# equations (p x p, Cholesky) rather than a QR of the (n + p) x p matrix: XLA's QR of a tall
# matrix costs ~8 ms at n = 196608, p = 6 on 2 CPU cores, the normal equations well under 1.
# The Jacobi scaling of the coordinates keeps J^T J well conditioned.
_LM_LINEAR_SOLVER = lx.Normal(lx.Cholesky())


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


# ------------------------------------------------------------------------------------------
# Targets and masks
# ------------------------------------------------------------------------------------------

class _Problem(eqx.Module):
    scenes: tuple[Scene, ...]
    fragments: tuple
    targets: tuple[jax.Array, ...]
    masks: tuple[jax.Array, ...]  # (H, W, 3) 1 where a channel is fitted as a plain residual
    censored: tuple[jax.Array, ...]  # (H, W, 3) 1 where a channel sits at the black level
    black: tuple[jax.Array, ...]  # () linear value below which a channel reads as code 0
    sigma: jax.Array  # () noise level for the censored residuals
    base: tuple
    u0: jax.Array
    scale: jax.Array  # solver coordinates z: u = u0 + z / scale (Jacobi preconditioning)
    layout: ParamLayout = eqx.field(static=True)
    model: str = eqx.field(static=True)
    shading: str = eqx.field(static=True)
    saturate: bool = eqx.field(static=True)
    tobit: bool = eqx.field(static=True, default=False)

    def to_u(self, z):
        return self.u0 + z / self.scale

    def renders_of(self, lights, gain):
        return [gain * render(s, lights, fragments=f, model=self.model, shading=self.shading,
                              saturate=self.saturate)
                for s, f in zip(self.scenes, self.fragments)]

    def renders(self, u):
        return self.renders_of(*self.layout.lights(u, self.base))

    def residuals_of(self, imgs):
        """Plain residuals ``img - target`` on fitted channels; with ``tobit``, channels
        censored at the black level add ``sigma sqrt(-2 log Phi((black - img) / sigma))``
        (the censored-Gaussian likelihood, as a least-squares residual): a model brighter
        than the black level there is penalised, a darker one is not."""
        r = [((img - t) * m).reshape(-1) for img, t, m in zip(imgs, self.targets, self.masks)]
        if self.tobit:
            for img, c, b in zip(imgs, self.censored, self.black):
                nll = -2.0 * jax.scipy.special.log_ndtr((b - img) / self.sigma)
                r.append((self.sigma * jnp.sqrt(jnp.maximum(nll, 0.0) + 1e-30) * c).reshape(-1))
        return jnp.concatenate(r)

    def residuals(self, u, args=None):
        """Residuals at unconstrained parameters ``u`` (flat)."""
        return self.residuals_of(self.renders(u))


def _make_solver(name: str, rtol: float, atol: float):
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=_LM_LINEAR_SOLVER)
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"unknown solver {name!r}; expected one of {', '.join(SOLVERS)}")


def _state_loss(state, fallback):
    """Loss at the accepted point, read from the solver state when it holds it."""
    info = getattr(state, "f_info", None)
    if isinstance(info, optx.FunctionInfo.ResidualJac):
        return 0.5 * jnp.sum(info.residual**2)
    if hasattr(info, "f"):
        return info.f
    return fallback()


def _progress(step, loss):
    print(f"  iter {int(step):4d}  loss {float(loss):.6e}", file=sys.stderr, flush=True)


class _Interrupt:
    """Ctrl-C during a solve: the SIGINT handler sets ``requested``; every iteration polls it
    through an ``io_callback`` and the jitted loop stops at the current (accepted, so best
    so far) point, which the fit then reports with status "interrupted"."""

    requested = False

    @classmethod
    def poll(cls, step, loss, verbose):
        if verbose:
            _progress(step, loss)
        return np.asarray(cls.requested)


def _iteration(step, loss, verbose: bool):
    """Per-iteration host callback: progress line, and whether the user asked to stop."""
    return io_callback(lambda s, v: _Interrupt.poll(s, v, verbose),
                       jax.ShapeDtypeStruct((), jnp.bool_), step, loss, ordered=False)


@eqx.filter_jit
def _solve(problem: _Problem, u0, solver_name: str, max_steps: int, rtol: float, atol: float,
           ftol: float, lr: float, verbose: bool):
    """Run the solver to completion in one jit: (u, steps, stopped, history, nonfinite)."""
    history = jnp.full((max_steps + 1,), jnp.nan, u0.dtype)

    def loss_of(z):
        r = problem.residuals(problem.to_u(z))
        return 0.5 * jnp.sum(r * r)

    history = history.at[0].set(loss_of(u0))
    if verbose:
        jax.debug.callback(_progress, 0, history[0])
    # (each iteration reports through _iteration, which also polls for Ctrl-C)

    if solver_name == "adam":
        # lr is in unit-column coordinates (each step changes the image by about lr); the
        # solver coordinates z have columns of norm _COLUMN_NORM.
        opt = optax.adam(lr / _COLUMN_NORM)
        vg = jax.value_and_grad(loss_of)

        def cond(c):
            step, _, _, done, _, _ = c
            return (~done) & (step < max_steps)

        def body(c):
            step, u, state, _, hist, best = c
            loss, g = vg(u)
            upd, state = opt.update(g, state, u)
            u_new = optax.apply_updates(u, upd)
            new_loss = loss_of(u_new)
            hist = hist.at[step + 1].set(new_loss)
            prev = hist[jnp.maximum(step - 9, 0)]
            done = (step >= 10) & (jnp.abs(prev - new_loss) <= rtol * jnp.abs(prev) + atol)
            done = done | _iteration(step + 1, new_loss, verbose)
            return step + 1, u_new, state, done, hist, best

        init = (jnp.asarray(0), u0, opt.init(u0), jnp.asarray(False), history, u0)
        steps, u, _, done, history, _ = jax.lax.while_loop(cond, body, init)
        return u, steps, done, history

    solver = _make_solver(solver_name, rtol, atol)
    options: dict = {}
    tags = frozenset()

    # The residuals with their Jacobian materialised once per linearisation (n x p, p small):
    # optimistix linearises fn and then applies the linear map p + 1 times per step (to
    # build the damped system and to predict the reduction); with this rule each application
    # is a small matmul instead of a pass through the renderer.
    @jax.custom_jvp
    def residuals_z(z):
        return problem.residuals(problem.to_u(z))

    @residuals_z.defjvp
    def _residuals_z_jvp(primals, tangents):
        (z,), (dz,) = primals, tangents

        def f(v):
            r = problem.residuals(problem.to_u(v))
            return r, r

        jac, r = jax.jacfwd(f, has_aux=True)(z)  # one pass gives residuals and Jacobian
        return r, jac @ dz

    # BFGS's line search may sit on one point for several steps: no ftol test there.
    use_ftol = solver_name != "bfgs"
    if solver_name == "bfgs":
        fn = lambda z, a: (loss_of(z), None)  # noqa: E731
    else:
        fn = lambda z, a: (residuals_z(z), None)  # noqa: E731
    # As optimistix's own iterate loop: closure-convert fn so the solver state holds the same
    # static jaxprs on every step, and carry only the state's arrays through the while loop.
    fn = eqx.filter_closure_convert(fn, u0, None)
    f_struct, aux_struct = fn.out_struct
    state = solver.init(fn, u0, None, options, f_struct, aux_struct, tags)
    done0, _ = solver.terminate(fn, u0, None, options, state, tags)
    dyn0, static_state = eqx.partition(state, eqx.is_array)

    def cond(c):
        step, _, _, done, _, _, _ = c
        return (~done) & (step < max_steps)

    def body(c):
        step, u, dyn, _, hist, acc, n_acc = c
        state = eqx.combine(static_state, dyn)
        u_new, state, _ = solver.step(fn, u, None, options, state, tags)
        done, result = solver.terminate(fn, u, None, options, state, tags)
        loss = _state_loss(state, lambda: loss_of(u_new))
        hist = hist.at[step + 1].set(loss)
        stop = _iteration(step + 1, loss, verbose)
        # MINPACK-style ftol: the sum of squares fell by less than ftol (relative) over the
        # last _FTOL_WINDOW accepted steps, i.e. the solve sits at its precision floor or in
        # a flat valley (a direction the data cannot determine, reported by the diagnostics).
        # Counted over *accepted* steps only (acc: the losses of the last _FTOL_WINDOW
        # accepted steps): rejected LM steps while it raises its damping are not convergence.
        accepted = loss < hist[step]
        acc = jnp.where(accepted, jnp.roll(acc, 1).at[0].set(loss), acc)
        n_acc = n_acc + accepted
        oldest = acc[-1]
        flat = (accepted & (n_acc >= _FTOL_WINDOW) & (oldest - loss <= ftol * oldest)
                & use_ftol)
        done = done | flat | stop | (result != optx.RESULTS.successful) | ~jnp.isfinite(loss)
        return (step + 1, u_new, eqx.partition(state, eqx.is_array)[0], done, hist, acc,
                n_acc)

    acc0 = jnp.full((_FTOL_WINDOW,), history[0])
    init = (jnp.asarray(0), u0, dyn0, jnp.asarray(done0), history, acc0, jnp.asarray(0))
    steps, u, _, done, history, _, _ = jax.lax.while_loop(cond, body, init)
    return u, steps, done, history


# ------------------------------------------------------------------------------------------
# Public entry point
# ------------------------------------------------------------------------------------------

def _run(compiled, problem, z0, args, max_steps):
    """One compiled solve. A runtime error inside it (a domain guard of the renderer firing
    on a numerically extreme step) ends the solve as non-finite instead of crashing."""
    try:
        return jax.block_until_ready(compiled(problem, z0, *args))
    except (RuntimeError, ValueError) as e:  # JaxRuntimeError, EquinoxRuntimeError
        print(f"solve stopped: {str(e).strip().splitlines()[0][:200]}", file=sys.stderr)
        hist = jnp.full((max_steps + 1,), jnp.nan, z0.dtype)
        return z0 * jnp.nan, jnp.asarray(0), jnp.asarray(True), hist


@contextlib.contextmanager
def _interrupt_handler():
    """While solving, the first Ctrl-C asks the solver to stop at its current point (see
    _Interrupt); a second one interrupts at once. Outside the main thread, nothing changes."""
    _Interrupt.requested = False
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if _Interrupt.requested:
            raise KeyboardInterrupt
        _Interrupt.requested = True
        print("interrupt: stopping at the current point (Ctrl-C again to abort)",
              file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _with_censoring(problem: _Problem, u) -> _Problem:
    """The problem with censored residuals switched on, the noise level estimated from the
    plain residuals at ``u`` where the fit is clearly above black, and ``u`` as the start."""
    r = np.asarray(problem.residuals(u))
    fit_vals = np.concatenate([np.asarray(x).reshape(-1) for x in problem.renders(u)])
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
    return vertex_map(frags, target.scene.mesh.faces) if shading == "vertex" else frags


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
            than this fraction over the last 5 steps (default 1e-6 in float32, 1e-10 in
            float64).
        verbose: print iteration and loss on stderr while solving.

    Returns:
        A :class:`FitResult`. The solve never raises for a failed convergence: look at
        ``status`` and ``message``.
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {', '.join(MODELS)}")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    if int(max_steps) < 1:
        raise ValueError("max_steps must be >= 1")
    t_start = time.perf_counter()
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
    u0 = layout.initial(base)
    problem = _Problem(
        u0=u0, scale=jnp.ones_like(u0), scenes=tuple(t.scene for t in prepared),
        fragments=tuple(_cache(t, shading) for t in prepared),
        targets=tuple(jnp.asarray(t.image) for t in prepared),
        masks=tuple(jnp.asarray(t.mask[..., None] & ~t.censored, jnp.float32)
                    for t in prepared),
        censored=tuple(jnp.asarray(t.censored, jnp.float32) for t in prepared),
        black=tuple(jnp.asarray(t.black, jnp.float32) for t in prepared),
        sigma=jnp.asarray(1.0), base=tuple(base), layout=layout, model=model,
        shading=shading, saturate=bool(saturate))
    first = problem.renders(u0)
    if all(float(jnp.max(img * jnp.asarray(t.mask)[..., None])) <= 1e-6
           for img, t in zip(first, prepared)):
        raise ValueError("the first-guess light lights none of the fitted pixels: it points "
                         "away, is outside the view, or its cone falls between the vertices "
                         "of a coarse mesh (more subdivisions or --shading pixel)")

    # Jacobi preconditioning: scale each coordinate so the Jacobian's columns have equal norm
    # at the first guess (Marquardt's scaling; optimistix damps with the identity). The norm
    # _COLUMN_NORM sets optimistix LM's initial damping (lambda = 1) to 1 / _COLUMN_NORM^2 of
    # the Gauss-Newton curvature, so the first steps are close to Gauss-Newton steps.
    col = jnp.linalg.norm(jax.jacfwd(problem.residuals)(u0), axis=0)
    fallback = jnp.where(jnp.max(col) > 0, jnp.max(col), 1.0)  # no gradient at all: unit scale
    col = jnp.where(col > 1e-8 * jnp.max(col), col, fallback) / _COLUMN_NORM
    problem = dataclasses.replace(problem, scale=col)
    starts = [jnp.zeros_like(u0)]
    rng = np.random.default_rng(seed)
    for _ in range(max(multistart, 1) - 1):
        starts.append(jnp.asarray(rng.normal(0.0, 0.5, u0.shape), u0.dtype) * col)

    if ftol is None:  # a few float32 ulps of the loss, or tighter in float64
        ftol = 1e-6 if u0.dtype == jnp.float32 else 1e-10
    args = (solver, int(max_steps), float(rtol), float(atol), float(ftol),
            float(learning_rate), bool(verbose))
    t0 = time.perf_counter()
    compiled = _solve.lower(problem, u0, *args).compile()
    t_compile = time.perf_counter() - t0
    best = None
    t0 = time.perf_counter()
    status = FitStatus.CONVERGED
    stage_start = None
    with _interrupt_handler():
        for us in starts:
            u, steps, done, hist = _run(compiled, problem, us, args, max_steps)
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
            compiled2 = _solve.lower(problem, jnp.zeros_like(u0), *args).compile()
            t_compile += time.perf_counter() - t1
            u, steps, done, hist = _run(compiled2, problem, jnp.zeros_like(u0), args,
                                        max_steps)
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
        if not (math.isfinite(final) and bool(jnp.all(jnp.isfinite(u)))):
            status = FitStatus.NONFINITE
        elif final > first_loss * (1 + 1e-6):
            status = FitStatus.DIVERGED
        elif not done:
            status = FitStatus.MAX_STEPS
    result = _finish(problem, prepared, layout, u, status, steps, history, solver, model,
                     free_per)
    result.time_s = {"compile": t_compile, "solve": t_solve,
                     "total": time.perf_counter() - t_start}
    return result


def _finish(problem, prepared, layout, u, status, steps, history, solver, model, free_per
            ) -> FitResult:
    """Diagnostics at the solution (eager: Jacobians, SVD, metrics)."""
    lights, gain = layout.lights(u, problem.base)
    finite = bool(jnp.all(jnp.isfinite(u)))
    images = [np.asarray(x) for x in problem.renders(u)] if finite else [
        np.full_like(t.image, np.nan) for t in prepared]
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
        nat = layout.natural(u, problem.base)

        def residual_nat(v):
            return problem.residuals_of(problem.renders_of(*layout.from_natural(
                v, problem.base)))

        r = np.asarray(residual_nat(nat))[keep]
        J = np.asarray(jax.jacfwd(residual_nat)(nat))[keep]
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



