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

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["resolve", "area", "area_error", "blur", "optics", "expose"]


def resolve(image: Float[Array, "HN WN ..."], samples: int) -> Float[Array, "H W ..."]:
    """Average each ``samples`` x ``samples`` block of sub-pixel values into one pixel."""
    if samples == 1:
        return image
    hn, wn = image.shape[:2]
    h, w = hn // samples, wn // samples
    blocks = image.reshape((h, samples, w, samples) + image.shape[2:])
    return blocks.mean(axis=(1, 3))


def _stencil(image: Array, taps: list[float], xp=jnp) -> Array:
    """Separable, symmetric filter of odd length over the first two axes, edge-extended
    (``xp``: ``jax.numpy``, or numpy on the host)."""
    radius = len(taps) // 2
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = xp.pad(image, pad, mode="edge")
        n = image.shape[axis]
        lead = (slice(None),) * axis
        image = sum(t * padded[lead + (slice(k, k + n),)] for k, t in enumerate(taps))
    return image


def area(image: Float[Array, "H W ..."], samples: int, xp=jnp) -> Float[Array, "H W ..."]:
    """Second-order pixel-area correction of an image resolved from ``samples`` x ``samples``
    midpoint sub-pixels: the 3-tap stencil [w, 1 - 2 w, w], w = 1 / (24 samples^2)."""
    w = 1.0 / (24.0 * samples * samples)
    return _stencil(image, [w, 1.0 - 2.0 * w, w], xp)


def area_error(image: Float[Array, "H W ..."], samples: int, xp=jnp
               ) -> Float[Array, "H W ..."]:
    """An estimate of what :func:`area` leaves of the pixel's area integral: :func:`area`
    less the same correction from second differences two pixels apart. For a smooth image
    the two corrections agree to the fourth derivative (this overstates the remaining error
    f/1920 - f/288 about 3.5 times); at a kink (a sharp cone edge) the stencil is no
    longer exact, and they part."""
    w = 1.0 / (24.0 * samples * samples)
    return area(image, samples, xp) - _stencil(image, [w / 4, 0.0, 1.0 - w / 2, 0.0, w / 4],
                                               xp)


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
