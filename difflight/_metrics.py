"""Image metrics and goodness of a fit (the end of the diagnose stage,
:mod:`difflight._diagnostics`), added by :func:`finish`.

* Metrics: RMSE and PSNR in linear radiance over the fitted pixels, SSIM on the whole
  sRGB-encoded images, mean CIEDE2000 over the fitted pixels (scikit-image's formulas: by
  scikit-image on the CPU, as one compiled program on an accelerator, :func:`image_metrics`);
  R^2 over the fitted pixels (a converged fit with R^2 under 0.5 is ``poor_fit``).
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
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from ._export import exportable
from ._goodness import goodness
from ._held import held_mismatch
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
    restored when the last open context ends: contexts nested, or open at once in several
    threads (:func:`difflight._pool.host_map`), share one limit. (Which threads it binds
    depends on the OpenBLAS build: here a thread that had already called BLAS kept its own.)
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


# scikit-image's constants (skimage.color, skimage.metrics), which the test suite checks
# this program against: sRGB (D65) to XYZ, the D65 white (2 degree observer), SSIM's K1, K2.
_XYZ_FROM_RGB = ((0.412453, 0.357580, 0.180423), (0.212671, 0.715160, 0.072169),
                 (0.019334, 0.119193, 0.950227))
_WHITE = (0.95047, 1.0, 1.08883)
_K1, _K2 = 0.01, 0.03


def _srgb(x):
    """:func:`difflight._colour.linear_to_srgb` of ``x`` clipped to [0, 1], in jnp."""
    x = jnp.clip(x, 0.0, 1.0)
    return jnp.where(x <= 0.0031308, x * 12.92,
                     1.055 * jnp.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


def _lab(codes):
    """``skimage.color.rgb2lab`` of sRGB ``codes`` (..., 3): CIELAB, D65, 2 degrees."""
    lin = jnp.where(codes > 0.04045, ((codes + 0.055) / 1.055) ** 2.4, codes / 12.92)
    xyz = lin @ jnp.asarray(_XYZ_FROM_RGB, codes.dtype).T / jnp.asarray(_WHITE, codes.dtype)
    f = jnp.where(xyz > 0.008856, jnp.cbrt(xyz), 7.787 * xyz + 16.0 / 116.0)
    x, y, z = f[..., 0], f[..., 1], f[..., 2]
    return 116.0 * y - 16.0, 500.0 * (x - y), 200.0 * (y - z)


def _polar(x, y):
    return jnp.hypot(x, y), jnp.mod(jnp.arctan2(y, x), 2 * jnp.pi)


def _ciede2000(lab1, lab2):
    """``skimage.color.deltaE_ciede2000`` (kL = kC = kH = 1) of two CIELAB triples."""
    (L1, a1, b1), (L2, a2, b2) = lab1, lab2
    c7 = (0.5 * (jnp.hypot(a1, b1) + jnp.hypot(a2, b2))) ** 7
    scale = 1.5 - 0.5 * jnp.sqrt(c7 / (c7 + 25.0**7))
    (C1, h1), (C2, h2) = _polar(a1 * scale, b1), _polar(a2 * scale, b2)
    tmp = (0.5 * (L1 + L2) - 50) ** 2
    L_term = (L2 - L1) / (1 + 0.015 * tmp / jnp.sqrt(20 + tmp))
    Cbar = 0.5 * (C1 + C2)
    C_term = (C2 - C1) / (1 + 0.045 * Cbar)
    h_diff, h_sum, CC = h2 - h1, h1 + h2, C1 * C2
    dH = h_diff - 2 * jnp.pi * (h_diff > jnp.pi) + 2 * jnp.pi * (h_diff < -jnp.pi)
    dH = jnp.where(CC == 0.0, 0.0, dH)
    wrap = (CC != 0.0) & (jnp.abs(h_diff) > jnp.pi)
    Hbar = h_sum + 2 * jnp.pi * (wrap & (h_sum < 2 * jnp.pi)) \
        - 2 * jnp.pi * (wrap & (h_sum >= 2 * jnp.pi))
    Hbar = 0.5 * jnp.where(CC == 0.0, 2 * Hbar, Hbar)
    T = (1 - 0.17 * jnp.cos(Hbar - jnp.deg2rad(30.0)) + 0.24 * jnp.cos(2 * Hbar)
         + 0.32 * jnp.cos(3 * Hbar + jnp.deg2rad(6.0)) - 0.20 * jnp.cos(4 * Hbar
                                                                      - jnp.deg2rad(63.0)))
    H_term = 2 * jnp.sqrt(CC) * jnp.sin(dH / 2) / (1 + 0.015 * Cbar * T)
    Cbar7 = Cbar**7
    Rc = 2 * jnp.sqrt(Cbar7 / (Cbar7 + 25.0**7))
    dtheta = jnp.deg2rad(30.0) * jnp.exp(-(((jnp.rad2deg(Hbar) - 275) / 25) ** 2))
    R_term = -jnp.sin(2 * dtheta) * Rc * C_term * H_term
    return jnp.sqrt(jnp.maximum(L_term**2 + C_term**2 + H_term**2 + R_term, 0.0))


def _box(x, win: int):
    """Sums of (H, W, C) ``x`` over ``win`` x ``win`` windows lying inside the image."""
    return jax.lax.reduce_window(x, jnp.zeros((), x.dtype), jax.lax.add, (win, win, 1),
                                 (1, 1, 1), "VALID")


def _ssim(a, b, win: int):
    """``skimage.metrics.structural_similarity(a, b, data_range=1, channel_axis=-1,
    win_size=win)``: uniform windows, sample covariances, the mean over the pixels whose
    window lies inside the image (scikit-image crops the rest), then over channels."""
    n = win * win
    ua, ub = _box(a, win) / n, _box(b, win) / n
    norm = n / (n - 1)
    va = norm * (_box(a * a, win) / n - ua * ua)
    vb = norm * (_box(b * b, win) / n - ub * ub)
    vab = norm * (_box(a * b, win) / n - ua * ub)
    c1, c2 = _K1**2, _K2**2
    s = (2 * ua * ub + c1) * (2 * vab + c2) / ((ua * ua + ub * ub + c1) * (va + vb + c2))
    return jnp.mean(s)


@exportable
def _image_metric_sums(fit, target, mask, win: int):
    """(sum of squared differences over the masked channels, their peak target value, SSIM,
    summed CIEDE2000 over the masked pixels) in one program."""
    dtype = jnp.result_type(float)
    fit, target = jnp.asarray(fit, dtype), jnp.asarray(target, dtype)
    m = jnp.asarray(mask, bool)
    sse = jnp.sum(jnp.where(m[..., None], (fit - target) ** 2, 0.0))
    peak = jnp.max(jnp.where(m[..., None], target, -jnp.inf))
    # computed once: XLA would otherwise fuse the sRGB curve into each of its ~10 consumers
    # (48 ms against 28 ms for this program on the 2-core CPU at 256^2)
    a, b = jax.lax.optimization_barrier((_srgb(fit), _srgb(target)))
    de = jnp.sum(jnp.where(m, _ciede2000(_lab(a), _lab(b)), 0.0))
    return sse, peak, _ssim(a, b, win), de


def image_metrics(fit: np.ndarray, target: np.ndarray, mask: np.ndarray,
                  compiled: bool | None = None) -> ImageMetrics:
    """RMSE/PSNR (linear) and mean CIEDE2000 over the ``mask`` (H, W) pixels; SSIM (sRGB)
    over the whole image: scikit-image's SSIM and sRGB -> CIELAB -> CIEDE2000 (D65, 2 degree
    observer). ``compiled`` (default: where the default device is not the CPU) computes
    them as one compiled program on the default device, else with scikit-image itself in
    float32. Measured at 256^2: on the 2-core CPU the program took 47 ms warm but 0.8-1.2 s
    to compile per image size, scikit-image 74 ms (90-125 in float64); on an accelerator
    the host's scikit-image was a third of a batch's per-fit host time (session 14)."""
    m = np.asarray(mask, bool)
    k = int(m.sum())
    win = min(7, *[d if d % 2 else d - 1 for d in np.shape(fit)[:2]])
    if compiled is None:
        compiled = jax.default_backend() != "cpu"
    if compiled:
        sse, peak, ssim, de = (float(x) for x in _image_metric_sums(fit, target, m, win))
    else:
        sse, peak, ssim, de = _scikit_image_sums(fit, target, m, win)
    rmse = math.sqrt(sse / (3 * k)) if k else math.nan
    peak = peak if k else 1.0
    psnr = float(20 * math.log10(peak / rmse)) if rmse > 0 else math.inf
    return ImageMetrics(rmse=rmse, psnr=psnr, ssim=ssim,
                        delta_e2000=de / k if k else math.nan)


def _scikit_image_sums(fit, target, m: np.ndarray, win: int):
    """:func:`_image_metric_sums` by scikit-image in float32 on the host."""
    from skimage.color import deltaE_ciede2000, rgb2lab
    from skimage.metrics import structural_similarity

    from ._io import linear_to_srgb

    fit = np.asarray(fit, np.float32)
    target = np.asarray(target, np.float32)
    diff = (fit - target)[m]
    sse = float(np.sum(np.square(diff, dtype=np.float64)))
    peak = float(np.max(target[m])) if m.any() else 1.0
    a = linear_to_srgb(np.clip(fit, 0.0, 1.0))
    b = linear_to_srgb(np.clip(target, 0.0, 1.0))
    ssim = float(structural_similarity(a, b, data_range=1.0, channel_axis=-1, win_size=win))
    with np.errstate(all="ignore"):
        de = deltaE_ciede2000(rgb2lab(a[m]), rgb2lab(b[m])) if m.any() else np.zeros(0)
    return sse, peak, ssim, float(np.sum(de, dtype=np.float64))


def finish(result: FitResult) -> FitResult:
    """``result`` (from :func:`diagnose` with ``metrics`` False) with its image metrics and
    goodness of fit, ``poor_fit`` where it converged with R^2 under 0.5, and
    ``model_mismatch`` where it converged but a held parameter scores above
    :data:`difflight._held.HELD_GAIN_MAX` and the fit is consistent with its image (else
    :func:`difflight._fit.recheck` solves it again first) or ``settings["recheck"]`` is
    off; itself where they are there already or its point is not finite."""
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
        with ThreadPoolExecutor(1) as pool:  # goodness beside the metrics: both on the host
            fit_quality = pool.submit(
                goodness, images, targets, result.identifiability.rank,
                noise=result.noise or None,
                model_error=float(result.settings.get("model_error", 0.0)))
            per = [image_metrics(img, t.image, t.mask) for img, t in zip(images, targets)]
            fit_quality = fit_quality.result()
        # A held parameter the image asks to move (difflight._held): a mismatch, once the
        # recheck has had its chance at an inconsistent fit (it may end in a better minimum).
        mismatch = held_mismatch(result.identifiability.held)
        if status is FitStatus.CONVERGED and mismatch and (
                fit_quality.consistent or not result.settings.get("recheck", True)):
            status = FitStatus.MODEL_MISMATCH
            message = mismatch + message[len(FitStatus.CONVERGED.message):]
        mean = {k: float(np.mean([getattr(p, k) for p in per]))
                for k in ("rmse", "psnr", "ssim", "delta_e2000")}
        metrics = ImageMetrics(**mean, r2=r2, per_target=tuple(per) if len(per) > 1 else ())
    return dataclasses.replace(result, status=status, message=message, metrics=metrics,
                               goodness=fit_quality)
