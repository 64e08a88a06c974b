"""Model selection: fit each lighting model with one and two spot lights, rank by BIC.

``BIC = n ln(RSS / n) + k ln(n)`` with ``k`` the number of *identifiable* parameters (the
Jacobian's rank at the solution), so a parameter the image cannot determine costs nothing and
earns nothing; the smallest model the data supports wins.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp

from ._diagnostics import bic
from ._fit import fit
from ._lighting import MODELS
from ._lights import SpotLight
from ._monitor import Monitor
from ._options import DEFAULT_FREE, FitOptions
from ._params import parse_free
from ._result import FitResult

__all__ = ["Candidate", "Selection", "select_model", "spill_guess"]


def spill_guess(light: SpotLight) -> SpotLight:
    """A second spot for "hot spot plus spill": same place and axis, a wider cone, dimmer."""
    phi = min(float(light.phi) * 1.6, math.radians(170.0))
    return eqx.tree_at(lambda lt: (lt.phi, lt.theta, lt.diffuse), light,
                       (jnp.asarray(phi, light.phi.dtype),
                        jnp.asarray(0.3 * phi, light.theta.dtype), 0.3 * light.diffuse))


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One (model, number of spots) fit of a selection and its score."""

    model: str
    lights: int
    result: FitResult
    n_params: int  # identifiable parameters (the Jacobian's rank)
    bic: float

    @classmethod
    def of(cls, model: str, lights: int, result: FitResult) -> Candidate:
        """A fit scored as :func:`select_model` scores its candidates (also for fits it
        does not make itself): BIC with the identifiable parameters, inf where the fit
        ended non-finite."""
        k = int(result.identifiability.rank)
        score = (bic(result.rss, result.n_residuals, k) if math.isfinite(result.rss)
                 else math.inf)
        return cls(model, lights, result, k, score)

    def row(self) -> dict:
        r = self.result
        return {"model": self.model, "lights": self.lights, "status": r.status.value,
                "rmse": None if r.metrics is None else r.metrics.rmse, "rss": r.rss,
                "n": r.n_residuals, "n_params": self.n_params, "bic": self.bic}


@dataclasses.dataclass(frozen=True)
class Selection:
    """Every candidate of a model selection, best (lowest BIC, then fewest parameters)
    first. ``best`` is the winner's :class:`~difflight.FitResult`."""

    candidates: tuple[Candidate, ...]

    @property
    def best(self) -> FitResult:
        return self.candidates[0].result

    def table(self) -> list[dict]:
        """One row per candidate, best first (the JSON result's ``models``)."""
        return [c.row() for c in self.candidates]

    def get(self, model: str, lights: int = 1) -> Candidate:
        for c in self.candidates:
            if c.model == model and c.lights == lights:
                return c
        raise KeyError(f"no candidate {model!r} with {lights} light(s)")


def select_model(targets, scene, options: FitOptions = FitOptions(), *, models=MODELS,
                 max_lights: int = 2, free=DEFAULT_FREE, monitor: Monitor | None = None
                 ) -> Selection:
    """Fit every (model, number of spots) candidate with ``options`` (its ``model`` is
    replaced by each candidate's) and rank them by BIC.

    The two-spot candidate also frees the second spot's ``diffuse`` (its share of the light).
    Work is shared: the targets are rasterized once and compiled programs are reused (both
    are cached by scene), and each model's two-spot candidate starts from its one-spot fit
    (the fitted spot plus a wider, dimmer spill, :func:`spill_guess`), so its solve refines
    rather than starts over.
    """
    free = parse_free(free)
    monitor = Monitor() if monitor is None else monitor
    first = scene if not isinstance(scene, (list, tuple)) else scene[0]
    spots = [lt for lt in first.lights if isinstance(lt, SpotLight)]
    if not spots:
        raise ValueError("model selection needs a spot light as first guess")
    for m in models:
        if m not in MODELS:
            raise ValueError(f"unknown model {m!r}; expected one of {', '.join(MODELS)}")
    candidates = []
    for model in models:
        start = spots[0]
        for n_lights in range(1, max_lights + 1):
            if n_lights == 1:
                lights, free_per = [start], [free]
            else:
                lights = [start, spill_guess(start)]
                free_per = [free, tuple(dict.fromkeys(free + ("diffuse",)))]
            monitor.stage(f"candidate {model}, {n_lights} spot(s)")
            res = fit(targets, scene, options.replace(model=model), free=free_per,
                      lights=lights, monitor=monitor)
            candidates.append(Candidate.of(model, n_lights, res))
            if res.status.value == "interrupted":
                break
            if n_lights == 1 and res.status.value not in ("nonfinite", "diverged"):
                start = res.lights[0]
        if candidates and candidates[-1].result.status.value == "interrupted":
            break
    candidates.sort(key=lambda c: (c.bic, c.n_params))
    return Selection(tuple(candidates))
