"""Diagnose (the pipeline's third stage, see :mod:`difflight._fit`): what a fit can claim
at its solution: uncertainties, identifiability, image metrics and goodness, assembled into a
:class:`~difflight.FitResult` by :func:`diagnose`.

* Uncertainty: the Gauss-Newton covariance ``s^2 (J^T J)^+`` with the noise variance
  ``s^2 = RSS / (n - rank)`` estimated from the residuals, and by default the tile sandwich
  robust to correlated residuals and model mismatch (:mod:`difflight._covariance`; each sd
  the larger of the two). ``J`` is taken with respect to the
  natural parameters themselves (not the fit's bounded transforms, whose derivative vanishes
  on a bound), restricted to the complement of the known gauge directions (the length of a
  direction; intensity against attenuation; exposure against either): the minimum-norm gauge.
* Identifiability: singular values of the column-scaled residual Jacobian at the solution.
  Directions with a singular value below ``rtol * s_max`` cannot be determined by the data;
  the parameters they involve are reported as undetermined (no standard deviation), with a
  sentence naming the reason where it is a known degeneracy (lighting reference section 4).
* Metrics and goodness (:mod:`difflight._metrics`, :func:`~difflight._metrics.finish`).
* The rank ``k`` (identifiable parameters) is what model selection's BIC counts
  (:func:`difflight._select.floored_bic`).
* Loose parameters and bounds (:mod:`difflight._loose`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import numpy as np

from . import _covariance
from ._arrays import device_array
from ._export import exportable
from ._held import UNSCORED, held_check, held_columns, theta_trials
from ._loose import at_bounds, loose
from ._metrics import finish, single_threaded_blas
from ._problem import Setup, _Problem, noise_rows
from ._result import FitResult, FitStatus, Identifiability
from ._sensor import integral_change
from ._solve import Solution

__all__ = ["diagnose", "identifiability"]

_RANK_RTOL = 1e-4

_INVOLVED = 0.01  # relative image effect above which a null direction involves a parameter
_GRAM_RTOL = 1e-6  # below this singular-value ratio the Gram matrix is too coarse: SVD of J


def _explain(names: list[str], model: str, zero: bool) -> str:
    """A sentence for one undetermined combination of natural parameter names."""
    base = sorted({n.split("[")[0].split(".")[-1].removesuffix("_deg") for n in names})
    listed = ", ".join(names)
    if zero:
        if base == ["theta"] and model == "opengl":
            return f"{listed}: theta does not enter the opengl model (no inner cone)"
        if base == ["phi"] and model == "opengl":
            return (f"{listed}: the opengl cutoff is a hard edge, so phi has no gradient; fit "
                    "it with --multistart or use a model with a penumbra (d3d9, gltf)")
        if base == ["falloff"] and model == "gltf":
            return f"{listed}: falloff is fixed at 2 in the gltf model"
        return f"{listed}: has no effect on (no gradient at) the fitted pixels"
    if "theta" in base and model == "paper":
        return (f"{listed}: theta only scales brightness in the paper model (paper = d3d9 with "
                "theta = 0 times a gain), so it cannot be told from the light's intensity")
    if "attenuation" in base and ("diffuse" in base or "gain" in base):
        return f"{listed}: intensity and attenuation share one scale"
    if base == ["attenuation"]:
        return (f"{listed}: the attenuation terms are confounded on this view (distance and "
                "angle off-axis are tied; an oblique wall or several distances separate them)")
    return f"{listed}: cannot be determined separately from this image"


def identifiability(J: np.ndarray, gauge: np.ndarray, residual: np.ndarray,
                    names: list[str], model: str, rtol: float,
                    noise_mask: np.ndarray | None = None, tiles=None,
                    method: str = _covariance.ROBUST,
                    shift_move: np.ndarray | None = None) -> dict:
    """Rank, condition number, covariance and undetermined parameters, in natural units.

    ``J`` (n, q) residual Jacobian with respect to the natural parameters (degrees for
    angles) at the solution; ``gauge`` (q, m) directions known to leave the image unchanged
    (fixed by the fit's gauge, so not reported as undetermined); ``residual`` (n,);
    ``noise_mask`` (n,) the residuals to estimate the noise from (default: all). Residuals
    where image or model sit at the black level are censored (noise clipped at 0 has a third
    of the variance), so pooling them would understate the noise. ``tiles``: the image
    tiles of the rows (:func:`difflight._covariance.tile_candidates`) for the robust
    covariance; without them, or with ``method="gauss-newton"``, the Gauss-Newton one.
    ``shift_move`` (q,): the change of ``J^T r`` under a finer model of the pixel
    (:func:`_pixel_integral_move`); the parameter shift ``-A^+ shift_move`` it causes is
    added to the robust covariance (:func:`difflight._covariance.with_shift`), never to the
    Gauss-Newton one (the textbook formula, for comparison).
    """
    # Everything below works on the q x q Gram matrix in float64 (J is tall: n ~ 10^5 rows,
    # q ~ 5 columns; 2.4 ms against 11 ms for the SVD of J at 256^2). Its eigenvalues
    # resolve singular values down to ~1e-8 of the largest, far below _RANK_RTOL; closer to
    # singular, the SVD of J itself gives the reported condition number exactly.
    Jt = np.ascontiguousarray(np.asarray(J).T, np.float64)  # (q, n)
    q, n = Jt.shape
    gram = Jt @ Jt.T  # BLAS: 2.3 ms at 256^2 with 6 parameters (np.einsum: 12.8 ms)
    col = np.sqrt(np.maximum(np.diag(gram), 0.0))
    zero = col <= 1e-12 * max(col.max(), 1e-300)
    live = np.flatnonzero(~zero)
    undetermined: set[int] = set(np.flatnonzero(zero).tolist())
    messages = [_explain([names[j]], model, True) for j in np.flatnonzero(zero)]
    # Basis of the live natural coordinates orthogonal to the gauge directions.
    g = np.asarray(gauge, np.float64)[live] if gauge.size else np.zeros((len(live), 0))
    g = g[:, np.linalg.norm(g, axis=0) > 0]
    if g.shape[1]:
        ug, sg, _ = np.linalg.svd(g, full_matrices=True)
        m = int((sg > 1e-9 * sg.max()).sum())
        B = ug[:, m:]
    else:
        B = np.eye(len(live))
    gram_b = B.T @ gram[np.ix_(live, live)] @ B
    cb = np.sqrt(np.maximum(np.diag(gram_b), 0.0))
    cb = np.where(cb > 0, cb, 1.0)
    lam, V = np.linalg.eigh(gram_b / np.outer(cb, cb))
    s, Vt = np.sqrt(np.maximum(lam[::-1], 0.0)), V[:, ::-1].T  # descending, as the SVD's
    if s.size and s.min() <= _GRAM_RTOL * s.max():
        _, s, Vt = np.linalg.svd((Jt[live].T @ B) / cb, full_matrices=False)
    s_max = s.max() if s.size else 0.0
    keep = s > rtol * s_max
    rank = int(keep.sum())
    cond = float(s_max / s.min()) if s.size and s.min() > 0 else math.inf
    rss = float(np.sum(np.asarray(residual, np.float64) ** 2))
    if noise_mask is not None and int(np.sum(noise_mask)) > 10 * max(rank, 1):
        r_ok = np.asarray(residual, np.float64)[noise_mask]
        sigma2 = float(np.sum(r_ok**2)) / max(r_ok.size - rank, 1)
    else:
        sigma2 = rss / max(n - rank, 1)
    Vk = Vt[keep].T
    bread = np.zeros((q, q))  # (J^T J)^+ on the identifiable directions beyond the gauges
    bread[np.ix_(live, live)] = B @ ((Vk / s[keep] ** 2) @ Vk.T / np.outer(cb, cb)) @ B.T
    cov_gn = bread * sigma2
    method = method if tiles is not None else _covariance.GAUSS_NEWTON
    cov, covariance = _covariance.estimate(np.asarray(J), np.asarray(residual), bread,
                                           cov_gn, rank, tiles or (), method)
    if shift_move is not None and method != _covariance.GAUSS_NEWTON:
        # The Gauss-Newton step of the finer model (rows r + D, Jacobian J + dJ) less that of
        # the fitted one, to first order in the change: -A^+ ((J + dJ)^T D + dJ^T r).
        cov, covariance = _covariance.with_shift(cov, covariance, -bread @ shift_move, names)
    # Null directions beyond the gauge: combinations the data cannot separate.
    # A null direction can be followed without bound, so every parameter it moves by a
    # visible amount is undetermined: judge "visible" by the image effect of the move
    # (|move_i| times the parameter's own column norm), relative to the largest one.
    for k in np.flatnonzero(~keep):
        move = np.abs(B @ (Vt[k] / cb)) * col[live]
        move = move / (move.max() + 1e-300)
        involved = [int(live[i]) for i in np.flatnonzero(move > _INVOLVED)]
        if involved:
            undetermined.update(involved)
            messages.append(_explain([names[i] for i in involved], model, False))
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    for i in undetermined:
        corr[i, :] = np.nan
        corr[:, i] = np.nan
    return {"rank": rank, "n_free": q - g.shape[1], "condition_number": cond,
            "singular_values": s.tolist(), "unidentified": messages,
            "undetermined": sorted(undetermined), "std": std, "cov": cov,
            "correlation": corr, "noise_sigma": math.sqrt(sigma2), "rss": rss, "n": n,
            "std_gauss_newton": np.sqrt(np.maximum(np.diag(cov_gn), 0.0)),
            "covariance": covariance, "gram": gram,
            "jtr": Jt @ np.asarray(residual, np.float64)}


_INWARD_CHI2 = 25.0  # a bound the loss leaves: moving inside lowers chi-square by more
_NEAR_BOUND = 1e-2  # a term under this share of the attenuation at its reference distance


def _inward(gram: np.ndarray, jtr: np.ndarray, nat: np.ndarray, names: list[str], refs,
            sigma: float) -> list[str]:
    """Attenuation coefficients at or near their bound 0 (under :data:`_NEAR_BOUND`, 1%, of
    the light's attenuation at its reference distance; 0.1% until session 21, when two of
    E3's fits had stopped, converged, with attenuation[1] at 0.002 and 2e-7 against the
    truth's 0.2, every attenuation term 4.0-4.3 reported sd off) that the loss would leave:
    the Gauss-Newton step along that coefficient, with every parameter off a bound re-fitted
    with it (the Schur complement), moves it inside and lowers chi-square (``sigma`` the
    residuals' sd) by more than :data:`_INWARD_CHI2`. Not a stationary point of the
    constrained problem: the shape's sigmoid saturated there and its gradient vanished.
    Measured: traps on issue 11's oblique wall predicted 723-1128 (the truth's loss was
    10^3-10^8 times lower); the Mitsuba and Cycles oblique renders' inverse-square bound
    79-146 (a solve from inside lowered the loss by 0.2-0.6%). :func:`difflight._fit.fit`
    solves again from inside.

    From the Gram matrix ``gram`` = J^T J and ``jtr`` = J^T r (float64, of
    :func:`identifiability`): with I the other parameters, the coefficient's column with
    them refitted has squared norm h = G_jj - G_jI G_II^+ G_Ij and meets the refitted
    residual in g = b_j - G_jI G_II^+ b_I (11-14 ms on the tall J at 256^2 before)."""
    gram = np.asarray(gram, np.float64)
    jtr = np.asarray(jtr, np.float64)
    if not sigma > 0:
        return []
    at_bound = []
    for i in {int(n[5:].split(".")[0]) for n in names if ".attenuation[" in n}:
        cols = [names.index(f"light{i}.attenuation[{k}]") for k in range(3)
                if f"light{i}.attenuation[{k}]" in names]
        if len(cols) == 3:
            d = float(np.asarray(refs)[i]) if refs is not None else 1.0
            terms = np.maximum(np.asarray(nat, np.float64)[cols], 0.0) * d ** np.arange(3)
            at_bound += [j for k, j in enumerate(cols) if terms[k] <= _NEAR_BOUND * terms.sum()]
    if not at_bound:
        return []
    return sorted(names[j] for j, (g, h) in zip(at_bound, _bound_steps(gram, jtr, at_bound))
                  if g < 0 and h > 0 and g * g / h / sigma**2 > _INWARD_CHI2)


def _bound_steps(gram: np.ndarray, jtr: np.ndarray, cols: list[int]) -> list[tuple]:
    """Per column ``j`` of ``cols``: ``(g, h)``, the column with every column not in ``cols``
    refitted against the refitted residual, and its squared norm (see :func:`_inward`)."""
    inner = [j for j in range(gram.shape[0]) if j not in cols]
    pinv = np.linalg.pinv(gram[np.ix_(inner, inner)])
    out = []
    for j in cols:
        cross = gram[j, inner] @ pinv  # G_jI G_II^+
        out.append((float(jtr[j] - cross @ jtr[inner]),
                    float(gram[j, j] - cross @ gram[inner, j])))
    return out


def _inward_gains(gram, jtr, names: list[str], inward: list[str], rss: float) -> dict:
    """Per ``inward`` coefficient, the share of the residual sum of squares that its
    Gauss-Newton step inside would remove to first order (``g^2 / h / RSS``)."""
    if not inward or not rss > 0:
        return {}
    cols = [names.index(n) for n in inward]
    steps = _bound_steps(np.asarray(gram, np.float64), np.asarray(jtr, np.float64), cols)
    return {n: (g * g / h / rss if h > 0 else 0.0) for n, (g, h) in zip(inward, steps)}


@eqx.filter_jit
def _lights_at(problem: _Problem, u):
    """(lights, exposure gain) at ``u``: one compiled program, not ~20 eager operations."""
    return problem.lights(u)


@exportable
def _at_solution(problem: _Problem, u, full):
    """Renders, natural values, residuals and the Jacobian in ``full``'s natural values."""
    layout = problem.layout
    nat = layout.natural(u, problem.base, problem.refs)
    lights, gain = layout.lights(u, problem.base, problem.refs)
    r, jac = problem.residuals_and_jac(full.values(lights, gain),
                                       lambda v: full.from_natural(v, lights))
    return problem.renders(u), nat, r, jac


@exportable
def _residuals_at(problem: _Problem, full, nats, lights):
    """Residuals (k, n) at each row of ``nats`` (k, q), natural values in ``full``'s layout
    (the held parameters' trial steps, :func:`difflight._held.stepped_gains`)."""
    return jax.vmap(lambda v: problem.residuals_of(problem.renders_of(
        *full.from_natural(v, lights))))(nats)


def _held_trials(problem: _Problem, full, lights, gain, free_cols: list[int]) -> dict:
    """Per held theta (a spot's, under a wider phi), the residual rows with it moved to
    :func:`difflight._held.theta_trials` (everything else at the fit): {group: (k, n)}."""
    nat = np.asarray(full.values(lights, gain), np.float64)
    keys = full.natural_names()
    where = {(j, key): c for c, (j, key, _) in enumerate(keys)}
    rows, names = [], []
    for c, (j, key, _) in enumerate(keys):
        if key != "theta_deg" or c in free_cols or (j, "phi_deg") not in where:
            continue
        for value in theta_trials(float(nat[c]), float(nat[where[j, "phi_deg"]])):
            v = nat.copy()
            v[c] = value
            rows.append(v)
            names.append(f"light{j}.theta_deg")  # as difflight._held.held_columns names it
    if not rows:
        return {}
    res = np.asarray(_residuals_at(problem, full, device_array(
        np.asarray(rows, np.asarray(problem.u0).dtype)), lights))
    return {name: res[[k for k, m in enumerate(names) if m == name]] for name in set(names)}


def diagnose(setup: Setup, solution: Solution, i: int, targets, *, solver: str,
             settings: dict, metrics: bool = True) -> FitResult:
    """The :class:`FitResult` of member ``i`` of ``solution`` (fitted to ``targets``):
    uncertainties, identifiability and image metrics at its point, and the final status.
    Eager (Jacobians, Gram matrix, metrics), with numpy's BLAS on one thread (see
    :func:`single_threaded_blas`). ``metrics`` False leaves the image metrics, goodness and
    the poor-fit verdict to :func:`finish` (a fit that may be solved again: a third of the
    diagnostics' time at 256^2)."""
    with single_threaded_blas():
        result = _diagnose(setup, solution, i, targets, solver, settings)
        return finish(result) if metrics else result


def _pixel_integral_move(setup: Setup, images, masks, keep: np.ndarray, J: np.ndarray,
                         residual: np.ndarray) -> np.ndarray:
    """``(J + dJ)^T D + dJ^T r`` (q,): the Gauss-Newton step's right-hand side if each
    pixel were integrated exactly, less the fitted model's, to first order. ``D`` and ``dJ``
    are the change of the fitted rows (``keep``) and of their Jacobian ``J`` (n, q) that
    :func:`difflight._sensor.integral_change` estimates from the model images, on the
    plainly fitted rows; ``r`` the residuals (n,). A target that difflight did not render
    integrates each pixel over its area (a camera, or a renderer's pixel filter); a fit at
    pixel centres, or one whose pixel-area stencil misses a sharp cone edge, then carries a
    bias that the residuals' scatter never shows (issue 15: the numpy target's phi 4-8 sd
    off in 8 of 240 fits; a theta 60 / phi 66 cone 8 sd off with the pixel-area correction
    on). ``dJ^T v`` is ``J^T C^T v`` with ``C`` the change's stencil: no (n, q) array is
    made. ``J`` counts as zero outside ``keep``: rows next to a masked-out pixel get a
    slightly wrong ``dJ`` (a second-order term)."""
    d_rows, planes, at = [], [], 0
    for t, img, m in zip(setup.targets, images, masks):
        plain = np.asarray(m) > 0
        d_rows.append((integral_change(img, t.scene.raster.samples, t.scene.raster.pixel_area)
                       * plain).reshape(-1))
        planes.append((t.scene.raster.samples, t.scene.raster.pixel_area, plain, at))
        at += plain.size
    d = np.concatenate(d_rows)[keep]
    v = np.zeros(keep.size)
    v[keep] = d + np.asarray(residual, np.float64)
    u = np.zeros(keep.size)
    for samples, on, plain, at in planes:
        vi = v[at:at + plain.size].reshape(plain.shape) * plain
        u[at:at + plain.size] = integral_change(vi, samples, on, transpose=True).reshape(-1)
    Jt = np.asarray(J, np.float64).T
    return Jt @ d + Jt @ u[keep]


def _nonfinite_identifiability(names: list[str], gauges) -> Identifiability:
    return Identifiability(
        rank=0, n_free=len(names), condition_number=math.inf, singular_values=(),
        unidentified=("the solve did not finish finite",), undetermined=tuple(names),
        gauges=tuple(gauges), at_bound=(), noise_sigma=math.nan, names=tuple(names),
        correlation=np.full((len(names),) * 2, np.nan))


def _diagnose(setup: Setup, solution: Solution, i: int, targets, solver: str,
              settings: dict) -> FitResult:
    problem, u, status = solution.problems[i], solution.u[i], solution.status[i]
    layout = setup.layout
    status = FitStatus(status.value)
    lights, gain = _lights_at(problem, u)
    finite = bool(np.all(np.isfinite(np.asarray(u))))
    full = layout.with_held(problem.base, skip=UNSCORED)
    if finite:
        imgs, nat, r, J = _at_solution(problem, u, full)
        images = [np.asarray(x) for x in imgs]
    else:
        images = [np.full_like(t.image, np.nan) for t in targets]
    plain_all = np.concatenate([np.asarray(m).reshape(-1) > 0 for m in problem.masks])
    keep = plain_all.copy()
    if problem.is_censored():
        keep |= np.concatenate([np.asarray(c).reshape(-1) > 0 for c in problem.censored])
    nat_keys = layout.natural_names()
    nat_names = [f"light{j}.{k}" + ("" if c is None else f"[{c}]") if j >= 0 else k
                 for j, k, c in nat_keys]
    free_cols, groups = held_columns(layout, full)
    if finite:
        r = np.asarray(r)[keep]
        J_full = np.asarray(J)[keep]
        J = J_full[:, free_cols]
        finite = bool(np.all(np.isfinite(J)) and np.all(np.isfinite(r)))
    held, noise = {}, ()
    n = int(keep.sum())
    if finite:
        # Directions weaker than _RANK_RTOL of the strongest count as undetermined, in float32
        # and float64 alike: it is the data, not the arithmetic, that cannot fix them (with
        # 8-bit noise they would need ~1e4 times the signal of the best-determined one).
        fit_all = np.concatenate([np.asarray(x).reshape(-1) for x in images])
        plain = plain_all[keep]
        noise_mask = plain.copy()
        noise_mask[plain] = noise_rows(r[plain], fit_all[keep][plain])
        tiles = _covariance.tile_candidates(
            [np.shape(m) for m in problem.masks], keep, settings.get("covariance_tile"))
        ident = identifiability(J, layout.gauge_vectors(np.asarray(nat, np.float64)), r,
                                nat_names, setup.model, _RANK_RTOL, noise_mask=noise_mask,
                                tiles=tiles,
                                method=settings.get("covariance", _covariance.ROBUST),
                                shift_move=_pixel_integral_move(setup, images,
                                                                problem.masks, keep, J, r))
        at_bound = at_bounds(lights, setup.free)
        undetermined = set(ident["undetermined"])
        ident["unidentified"] += loose(lights, setup.free, nat_names, ident["std"],
                                        undetermined, ident["correlation"])
        ident["undetermined"] = sorted(undetermined)
        inward = _inward(ident["gram"], ident["jtr"], np.asarray(nat), nat_names,
                         problem.refs, ident["noise_sigma"])
        inward_gain = _inward_gains(ident["gram"], ident["jtr"], nat_names, inward,
                                    ident["rss"])
        trials = {k: v[:, keep][:, plain] for k, v in
                  _held_trials(problem, full, lights, gain, free_cols).items()}
        held, noise = held_check(J_full[plain], r[plain], plain_all, targets,
                                 float(settings.get("model_error", 0.0)), free_cols, groups,
                                 trials)
        record = Identifiability(
            rank=ident["rank"], n_free=ident["n_free"],
            condition_number=ident["condition_number"],
            singular_values=tuple(ident["singular_values"]),
            unidentified=tuple(ident["unidentified"]),
            undetermined=tuple(nat_names[j] for j in ident["undetermined"]),
            gauges=tuple(layout.gauges), at_bound=tuple(at_bound),
            noise_sigma=ident["noise_sigma"], names=tuple(nat_names),
            correlation=np.asarray(ident["correlation"]), covariance=ident["covariance"],
            inward=tuple(inward), inward_gain=inward_gain, held=held,
            std_gauss_newton=tuple(None if j in ident["undetermined"] else float(x)
                                   for j, x in enumerate(ident["std_gauss_newton"])))
        rss, stds, undetermined = ident["rss"], ident["std"], set(ident["undetermined"])
    else:
        record = _nonfinite_identifiability(nat_names, layout.gauges)
        rss, stds, undetermined = math.inf, None, set(range(len(nat_names)))
    std_lists: list[dict] = [{} for _ in problem.base]
    for j, (li, k, c) in enumerate(nat_keys):
        val = None if j in undetermined or not finite else float(stds[j])
        slot = std_lists[li] if li >= 0 else std_lists[0]
        if c is None:
            slot[k] = val
        else:
            slot.setdefault(k, [None, None, None])[c] = val
    if status is FitStatus.CONVERGED and not finite:
        status = FitStatus.NONFINITE
    if status is FitStatus.CONVERGED and record.rank == 0:
        status = FitStatus.UNDETERMINED
    message = status.message
    if record.at_bound:
        message += "; at a bound: " + "; ".join(record.at_bound)
    if record.unidentified:
        message += "; undetermined: " + "; ".join(record.unidentified)
    return FitResult(
        model=setup.model, status=status, message=message, iterations=solution.steps[i],
        loss_history=solution.history[i], time_s={}, lights=lights, gain=float(gain),
        std=std_lists, identifiability=record, metrics=None, n_residuals=n,
        rss=float(rss), solver=solver, free=tuple(setup.free), goodness=None,
        settings=settings,
        initial_lights=list(setup.base), images=images, targets=list(targets), noise=noise)
