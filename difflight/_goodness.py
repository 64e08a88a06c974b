"""Goodness (part of the diagnose stage, :mod:`difflight._diagnostics`): the fit's residuals
against the noise of each target estimated from the target alone (:mod:`difflight._noise`):
reduced chi-square, their lag-1 spatial autocorrelation and the largest coherent blob of them.
Diagnose sets no status from them: :func:`difflight._fit.recheck` solves an inconsistent fit
again.
"""

from __future__ import annotations

import math

import numpy as np

from ._noise import estimate_noise
from ._result import Goodness

__all__ = ["goodness"]

_BLOB_SDS = 2.0  # a blob: the 3x3-summed standardised residual beyond this many sd


def _sum3(x: np.ndarray) -> np.ndarray:
    """3x3 sums of (H, W) ``x``, zero outside."""
    p = np.pad(x, 1)
    rows = p[:-2] + p[1:-1] + p[2:]
    return rows[:, :-2] + rows[:, 1:-1] + rows[:, 2:]


def goodness(fits, targets, rank: int, noise=None, model_error: float = 0.0) -> Goodness:
    """The fit's residuals ``fit - target`` against each target's noise ``sd`` (estimated
    from the target alone, :func:`~difflight._noise.estimate_noise`, unless ``noise`` gives
    one :class:`~difflight._noise.NoiseEstimate` per target): reduced chi-square (``rank``
    parameters), the lag-1 autocorrelation of the standardised residuals and their largest
    blob, pooled over the targets (see :class:`~difflight.Goodness`).

    The channels used are those of the mask that the target (3x3 mean) or the fit puts more
    than 3 sd above the black level. Where both are darker, the noise is clipped at black,
    the channels left are the ones the noise lifted, and their residuals are one-sided: a
    correct fit of an 8-bit spot showed a coherent blob over most of its dark surround.
    A censored channel (at most black) among those used has the residual
    ``max(fit - black, 0)``: the least by which the fit is too bright there.
    ``chi2_model`` divides by ``sd^2 + (model_error x peak)^2`` instead.
    """
    from scipy import ndimage

    chi2, n, pair_sum, first, second, blob, pixels = 0.0, 0, 0.0, 0.0, 0.0, 0, 0
    chi2_model = 0.0
    per, sds, methods, floors = [], [], [], []
    for i, (fit, t) in enumerate(zip(fits, targets)):
        est = estimate_noise(t.image, t.mask, t.censored) if noise is None else noise[i]
        fit = np.asarray(fit, np.float32)
        cens = np.asarray(t.censored, bool)
        lift = np.float32(t.black) + np.float32(3.0) * est.sd
        f = t.mask[..., None] & ((est.level >= lift) | (fit >= lift))  # (H, W, 3)
        r = np.where(cens, np.maximum(fit - np.float32(t.black), 0.0), fit - t.image)
        z = np.where(f, r / est.sd, np.float32(0))
        z2 = float(np.sum(np.square(z, dtype=np.float64)))
        floor2 = np.float32((model_error * t.peak()) ** 2)
        chi2_model += float(np.sum(np.square(np.where(f, r, np.float32(0)), dtype=np.float64)
                                   / (np.square(est.sd, dtype=np.float64) + floor2)))
        k = int(f.sum())
        per.append(z2 / max(k - rank, 1))
        chi2, n = chi2 + z2, n + k
        # lag 1: z is 0 off the channels used, so only pairs of them add to the sums
        for a, b, fa, fb in ((z[:, :-1], z[:, 1:], f[:, :-1], f[:, 1:]),
                             (z[:-1], z[1:], f[:-1], f[1:])):
            pair_sum += float(np.sum(a * b, dtype=np.float64))
            first += float(np.sum(np.square(a, dtype=np.float64), where=fb))
            second += float(np.sum(np.square(b, dtype=np.float64), where=fa))
        # blobs: the residual summed over channels and 3x3, in sd of that sum under noise
        # (sums over the channel axis as slices: numpy's reductions over a short last axis
        # are slow)
        zs = z[..., 0] + z[..., 1] + z[..., 2]
        fs = f[..., 0].astype(np.float32) + f[..., 1] + f[..., 2]
        px = fs > 0
        score = np.where(px, _sum3(zs) / np.sqrt(np.maximum(_sum3(fs), 1.0)), 0.0)
        for side in (score > _BLOB_SDS, score < -_BLOB_SDS):
            labels, found = ndimage.label(side)
            if found:
                blob = max(blob, int(np.bincount(labels.reshape(-1))[1:].max()))
        pixels += int(px.sum())
        used = est.sd[f]
        sds.append(float(np.median(used[:: max(1, used.size // 20000)])) if k else math.nan)
        methods.append(est.method)
        floors.append(float(est.floor[f].mean()) if k else math.nan)
    dof = max(n - rank, 1)
    norm = math.sqrt(first * second)
    autocorr = pair_sum / norm if norm > 0 else math.nan
    return Goodness(chi2_red=chi2 / dof, chi2_model=chi2_model / dof,
                    model_error=float(model_error), dof=dof, autocorr=float(autocorr),
                    blob_fraction=blob / max(pixels, 1), noise_sd=tuple(sds),
                    noise_method=tuple(methods), floor_fraction=tuple(floors),
                    chi2_red_per_target=tuple(per) if len(per) > 1 else ())
