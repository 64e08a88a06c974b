"""The compiled solve loop: an optimistix least-squares solver (or optax's Adam) stepped
inside a jitted ``while_loop``, compiled once per problem structure (see :mod:`difflight._solve`
for the stage that runs it).

The loop has no host callbacks, so both halves (start, steps) reach JAX's persistent
compilation cache. Its stopping tests are one :class:`StopRule`: besides the solvers' own step
tolerances it stops when the Gauss-Newton step left would lower chi-square by less than 0.1
(or moves no coordinate by more than a few float ulps), after a flat stretch of accepted steps
(ftol), or after a run of rejected steps at the float floor.
"""

from __future__ import annotations

import collections
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _normal
from ._arrays import device_array
from ._export import load_or_export
from ._options import FitOptions
from ._params import SATURATED
from ._problem import COLUMN_NORM, _fields, _merge, _Problem


# The damped Gauss-Newton system [J; sqrt(lambda) I] dz = [r; 0] is solved through its normal
# equations (p x p, Cholesky) rather than a QR of the (n + p) x p matrix (the solver sees the
# compressed (p + 1) x p Jacobian, see _loop, so either is cheap now; a QR of the full one
# cost ~8 ms at n = 196608, p = 6 on 2 CPU cores). The Jacobi scaling of the coordinates
# keeps J^T J well conditioned.
def _make_solver(name: str, rtol: float, atol: float):
    import lineax as lx  # imported where a solve is traced: a fresh process whose solve
    import optimistix as optx  # comes from its exported programs never needs them (0.2 s)

    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol,
                                       linear_solver=lx.Normal(lx.Cholesky()))
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"unknown solver {name!r}")


def _successful():
    import optimistix as optx

    return optx.RESULTS.successful


def _state_loss(state, fallback):
    """Loss at the accepted point, read from the solver state when it holds it."""
    import optimistix as optx

    info = getattr(state, "f_info", None)
    if isinstance(info, optx.FunctionInfo.ResidualJac):
        return 0.5 * jnp.sum(info.residual**2)
    if hasattr(info, "f"):
        return info.f
    return fallback()


class StopRule(eqx.Module):
    """Every stopping test of the solve loop, in one place (static: part of the compiled
    loop's cache key). Besides ``max_steps`` and the solver's own ``rtol``/``atol``:

    * ``ftol`` (MINPACK style): the loss fell by less than ``ftol`` (relative) over the last
      ``ftol_window`` *accepted* steps: the precision floor, or a flat valley (a direction
      the data cannot determine, which the diagnostics report);
    * stuck: ``reject_window`` rejected steps in a row (the trust region has shrunk by
      0.25^10 ~ 1e-6 and even a step that short does not lower the loss: a stationary point);
    * stationary (LM, GN, Dogleg): the undamped Gauss-Newton step left would lower chi-square
      by less than ``chi2_tol``, with the noise variance estimated from the residuals
      (``sigma^2 = 2 loss / n``), i.e. the step is shorter than ``sqrt(chi2_tol)`` standard
      errors in the parameters' joint (Mahalanobis) metric: what is left is far inside the
      fit's own uncertainty. Or it moves every coordinate by less than ``stationary_ulps``
      float ulps: at the rounding floor of a noise-free fit, the residuals' rounding alone
      moves the Gauss-Newton solution by a few ulps (measured up to 4.7 at 256^2, 131072
      faces). Tested at every accepted point and at the start (the solvers' first step only
      evaluates there), so a stage that starts at its optimum ends after one evaluation. A
      bounded coordinate run out to its bound that the step would push further is left
      out of the test (an optimum on a bound, such as inverse-square attenuation). Or the
      same step is shorter than ``sqrt(chi2_tol)`` standard errors of the tile sandwich (the
      robust covariance the fit reports, :mod:`difflight._covariance`): ``g^T B^-1 g <=
      chi2_tol`` with ``g = J^T r`` and ``B = sum_t g_t g_t^T`` over image tiles of
      ``_Problem.stop_tile`` pixels (0: not tested), which is ``x^T C^-1 x`` for the step
      ``x = (J^T J)^-1 g`` and the sandwich ``C = (J^T J)^-1 B (J^T J)^-1``. Where the
      residuals are coherent over many pixels (model mismatch) the independent-pixel test
      asks for precision the data do not have: OpenGL's hard-edged spot on Cycles' facing
      wall crawled 60 steps along an attenuation valley, the loss falling by 0.3%;
    * warm (a stage that holds coordinates, the solve's first): the step left would lower
      the loss by under ``warm_rtol`` (relative);
    * Adam: the loss changed by less than ``rtol`` (relative) plus ``atol`` over 10 steps;
    * a non-finite loss.
    """

    max_steps: int = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    ftol: float = eqx.field(static=True)
    ftol_window: int = eqx.field(static=True, default=5)
    reject_window: int = eqx.field(static=True, default=10)
    chi2_tol: float = eqx.field(static=True, default=0.1)
    stationary_ulps: float = eqx.field(static=True, default=16.0)
    warm_rtol: float = eqx.field(static=True, default=0.01)

    def start(self, loss0):
        """The tests' own state: (last accepted losses, accepted count, rejections in a
        row)."""
        return (jnp.full((self.ftol_window,), loss0), jnp.asarray(0), jnp.asarray(0))

    def after_step(self, state, i, hist, loss, stationary, *, use_ftol: bool):
        """(stop?, new state) after step ``i`` reached ``loss`` (``hist[i]`` the loss
        before it); ``stationary()`` the stationarity test (or None), evaluated only at
        accepted points (a rejected one was tested already)."""
        acc, n_acc, n_rej = state
        # Step 0 of the Gauss-Newton family evaluates at the start and moves nowhere (its
        # loss, from the compressed residuals, may differ from hist[0] in the last ulp).
        accepted = (loss < hist[i]) | ((i == 0) & jnp.isfinite(loss))
        acc = jnp.where(accepted, jnp.roll(acc, 1).at[0].set(loss), acc)
        n_acc = n_acc + accepted
        oldest = acc[-1]
        flat = (accepted & (n_acc >= self.ftol_window) & (oldest - loss <= self.ftol * oldest)
                & use_ftol)
        n_rej = jnp.where(accepted, 0, n_rej + 1)
        stuck = (n_rej >= self.reject_window) & use_ftol
        if stationary is not None:
            flat = flat | (accepted & jax.lax.cond(accepted, stationary,
                                                   lambda: jnp.asarray(False)))
        return flat | stuck | ~jnp.isfinite(loss), (acc, n_acc, n_rej)

    def is_stationary(self, pred, x, loss, n, ulp, robust):
        """The Gauss-Newton step ``x`` (predicted reduction ``pred``, tile-sandwich length
        ``robust``) left at a point of ``loss`` over ``n`` residuals, against the
        coordinates' float resolution ``ulp``."""
        return ((pred * n <= self.chi2_tol * loss) | (robust <= self.chi2_tol)
                | jnp.all(jnp.abs(x) <= self.stationary_ulps * ulp))

    def adam_done(self, i, hist, new_loss):
        prev = hist[jnp.maximum(i - 9, 0)]
        return ((i >= 10) & (jnp.abs(prev - new_loss) <= self.rtol * jnp.abs(prev) + self.atol)
                | ~jnp.isfinite(new_loss))


class _Config(eqx.Module):
    """Static solve settings (hashable: part of the compiled functions' cache key)."""

    solver: str = eqx.field(static=True)
    lr: float = eqx.field(static=True)
    stop: StopRule

    @property
    def max_steps(self) -> int:
        return self.stop.max_steps

    @property
    def counts_steps(self) -> bool:
        """Whether the ftol and stuck tests run (BFGS's line search may sit on one point
        for several steps, so not for BFGS)."""
        return self.solver != "bfgs"


def config(u0, options: FitOptions) -> _Config:
    """The compiled loop's settings for ``options`` (see :meth:`FitOptions.ftol_for`)."""
    return _Config(solver=options.solver, lr=float(options.learning_rate),
                   stop=StopRule(max_steps=int(options.max_steps), rtol=float(options.rtol),
                                 atol=float(options.atol), ftol=options.ftol_for(u0.dtype)))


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
        # solver coordinates z have columns of norm COLUMN_NORM.
        import optax  # only here: importing it costs ~0.17 s of every fresh process

        opt = optax.adam(cfg.lr / COLUMN_NORM)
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
            return i + 1, z_new, state, cfg.stop.adam_done(i, hist, new_loss), hist, extra

        return loss_of, start, step

    solver = _make_solver(cfg.solver, cfg.stop.rtol, cfg.stop.atol)
    options: dict = {}
    tags = frozenset()

    # optimistix linearises fn and applies the linear map p + 1 times per step (to build the
    # damped system and to predict the reduction), and each pass over an n x p Jacobian
    # costs more than the renderer's own pass (9 ms of a 16 ms step at 256^2 on 2 cores).
    # So fn hands it p + 1 compressed residuals with the same loss, gradient J^T r and
    # Gauss-Newton matrix J^T J (difflight._normal.compressed): every step, trust-region
    # ratio and predicted reduction is the one the full residuals give. The terms come
    # from the vertex-space normal equations where the problem has them, else from the
    # pixel residuals' Jacobian in one pass; the tile scores ride along as the aux.
    def terms(z):
        u = problem.to_u(z)
        return problem.normal_terms(u) if problem.grams is not None else problem.pixel_terms(u)

    @jax.custom_jvp
    def residuals_z(z):
        loss, g, h, scores = terms(z)
        return _normal.compressed(loss, g, h)[0], scores

    @residuals_z.defjvp
    def _residuals_z_jvp(primals, tangents):
        (z,), (dz,) = primals, tangents
        loss, g, h, scores = terms(z)
        r, jac = _normal.compressed(loss, g, h)
        return (r, scores), (jac @ dz, jnp.zeros_like(scores))

    use_ftol = cfg.counts_steps
    if cfg.solver == "bfgs":
        fn = lambda z, a: (loss_of(z), None)  # noqa: E731
    else:
        fn = lambda z, a: residuals_z(z)  # noqa: E731
    # As optimistix's own iterate loop: closure-convert fn so the solver state holds the same
    # static jaxprs on every step, and carry only the state's arrays.
    fn = eqx.filter_closure_convert(fn, z_like, None)
    f_struct, aux_struct = fn.out_struct
    static_state = eqx.partition(
        solver.init(fn, z_like, None, options, f_struct, aux_struct, tags), eqx.is_array)[1]

    def start(z0):
        state = solver.init(fn, z0, None, options, f_struct, aux_struct, tags)
        done0, _ = solver.terminate(fn, z0, None, options, state, tags)
        return (eqx.partition(state, eqx.is_array)[0], jnp.asarray(done0),
                cfg.stop.start(loss_of(z0)))

    eps = jnp.finfo(z_like.dtype).eps

    bounded = np.zeros(z_like.shape[-1], bool)
    bounded[problem.layout.bounded_coordinates()] = True

    n_rows = problem.residual_count()

    def stationary(f_info, scores, z, loss):
        # The Gauss-Newton step left at the accepted point z, against what the data can tell
        # (standard errors) and what float arithmetic can tell (ulps): see StopRule.
        u = problem.to_u(z)
        saturated = jnp.asarray(bounded) & (jnp.abs(u) > SATURATED)
        jac = f_info.jac.as_matrix()  # the compressed (p + 1) x p Jacobian
        pred, x, robust = _step_left(jac.T @ f_info.residual, jac.T @ jac,
                                     scores.T @ scores if problem.stop_tile else None,
                                     saturated, jnp.sign(u))
        # Float resolution of u = u0 + z / scale, in z units. The transforms make every
        # coordinate of u order one (angles through sigmoids, log intensities, metres,
        # direction offsets), so a step below eps max(|u|, 1) moves the image by rounding.
        ulp = eps * (jnp.abs(z) + problem.scale * (jnp.abs(problem.u0)
                                                   + jnp.maximum(jnp.abs(u), 1.0)))
        # A stage holding coordinates (the attenuation shape, stage 1) is a warm start for
        # the next: it ends once the step left would lower the loss by under warm_rtol.
        warm = jnp.any(problem.keep == 0) & (pred <= cfg.stop.warm_rtol * loss)
        return cfg.stop.is_stationary(pred, x, loss, n_rows, ulp, robust) | warm

    use_stationary = cfg.solver in ("lm", "gn", "dogleg")

    def step(c):
        i, z, dyn, _, hist, extra = c
        state = eqx.combine(static_state, dyn)
        z_new, state, _ = solver.step(fn, z, None, options, state, tags)
        done, result = solver.terminate(fn, z, None, options, state, tags)
        loss = _state_loss(state, lambda: loss_of(z_new))
        hist = hist.at[i + 1].set(loss)
        stop, extra = cfg.stop.after_step(
            extra, i, hist, loss,
            (lambda: stationary(state.f_info, state.aux, z_new, loss)) if use_stationary
            else None,
            use_ftol=use_ftol)
        done = done | stop | (result != _successful())
        return (i + 1, z_new, eqx.partition(state, eqx.is_array)[0], done, hist, extra)

    return loss_of, start, step


def _step_left(g, a, b, saturated, side) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(0.5 g^T a^-1 g, a^-1 g, g^T b^-1 g)`` from ``g = J^T r``, ``a = J^T J`` and the
    tile scores' ``b = sum_t g_t g_t^T`` (None: no sandwich length): the reduction of the
    loss the undamped Gauss-Newton step ``-x`` predicts at the point, i.e. half the
    squared projection of the residuals onto the Jacobian's columns (a ridge of 1e-6 of each
    column's own curvature keeps directions the data does not determine from dividing by
    rounding, in any coordinate scale). Computed from ``J^T r``, not from a difference of
    losses, so it is accurate far below the loss's own float precision.

    Bounds (the KKT conditions): a coordinate ``saturated`` at the bound on its ``side``
    (sign of ``u``) whose step would push it further out is dropped and the step solved
    again on the rest. Its optimum lies at the bound, at infinity in ``u``; without this the
    step predicted a reduction there that no finite step reaches (an attenuation at the
    inverse-square corner, which physically based renders sit at: 10-20 iterations of
    rejected or nearly flat steps before another test stopped the solve).

    The third value is the step's squared length in the tile sandwich's metric, ``g^T b^-1
    g`` (the same ridge); ``inf`` without ``b``."""

    def ridged(m):
        diag = jnp.diag(m)
        return m + jnp.diag(1e-6 * diag + 1e-12 * jnp.max(diag) + jnp.finfo(m.dtype).tiny)

    def solve(active):
        both = active[:, None] & active[None, :]
        eye = jnp.eye(a.shape[0], dtype=a.dtype)
        ga = jnp.where(active, g, 0.0)
        x = jax.scipy.linalg.solve(jnp.where(both, ridged(a), eye), ga, assume_a="pos")
        if b is None:
            robust = jnp.asarray(jnp.inf, a.dtype)
        else:
            robust = jnp.dot(ga, jax.scipy.linalg.solve(jnp.where(both, ridged(b), eye), ga,
                                                        assume_a="pos"))
        return 0.5 * jnp.dot(ga, x), x, robust

    pred, x, robust = solve(jnp.ones(g.shape, bool))
    outward = saturated & (-x * side > 0)  # the step -x moves u away from 0
    return jax.lax.cond(jnp.any(outward), lambda: solve(~outward),
                        lambda: (pred, x, robust))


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


def compile_solve(problem: _Problem, z0, cfg: _Config, batched: bool = False) -> _Compiled:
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


def _trace_and_compile(problem: _Problem, z0, cfg: _Config, batched: bool):
    until = device_array(1, jnp.result_type(int))  # a traced int: any chunk length
    if not batched:  # from its exported programs where a persistent cache is on
        exported = load_or_export(problem, z0, cfg, until, _start_impl, _steps_impl)
        if exported is not None:
            return exported
    start, steps = ((_solve_start_batch, _solve_steps_batch) if batched
                    else (_solve_start, _solve_steps))
    c_start = start.lower(problem, z0, cfg).compile()
    carry = c_start(problem, z0, cfg)
    c_steps = steps.lower(problem, carry, until, cfg).compile()
    return _Compiled(start=c_start, steps=c_steps)


@eqx.filter_jit
def _solve_start_batch(problem: _Problem, z0, cfg: _Config):
    return jax.vmap(lambda f, z: _start_impl(_merge(problem, f), z, cfg))(
        _fields(problem), z0)


@eqx.filter_jit
def _solve_steps_batch(problem: _Problem, carry, until, cfg: _Config):
    return jax.vmap(lambda f, c: _steps_impl(_merge(problem, f), c, until, cfg))(
        _fields(problem), carry)
