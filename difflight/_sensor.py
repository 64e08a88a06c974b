"""Sensor stage: what a camera does with the radiance that reaches a pixel.

* ``samples`` (``RasterSettings.samples``): the rasterizer renders N x N stratified sub-pixel
  positions per pixel (the centres of an N x N grid of cells, ``j + (s + 0.5) / N``), and
  :func:`resolve` averages each N x N block: the pixel's area integral by the midpoint rule,
  as a sensor pixel integrates over its area (antialiased edges).
* ``psf_sigma_px`` (``RasterSettings.psf_sigma_px``): an optional Gaussian optical blur of that
  standard deviation in output pixels, applied to the resolved linear image (:func:`blur`).
  The kernel is truncated at 4 sigma and normalised; the image is extended by its edge values
  beyond the border.
* ``pixel_area`` (``RasterSettings.pixel_area``): the midpoint rule's error corrected to second
  order (:func:`area`). For a smooth image f the N x N average misses the pixel's area integral
  by (Laplacian f) / (24 N^2) (pixel units); the separable 3-tap stencil [w, 1 - 2 w, w] with
  w = 1 / (24 N^2) adds it back from the neighbouring pixels. It is exact for any quadratic
  image away from the border, costs one stencil per image (not N^2 more shading), and takes
  most of the pixel-centre bias off a fit of an area-integrated photo.

All three are linear maps of the image, so they apply unchanged to tangents (the fitter's
Jacobian) and to images with extra trailing axes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["resolve", "area", "area_error", "integral_change", "blur", "optics", "expose"]


def resolve(image: Float[Array, "HN WN ..."], samples: int) -> Float[Array, "H W ..."]:
    """Average each ``samples`` x ``samples`` block of sub-pixel values into one pixel."""
    if samples == 1:
        return image
    hn, wn = image.shape[:2]
    h, w = hn // samples, wn // samples
    blocks = image.reshape((h, samples, w, samples) + image.shape[2:])
    return blocks.mean(axis=(1, 3))


def _stencil(image: Array, taps: list[float]) -> Array:
    """Separable, symmetric filter of odd length over the first two axes, edge-extended."""
    radius = len(taps) // 2
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = jnp.pad(image, pad, mode="edge")
        n = image.shape[axis]
        image = sum(t * jax.lax.slice_in_dim(padded, k, k + n, axis=axis)
                    for k, t in enumerate(taps))
    return image


def area(image: Float[Array, "H W ..."], samples: int) -> Float[Array, "H W ..."]:
    """Second-order pixel-area correction of an image resolved from ``samples`` x ``samples``
    midpoint sub-pixels: the 3-tap stencil [w, 1 - 2 w, w], w = 1 / (24 samples^2)."""
    return _stencil(image, _integral_taps(samples)[0])


def area_error(image: Float[Array, "H W ..."], samples: int) -> Float[Array, "H W ..."]:
    """An estimate of what :func:`area` leaves of the pixel's area integral: :func:`area`
    less the same correction from second differences two pixels apart. For a smooth image
    the two corrections agree up to the fourth derivative f4 (this overstates the remaining
    error, f4 / 1920 - f4 / 288, about 3.5 times); at a kink (a sharp cone edge) the stencil
    is no longer exact, and they part. :func:`integral_change` is its host twin."""
    return area(image, samples) - _stencil(image, _integral_taps(samples)[1])


def _host_stencil(image: np.ndarray, taps: list[float], transpose: bool) -> np.ndarray:
    """:func:`_stencil` on the host in C (scipy's ``correlate1d``, mode ``nearest`` is the
    edge extension), or its adjoint: the same symmetric taps over a zero-extended image,
    with what the edge extension read from each edge pixel folded back into it."""
    from scipy.ndimage import correlate1d

    radius = len(taps) // 2
    for axis in (0, 1):
        if not transpose:
            image = correlate1d(image, taps, axis=axis, mode="nearest")
            continue
        out = correlate1d(image, taps, axis=axis, mode="constant")
        lead = (slice(None),) * axis
        n = image.shape[axis]
        for i in range(radius):  # output pixel i read the edge pixel through taps k < r - i
            w = sum(taps[: radius - i])
            out[lead + (0,)] += w * image[lead + (i,)]
            out[lead + (n - 1,)] += w * image[lead + (n - 1 - i,)]
        image = out
    return image


def _integral_taps(samples: int) -> tuple[list[float], list[float]]:
    w = 1.0 / (24.0 * samples * samples)
    return [w, 1.0 - 2.0 * w, w], [w / 4, 0.0, 1.0 - w / 2, 0.0, w / 4]


def integral_change(image: np.ndarray, samples: int, pixel_area: bool,
                    transpose: bool = False) -> np.ndarray:
    """On the host, in float64: the estimated change of a resolved image (H, W, ...) if
    each pixel were integrated exactly: :func:`area_error`, plus :func:`area`'s correction
    where ``pixel_area`` is off. A linear map; ``transpose`` applies its adjoint."""
    near, wide = _integral_taps(samples)
    image = np.asarray(image, np.float64)
    near_x = _host_stencil(image, near, transpose)
    out = near_x - _host_stencil(image, wide, transpose)
    return out if pixel_area else out + near_x - image


def _kernel(sigma: float) -> list[float]:
    radius = max(1, math.ceil(4.0 * sigma))
    taps = [math.exp(-0.5 * (k / sigma) ** 2) for k in range(-radius, radius + 1)]
    total = sum(taps)
    return [t / total for t in taps]


def blur(image: Float[Array, "H W ..."], sigma_px: float) -> Float[Array, "H W ..."]:
    """Separable Gaussian blur of standard deviation ``sigma_px`` pixels (0: none)."""
    if sigma_px == 0:
        return image
    return _stencil(image, _kernel(float(sigma_px)))


def optics(image: Float[Array, "H W ..."], samples: int, psf_sigma_px: float,
           pixel_area: bool = False) -> Float[Array, "H W ..."]:
    """A resolved image's pixel-area correction (if ``pixel_area``), then optical blur."""
    return blur(area(image, samples) if pixel_area else image, psf_sigma_px)


def expose(image: Float[Array, "HN WN ..."], samples: int, psf_sigma_px: float,
           pixel_area: bool = False) -> Float[Array, "H W ..."]:
    """Sub-pixel average, pixel-area correction, optical blur: the rendered image as the
    sensor records it."""
    return optics(resolve(image, samples), samples, psf_sigma_px, pixel_area)
