"""Per-point lighting: the D3D9 fixed-function rule, the paper's variant, OpenGL and glTF spots.

One function, :func:`shade_vertices`, evaluates the light sum at a set of points (mesh
vertices for Gouraud shading, interpolated surface points for per-pixel shading). The
formulas are those of ``shared/docs/lighting-reference.md``:

* ``"d3d9"`` -- section 1 (Microsoft, "Mathematics of Lighting", "Attenuation and Spotlight
  Factor"; cross-checked against DXVK's fixed-function shader), Range and saturate included.
* ``"paper"`` -- Su, Chen & Guo (2006), eqs. (2)-(7), with the slips fixed as section 2 of the
  reference lists; each fix is marked ``[paper fix N]`` below.
* ``"opengl"`` -- OpenGL 1.x fixed-function spot ``max(rho, 0)^e`` inside ``cutoff``.
* ``"gltf"`` -- ``KHR_lights_punctual`` spot ``saturate((rho - cos outer) / max(1e-3, cos inner
  - cos outer))^2`` with its smooth range window.

For every model the spot parameters map as: inner half-angle ``theta/2``, outer half-angle
(OpenGL ``cutoff``) ``phi/2``, exponent (OpenGL ``GL_SPOT_EXPONENT``) ``falloff``. Attenuation
is D3D9's ``1/(a0 + a1 d + a2 d^2)`` in every model, so that the models differ only in the
spot factor (the glTF inverse-square law is ``attenuation=(0, 0, 1)``). Parameters a model
ignores (``theta`` and the Range cut in ``opengl``, ``falloff`` in ``gltf``) get zero gradient.

All functions are written so that values *and* gradients stay finite on the whole valid
domain, boundaries included (``rho`` on a cone edge, ``theta == phi``, ``falloff < 1`` at a
zero base, a light in the plane of the surface, a light almost on the surface).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._lights import DirectionalLight, Material, PointLight, SpotLight, as_light_list, domain_rules

__all__ = ["shade_vertices", "spot_factor", "attenuation_factor", "MODELS"]

Model = Literal["d3d9", "paper", "opengl", "gltf"]
MODELS: tuple[str, ...] = ("d3d9", "paper", "opengl", "gltf")

# Squared-length floor for normalisation: keeps |x| and its gradient finite at x = 0.
_TINY2 = 1e-24
# [paper fix 6] Theta == Phi divides by zero in eq. (6); the denominator is floored here.
_PAPER_MIN_DENOM = 1e-6
# glTF KHR_lights_punctual's own floor on cos(inner) - cos(outer).
_GLTF_MIN_DENOM = 1e-3


def _norm(x: Array) -> Array:
    return jnp.sqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), _TINY2))


def _normalize(x: Array) -> Array:
    return x / _norm(x)


def _safe_pow(base: Array, exponent: Array) -> Array:
    """``base ** exponent`` for ``base >= 0`` with finite gradients: 0 where ``base <= 0``.

    The double ``where`` keeps ``log(0)`` and ``0 ** (F - 1)`` (F < 1) out of both the value
    and the gradient. Callers handle ``base == 0`` themselves where ``0 ** 0`` matters.
    """
    positive = base > 0
    safe = jnp.where(positive, base, 1.0)
    return jnp.where(positive, jnp.exp(exponent * jnp.log(safe)), 0.0)


def spot_factor(rho: Array, theta: Array, phi: Array, falloff: Array, model: Model) -> Array:
    """Spot factor for ``rho`` = cosine of the angle between the spot axis and light->point.

    ``theta``, ``phi`` are full cone angles in radians. Returns an array shaped like ``rho``.
    """
    c_theta = jnp.cos(theta / 2)
    c_phi = jnp.cos(phi / 2)
    denom = c_theta - c_phi
    if model == "d3d9":
        # Reference section 1: 1 inside the inner cone, 0 outside the outer cone, else
        # ((rho - cos(Phi/2)) / (cos(Theta/2) - cos(Phi/2)))^Falloff. When theta == phi the
        # ramp branch is never selected; the safe denominator only keeps its gradient finite.
        inside = rho > c_theta
        outside = rho <= c_phi
        t = (rho - c_phi) / jnp.where(denom > 0, denom, 1.0)
        ramp = _safe_pow(jnp.clip(t, 0.0, 1.0), falloff)
        return jnp.where(inside, 1.0, jnp.where(outside, 0.0, ramp))
    if model == "paper":
        # Eq. (6) of the paper: (max(rho - cos(Phi/2), 0) / (cos(Theta/2) - cos(Phi/2)))^F.
        # [paper fix 4] no clamp to 1 inside the inner cone: the paper's intended change.
        # [paper fix 6] outside the outer cone the factor is 0 even for Falloff = 0 (the
        # paper's 0^0 = 1 would leak light outside the cone), and Theta == Phi is guarded by
        # flooring the denominator at _PAPER_MIN_DENOM.
        t = jnp.maximum(rho - c_phi, 0.0) / jnp.maximum(denom, _PAPER_MIN_DENOM)
        return _safe_pow(t, falloff)
    if model == "opengl":
        # OpenGL 1.x: max(rho, 0)^GL_SPOT_EXPONENT if rho >= cos(cutoff), else 0.
        # rho >= cos(phi/2) > 0 inside the cone (phi < pi), so the base is positive there.
        return jnp.where(rho >= c_phi, _safe_pow(rho, falloff), 0.0)
    if model == "gltf":
        t = jnp.clip((rho - c_phi) / jnp.maximum(_GLTF_MIN_DENOM, denom), 0.0, 1.0)
        return t * t
    raise ValueError(f"unknown lighting model {model!r}; expected one of {MODELS}")


def attenuation_factor(distance: Array, attenuation: Array, light_range: Array,
                       model: Model) -> Array:
    """``1 / (a0 + a1 d + a2 d^2)`` with the model's range rule; ``distance`` is (...)."""
    a0, a1, a2 = attenuation[..., 0], attenuation[..., 1], attenuation[..., 2]
    denom = a0 + a1 * distance + a2 * distance * distance
    # Floor only against an exact 0 (a0 = 0 with the light on the surface); the domain check
    # forbids a0 = a1 = a2 = 0.
    att = 1.0 / jnp.maximum(denom, 1e-30)
    if model == "d3d9":
        # D3D9: no light beyond Range.
        return jnp.where(distance > light_range, 0.0, att)
    if model == "gltf":
        # KHR_lights_punctual range window saturate(1 - (d/range)^4)^2 (1 for range = inf).
        ratio = distance / light_range
        window = jnp.clip(1.0 - ratio**4, 0.0, 1.0) ** 2
        return att * window
    # [paper fix 5] the paper has no Range cut-off; OpenGL has none either.
    return att


def _check_domain(light: SpotLight | PointLight | DirectionalLight, model: Model):
    """Guards for traced light values (concrete ones were checked at construction): the
    rules of :data:`difflight._lights.RULES` as one ``eqx.branched_error_if`` per light,
    naming the first broken rule (one conditional in the compiled code rather than one per
    rule; on a GPU each is a synchronisation point)."""
    kind = type(light).__name__
    rules = domain_rules(kind)
    bad = jnp.stack([jnp.any(rule.broken(jnp, *(getattr(light, f) for f in rule.fields)))
                     for rule in rules])
    messages = tuple(f"{kind} {rule.say()}" for rule in rules)
    # The guarded values are the light's arrays: the check runs before any use of them.
    return eqx.branched_error_if(light, jnp.any(bad), jnp.argmax(bad), messages)


def _light_terms(light, positions: Array, normals: Array, model: Model, eye_dir: Array | None,
                 power: Array):
    # eye_dir: (V, 3) or (3,) unit vector from the point to the viewer (None: no specular).
    """Per-point (att*spot, N.L clamped, specular term) for one light, each shaped (V, 1)."""
    if isinstance(light, DirectionalLight):
        to_light = jnp.broadcast_to(-_normalize(light.direction), positions.shape)
        scale = jnp.ones(positions.shape[:-1] + (1,), positions.dtype)
    else:
        offset = light.position - positions
        dist = _norm(offset)
        to_light = offset / dist
        scale = attenuation_factor(dist[..., 0], light.attenuation, light.range, model)[..., None]
        if isinstance(light, SpotLight):
            # rho = dot(normalize(Ldirection), normalize(V - Lpos)).
            rho = -jnp.sum(_normalize(light.direction) * to_light, axis=-1)
            scale = scale * spot_factor(rho, light.theta, light.phi, light.falloff, model)[
                ..., None]
    n_dot_l = jnp.sum(normals * to_light, axis=-1, keepdims=True)
    lambert = jnp.maximum(n_dot_l, 0.0)
    spec = None
    if eye_dir is not None:
        # Blinn-Phong, only where N.L > 0; the viewer vector is the point's own
        # (D3DRS_LOCALVIEWER = TRUE) or the camera's fixed one (FALSE).
        half = _normalize(to_light + eye_dir)
        n_dot_h = jnp.maximum(jnp.sum(normals * half, axis=-1, keepdims=True), 0.0)
        spec = jnp.where(n_dot_l > 0, _safe_pow(n_dot_h, power[..., None]), 0.0)
    return scale, lambert, spec


def shade_vertices(
    positions: Float[ArrayLike, "V 3"],
    normals: Float[ArrayLike, "V 3"],
    material: Material,
    lights,
    *,
    model: Model = "d3d9",
    global_ambient: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
    eye: Float[ArrayLike, "3"] | None = None,
    saturate: bool = True,
    specular: bool = False,
    check_domain: bool = True,
    normalize_normals: bool = True,
    local_viewer: bool = True,
    view_direction: Float[ArrayLike, "3"] | None = None,
) -> Float[Array, "V 3"]:
    """Light points (vertices or surface samples) with one or several lights.

    Arguments:
        positions: (V, 3) world-space points.
        normals: (V, 3) world-space normals (normalised here).
        material: a :class:`Material`; its colours are (3,) or (V, 3).
        lights: a light or a sequence of lights of mixed types; their contributions sum.
        model: ``"d3d9"``, ``"paper"``, ``"opengl"`` or ``"gltf"`` (see the module docstring).
        global_ambient: (3,) ``D3DRS_AMBIENT`` in linear RGB.
        eye: (3,) camera position; required when ``specular=True`` with ``local_viewer``.
        saturate: clamp the result to [0, 1] per channel (D3D9's final saturate, which the
            hardware applies to vertex colour outputs of every model): the diffuse part
            (emissive, ambient and diffuse terms) and the specular part are clamped
            separately, then their sum, ``saturate(saturate(D) + saturate(S))``, as D3D9
            outputs them in two colour registers. ``False`` returns the unclamped linear sum
            ``D + S``, for HDR work.
        specular: add the Blinn-Phong term ``Cs * sum Ls (N.H)^P Atten Spot``.
        normalize_normals: ``D3DRS_NORMALIZENORMALS``. ``False`` uses the normals as given
            (D3D9's default; lengths other than 1 then scale N.L and N.H).
        local_viewer: ``D3DRS_LOCALVIEWER``. ``True`` (D3D9's default): the half vector uses
            the direction from each point to ``eye``; ``False``: the fixed direction
            ``-view_direction`` (a viewer infinitely far away).
        view_direction: (3,) the camera's unit forward axis; required when ``specular=True``
            and ``local_viewer=False``.
        check_domain: inside a trace, raise (``eqx.error_if``) on out-of-domain light values
            (theta > phi, negative attenuation, ...). ``False`` skips the guards: such values
            then give NaN or meaningless colours, never an error. The fitter turns them off
            (its parameter transforms keep lights in the domain, and a NaN trial step is
            simply rejected); so does any code that wants a persistent compilation cache
            entry, since the guards are host callbacks on some backends.

    Returns:
        (V, 3) linear RGB colours.
    """
    if model not in MODELS:
        raise ValueError(f"unknown lighting model {model!r}; expected one of {', '.join(MODELS)}")
    light_list = as_light_list(lights)
    positions = jnp.asarray(positions)
    if not jnp.issubdtype(positions.dtype, jnp.floating):
        positions = positions.astype(jnp.result_type(float))
    normals = jnp.asarray(normals, positions.dtype)
    if positions.ndim != 2 or positions.shape[-1] != 3:
        raise ValueError(f"positions must have shape (V, 3), got {positions.shape}")
    if normals.shape != positions.shape:
        raise ValueError(f"normals must have the shape of positions {positions.shape}, "
                         f"got {normals.shape}")
    eye_dir = None
    if specular and local_viewer:
        if eye is None:
            raise ValueError("specular=True needs the eye position (eye=...)")
        eye_dir = _normalize(jnp.asarray(eye, positions.dtype) - positions)
    elif specular:
        if view_direction is None:
            raise ValueError("specular=True with local_viewer=False needs the camera's "
                             "forward axis (view_direction=...)")
        eye_dir = -_normalize(jnp.asarray(view_direction, positions.dtype))
    if normalize_normals:
        normals = _normalize(normals)
    ga = jnp.asarray(global_ambient, positions.dtype)
    power = jnp.broadcast_to(material.power, positions.shape[:-1])

    colour = material.emissive + material.ambient * ga
    colour = jnp.broadcast_to(colour, positions.shape)
    highlight = jnp.zeros_like(colour)
    for light in light_list:
        if check_domain:
            light = _check_domain(light, model)
        scale, lambert, spec = _light_terms(light, positions, normals, model, eye_dir, power)
        if model == "paper":
            # Eq. (7), [paper fix 1]: P = normalize(Lpos - V) (the paper writes V - Lpos).
            # [paper fix 2]: the light's ambient is not multiplied by the material ambient.
            # [paper fix 3]: attenuation and spot scale only this light's own terms, never
            # the emissive and global-ambient terms.
            colour = colour + (light.ambient + lambert * light.diffuse * material.diffuse) * scale
        else:
            colour = colour + (material.ambient * light.ambient
                               + material.diffuse * light.diffuse * lambert) * scale
        if spec is not None:
            highlight = highlight + material.specular * light.specular * spec * scale
    if saturate:  # the diffuse and specular colour registers, then their sum
        return jnp.clip(jnp.clip(colour, 0.0, 1.0) + jnp.clip(highlight, 0.0, 1.0), 0.0, 1.0)
    return colour + highlight


shade_vertices = eqx.filter_jit(shade_vertices)
