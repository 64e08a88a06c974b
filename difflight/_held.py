"""Held parameters against the image (part of the diagnose stage,
:mod:`difflight._diagnostics`): would freeing a parameter the fit held explain its
residuals?

A fit frees some parameters and holds the rest where the scene (or the caller's lights) put
them: by default the light's position, direction and colour. Held at a wrong value, such a
parameter leaves a fit that converges, with residuals only a little above the image's noise
and the model-error floor, and answers that are wrong (a phi held 5 degrees wide moved
theta by 0.6-2.3 degrees in ``experiments/goodness_check.py``, and its fits ended
``converged``). The goodness check (:mod:`difflight._goodness`) cannot tell that from an
ordinary mismatch of beam shapes, which leaves residuals of the same size.

Here each held group (a light's phi, its position, ...) is scored by how much of the
residual the Jacobian's columns of the free parameters *and that group* span beyond those of
the free parameters alone: ``gain = (|P_{F+g} w r|^2 - |P_F w r|^2) / dof``, with ``w`` the
residuals' weights ``1 / sqrt(sd^2 + (model_error peak)^2)`` (the noise estimated from the
target, :func:`difflight._noise.estimate_noise`, and the model-error floor, as
``Goodness.chi2_model``) and ``P`` the orthogonal projection. It is the first-order drop of
``chi2_model`` if the group were set free (a score test), per degree of freedom. Scores above
:func:`line` make a converged fit ``model_mismatch``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["HELD_GAIN_MAX", "HELD_PLACEMENT_MAX", "UNSCORED", "held_check", "held_columns",
           "held_gains", "held_mismatch", "line", "stepped_gains", "theta_trials"]

# Read off experiments/results/goodness-check.md's Cycles and Mitsuba targets (linear EXR and
# 8-bit sRGB with 1% noise; the 1% model-error floor). A light's placement can stand in for
# the shape of its beam (its distance rescales the cone over a frontal wall), so it gets a
# line of its own: the right fits of cycles_wall scored 0.17-0.22 for the position (every
# other right fit at most 0.018), fits with the position held 5 cm off 0.38 and more. Fits
# with phi held 5 degrees wide scored 0.15-0.9 for phi.
HELD_GAIN_MAX = 0.07
HELD_PLACEMENT_MAX = 0.3
# Held groups left unscored: the position's three Jacobian columns took 75 ms at 256^2 on
# the 2-core CPU (XLA's forward-mode code for the distance terms; the direction's 6 ms, the
# colour's 5 ms), more than the rest of the diagnostics. A position held 5 cm off is caught
# by the goodness check and its recheck (12 of 12 such fits in goodness-check.md).
UNSCORED = ("position",)


def line(group: str) -> float:
    """The score above which a held ``group`` (``light0.position``, ...) is a mismatch."""
    return HELD_PLACEMENT_MAX if group.split(".")[-1] in ("position", "direction") \
        else HELD_GAIN_MAX


def _projected(gram: np.ndarray, b: np.ndarray, cols: list[int]) -> float:
    """``|P_S w r|^2`` for the columns ``cols``: ``b_S^T G_SS^+ b_S`` (columns scaled to
    unit norm first, so that the pseudo-inverse's cut is relative to each one)."""
    if not cols:
        return 0.0
    g = gram[np.ix_(cols, cols)]
    d = np.sqrt(np.maximum(np.diag(g), 0.0))
    live = d > 1e-12 * max(float(d.max()), 1e-300)
    if not live.any():
        return 0.0
    d, bs = d[live], b[cols][live]
    g = g[np.ix_(live, live)] / np.outer(d, d)
    return float((bs / d) @ np.linalg.pinv(g, rcond=1e-10, hermitian=True) @ (bs / d))


def held_gains(J: np.ndarray, r: np.ndarray, weights: np.ndarray, free_cols: list[int],
               groups: dict[str, list[int]]) -> dict[str, float]:
    """Per held group (name -> its columns of ``J``), the first-order drop of the weighted
    chi-square per degree of freedom if it were set free beside ``free_cols``. ``J`` (n, q)
    and ``r`` (n,) the fitted rows' Jacobian (natural coordinates) and residuals,
    ``weights`` (n,) ``1 / sqrt(var)``."""
    if not groups:
        return {}
    w = np.asarray(weights, np.float64)
    Jw = np.asarray(J, np.float64) * w[:, None]
    rw = np.asarray(r, np.float64) * w
    gram, b = Jw.T @ Jw, Jw.T @ rw
    dof = max(rw.size - len(free_cols), 1)
    base = _projected(gram, b, free_cols)
    return {name: max(_projected(gram, b, free_cols + cols) - base, 0.0) / dof
            for name, cols in groups.items()}


def _group_name(light: int, key: str) -> str:
    return f"light{light}.{key}" if light >= 0 else key


def held_columns(layout, full) -> tuple[list[int], dict[str, list[int]]]:
    """The columns of ``full``'s natural coordinates (``ParamLayout.with_held``) that
    ``layout``'s free ones are, and those of each held group, by name
    (``light0.phi_deg``, ``light0.position``, ...)."""
    mine = set(layout.natural_names())
    free_cols, groups = [], {}
    for j, (light, key, comp) in enumerate(full.natural_names()):
        if (light, key, comp) in mine:
            free_cols.append(j)
        else:
            groups.setdefault(_group_name(light, key), []).append(j)
    return free_cols, groups


# A held theta is also moved this far of the way to its light's phi (one render each): the
# score test is blind near theta = 0, where d cos(theta / 2) / d theta vanishes and D3D9's
# spot factor changes with cos(theta / 2) only as the brightness does (its derivative there
# is the factor itself, times a constant). spot_oblique's fits with theta held at its floor
# (0.16 degrees, against 17.7) scored 0 and ended converged (goodness-check.md).
THETA_TRIALS = (0.25, 0.5, 0.75)


def theta_trials(held: float, phi: float) -> list[float]:
    """The trial values (degrees) of a theta held at ``held`` under a cone of ``phi``."""
    return [held + f * (phi - held) for f in THETA_TRIALS] if phi > held else []


def stepped_gains(J: np.ndarray, r: np.ndarray, trials: dict[str, np.ndarray],
                  weights: np.ndarray, free_cols: list[int]) -> dict[str, float]:
    """Per held group with trial residuals ``trials[name]`` (k, n) (the group moved to each
    trial value, everything else at the fit), the largest drop of the weighted chi-square per
    degree of freedom with the free parameters refitted to first order at the trial:
    ``(|(I - P_F) w r|^2 - |(I - P_F) w r_t|^2) / dof`` (at most 0: no trial helps)."""
    w = np.asarray(weights, np.float64)
    Jw = np.asarray(J, np.float64)[:, free_cols] * w[:, None]
    gram = Jw.T @ Jw
    cols = list(range(len(free_cols)))
    dof = max(w.size - len(free_cols), 1)

    def left(res):
        rw = np.asarray(res, np.float64) * w
        return float(rw @ rw) - _projected(gram, Jw.T @ rw, cols)

    base = left(r)
    return {name: max([base - left(rt) for rt in rows if np.all(np.isfinite(rt))] + [0.0]) / dof
            for name, rows in trials.items()}


def held_check(J: np.ndarray, r: np.ndarray, rows: np.ndarray, targets, model_error: float,
               free_cols: list[int], groups: dict[str, list[int]],
               trials: dict[str, np.ndarray] | None = None):
    """(gains per held group (:func:`held_gains`; for groups in ``trials``, the larger of
    that and :func:`stepped_gains`), the targets' noise estimates) from the plainly fitted
    rows' Jacobian ``J`` and residuals ``r``; ``rows`` marks those rows among all the
    residual rows (the targets' (H, W, 3) channels, in order)."""
    from ._noise import estimate_noise

    noise = tuple(estimate_noise(t.image, t.mask, t.censored) for t in targets)
    if not groups or not np.all(np.isfinite(J)):
        return {}, noise
    var = np.concatenate([(np.square(np.asarray(e.sd, np.float64))
                           + (model_error * t.peak()) ** 2).reshape(-1)
                          for e, t in zip(noise, targets)])[rows]
    w = 1.0 / np.sqrt(np.maximum(var, 1e-300))
    gains = held_gains(J, r, w, free_cols, groups)
    for name, g in stepped_gains(J, r, trials or {}, w, free_cols).items():
        gains[name] = max(gains[name], g)
    return gains, noise


def held_mismatch(gains: dict[str, float]) -> str | None:
    """The message of a converged fit whose held groups score above their :func:`line`
    (the largest first), or None where none does."""
    wrong = sorted((k for k, v in gains.items() if v > line(k)), key=lambda k: -gains[k])
    if not wrong:
        return None
    return ("the solver met its tolerance, but the image asks to move what the fit held: "
            "setting " + ", ".join(f"{k} free would lower chi2/dof (with the model-error "
                                   f"floor) by {gains[k]:.2g} (a score test; the line is "
                                   f"{line(k):g})" for k in wrong)
            + ": free it, or correct it in the scene")
