"""Model selection: fit each lighting model with one and two spot lights, rank by BIC.

``BIC = n ln(RSS / n) + k ln(n)`` with ``k`` the number of *identifiable* parameters (the
Jacobian's rank at the solution), so a parameter the image cannot determine costs nothing and
earns nothing; the smallest model the data supports wins.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp

from ._diagnostics import bic
from ._fit import FitResult, fit
from ._lighting import MODELS
from ._lights import SpotLight
from ._params import parse_free

__all__ = ["select_model", "spill_guess"]


def spill_guess(light: SpotLight) -> SpotLight:
    """A second spot for "hot spot plus spill": same place and axis, a wider cone, dimmer."""
    phi = min(float(light.phi) * 1.6, math.radians(170.0))
    return eqx.tree_at(lambda lt: (lt.phi, lt.theta, lt.diffuse), light,
                       (jnp.asarray(phi, light.phi.dtype),
                        jnp.asarray(0.3 * phi, light.theta.dtype), 0.3 * light.diffuse))


def select_model(targets, scene, *, models=MODELS, max_lights: int = 2,
                 free=("theta", "phi", "falloff", "attenuation"), **kwargs
                 ) -> tuple[FitResult, list[dict]]:
    """Fit every (model, number of spots) candidate; return (best result, table best first).

    Each table row: model, lights, status, rmse, rss, n, n_params (identifiable), bic.
    The two-spot candidate also frees the second spot's ``diffuse`` (its share of the light).
    """
    free = parse_free(free)
    first = scene if not isinstance(scene, (list, tuple)) else scene[0]
    spots = [lt for lt in first.lights if isinstance(lt, SpotLight)]
    if not spots:
        raise ValueError("model selection needs a spot light as first guess")
    rows, results = [], []
    for model in models:
        for n_lights in range(1, max_lights + 1):
            if n_lights == 1:
                lights, free_per = [spots[0]], [free]
            else:
                lights = [spots[0], spill_guess(spots[0])]
                free_per = [free, tuple(dict.fromkeys(free + ("diffuse",)))]
            res = fit(targets, scene, model=model, free=free_per, lights=lights, **kwargs)
            k = int(res.identifiability["rank"])
            score = bic(res.rss, res.n_residuals, k) if math.isfinite(res.rss) else math.inf
            rows.append({"model": model, "lights": n_lights, "status": res.status.value,
                         "rmse": res.metrics.get("rmse"), "rss": res.rss, "n": res.n_residuals,
                         "n_params": k, "bic": score})
            results.append(res)
    order = sorted(range(len(rows)), key=lambda i: (rows[i]["bic"], rows[i]["n_params"]))
    return results[order[0]], [rows[i] for i in order]
