"""What a fit returns: :class:`FitResult` with typed :class:`Identifiability`,
:class:`ImageMetrics` and :class:`Goodness` records, its JSON form
(:meth:`FitResult.to_json`), one flat table row (:meth:`FitResult.row`) and a readable
summary in the user's units (degrees)."""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any

import numpy as np

from ._lights import SpotLight

__all__ = ["FitResult", "FitStatus", "Goodness", "Identifiability", "ImageMetrics",
           "light_json"]


class FitStatus(enum.Enum):
    """How a fit ended; ``message`` tells the user what to do next."""

    CONVERGED = "converged"
    MAX_STEPS = "max_steps"
    NONFINITE = "nonfinite"
    DIVERGED = "diverged"
    UNDETERMINED = "undetermined"
    POOR_FIT = "poor_fit"
    LOCAL_MINIMUM = "local_minimum"
    MODEL_MISMATCH = "model_mismatch"
    INTERRUPTED = "interrupted"

    @property
    def message(self) -> str:
        return {
            "converged": "the solver met its tolerance",
            "max_steps": "the solver stopped at max_steps before meeting its tolerance; raise "
                         "--max-steps, start closer (edit the scene's first guess) or free fewer "
                         "parameters",
            "nonfinite": "the solve produced a non-finite loss or parameter; check the target "
                         "for NaN/inf and start from a first guess that lights the wall",
            "diverged": "the solver failed to reduce the loss (it diverged or stalled); try "
                        "--solver lm, a better first guess or fewer free parameters",
            "undetermined": "the image determines none of the free parameters: check that the "
                            "scene matches the photo (camera, wall, light roughly in place) "
                            "and that the light's cone and penumbra fall on the geometry",
            "poor_fit": "the solver converged but the fit explains less than half of the "
                        "target's variation (R^2 < 0.5): the scene, the light type or the "
                        "model does not match the image",
            "local_minimum": "the fit does not explain the image (far above its noise and "
                             "the model-error floor, with structured residuals); solving "
                             "again from the image's first guess and spread starts found a "
                             "lower but still inconsistent point, kept here: try "
                             "--multistart 16 or a closer first guess in the scene file",
            "model_mismatch": "the fit does not explain the image (far above its noise and "
                              "the model-error floor, with structured residuals), and solving "
                              "again from the image's first guess and spread starts ends no "
                              "better: the scene (camera, geometry, the light's position or "
                              "another held parameter), the light type or the lighting model "
                              "does not match the image; free position and direction, try "
                              "--model all (another model, a second light) or check the scene",
            "interrupted": "interrupted by the user; the result is the best point so far",
        }[self.value]


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """What the image determines, at the solution (see :mod:`difflight._diagnostics`).

    ``rank`` of the Jacobian beyond the known gauges out of ``n_free`` directions;
    ``condition_number`` and ``singular_values`` of the column-scaled Jacobian;
    ``unidentified`` one sentence per undetermined combination; ``undetermined`` the
    parameter names it involves; ``gauges`` the fixed gauge choices; ``at_bound`` free
    parameters that ended at the edge of their range; ``noise_sigma`` the noise level
    estimated from the residuals; ``names`` and ``correlation`` the parameters' correlation
    matrix (NaN rows for undetermined ones); ``covariance`` how the reported standard
    deviations were estimated (``method``: ``"tile sandwich"`` with its ``tile_px`` and
    ``tiles``, or ``"gauss-newton"``, with ``why`` when the sandwich had too few tiles;
    ``pixel_integral_shift``, the estimated shift of each parameter that integrating every
    pixel exactly would make, counted in the covariance; see
    :mod:`difflight._covariance`); ``std_gauss_newton`` the Gauss-Newton sd of each name
    (``None`` where undetermined), for comparison; ``inward`` coefficients at their bound
    where the loss falls moving inside (not a stationary point; :func:`~difflight.fit`
    solves again from inside), ``inward_gain`` per such coefficient the share of the
    residual sum of squares its step inside would remove, to first order (above 1% at a
    fit's end: ``local_minimum``, :func:`difflight._bounds.still_inward`); ``held`` per
    group of held parameters (``light0.position``, ``light0.phi_deg``, ...) the first-order
    drop of ``Goodness.chi2_model`` if it were set free (:mod:`difflight._held`: above 0.3
    for a position or direction, 0.07 for the rest, a converged fit is ``model_mismatch``).
    """

    rank: int
    n_free: int
    condition_number: float
    singular_values: tuple[float, ...]
    unidentified: tuple[str, ...]
    undetermined: tuple[str, ...]
    gauges: tuple[str, ...]
    at_bound: tuple[str, ...]
    noise_sigma: float
    names: tuple[str, ...]
    correlation: np.ndarray = dataclasses.field(repr=False)
    covariance: dict = dataclasses.field(default_factory=lambda: {"method": "gauss-newton"})
    std_gauss_newton: tuple = ()
    inward: tuple[str, ...] = ()
    held: dict = dataclasses.field(default_factory=dict)
    inward_gain: dict = dataclasses.field(default_factory=dict)

    @property
    def held_above(self) -> tuple[str, ...]:
        """The held groups scoring above their line (:func:`difflight._held.line`)."""
        from ._held import line

        return tuple(k for k, v in self.held.items() if v > line(k))

    def to_json(self) -> dict:
        return {"rank": self.rank, "n_free": self.n_free,
                "condition_number": self.condition_number,
                "unidentified": list(self.unidentified),
                "singular_values": list(self.singular_values),
                "noise_sigma": self.noise_sigma, "undetermined": list(self.undetermined),
                "gauges": list(self.gauges), "at_bound": list(self.at_bound),
                "covariance": dict(self.covariance),
                "std_gauss_newton": dict(zip(self.names, self.std_gauss_newton)),
                "inward": list(self.inward), "inward_gain": dict(self.inward_gain),
                "held": dict(self.held)}

    def covariance_line(self) -> str:
        """How the reported standard deviations were estimated, in a few words."""
        c = self.covariance
        shift = ("; counting the shift that integrating each pixel's area would make"
                 if c.get("pixel_integral_shift") else "")
        if c.get("method") == "tile sandwich":
            return (f"1 sd, tile sandwich over {c['tiles']} image tiles of {c['tile_px']} px "
                    f"(robust to correlated residuals; at least the Gauss-Newton sd){shift}")
        return "1 sd, Gauss-Newton (independent pixel noise)" + (
            f": {c['why']}" if c.get("why") else "") + shift

    def correlation_json(self) -> dict:
        return {"names": list(self.names),
                "matrix": [[None if not np.isfinite(x) else float(x) for x in row]
                           for row in np.asarray(self.correlation)]}


@dataclasses.dataclass(frozen=True)
class ImageMetrics:
    """Image errors of the fit: RMSE and PSNR (dB) in linear radiance over the fitted
    pixels, SSIM on the whole sRGB images (its windows need neighbours), mean CIEDE2000 over
    the fitted pixels, and R^2 (the share of the target's variance the fit explains).
    ``per_target`` holds each target's own, for joint fits."""

    rmse: float
    psnr: float
    ssim: float
    delta_e2000: float
    r2: float = math.nan
    per_target: tuple[ImageMetrics, ...] = ()

    def to_json(self) -> dict:
        d = {"rmse": self.rmse, "psnr": self.psnr, "ssim": self.ssim,
             "delta_e2000": self.delta_e2000, "r2": self.r2}
        if self.per_target:
            d["per_target"] = [{k: v for k, v in m.to_json().items() if k != "r2"}
                               for m in self.per_target]
        return d


# A fit is inconsistent with its image above both (Goodness.consistent). Measured on 8-bit
# targets with 1% noise from Cycles and Mitsuba (experiments/results/goodness-check.md):
# right fits reached chi2/dof 2.4 against the noise alone and autocorrelation 0.54.
CHI2_MODEL_MAX = 3.0
AUTOCORR_MAX = 0.6


@dataclasses.dataclass(frozen=True)
class Goodness:
    """How well the fit matches the target *to its noise*, the noise estimated from the
    target alone (:mod:`difflight._noise`), over the fitted channels that the target or the
    fit puts more than 3 noise sd above black (see :func:`difflight._goodness.goodness`);
    the targets of a joint fit pooled.

    ``chi2_red`` ``sum(z^2) / dof`` of the standardised residuals ``z = (fit - target) /
    sd``, ``dof = n - rank`` (about 1 when the residuals are the noise; above it by the
    model error's share, so a nearly noise-free target makes it huge even for the best
    fit); ``autocorr`` their lag-1 spatial autocorrelation ``sum z_i z_j / sqrt(sum z_i^2
    sum z_j^2)`` over horizontal and vertical neighbours ``i, j`` both used, per channel,
    not mean-subtracted (about 0 for noise, towards 1 for a smooth misfit or an offset);
    ``blob_fraction`` the largest connected region (4 neighbours) where ``z`` summed over
    the channels and a 3x3 window is beyond 2 of its noise sd with one sign, as a fraction
    of the pixels used; per target ``noise_sd`` (median over the channels used, linear
    radiance), ``noise_method`` and ``floor_fraction`` (the share of those channels whose
    noise is mostly the quantisation or float-rounding floor); ``chi2_red_per_target`` for
    joint fits. ``chi2_model`` is the reduced chi-square against the noise plus the
    model-error floor, ``sd^2 + (model_error x peak)^2`` (``Target.peak``): what a light
    model is asked to explain. ``consistent`` is False where ``chi2_model > 3`` and
    ``autocorr > 0.6`` (far above the noise and the floor, with structured residuals): the
    fit does not explain the image (a local minimum, or the wrong scene or model), and
    :func:`~difflight.fit` then solves again (``FitOptions.recheck``).
    """

    chi2_red: float
    dof: int
    autocorr: float
    blob_fraction: float
    noise_sd: tuple[float, ...]
    noise_method: tuple[str, ...]
    floor_fraction: tuple[float, ...]
    chi2_red_per_target: tuple[float, ...] = ()
    chi2_model: float = math.nan
    model_error: float = 0.0

    @property
    def consistent(self) -> bool:
        return not (self.chi2_model > CHI2_MODEL_MAX and self.autocorr > AUTOCORR_MAX)

    def to_json(self) -> dict:
        d = {"chi2_red": self.chi2_red, "chi2_model": self.chi2_model,
             "model_error": self.model_error, "consistent": self.consistent,
             "dof": self.dof, "autocorr": self.autocorr,
             "blob_fraction": self.blob_fraction, "noise_sd": list(self.noise_sd),
             "noise_method": list(self.noise_method),
             "floor_fraction": list(self.floor_fraction)}
        if self.chi2_red_per_target:
            d["chi2_red_per_target"] = list(self.chi2_red_per_target)
        return d

    def line(self) -> str:
        """One line for :meth:`FitResult.summary`."""
        sd = ", ".join(f"{s:.3g}" for s in self.noise_sd)
        return (f"  goodness: chi2/dof {self.chi2_red:.3g} against noise sd {sd}, "
                f"{self.chi2_model:.3g} with the {100 * self.model_error:g}% model-error "
                f"floor{'' if self.consistent else ' (inconsistent)'} "
                f"({'; '.join(dict.fromkeys(self.noise_method))}), residual autocorrelation "
                f"{self.autocorr:.2f}, largest residual blob {100 * self.blob_fraction:.1f}% "
                "of the fitted pixels")


def _file_json(info) -> dict | None:
    """How a target file was read (``None`` for an array target): format, bit depth,
    transfer curve, the EXIF orientation applied and the colour space converted from."""
    if info is None:
        return None
    return {"format": info.format, "bit_depth": info.bit_depth, "encoding": info.encoding,
            "orientation": int(getattr(info, "orientation", 1)),
            "colourspace": getattr(info, "colourspace", "sRGB"),
            "colour_source": getattr(info, "colour_source", "default")}


def light_json(light) -> dict:
    """A light as JSON values in the user's units (angles in degrees)."""
    d: dict = {"type": {"SpotLight": "spot", "PointLight": "point",
                        "DirectionalLight": "directional"}[type(light).__name__]}
    for k in ("position", "direction", "diffuse", "ambient"):
        if hasattr(light, k):
            d[k] = [float(x) for x in np.asarray(getattr(light, k))]
    if isinstance(light, SpotLight):
        d["theta_deg"] = math.degrees(float(light.theta))
        d["phi_deg"] = math.degrees(float(light.phi))
        d["falloff"] = float(light.falloff)
    if hasattr(light, "attenuation"):
        d["attenuation"] = [float(x) for x in np.asarray(light.attenuation)]
        r = float(light.range)
        d["range"] = None if math.isinf(r) else r
    return d


def _fmt(x: Any, digits: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}"


@dataclasses.dataclass
class FitResult:
    """Everything a fit reports.

    ``lights`` the fitted lights (difflight light modules, radians); ``light_dicts()`` the
    same in the user's units; ``std`` one dict per light of standard deviations keyed like
    the JSON result (degrees for angles, ``None`` where the data cannot determine the
    parameter); ``identifiability`` and ``metrics`` typed records; ``images`` the fitted
    renders (one per target); ``goodness`` the residuals against the target's own noise
    (``None`` for a non-finite fit); ``options``, ``initial_lights`` and ``scene`` what
    produced it. ``print(result)`` shows :meth:`summary`.
    """

    model: str
    status: FitStatus
    message: str
    iterations: int
    loss_history: list[float]
    time_s: dict[str, float]
    lights: list
    gain: float
    std: list[dict]
    identifiability: Identifiability
    metrics: ImageMetrics | None
    n_residuals: int
    rss: float
    solver: str
    free: tuple[tuple[str, ...], ...]
    goodness: Goodness | None = None
    settings: dict = dataclasses.field(default_factory=dict, repr=False)
    initial_lights: list = dataclasses.field(default_factory=list, repr=False)
    images: list[np.ndarray] = dataclasses.field(default_factory=list, repr=False)
    targets: list = dataclasses.field(default_factory=list, repr=False)
    # the targets' noise estimates (difflight._noise), made by diagnose for the held check
    # and used again by the goodness check; () where none was made
    noise: tuple = dataclasses.field(default=(), repr=False)

    @property
    def converged(self) -> bool:
        return self.status is FitStatus.CONVERGED

    @property
    def gauges(self) -> tuple[str, ...]:
        return self.identifiability.gauges

    @property
    def scene(self) -> str | None:
        """The path of the (first target's) scene file, if it came from one."""
        return self.targets[0].scene.source if self.targets else None

    def light_dicts(self) -> list[dict]:
        """The fitted lights in the user's units (degrees), as in the JSON result."""
        return [light_json(lt) for lt in self.lights]

    def to_json(self, *, timings: bool = True) -> dict:
        """The JSON-ready dictionary of the result (angles in degrees), strict: every NaN or
        infinite number is ``None`` (JSON ``null``) and named under ``"nonfinite"``
        (``"identifiability.condition_number: inf"``). ``timings=False`` leaves out
        ``time_s``, the one part that differs between runs on the same inputs."""
        from ._io import finite_json
        from ._version import __version__

        doc = {
            "version": __version__,
            "model": self.model, "status": self.status.value, "message": self.message,
            "iterations": self.iterations, "solver": self.solver,
            "time_s": {k: round(v, 4) for k, v in self.time_s.items()},
            "lights": self.light_dicts(),
            "std": self.std,
            "exposure_gain": self.gain,
            "identifiability": self.identifiability.to_json(),
            "correlation": self.identifiability.correlation_json(),
            "metrics": {} if self.metrics is None else self.metrics.to_json(),
            "goodness": {} if self.goodness is None else self.goodness.to_json(),
            "loss_history": self.loss_history,
            "free": [list(f) for f in self.free],
            "scene": self.scene,
            "settings": self.settings,
            "initial_lights": [light_json(lt) for lt in self.initial_lights],
            "targets": [t.source for t in self.targets],
            "fitted_pixels": [int(t.mask.sum()) for t in self.targets],
            "clipped_pixels": [t.clipped for t in self.targets],
            "target_files": [_file_json(getattr(t, "info", None)) for t in self.targets],
        }
        if not timings:
            del doc["time_s"]
        return finite_json(doc)

    def row(self, light: int = 0) -> dict:
        """One flat row for experiment tables: status, iterations, times, the light's fitted
        values (degrees) and standard deviations, rank, condition number and image errors."""
        lt = light_json(self.lights[light]) if self.lights else {}
        sd = self.std[light] if self.std else {}
        row: dict = {"model": self.model, "status": self.status.value,
                     "iterations": self.iterations,
                     "solve_s": self.time_s.get("solve"), "total_s": self.time_s.get("total")}
        for key in ("theta_deg", "phi_deg", "falloff"):
            if key in lt:
                row[key] = lt[key]
                row[f"std_{key}"] = sd.get(key)
        for k, a in enumerate(lt.get("attenuation", ())):
            row[f"att{k}"] = a
        m = self.metrics
        row.update(rank=self.identifiability.rank,
                   condition_number=self.identifiability.condition_number,
                   rmse=None if m is None else m.rmse, psnr=None if m is None else m.psnr,
                   r2=None if m is None else m.r2, rss=self.rss, n=self.n_residuals)
        g = self.goodness
        row.update(chi2_red=None if g is None else g.chi2_red,
                   autocorr=None if g is None else g.autocorr,
                   blob_fraction=None if g is None else g.blob_fraction)
        return row

    def summary(self) -> str:
        """A few lines in the user's units: status, each light's values +- standard
        deviation, image errors and what the image cannot determine."""
        t = self.time_s
        lines = [f"{self.model}: {self.status.value} after {self.iterations} iterations"
                 + (f" ({t['solve']:.2f} s solve, {t['compile']:.2f} s compile)"
                    if "solve" in t and "compile" in t else "")]
        for i, (lt, sd) in enumerate(zip(self.light_dicts(), self.std)):
            parts = []
            for key in ("theta_deg", "phi_deg", "falloff"):
                if key in lt:
                    s = sd.get(key, "fixed")
                    parts.append(f"{key} {lt[key]:.4g}" + (
                        "" if key not in sd else " (undetermined)" if s is None else
                        f" +- {s:.2g}"))
            if "attenuation" in lt:
                parts.append("attenuation " + ", ".join(f"{a:.4g}" for a in lt["attenuation"]))
            lines.append(f"  light {i} ({lt['type']}): " + "; ".join(parts))
        if self.std and any(v is not None for sd in self.std for v in sd.values()):
            lines.append("  +- " + self.identifiability.covariance_line())
        m = self.metrics
        if m is not None:
            lines.append(f"  RMSE {_fmt(m.rmse)}, PSNR {m.psnr:.1f} dB, SSIM {m.ssim:.4f}, "
                         f"mean dE2000 {m.delta_e2000:.3f}")
        if self.goodness is not None:
            lines.append(self.goodness.line())
        for u in self.identifiability.unidentified:
            lines.append(f"  undetermined: {u}")
        if self.status is not FitStatus.CONVERGED:
            lines.append(f"  {self.message}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def __repr__(self) -> str:
        return f"FitResult(\n{self.summary()}\n)"
