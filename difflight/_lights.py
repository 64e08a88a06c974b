"""Light and material types (Direct3D 9 ``D3DLIGHT9`` / ``D3DMATERIAL9``).

All vectors are in world space (right-handed). Angles are radians and are *full* cone
angles, as in D3D9: ``theta`` is the inner cone, ``phi`` the outer cone, ``0 <= theta <= phi
< pi``. Colours are linear RGB. Every field is a JAX array so lights can be differentiated,
``vmap``-ed and passed through ``jit``; the checks in ``__check_init__`` run only on concrete
values (inside a trace the lighting code guards the domain with ``eqx.error_if``).

Fields may carry leading batch dimensions (for ``vmap``); the trailing shape is what the
annotations give.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

__all__ = ["DirectionalLight", "PointLight", "SpotLight", "Material", "Light", "as_light_list"]


def _vec(x: ArrayLike, name: str, size: int = 3) -> Array:
    a = jnp.asarray(x, dtype=jnp.result_type(float))
    if a.ndim == 0 and size == 1:
        return a
    if a.shape[-1:] != (size,):
        raise ValueError(f"{name} must have trailing shape ({size},), got shape {a.shape}")
    return a


def _scalar(x: ArrayLike, name: str) -> Array:
    a = jnp.asarray(x, dtype=jnp.result_type(float))
    return a


def _concrete(*xs) -> list[np.ndarray] | None:
    """The values as numpy arrays, or None when any is a tracer (inside jit/vmap/grad)."""
    if any(isinstance(x, jax.core.Tracer) for x in xs):
        return None
    return [np.asarray(x) for x in xs]


def _check_direction(direction: Array, kind: str) -> None:
    vals = _concrete(direction)
    if vals is None:
        return
    (d,) = vals
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{kind} direction must be finite, got {d.tolist()}")
    if np.any(np.linalg.norm(d, axis=-1) < 1e-12):
        raise ValueError(f"{kind} direction has zero length: {d.tolist()}")


def _check_colours(kind: str, **colours: Array) -> None:
    for name, c in colours.items():
        vals = _concrete(c)
        if vals is not None and not np.all(np.isfinite(vals[0])):
            raise ValueError(f"{kind} {name} must be finite, got {vals[0].tolist()}")


def _check_attenuation(attenuation: Array, light_range: Array, kind: str) -> None:
    vals = _concrete(attenuation, light_range)
    if vals is None:
        return
    a, r = vals
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"{kind} attenuation must be finite and >= 0, got {a.tolist()}")
    if np.any(np.all(a == 0, axis=-1)):
        raise ValueError(
            f"{kind} attenuation (a0, a1, a2) must not all be zero (D3D9 requires at least one "
            "nonzero term); use (1, 0, 0) for no attenuation"
        )
    if np.any(np.isnan(r)) or np.any(r <= 0):
        raise ValueError(f"{kind} range must be > 0 (or inf), got {r.tolist()}")


class DirectionalLight(eqx.Module):
    """A light at infinity shining along ``direction`` (``D3DLIGHT_DIRECTIONAL``).

    Fields: ``direction`` (3,) world-space direction the light travels (need not be unit),
    ``diffuse``, ``ambient``, ``specular`` (3,) linear RGB.
    """

    direction: Float[Array, "3"]
    diffuse: Float[Array, "3"]
    ambient: Float[Array, "3"]
    specular: Float[Array, "3"]

    def __init__(self, direction, diffuse=(1.0, 1.0, 1.0), ambient=(0.0, 0.0, 0.0),
                 specular=(1.0, 1.0, 1.0)):
        self.direction = _vec(direction, "DirectionalLight.direction")
        self.diffuse = _vec(diffuse, "DirectionalLight.diffuse")
        self.ambient = _vec(ambient, "DirectionalLight.ambient")
        self.specular = _vec(specular, "DirectionalLight.specular")

    def __check_init__(self):
        _check_direction(self.direction, "DirectionalLight")
        _check_colours("DirectionalLight", diffuse=self.diffuse, ambient=self.ambient,
                       specular=self.specular)


class PointLight(eqx.Module):
    """An omnidirectional light at ``position`` (``D3DLIGHT_POINT``).

    ``attenuation`` is (a0, a1, a2) with ``Atten = 1 / (a0 + a1 d + a2 d^2)``; they must be
    >= 0 and not all zero. ``range`` is the D3D9 Range cut-off (world units, default inf).
    """

    position: Float[Array, "3"]
    diffuse: Float[Array, "3"]
    ambient: Float[Array, "3"]
    specular: Float[Array, "3"]
    attenuation: Float[Array, "3"]
    range: Float[Array, ""]

    def __init__(self, position, diffuse=(1.0, 1.0, 1.0), ambient=(0.0, 0.0, 0.0),
                 attenuation=(1.0, 0.0, 0.0), range=math.inf, specular=(1.0, 1.0, 1.0)):
        self.position = _vec(position, "PointLight.position")
        self.diffuse = _vec(diffuse, "PointLight.diffuse")
        self.ambient = _vec(ambient, "PointLight.ambient")
        self.specular = _vec(specular, "PointLight.specular")
        self.attenuation = _vec(attenuation, "PointLight.attenuation")
        self.range = _scalar(range, "PointLight.range")

    def __check_init__(self):
        _check_colours("PointLight", position=self.position, diffuse=self.diffuse,
                       ambient=self.ambient, specular=self.specular)
        _check_attenuation(self.attenuation, self.range, "PointLight")


class SpotLight(eqx.Module):
    """A cone light at ``position`` shining along ``direction`` (``D3DLIGHT_SPOT``).

    ``theta`` and ``phi`` are the *full* inner and outer cone angles in radians,
    ``0 <= theta <= phi < pi``; ``falloff`` >= 0 is the exponent of the penumbra ramp
    (typically 1). ``attenuation`` and ``range`` as for :class:`PointLight`.
    """

    position: Float[Array, "3"]
    direction: Float[Array, "3"]
    diffuse: Float[Array, "3"]
    ambient: Float[Array, "3"]
    specular: Float[Array, "3"]
    theta: Float[Array, ""]
    phi: Float[Array, ""]
    falloff: Float[Array, ""]
    attenuation: Float[Array, "3"]
    range: Float[Array, ""]

    def __init__(self, position, direction, diffuse=(1.0, 1.0, 1.0), ambient=(0.0, 0.0, 0.0),
                 theta=math.radians(20.0), phi=math.radians(40.0), falloff=1.0,
                 attenuation=(1.0, 0.0, 0.0), range=math.inf, specular=(1.0, 1.0, 1.0)):
        self.position = _vec(position, "SpotLight.position")
        self.direction = _vec(direction, "SpotLight.direction")
        self.diffuse = _vec(diffuse, "SpotLight.diffuse")
        self.ambient = _vec(ambient, "SpotLight.ambient")
        self.specular = _vec(specular, "SpotLight.specular")
        self.theta = _scalar(theta, "SpotLight.theta")
        self.phi = _scalar(phi, "SpotLight.phi")
        self.falloff = _scalar(falloff, "SpotLight.falloff")
        self.attenuation = _vec(attenuation, "SpotLight.attenuation")
        self.range = _scalar(range, "SpotLight.range")

    def __check_init__(self):
        _check_direction(self.direction, "SpotLight")
        _check_colours("SpotLight", position=self.position, diffuse=self.diffuse,
                       ambient=self.ambient, specular=self.specular)
        _check_attenuation(self.attenuation, self.range, "SpotLight")
        vals = _concrete(self.theta, self.phi, self.falloff)
        if vals is None:
            return
        theta, phi, falloff = vals
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(phi))):
            raise ValueError("SpotLight theta and phi must be finite")
        if np.any(theta < 0) or np.any(phi >= math.pi):
            raise ValueError(
                f"SpotLight cone angles must satisfy 0 <= theta <= phi < pi (radians), got "
                f"theta={np.degrees(theta).tolist()} deg, phi={np.degrees(phi).tolist()} deg"
            )
        if np.any(theta > phi):
            raise ValueError(
                f"SpotLight theta (inner cone, {np.degrees(theta).tolist()} deg) must not exceed "
                f"phi (outer cone, {np.degrees(phi).tolist()} deg)"
            )
        if not np.all(np.isfinite(falloff)) or np.any(falloff < 0):
            raise ValueError(f"SpotLight falloff must be finite and >= 0, got {falloff.tolist()}")


Light = DirectionalLight | PointLight | SpotLight


class Material(eqx.Module):
    """Surface material (``D3DMATERIAL9``): linear RGB reflectances and Blinn-Phong power.

    Fields broadcast against vertices: each colour is (3,) for one material or (V, 3) for one
    per vertex. D3D9 defaults: ambient, emissive and specular black, power 0.
    """

    diffuse: Float[Array, "*V 3"]
    ambient: Float[Array, "*V 3"]
    emissive: Float[Array, "*V 3"]
    specular: Float[Array, "*V 3"]
    power: Float[Array, "*V"]

    def __init__(self, diffuse=(1.0, 1.0, 1.0), ambient=(0.0, 0.0, 0.0),
                 emissive=(0.0, 0.0, 0.0), specular=(0.0, 0.0, 0.0), power=0.0):
        self.diffuse = _vec(diffuse, "Material.diffuse")
        self.ambient = _vec(ambient, "Material.ambient")
        self.emissive = _vec(emissive, "Material.emissive")
        self.specular = _vec(specular, "Material.specular")
        self.power = _scalar(power, "Material.power")

    def __check_init__(self):
        _check_colours("Material", diffuse=self.diffuse, ambient=self.ambient,
                       emissive=self.emissive, specular=self.specular)
        vals = _concrete(self.power)
        if vals is not None and (not np.all(np.isfinite(vals[0])) or np.any(vals[0] < 0)):
            raise ValueError(f"Material power must be finite and >= 0, got {vals[0].tolist()}")


def as_light_list(lights) -> list[Light]:
    """Accept one light or a sequence of lights; return a list, checking the types."""
    if isinstance(lights, (DirectionalLight, PointLight, SpotLight)):
        return [lights]
    try:
        out = list(lights)
    except TypeError:
        raise TypeError(
            f"lights must be a DirectionalLight, PointLight, SpotLight or a sequence of them, "
            f"got {type(lights).__name__}"
        ) from None
    for i, light in enumerate(out):
        if not isinstance(light, (DirectionalLight, PointLight, SpotLight)):
            raise TypeError(f"lights[{i}] is a {type(light).__name__}, not a light")
    return out
