"""Blending stage: SoftRas aggregation of fragment colours and the background colour.

``image = sum_k weights_k * colour_k + background_weight * background`` (reference section 5;
the weights come from :func:`~difflight.rasterize`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._raster_plan import Fragments

__all__ = ["blend"]


def blend(fragments: Fragments, colours: Float[Array, "H W K 3"],
          background: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0)) -> Float[Array, "H W 3"]:
    """Aggregate per-slot colours into an (H, W, 3) linear-radiance image."""
    bg = jnp.asarray(background, colours.dtype)
    return (jnp.einsum("hwk,hwkc->hwc", fragments.weights, colours)
            + fragments.background[..., None] * bg)
