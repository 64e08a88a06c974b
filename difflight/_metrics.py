"""Image metrics and goodness of a fit (the end of the diagnose stage,
:mod:`difflight._diagnostics`), added by :func:`finish`.

* Metrics: RMSE and PSNR in linear radiance over the fitted pixels, SSIM (scikit-image) on the
  whole sRGB-encoded images, mean CIEDE2000 (scikit-image) over the fitted pixels; R^2 over
  the fitted pixels (a converged fit with R^2 under 0.5 is ``poor_fit``).
* Goodness (:func:`difflight._goodness.goodness`): the residuals against the noise of each
  target estimated from the target alone (:mod:`difflight._noise`): reduced chi-square,
  their lag-1 spatial autocorrelation, and the largest coherent blob of them. No status is
  set from them: :func:`difflight._fit.recheck` solves an inconsistent fit again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import threading

import numpy as np

from ._goodness import goodness
from ._result import FitResult, FitStatus, ImageMetrics

__all__ = ["finish", "image_metrics", "single_threaded_blas"]

_MIN_R2 = 0.5  # a converged fit explaining less of the target's variance is "poor_fit"


@functools.cache
def _blas_controller():
    from skimage.color import rgb2lab  # noqa: F401 - load the BLAS it uses before looking
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


_BLAS_LOCK = threading.Lock()
_BLAS_DEPTH = [0, None]  # open contexts, and the outermost one's limiter


@contextlib.contextmanager
def single_threaded_blas():
    """Context: numpy's BLAS on one thread (the diagnostics' matrices are small or tall).

    OpenBLAS's worker threads spin for a while after each threaded call; on a 2-core
    machine they took half the cores from the XLA threads of the next solve (a 256^2 solve
    right after a fit's diagnostics took 96 ms instead of 59 ms, measured). The threads are
    restored when the outermost context ends: the limit is the process's, so contexts
    nested or open at once in several threads (:func:`difflight._pool.host_map`) share it.
    """
    with _BLAS_LOCK:
        if _BLAS_DEPTH[0] == 0:
            _BLAS_DEPTH[1] = _blas_controller().limit(limits=1, user_api="blas")
        _BLAS_DEPTH[0] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_DEPTH[0] -= 1
            if _BLAS_DEPTH[0] == 0:
                _BLAS_DEPTH[1].restore_original_limits()
                _BLAS_DEPTH[1] = None


def image_metrics(fit: np.ndarray, target: np.ndarray, mask: np.ndarray) -> ImageMetrics:
    """RMSE/PSNR (linear) and mean CIEDE2000 over the ``mask`` (H, W) pixels; SSIM (sRGB)
    over the whole image."""
    from skimage.color import deltaE_ciede2000, rgb2lab
    from skimage.metrics import structural_similarity

    from ._io import linear_to_srgb

    fit = np.asarray(fit, np.float64)
    target = np.asarray(target, np.float64)
    m = np.asarray(mask, bool)
    diff = (fit - target)[m]
    rmse = float(np.sqrt(np.mean(diff**2))) if diff.size else math.nan
    peak = float(np.max(target[m])) if m.any() else 1.0
    psnr = float(20 * math.log10(peak / rmse)) if rmse > 0 else math.inf
    a = linear_to_srgb(np.clip(fit, 0.0, 1.0))
    b = linear_to_srgb(np.clip(target, 0.0, 1.0))
    win = min(7, *[d if d % 2 else d - 1 for d in a.shape[:2]])
    ssim = float(structural_similarity(a, b, data_range=1.0, channel_axis=-1, win_size=win))
    with np.errstate(all="ignore"):
        # sRGB (D65) -> CIELAB (D65, 2 degree observer) -> CIEDE2000, by scikit-image.
        de = deltaE_ciede2000(rgb2lab(a[m]), rgb2lab(b[m])) if m.any() else np.zeros(0)
    return ImageMetrics(rmse=rmse, psnr=psnr, ssim=ssim,
                        delta_e2000=float(np.mean(de)) if np.size(de) else math.nan)


def finish(result: FitResult) -> FitResult:
    """``result`` (from :func:`diagnose` with ``metrics`` False) with its image metrics and
    goodness of fit, and ``poor_fit`` where it converged with R^2 under 0.5; itself where
    they are there already or its point is not finite."""
    if result.metrics is not None or result.n_residuals == 0 or not math.isfinite(result.rss):
        return result
    targets, images, status = result.targets, result.images, result.status
    with single_threaded_blas():
        tgt = np.concatenate([t.image[t.mask].reshape(-1) for t in targets])
        fit_px = np.concatenate([img[t.mask].reshape(-1) for img, t in zip(images, targets)])
        tss = float(np.sum((tgt - tgt.mean()) ** 2))
        r2 = 1.0 - float(np.sum((fit_px - tgt) ** 2)) / max(tss, 1e-300)
        message = result.message
        if status is FitStatus.CONVERGED and r2 < _MIN_R2:
            status = FitStatus.POOR_FIT
            message = status.message + message[len(FitStatus.CONVERGED.message):]
        per = [image_metrics(img, t.image, t.mask) for img, t in zip(images, targets)]
        mean = {k: float(np.mean([getattr(p, k) for p in per]))
                for k in ("rmse", "psnr", "ssim", "delta_e2000")}
        metrics = ImageMetrics(**mean, r2=r2, per_target=tuple(per) if len(per) > 1 else ())
        fit_quality = goodness(images, targets, result.identifiability.rank,
                               model_error=float(result.settings.get("model_error", 0.0)))
    return dataclasses.replace(result, status=status, message=message, metrics=metrics,
                               goodness=fit_quality)
