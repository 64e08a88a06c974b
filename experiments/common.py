"""Pieces shared by the experiment scripts."""

from __future__ import annotations

import os
import platform

import numpy as np

from difflight._io import linear_to_srgb, srgb_to_linear

# (black, white) censoring levels of an 8-bit sRGB image, linear: code 0 means "below half a
# code step", code 255 "at least 1".
EIGHT_BIT = (float(srgb_to_linear(np.asarray(0.5 / 255))), 1.0)


def photo(image: np.ndarray, rng: np.random.Generator, noise: float = 0.01) -> np.ndarray:
    """As a photo arrives: + Gaussian noise (sigma = noise x peak), clip, sRGB 8-bit, decode."""
    noisy = image + rng.normal(0.0, noise * float(image.max()), image.shape)
    codes = np.round(linear_to_srgb(np.clip(noisy, 0.0, 1.0)) * 255.0) / 255.0
    return srgb_to_linear(codes).astype(np.float32)


def machine() -> str:
    import jax

    return (f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
            f"({jax.default_backend()})")
