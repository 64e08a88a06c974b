"""Light and material types (Direct3D 9 ``D3DLIGHT9`` / ``D3DMATERIAL9``).

All vectors are in world space (right-handed). Angles are radians and are *full* cone
angles, as in D3D9: ``theta`` is the inner cone, ``phi`` the outer cone, ``0 <= theta <= phi
< pi``. Colours are linear RGB. Every field is a JAX array so lights can be differentiated,
``vmap``-ed and passed through ``jit``. The parameter domains are defined once, in
:data:`RULES`: ``__check_init__`` checks them on concrete values, the lighting code inside a
trace (``eqx.error_if``), and the scene-file reader in the file's own names and units.

Fields may carry leading batch dimensions (for ``vmap``); the trailing shape is what the
annotations give.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._arrays import device_array

__all__ = ["DirectionalLight", "PointLight", "SpotLight", "Material", "Light", "as_light_list"]


def _float_array(x: ArrayLike) -> Array:
    return device_array(x, jnp.result_type(float))  # a host value: no compiled conversion


def _vec(x: ArrayLike, name: str, size: int = 3) -> Array:
    a = _float_array(x)
    if a.ndim == 0 and size == 1:
        return a
    if a.shape[-1:] != (size,):
        raise ValueError(f"{name} must have trailing shape ({size},), got shape {a.shape}")
    return a


def _scalar(x: ArrayLike, name: str) -> Array:
    return _float_array(x)


def _concrete(*xs) -> list[np.ndarray] | None:
    """The values as numpy arrays, or None when any is a tracer (inside jit/vmap/grad)."""
    if any(isinstance(x, jax.core.Tracer) for x in xs):
        return None
    return [np.asarray(x) for x in xs]


# ----------------------------------------------------------------------------------------
# The parameter domains: one definition, used by the constructors below (concrete values),
# by the lighting code inside a trace (difflight._lighting) and by the scene-file reader
# (difflight._scene_file, which names the keys as the file does).
# ----------------------------------------------------------------------------------------


class Rule(NamedTuple):
    """One domain rule of a light or material parameter.

    ``broken(xp, *values)``: True where the values of ``fields`` break the rule (per
    element; ``xp`` is ``numpy`` for concrete values, ``jax.numpy`` inside a trace).
    ``message``: the rule in one line, as a template (see :meth:`say`).
    """

    fields: tuple[str, ...]
    broken: Callable[..., Any]
    message: str

    def say(self, name: Callable[[str], str] = str, value: Callable[[str], str] | None = None,
            pi: str = "pi") -> str:
        """The message: ``{x}`` is field ``x`` as ``name`` calls it, ``{pi}`` half a turn as
        ``pi`` writes it; the values, as ``value`` writes them, go in ``{got}`` (", got v")
        and ``{x_got}`` (" (v)"). ``value=None`` (no values, inside a trace) leaves both
        empty."""
        fields = self.fields

        class Words(dict):
            def __missing__(self, key: str) -> str:
                if key == "pi":
                    return pi
                if key == "got":
                    return "" if value is None else ", got " + ", ".join(map(value, fields))
                if key.endswith("_got"):
                    return "" if value is None else f" ({value(key[:-4])})"
                return name(key)

        return self.message.format_map(Words())


def _not_finite(xp, x):
    return ~xp.isfinite(x)


def _finite(field: str) -> Rule:
    return Rule((field,), _not_finite, "{" + field + "} must be finite{got}")


_CONE = " (a cone needs 0 <= {theta} <= {phi} < {pi})"

# Each parameter's rules, checked in this order (a parameter's own rules first, then, for
# phi, the rule it shares with theta).
RULES: dict[str, tuple[Rule, ...]] = {
    "direction": (_finite("direction"),
                  Rule(("direction",), lambda xp, d: xp.sum(d * d, -1) < 1e-24,
                       "{direction} has zero length{got}")),
    "attenuation": (_finite("attenuation"),
                    Rule(("attenuation",), lambda xp, a: a < 0, "{attenuation} must be >= 0{got}"),
                    Rule(("attenuation",), lambda xp, a: xp.all(a == 0, -1),
                         "{attenuation} must not be all zero (use [1, 0, 0] for no "
                         "attenuation)")),
    "range": (Rule(("range",), lambda xp, r: ~(r > 0), "{range} must be > 0 (or inf){got}"),),
    "theta": (_finite("theta"),
              Rule(("theta",), lambda xp, t: t < 0, "{theta} must be >= 0{got}" + _CONE)),
    "phi": (_finite("phi"),
            Rule(("phi",), lambda xp, p: p >= math.pi, "{phi} must be < {pi}{got}" + _CONE),
            Rule(("theta", "phi"), lambda xp, t, p: t > p,
                 "{theta}{theta_got} must not exceed {phi}{phi_got}")),
    "falloff": (_finite("falloff"),
                Rule(("falloff",), lambda xp, f: f < 0, "{falloff} must be >= 0{got}")),
    "power": (_finite("power"),
              Rule(("power",), lambda xp, p: p < 0, "{power} must be >= 0{got}")),
}
# The checked parameters of each type, in the order of the checks.
DOMAIN: dict[str, tuple[str, ...]] = {
    "DirectionalLight": ("direction",),
    "PointLight": ("attenuation", "range"),
    "SpotLight": ("direction", "attenuation", "range", "theta", "phi", "falloff"),
    "Material": ("power",),
}


def domain_rules(kind: str) -> tuple[Rule, ...]:
    """All rules of the type named ``kind``, in the order they are checked."""
    return tuple(rule for param in DOMAIN[kind] for rule in RULES[param])


def first_broken(params, values: dict[str, Any]) -> Rule | None:
    """The first rule of ``params`` that the concrete ``values`` (field: array-like) break at
    any element; rules reading a field missing from ``values`` are skipped."""
    for param in params:
        for rule in RULES[param]:
            if all(f in values for f in rule.fields) and np.any(
                    rule.broken(np, *(np.asarray(values[f]) for f in rule.fields))):
                return rule
    return None


def _show_field(field: str, x: np.ndarray) -> str:
    """A field's value for messages (the cone angles in degrees)."""
    return f"{np.degrees(x).tolist()} deg" if field in ("theta", "phi") else str(x.tolist())


def _check_concrete(obj: eqx.Module, *params: str) -> None:
    """Raise ValueError for the first rule of ``params`` that ``obj``'s concrete fields break
    (traced fields are checked in the trace, by difflight._lighting)."""
    values = {f: np.asarray(getattr(obj, f)) for p in params for rule in RULES[p]
              for f in rule.fields if not isinstance(getattr(obj, f), jax.core.Tracer)}
    rule = first_broken(params, values)
    if rule is not None:
        shown = lambda f: _show_field(f, values[f])  # noqa: E731
        raise ValueError(f"{type(obj).__name__} {rule.say(value=shown)}")


def _readable(obj: eqx.Module) -> str:
    """``SpotLight(position=(0, -1.2, 0), ..., theta_deg=25, phi_deg=50, ...)``: concrete
    unbatched values rounded, the cone angles in degrees; inside a trace or with batch
    dimensions, equinox's own form."""
    names = [f for f in obj.__dataclass_fields__]
    vals = _concrete(*(getattr(obj, f) for f in names))
    if vals is None or any(v.ndim > 1 or (v.ndim == 1 and v.shape != (3,)) for v in vals):
        return eqx.tree_pformat(obj)
    parts = []
    for f, v in zip(names, vals):
        if f in ("theta", "phi"):
            parts.append(f"{f}_deg={math.degrees(float(v)):.6g}")
        elif v.ndim == 0:
            parts.append(f"{f}={float(v):.6g}")
        else:
            parts.append(f"{f}=(" + ", ".join(f"{float(x):.6g}" for x in v) + ")")
    return f"{type(obj).__name__}({', '.join(parts)})"


def _check_colours(kind: str, **colours: Array) -> None:
    for name, c in colours.items():
        vals = _concrete(c)
        if vals is not None and not np.all(np.isfinite(vals[0])):
            raise ValueError(f"{kind} {name} must be finite, got {vals[0].tolist()}")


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

    __repr__ = _readable

    def __check_init__(self):
        _check_concrete(self, *DOMAIN["DirectionalLight"])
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

    __repr__ = _readable

    def __check_init__(self):
        _check_colours("PointLight", position=self.position, diffuse=self.diffuse,
                       ambient=self.ambient, specular=self.specular)
        _check_concrete(self, *DOMAIN["PointLight"])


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

    __repr__ = _readable

    def __check_init__(self):
        _check_concrete(self, "direction")
        _check_colours("SpotLight", position=self.position, diffuse=self.diffuse,
                       ambient=self.ambient, specular=self.specular)
        _check_concrete(self, *DOMAIN["SpotLight"][1:])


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

    __repr__ = _readable

    def __check_init__(self):
        _check_colours("Material", diffuse=self.diffuse, ambient=self.ambient,
                       emissive=self.emissive, specular=self.specular)
        _check_concrete(self, *DOMAIN["Material"])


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
