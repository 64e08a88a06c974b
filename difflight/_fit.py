"""Fit light parameters to one or several target images (optimistix least squares).

The residuals are ``gain * render(lights) - target`` in linear radiance over the fitted
pixels, with the fragments of each target's scene computed once (geometry and camera are
fixed), so one residual evaluation is per-vertex lighting plus a gather. The free parameters
are mapped through smooth bounded transforms (:mod:`difflight._params`). The whole solve (every
iteration, its loss history and the stopping test) runs inside one ``jit``.
"""

from __future__ import annotations

import collections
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

from ._diagnostics import identifiability, image_metrics, single_threaded_blas
from ._lighting import MODELS, shade_vertices
from ._lights import SpotLight
from ._params import ParamLayout, parse_free
from ._renderer import render
from ._scene import Scene
from ._shading import SHADINGS, VertexMap, vertex_map
from ._targets import Target, prepare_targets, scene_extra

__all__ = ["fit", "fit_batch", "FitResult", "FitStatus", "SOLVERS", "Target", "prepare_targets"]

SOLVERS: tuple[str, ...] = ("lm", "gn", "dogleg", "bfgs", "adam")
_COLUMN_NORM = 30.0
_FTOL_WINDOW = 5
_REJECT_WINDOW = 10
# Stationarity stop (LM, GN, Dogleg): the Gauss-Newton step left is shorter than this many
# standard errors of the parameters, or within _FLOOR_FACTOR of the float rounding floor.
_STATIONARY_STD = 0.01
_STATIONARY_ULPS = 4.0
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
                              saturate=self.saturate, check_domain=False)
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

    def residuals_and_jac(self, u, lights_of=None):
        """(residuals, Jacobian d residuals / d u) at ``u`` in one pass; ``lights_of(u) ->
        (lights, gain)`` defaults to the layout's transforms from unconstrained coordinates.

        With Gouraud shading over :class:`VertexMap` s the p tangents go through the
        per-vertex lighting only (V points, cheap), and each map is applied once to the
        values and the tangents together: one gather of 3 (p + 1) channels per pixel
        reference instead of p + 1 gathers of 3 (what ``jax.jacfwd`` of :meth:`residuals`
        does). Exact: ``render`` is linear in the vertex colours for fixed fragments.
        """
        if lights_of is None:
            lights_of = lambda v: self.layout.lights(v, self.base)  # noqa: E731
        if not all(isinstance(f, VertexMap) for f in self.fragments):
            def res(v):
                r = self.residuals_of(self.renders_of(*lights_of(v)))
                return r, r

            jac, r = jax.jacfwd(res, has_aux=True)(u)
            return r, jac

        def vertex_values(v):
            lights, gain = lights_of(v)
            return [gain * shade_vertices(
                sc.mesh.vertices, sc.mesh.normals, sc.mesh.material, lights, model=self.model,
                global_ambient=sc.global_ambient, eye=sc.camera.eye, saturate=self.saturate,
                specular=bool(sc.specular), check_domain=False) for sc in self.scenes], gain

        (dqs, dgain), (qs, gain) = jax.jacfwd(lambda v: (vertex_values(v),) * 2,
                                              has_aux=True)(u)
        gains = jnp.concatenate([gain[None], dgain])  # (1 + p,)
        imgs, dimgs = [], []
        for sc, vm, q, dq in zip(self.scenes, self.fragments, qs, dqs):
            both = jnp.concatenate([q[..., None], dq], -1)  # (V, 3, 1 + p)
            h, w = vm.background.shape
            out = vm.apply(both.reshape(q.shape[0], -1)).reshape(h, w, 3, -1)
            bg = vm.background[..., None] * jnp.asarray(sc.background, q.dtype)
            out = out + bg[..., None] * gains
            imgs.append(out[..., 0])
            dimgs.append(out[..., 1:])
        # Each residual depends on one channel of one pixel (residuals_of is elementwise), so
        # its Jacobian row is its derivative in that channel times the channel's tangents.
        r, dr = jax.jvp(self.residuals_of, (imgs,), ([jnp.ones_like(x) for x in imgs],))
        rows = [d.reshape(-1, d.shape[-1]) for d in dimgs]
        if self.tobit:
            rows = rows + rows  # the censored rows follow the plain ones, same pixel order
        return r, dr[:, None] * jnp.concatenate(rows, 0)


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
    """Ctrl-C during a solve: the SIGINT handler sets ``requested``; the solve runs in chunks
    of iterations (see :func:`_run`) and stops after the current chunk, at the current
    (accepted, so best so far) point, which the fit then reports with status "interrupted"."""

    requested = False


class _Config(eqx.Module):
    """Static solve settings (hashable: part of the compiled functions' cache key)."""

    solver: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    ftol: float = eqx.field(static=True)
    lr: float = eqx.field(static=True)


def _loop(problem: _Problem, z_like, cfg: _Config):
    """The solver as ``(start(z0) -> carry, step(carry) -> carry)``, built inside a trace.

    ``carry = (step, z, solver_state, done, history, extra)``. Both functions are pure, with no
    host callbacks, so the compiled code goes to JAX's persistent compilation cache.
    """

    def loss_of(z):
        r = problem.residuals(problem.to_u(z))
        return 0.5 * jnp.sum(r * r)

    if cfg.solver == "adam":
        # lr is in unit-column coordinates (each step changes the image by about lr); the
        # solver coordinates z have columns of norm _COLUMN_NORM.
        opt = optax.adam(cfg.lr / _COLUMN_NORM)
        vg = jax.value_and_grad(loss_of)

        def start(z0):
            return opt.init(z0), jnp.asarray(False), ()

        def step(c):
            i, z, state, _, hist, extra = c
            _, g = vg(z)
            upd, state = opt.update(g, state, z)
            z_new = optax.apply_updates(z, upd)
            new_loss = loss_of(z_new)
            hist = hist.at[i + 1].set(new_loss)
            prev = hist[jnp.maximum(i - 9, 0)]
            done = (i >= 10) & (jnp.abs(prev - new_loss) <= cfg.rtol * jnp.abs(prev) + cfg.atol)
            return i + 1, z_new, state, done | ~jnp.isfinite(new_loss), hist, extra

        return loss_of, start, step

    solver = _make_solver(cfg.solver, cfg.rtol, cfg.atol)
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

        r, jac = problem.residuals_and_jac(problem.to_u(z))  # one pass: both
        return r, (jac / problem.scale) @ dz

    # BFGS's line search may sit on one point for several steps: no ftol test there.
    use_ftol = cfg.solver != "bfgs"
    if cfg.solver == "bfgs":
        fn = lambda z, a: (loss_of(z), None)  # noqa: E731
    else:
        fn = lambda z, a: (residuals_z(z), None)  # noqa: E731
    # As optimistix's own iterate loop: closure-convert fn so the solver state holds the same
    # static jaxprs on every step, and carry only the state's arrays.
    fn = eqx.filter_closure_convert(fn, z_like, None)
    f_struct, aux_struct = fn.out_struct
    static_state = eqx.partition(
        solver.init(fn, z_like, None, options, f_struct, aux_struct, tags), eqx.is_array)[1]

    def start(z0):
        state = solver.init(fn, z0, None, options, f_struct, aux_struct, tags)
        done0, _ = solver.terminate(fn, z0, None, options, state, tags)
        acc0 = jnp.full((_FTOL_WINDOW,), loss_of(z0))
        return (eqx.partition(state, eqx.is_array)[0], jnp.asarray(done0),
                (acc0, jnp.asarray(0), jnp.asarray(0)))

    eps = jnp.finfo(z_like.dtype).eps

    def stationary(f_info, z):
        # The Gauss-Newton step left at the accepted point z: shorter than _STATIONARY_STD
        # standard errors of the parameters (what the data can tell), or than a few float
        # ulps of the parameters in every coordinate (what float arithmetic can tell).
        pred, x = _gauss_newton_step(f_info)
        loss = 0.5 * jnp.sum(f_info.residual**2)
        # Float resolution of u = u0 + z / scale, in z units. The transforms make every
        # coordinate of u order one (angles through sigmoids, log intensities, metres,
        # direction offsets), so a step below eps max(|u|, 1) moves the image by rounding.
        u = problem.to_u(z)
        ulp = eps * (jnp.abs(z) + problem.scale * (jnp.abs(problem.u0)
                                                   + jnp.maximum(jnp.abs(u), 1.0)))
        return ((pred <= _STATIONARY_STD**2 * loss / f_info.residual.size)
                | jnp.all(jnp.abs(x) <= _STATIONARY_ULPS * ulp))

    use_stationary = cfg.solver in ("lm", "gn", "dogleg")

    def step(c):
        i, z, dyn, _, hist, (acc, n_acc, n_rej) = c
        state = eqx.combine(static_state, dyn)
        z_new, state, _ = solver.step(fn, z, None, options, state, tags)
        done, result = solver.terminate(fn, z, None, options, state, tags)
        loss = _state_loss(state, lambda: loss_of(z_new))
        hist = hist.at[i + 1].set(loss)
        # MINPACK-style ftol: the sum of squares fell by less than ftol (relative) over the
        # last _FTOL_WINDOW accepted steps, i.e. the solve sits at its precision floor or in
        # a flat valley (a direction the data cannot determine, reported by the diagnostics).
        # Counted over *accepted* steps only (acc: the losses of the last _FTOL_WINDOW
        # accepted steps): rejected LM steps while it raises its damping are not convergence.
        accepted = loss < hist[i]
        acc = jnp.where(accepted, jnp.roll(acc, 1).at[0].set(loss), acc)
        n_acc = n_acc + accepted
        oldest = acc[-1]
        flat = (accepted & (n_acc >= _FTOL_WINDOW) & (oldest - loss <= cfg.ftol * oldest)
                & use_ftol)
        # xtol at the precision floor: after _REJECT_WINDOW rejections in a row the trust
        # region has shrunk by 0.25^_REJECT_WINDOW ~ 1e-6 and even a step that short along
        # the gradient does not lower the loss in floating point: a stationary point.
        # (optimistix tests its own step tolerances on accepted steps only.)
        n_rej = jnp.where(accepted, 0, n_rej + 1)
        stuck = (n_rej >= _REJECT_WINDOW) & use_ftol
        if use_stationary:  # at accepted points only (a rejected one was tested already)
            flat = flat | (accepted & jax.lax.cond(
                accepted, lambda: stationary(state.f_info, z_new), lambda: jnp.asarray(False)))
        done = done | flat | stuck | (result != optx.RESULTS.successful) | ~jnp.isfinite(loss)
        return (i + 1, z_new, eqx.partition(state, eqx.is_array)[0], done, hist,
                (acc, n_acc, n_rej))

    return loss_of, start, step


def _gauss_newton_step(f_info) -> tuple[jax.Array, jax.Array]:
    """``0.5 g^T (J^T J)^-1 g`` with ``g = J^T r``: the reduction of the loss the undamped
    Gauss-Newton step predicts at ``f_info``'s point, i.e. half the squared projection of
    the residuals onto the Jacobian's columns (a relative ridge of 1e-6 keeps directions
    the data does not determine from dividing by rounding). Computed from ``J^T r``, not from
    a difference of losses, so it is accurate far below the loss's own float precision."""
    jac = f_info.jac.as_matrix()  # (n, p): the Jacobian the step just materialised
    g = jac.T @ f_info.residual
    a = jac.T @ jac
    ridge = 1e-6 * jnp.max(jnp.diag(a)) + jnp.finfo(a.dtype).tiny
    x = jax.scipy.linalg.solve(a + ridge * jnp.eye(a.shape[0], dtype=a.dtype), g,
                               assume_a="pos")
    return 0.5 * jnp.dot(g, x), x


def _start_impl(problem: _Problem, z0, cfg: _Config):
    """The solve's initial carry (see :func:`_loop`)."""
    loss_of, start, _ = _loop(problem, z0, cfg)
    history = jnp.full((cfg.max_steps + 1,), jnp.nan, z0.dtype).at[0].set(loss_of(z0))
    state, done, extra = start(z0)
    return jnp.asarray(0), z0, state, done, history, extra


def _steps_impl(problem: _Problem, carry, until, cfg: _Config):
    """Iterate until the solver is done, ``max_steps`` or step ``until`` (a traced int, so
    chunks of any length share one compiled loop)."""
    _, _, step = _loop(problem, carry[1], cfg)
    stop_at = jnp.minimum(until, cfg.max_steps)
    return jax.lax.while_loop(lambda c: (~c[3]) & (c[0] < stop_at), step, carry)


_solve_start = eqx.filter_jit(_start_impl)
_solve_steps = eqx.filter_jit(_steps_impl)


@dataclasses.dataclass
class _Compiled:
    """The two compiled halves of a solve (``jax.stages.Compiled`` of start and steps), and
    the seconds per iteration its last solve took (sizes the chunks of the next one)."""

    start: object
    steps: object
    step_s: float | None = None


_COMPILED: collections.OrderedDict = collections.OrderedDict()  # LRU of _Compiled
_COMPILED_MAX = 16


def _compile_key(problem: _Problem, z0, cfg: _Config, batched: bool):
    """What the compiled solve depends on: the problem's structure (static fields included),
    its arrays' shapes and dtypes, and the settings. None if something is unhashable."""
    leaves, treedef = jax.tree.flatten((problem, z0))
    spec = tuple((tuple(x.shape), str(x.dtype)) if hasattr(x, "shape") else x for x in leaves)
    key = (treedef, spec, cfg, batched)
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _compile_solve(problem: _Problem, z0, cfg: _Config, batched: bool = False) -> _Compiled:
    """Trace and compile both halves ahead of time (timed as the fit's compile time); a
    later fit of the same structure in this process reuses them (no tracing)."""
    key = _compile_key(problem, z0, cfg, batched)
    if key is not None and key in _COMPILED:
        _COMPILED.move_to_end(key)
        return _COMPILED[key]
    compiled = _trace_and_compile(problem, z0, cfg, batched)
    if key is not None:
        _COMPILED[key] = compiled
        while len(_COMPILED) > _COMPILED_MAX:
            _COMPILED.popitem(last=False)
    return compiled


def _trace_and_compile(problem: _Problem, z0, cfg: _Config, batched: bool) -> _Compiled:
    if batched:
        start, steps = _solve_start_batch, _solve_steps_batch
        c_start = start.lower(problem, z0, cfg).compile()
        carry = c_start(problem, z0, cfg)
        c_steps = steps.lower(problem, carry, jnp.asarray(1), cfg).compile()
    else:
        c_start = _solve_start.lower(problem, z0, cfg).compile()
        carry = c_start(problem, z0, cfg)
        c_steps = _solve_steps.lower(problem, carry, jnp.asarray(1), cfg).compile()
    return _Compiled(start=c_start, steps=c_steps)


_CHUNK_SECONDS = 0.1  # target wall time of one chunk: the Ctrl-C latency
_FIRST_CHUNK = 4  # iterations in the first chunk when nothing is known of their cost


def _run(compiled: _Compiled, problem, z0, cfg: _Config, verbose: bool):
    """One compiled solve, run in chunks of iterations so that Ctrl-C (between chunks) and
    progress lines need no host callback inside the compiled loop. Each call costs a few
    milliseconds of its own (the loop state, Jacobian included, goes in and out), so chunks
    are sized to take about _CHUNK_SECONDS: from the previous solve's seconds per iteration,
    else _FIRST_CHUNK iterations, doubling while a chunk takes less.

    A runtime error inside it (a numerically extreme step) ends the solve as non-finite
    instead of crashing. Returns (z, steps, done, history); batched carries give arrays."""
    try:
        carry = compiled.start(problem, z0, cfg)
        hist = np.asarray(carry[4])
        if verbose:
            for h in np.atleast_2d(hist):
                _progress(0, h[0])
        chunk, shown = _FIRST_CHUNK, 0
        if compiled.step_s:
            chunk = max(1, int(_CHUNK_SECONDS / compiled.step_s))
        t_loop, step0 = time.perf_counter(), 0
        while True:
            step = int(np.max(np.asarray(carry[0])))
            if bool(np.all(np.asarray(carry[3]))) or step >= cfg.max_steps:
                break
            if _Interrupt.requested:
                break
            t0 = time.perf_counter()
            carry = jax.block_until_ready(compiled.steps(problem, carry, jnp.asarray(
                step + chunk), cfg))
            dt = time.perf_counter() - t0
            if verbose:
                now = int(np.max(np.asarray(carry[0])))
                hist = np.atleast_2d(np.asarray(carry[4]))
                for k in range(shown + 1, now + 1):
                    _progress(k, np.nanmin(hist[:, k]) if hist.shape[0] > 1 else hist[0, k])
                shown = now
            chunk = chunk * 2 if dt < _CHUNK_SECONDS else max(chunk // 2, 1)
        steps, z, _, done, history, _ = carry
        n = int(np.max(np.asarray(steps))) - step0
        if n > 0:
            compiled.step_s = (time.perf_counter() - t_loop) / n
        return z, steps, np.asarray(done) | _Interrupt.requested, np.asarray(history)
    except (RuntimeError, ValueError) as e:  # JaxRuntimeError, EquinoxRuntimeError
        print(f"solve stopped: {str(e).strip().splitlines()[0][:200]}", file=sys.stderr)
        hist = np.full(np.shape(z0)[:-1] + (cfg.max_steps + 1,), np.nan)
        return z0 * jnp.nan, np.zeros(np.shape(z0)[:-1], int), np.ones(np.shape(z0)[:-1],
                                                                        bool), hist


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
                       lambda: vertex_map(frags, target.scene.mesh.faces, transpose=False))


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
            u0=u0, scale=jnp.ones_like(u0), scenes=tuple(t.scene for t in group),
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


def _check_solver_args(solver: str, max_steps: int) -> None:
    """Checked before any target is read."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    if int(max_steps) < 1:
        raise ValueError("max_steps must be >= 1")


def _config(u0, solver, max_steps, rtol, atol, ftol, learning_rate) -> _Config:
    if ftol is None:  # a few float32 ulps of the loss, or tighter in float64
        ftol = 1e-6 if u0.dtype == jnp.float32 else 1e-10
    return _Config(solver=solver, max_steps=int(max_steps), rtol=float(rtol),
                   atol=float(atol), ftol=float(ftol), lr=float(learning_rate))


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
            than this fraction over the last 5 steps (default 1e-6 in float32, 1e-10 in
            float64).
        verbose: print iteration and loss on stderr while solving.

    Returns:
        A :class:`FitResult`. The solve never raises for a failed convergence: look at
        ``status`` and ``message``. ``time_s`` splits the wall time into ``setup`` (reading,
        rasterizing, preconditioning), ``compile``, ``solve``, ``diagnostics`` and ``total``.
    """
    t_start = time.perf_counter()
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


# Fields of _Problem that differ between the images of a batch (stacked on a leading axis).
_BATCHED = ("targets", "masks", "censored", "black", "sigma", "scale", "u0")


def _fields(problem: _Problem) -> tuple:
    return tuple(getattr(problem, k) for k in _BATCHED)


def _merge(problem: _Problem, fields) -> _Problem:
    return dataclasses.replace(problem, **dict(zip(_BATCHED, fields)))


def _stack(problems: Sequence[_Problem]) -> _Problem:
    fields = [jax.tree.map(lambda *xs: jnp.stack(xs), *[getattr(p, k) for p in problems])
              for k in _BATCHED]
    return _merge(problems[0], fields)


def _unstack(problem: _Problem, i: int) -> _Problem:
    return _merge(problem, jax.tree.map(lambda x: x[i], _fields(problem)))


@eqx.filter_jit
def _solve_start_batch(problem: _Problem, z0, cfg: _Config):
    return jax.vmap(lambda f, z: _start_impl(_merge(problem, f), z, cfg))(
        _fields(problem), z0)


@eqx.filter_jit
def _solve_steps_batch(problem: _Problem, carry, until, cfg: _Config):
    return jax.vmap(lambda f, c: _steps_impl(_merge(problem, f), c, until, cfg))(
        _fields(problem), carry)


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



