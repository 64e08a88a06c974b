"""Naive float64 numpy reference for per-vertex lighting (tests only).

Written from ``shared/docs/lighting-reference.md`` sections 1-3, independently of
``difflight/_lighting.py``: one vertex and one light at a time, in plain Python/numpy loops,
so that it reads like the formulas. It exists to be compared with the fast path; it is slow on
purpose and knows nothing about JAX.

Conventions (the reference doc's, plus the choices difflight documents):

* Full cone angles ``theta`` (inner) and ``phi`` (outer) in radians; every model uses the
  half-angles ``theta/2`` (inner) and ``phi/2`` (outer; OpenGL's ``cutoff``) and ``falloff`` as
  its exponent (OpenGL's ``GL_SPOT_EXPONENT``).
* Attenuation ``1 / (a0 + a1 d + a2 d^2)`` in every model. Range: ``d3d9`` gives 0 beyond it;
  ``gltf`` multiplies by the window ``saturate(1 - (d/range)^4)^2``; ``paper`` and ``opengl``
  have no range.
* Spot factors (``rho`` = cosine of the angle between the spot axis and light -> vertex,
  ``ct = cos(theta/2)``, ``cp = cos(phi/2)``):
  ``d3d9``: 1 if ``rho > ct``, 0 if ``rho <= cp``, else ``((rho - cp)/(ct - cp))^F``;
  ``paper``: ``(max(rho - cp, 0)/(ct - cp))^F`` with 0 outside the outer cone even for F = 0;
  ``opengl``: ``rho^F`` if ``rho >= cp`` else 0;
  ``gltf``: ``t^2``, ``t = clip((rho - cp)/max(1e-3, ct - cp), 0, 1)``.
* Colour: ``d3d9``, ``opengl``, ``gltf``:
  ``Ce + Ca*Ga + sum_i (Ca*La_i + Cd*Ld_i*max(N.L_i, 0)) * Atten_i * Spot_i``;
  ``paper``: ``Ce + Ca*Ga + sum_i (La_i + max(N.P_i, 0)*Ld_i*Cd) * Atten_i * Spot_i`` with
  ``P = normalize(Lpos - V)``. Optional Blinn-Phong specular with a local viewer,
  ``Cs*Ls_i*max(N.H_i, 0)^power*Atten_i*Spot_i`` only where ``N.L_i > 0``,
  ``H = normalize(L_i + normalize(eye - V))``. Optional final clamp to [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MODELS = ("d3d9", "paper", "opengl", "gltf")


@dataclass(frozen=True)
class RefDirectional:
    direction: np.ndarray
    diffuse: np.ndarray
    ambient: np.ndarray
    specular: np.ndarray


@dataclass(frozen=True)
class RefPoint:
    position: np.ndarray
    diffuse: np.ndarray
    ambient: np.ndarray
    specular: np.ndarray
    attenuation: np.ndarray
    range: float


@dataclass(frozen=True)
class RefSpot:
    position: np.ndarray
    direction: np.ndarray
    diffuse: np.ndarray
    ambient: np.ndarray
    specular: np.ndarray
    theta: float
    phi: float
    falloff: float
    attenuation: np.ndarray
    range: float


def _f64(x) -> np.ndarray:
    return np.array(x, dtype=np.float64)


def from_difflight(light) -> RefDirectional | RefPoint | RefSpot:
    """Copy the field values of a difflight light into a reference light (by class name, so
    that this module does not import difflight)."""
    kind = type(light).__name__
    common = dict(diffuse=_f64(light.diffuse), ambient=_f64(light.ambient),
                  specular=_f64(light.specular))
    if kind == "DirectionalLight":
        return RefDirectional(direction=_f64(light.direction), **common)
    if kind == "PointLight":
        return RefPoint(position=_f64(light.position), attenuation=_f64(light.attenuation),
                        range=float(light.range), **common)
    if kind == "SpotLight":
        return RefSpot(position=_f64(light.position), direction=_f64(light.direction),
                       theta=float(light.theta), phi=float(light.phi),
                       falloff=float(light.falloff), attenuation=_f64(light.attenuation),
                       range=float(light.range), **common)
    raise TypeError(f"not a light: {kind}")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / math.sqrt(float(np.dot(v, v)))


def reference_spot(rho: float, theta: float, phi: float, falloff: float, model: str) -> float:
    """Spot factor of one vertex (see the module docstring)."""
    ct = math.cos(theta / 2)
    cp = math.cos(phi / 2)
    if model == "d3d9":
        if rho > ct:
            return 1.0
        if rho <= cp:
            return 0.0
        return ((rho - cp) / (ct - cp)) ** falloff
    if model == "paper":
        if rho <= cp:
            return 0.0  # also for falloff = 0 (no 0^0 leak outside the cone)
        return ((rho - cp) / (ct - cp)) ** falloff
    if model == "opengl":
        return rho**falloff if rho >= cp else 0.0
    if model == "gltf":
        t = (rho - cp) / max(1e-3, ct - cp)
        t = min(max(t, 0.0), 1.0)
        return t * t
    raise ValueError(model)


def reference_attenuation(d: float, attenuation: np.ndarray, light_range: float,
                          model: str) -> float:
    """Distance attenuation of one vertex, range rule included."""
    a0, a1, a2 = (float(a) for a in attenuation)
    att = 1.0 / (a0 + a1 * d + a2 * d * d)
    if model == "d3d9":
        return 0.0 if d > light_range else att
    if model == "gltf":
        window = min(max(1.0 - (d / light_range) ** 4, 0.0), 1.0) ** 2
        return att * window
    return att  # paper, opengl: no range


def reference_shade(positions, normals, material: dict, lights, *, model: str = "d3d9",
                    global_ambient=(0.0, 0.0, 0.0), eye=None, saturate: bool = True,
                    specular: bool = False) -> np.ndarray:
    """(V, 3) float64 colours.

    ``material`` is a dict with ``diffuse``, ``ambient``, ``emissive``, ``specular`` ((3,) or
    (V, 3)) and ``power`` (scalar or (V,)); ``lights`` a sequence of Ref* lights.
    """
    if model not in MODELS:
        raise ValueError(model)
    positions = _f64(positions)
    normals = _f64(normals)
    n_vert = positions.shape[0]

    def per_vertex(x, shape):
        return np.broadcast_to(_f64(x), shape)

    cd = per_vertex(material["diffuse"], (n_vert, 3))
    ca = per_vertex(material["ambient"], (n_vert, 3))
    ce = per_vertex(material["emissive"], (n_vert, 3))
    cs = per_vertex(material.get("specular", (0.0, 0.0, 0.0)), (n_vert, 3))
    power = per_vertex(material.get("power", 0.0), (n_vert,))
    ga = _f64(global_ambient)
    out = np.zeros((n_vert, 3))
    for v in range(n_vert):
        pos = positions[v]
        nrm = _unit(normals[v])
        colour = ce[v] + ca[v] * ga
        for light in lights:
            if isinstance(light, RefDirectional):
                to_light = -_unit(light.direction)
                scale = 1.0
            else:
                offset = light.position - pos
                d = math.sqrt(float(np.dot(offset, offset)))
                to_light = offset / d
                scale = reference_attenuation(d, light.attenuation, light.range, model)
                if isinstance(light, RefSpot):
                    rho = float(np.dot(_unit(light.direction), (pos - light.position) / d))
                    scale *= reference_spot(rho, light.theta, light.phi, light.falloff, model)
            n_dot_l = float(np.dot(nrm, to_light))
            lambert = max(n_dot_l, 0.0)
            if model == "paper":
                colour = colour + (light.ambient + lambert * light.diffuse * cd[v]) * scale
            else:
                colour = colour + (ca[v] * light.ambient
                                   + cd[v] * light.diffuse * lambert) * scale
            if specular and n_dot_l > 0:
                half = _unit(to_light + _unit(_f64(eye) - pos))
                n_dot_h = max(float(np.dot(nrm, half)), 0.0)
                colour = colour + cs[v] * light.specular * n_dot_h ** power[v] * scale
        out[v] = np.clip(colour, 0.0, 1.0) if saturate else colour
    return out
