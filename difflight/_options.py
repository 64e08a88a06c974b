"""How a fit runs: :class:`FitOptions`, one record validated once.

Every setting that shapes a fit, other than what is fitted (``free``), the first guess
(``lights``) and how progress is reported (``monitor``), lives here with its one default;
:func:`~difflight.fit`, :func:`~difflight.fit_batch`, :func:`~difflight.select_model` and the
command line all take it (the CLI's defaults are read from ``FitOptions()``).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import equinox as eqx
import numpy as np

from ._colour import COLOURSPACES
from ._lighting import MODELS
from ._shading import SHADINGS

__all__ = ["DEFAULT_FREE", "FitOptions", "SOLVERS"]

SOLVERS: tuple[str, ...] = ("lm", "gn", "dogleg", "bfgs", "adam")
DEFAULT_FREE: tuple[str, ...] = ("theta", "phi", "falloff", "attenuation")


def _number(name: str, value: Any, lo: float, hi: float = math.inf, *, open_lo=False) -> None:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if ok:
        v = float(value)
        ok = math.isfinite(v) and (v > lo if open_lo else v >= lo) and v <= hi
    if not ok:
        bound = f"> {lo:g}" if open_lo else f">= {lo:g}"
        raise ValueError(f"FitOptions.{name} must be a finite number {bound}"
                         + ("" if math.isinf(hi) else f" and <= {hi:g}") + f", got {value!r}")


def _integer(name: str, value: Any, lo: int, hi: int) -> None:
    if (not isinstance(value, (int, np.integer)) or isinstance(value, bool)
            or not lo <= int(value) <= hi):
        raise ValueError(f"FitOptions.{name} must be an integer in [{lo}, {hi}], got {value!r}")


class FitOptions(eqx.Module):
    """The settings of a fit (all optional; each has one default, used by the CLI too).

    Attributes:
        model: lighting model, one of ``d3d9``, ``paper``, ``opengl``, ``gltf``.
        solver: ``lm`` (optimistix LevenbergMarquardt), ``gn`` (GaussNewton), ``dogleg``,
            ``bfgs`` or ``adam`` (optax; a baseline).
        shading: ``vertex`` (Gouraud) or ``pixel``; ``None``: the scene's.
        mask: ``"auto"`` (covered, unclipped pixels; code-0 channels censored), ``"none"``
            (every pixel), a mask image path or an (H, W) array (non-zero = fit).
        init: ``"auto"``: the first guess of the cone (theta, phi, falloff, and the axis
            when ``direction`` is free) and of the brightness read from the target on the
            known geometry, kept only where it fits better than the scene's light (see
            :mod:`difflight._init`); ``"scene"``: the scene's (or ``lights``) as given. The
            light's type and position always come from the scene.
        max_steps: iteration limit of each solve stage.
        rtol, atol: optimistix's step tolerances.
        ftol: stop when the loss fell by less than this fraction over the last 5 accepted
            steps; ``None``: 1e-6 in float32, 1e-10 in float64.
        exposure: also fit an exposure gain (a nuisance parameter).
        multistart: number of starts (the first guess plus perturbed ones); the lowest
            final loss wins. :func:`~difflight.fit_batch` allows only 1.
        seed: seed of the perturbed starts.
        learning_rate: Adam's step (in units of one image change per step).
        saturate: clamp the lit colour at 1 as D3D9 does; ``None``: the scene's.
        levels: ``(black, white)`` censoring levels of array targets (linear); image files
            know their own (code 0 and the top code).
        colourspace: the colour space of the target image files, overriding what they say
            (one of ``srgb``, ``display-p3``, ``adobe-rgb``, ``prophoto``, ``rec2020``, or
            ``linear-`` one of them); ``None``: each file's own (ICC profile, PNG chunks,
            EXR chromaticities; untagged PNG/JPEG are sRGB). See
            :func:`~difflight.read_image`.
        vectorize: :func:`~difflight.fit_batch` only: ``True`` one vmapped solve, ``False``
            one fit after another, ``None`` vmapped on an accelerator and not on the CPU.
        model_error: what a light model is asked to explain, as an RMSE in units of the
            target's peak (0.01: 1%): the floor added to the noise when a fit is checked
            against the image, and model selection's BIC floor.
        recheck: a converged fit far above the image's noise and model-error floor, with
            structured residuals, is solved again from the image's first guess and spread
            starts, and ends ``local_minimum`` or ``model_mismatch`` if still inconsistent
            (see :func:`difflight._fit.fit`), and one whose cone angles integrating each
            pixel would move by more than 0.2 degrees is solved again with 2x2 sub-pixels
            (:mod:`difflight._refine`); ``False`` reports the solve as it ends.
        covariance: how the reported standard deviations are estimated: ``"robust"``
            (default) the tile sandwich, robust to spatially correlated residuals and model
            mismatch, each sd at least the Gauss-Newton one; ``"gauss-newton"`` the classic
            ``s^2 (J^T J)^+``, right only for independent pixel noise (see
            :mod:`difflight._covariance`).
        covariance_tile: the sandwich's tile side in pixels; ``None``: 1/16 of the image's
            side, at least 8, smaller on small images.
        normal_equations: solve Gouraud-shaded fits through the normal equations in vertex
            space (:mod:`difflight._normal`: no pixels x parameters Jacobian per step);
            ``False``: through the pixel residuals' Jacobian, as the censored stage, pixel
            shading and meshes finer than about one vertex per two pixels always do (the
            result's ``settings["normal_equations"]`` says which ran). Both give the same
            steps up to float rounding.
    """

    model: str = "d3d9"
    solver: str = "lm"
    shading: str | None = None
    mask: Any = "auto"
    init: str = "auto"
    max_steps: int = 200
    rtol: float = 1e-6
    atol: float = 1e-9
    ftol: float | None = None
    exposure: bool = False
    multistart: int = 1
    seed: int = 0
    learning_rate: float = 0.05
    saturate: bool | None = None
    levels: tuple[float, float] | None = None
    colourspace: str | None = None
    vectorize: bool | None = None
    model_error: float = 0.01
    recheck: bool = True
    covariance: str = "robust"
    covariance_tile: int | None = None
    normal_equations: bool = True

    def __check_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r}; expected one of "
                             f"{', '.join(MODELS)}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; expected one of "
                             f"{', '.join(SOLVERS)}")
        if self.shading is not None and self.shading not in SHADINGS:
            raise ValueError(f"unknown shading {self.shading!r}; expected 'vertex' or 'pixel'")
        if self.init not in ("auto", "scene"):
            raise ValueError(f"unknown init {self.init!r}; expected 'auto' or 'scene'")
        mask = self.mask
        if isinstance(mask, str) and mask not in ("auto", "none") and not mask.strip():
            raise ValueError("FitOptions.mask: an empty path; give 'auto', 'none', a mask "
                             "image path or an (H, W) array")
        if not isinstance(mask, (str, os.PathLike, np.ndarray)) and not hasattr(mask, "shape"):
            raise ValueError(f"FitOptions.mask must be 'auto', 'none', a path or an (H, W) "
                             f"array, got {type(mask).__name__}")
        if hasattr(mask, "shape") and len(mask.shape) != 2:
            raise ValueError(f"FitOptions.mask array must be (H, W), got {tuple(mask.shape)}")
        _integer("max_steps", self.max_steps, 1, 10**9)
        _integer("multistart", self.multistart, 1, 10**6)
        _integer("seed", self.seed, 0, 2**63 - 1)
        _number("model_error", self.model_error, 0.0, 1.0)
        if not isinstance(self.recheck, bool):
            raise ValueError(f"FitOptions.recheck must be True or False, got {self.recheck!r}")
        if self.covariance not in ("robust", "gauss-newton"):
            raise ValueError(f"unknown covariance {self.covariance!r}; expected 'robust' or "
                             "'gauss-newton'")
        if self.covariance_tile is not None:
            _integer("covariance_tile", self.covariance_tile, 1, 10**6)
        _number("rtol", self.rtol, 0.0)
        _number("atol", self.atol, 0.0)
        if self.ftol is not None:
            _number("ftol", self.ftol, 0.0, 1.0)
        _number("learning_rate", self.learning_rate, 0.0, open_lo=True)
        for name in ("exposure", "normal_equations"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"FitOptions.{name} must be True or False")
        for name in ("saturate", "vectorize"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name),
                                                                  (bool, np.bool_)):
                raise ValueError(f"FitOptions.{name} must be True, False or None")
        if self.colourspace is not None and self.colourspace not in COLOURSPACES:
            raise ValueError(f"unknown colourspace {self.colourspace!r}; expected one of "
                             f"{', '.join(COLOURSPACES)}")
        if self.levels is not None:
            try:
                black, white = (float(x) for x in self.levels)
            except (TypeError, ValueError):
                raise ValueError("FitOptions.levels must be (black, white)") from None
            if not (math.isfinite(black) and math.isfinite(white) and black < white):
                raise ValueError(f"FitOptions.levels must be finite with black < white, got "
                                 f"{self.levels!r}")

    def ftol_for(self, dtype) -> float:
        """``ftol``, or its default for parameters of ``dtype``: a few float32 ulps of the
        loss, or tighter in float64."""
        if self.ftol is not None:
            return float(self.ftol)
        return 1e-6 if np.dtype(dtype) == np.float32 else 1e-10

    def replace(self, **changes) -> FitOptions:
        """A copy with some settings changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def settings(self) -> dict:
        """The options as JSON-ready values (an array mask is written as ``"<array>"``)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "mask" and not isinstance(v, str):
                v = os.fspath(v) if isinstance(v, os.PathLike) else "<array>"
            elif f.name == "levels" and v is not None:
                v = [float(x) for x in v]
            elif isinstance(v, (np.bool_, np.integer, np.floating)):
                v = v.item()
            out[f.name] = v
        return out
