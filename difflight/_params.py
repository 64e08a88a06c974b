"""Free light parameters <-> an unconstrained vector, through smooth bounded transforms.

Every point of the unconstrained space maps to a valid light, so no solver step can leave the
domain:

* the cone angles through their half-angle cosines, which is what the spot factor depends on:
  ``cos(phi/2) = e + (1 - 2e) sigmoid(u)`` and ``cos(theta/2) = cos(phi/2) + (1 - e' -
  cos(phi/2)) sigmoid(v)``, so ``0 < theta < phi < pi`` (when only one of the two is free the
  other bounds it). In the angles themselves the image is flat at ``theta = 0``
  (``d cos(theta/2) / d theta = 0``), and a fit started near a zero inner cone never left it;
  in the cosines the gradient does not vanish there;
* ``falloff = exp(u)`` (> 0);
* attenuation through what the image sees of it: the denominator ``D(d) = a0 + a1 d + a2 d^2``
  over the narrow range of distances the lit pixels span. With ``x = d / d_ref`` (``d_ref``
  the target-weighted mean distance of the fitted pixels,
  :func:`difflight._problem.reference_distances`),
  ``D = D(d_ref) (w0 + w1 x + w2 x^2)`` with ``w`` on the simplex, and the coordinates are
  ``s = log D(d_ref)`` (the brightness), the log slope ``p = w1 + 2 w2 = 2 sigmoid(u_p)`` and
  the curvature ``c = 2 w2 = lo + (p - lo) sigmoid(u_c)`` (``lo = max(0, 2 p - 2)``), so
  ``a >= 0`` everywhere. Level, slope and curvature change the image in nearly orthogonal
  ways (the raw coefficients are nearly collinear over a narrow range: a fit in them crawled
  ~50 steps along the valley). Near a bound of the simplex a sigmoid saturates and its
  column vanishes, so the solve holds the shape in its first stage
  (:meth:`ParamLayout.shape_coordinates`, :func:`difflight._solve.solve`). When the
  light's ``diffuse`` (or the exposure gain) is free too, intensity and attenuation share
  one scale: the gauge is fixed by keeping ``D(d_ref)`` at its first guess and fitting the
  shape ``(u_p, u_c)`` only;
* ``diffuse = exp(u)`` per channel; with the exposure gain free its gauge is fixed the same way
  (the geometric mean of the channels is kept);
* ``position`` is free as is; ``direction = normalize(d0 + u1 e1 + u2 e2)`` with ``e1, e2`` an
  orthonormal basis of the plane perpendicular to the first guess ``d0`` (two degrees of freedom,
  no gauge).

Natural parameters are what users read: angles in degrees, colours, coefficients.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._arrays import device_array
from ._lights import SpotLight

__all__ = ["FREE_NAMES", "ParamLayout", "attenuation_shape", "held_names", "parse_free"]

FREE_NAMES: tuple[str, ...] = ("theta", "phi", "falloff", "attenuation", "diffuse", "position",
                               "direction")
_NEEDS_SPOT = {"theta", "phi", "falloff", "direction"}
_EDGE = 1e-4  # keeps sigmoid arguments of the first guess finite at a closed bound
# Bounds of the half-angle cosines: cos(phi/2) >= _C_EPS keeps phi strictly below pi, and
# cos(theta/2) <= _C_TOP keeps arccos away from its infinite slope at 1, in float32 too.
_C_EPS = 1e-6
_C_TOP = 1.0 - 1e-6
_ATT_START = 0.02  # slope and curvature start at least this far inside their (0, 1) ranges
# A sigmoid coordinate beyond this (sigmoid within 1e-3 of 0 or 1, slope under 1e-3) sits at
# its bound: the parameter has under a thousandth of its range left to go there.
SATURATED = 6.9


def parse_free(free: str | Sequence[str]) -> tuple[str, ...]:
    """Validate parameter names (a comma-separated string or a sequence)."""
    names = [n.strip() for n in (free.split(",") if isinstance(free, str) else free)]
    names = [n for n in names if n]
    for n in names:
        if n not in FREE_NAMES:
            raise ValueError(f"unknown parameter name {n!r}; expected some of "
                             f"{', '.join(FREE_NAMES)}")
    if not names:
        raise ValueError("no free parameters given")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"parameter name{'s' if len(repeated) > 1 else ''} "
                         f"{', '.join(map(repr, repeated))} given more than once")
    return tuple(names)


def _logit(p: float) -> float:
    p = min(max(p, _EDGE), 1 - _EDGE)
    return math.log(p / (1 - p))


def attenuation_shape(a, d_ref: float) -> tuple[float, float, float]:
    """(log D(d_ref), slope fraction p / 2, curvature fraction) of attenuation ``a`` (see the
    module docstring); the fractions in [0, 1]."""
    a = np.maximum(np.asarray(a, np.float64), 0.0)
    terms = a * d_ref ** np.arange(3)
    level = float(terms.sum())
    w = terms / level
    p = w[1] + 2 * w[2]
    lo, c = max(0.0, 2 * p - 2), 2 * w[2]
    frac = (c - lo) / (p - lo) if p - lo > 1e-12 else 0.5
    return math.log(level), p / 2, frac


def _attenuation(level, m, d_ref):
    """Coefficients from ``level = D(d_ref)`` and the shape coordinates ``m = (u_p, u_c)``."""
    p = 2 * jax.nn.sigmoid(m[0])
    lo = jnp.maximum(0.0, 2 * p - 2)
    c = lo + (p - lo) * jax.nn.sigmoid(m[1])
    w = jnp.stack([1 - p + c / 2, p - c, c / 2])
    return level * jnp.maximum(w, 0.0) / d_ref ** jnp.arange(3, dtype=w.dtype)


def held_names(light, free: Sequence[str]) -> tuple[str, ...]:
    """The parameters ``light`` has that ``free`` leaves held, in :data:`FREE_NAMES` order."""
    return tuple(n for n in FREE_NAMES if n not in free and hasattr(light, n)
                 and (n not in _NEEDS_SPOT or isinstance(light, SpotLight)))


def _basis(d0):
    """Unit ``d0`` and an orthonormal basis (e1, e2) of the plane perpendicular to it."""
    d0 = d0 / jnp.linalg.norm(d0)
    helper = jnp.where(jnp.abs(d0[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], d0.dtype),
                       jnp.array([0.0, 1.0, 0.0], d0.dtype))
    e1 = jnp.cross(d0, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    return d0, e1, jnp.cross(d0, e1)


@dataclasses.dataclass(frozen=True)
class _Block:
    light: int
    name: str
    start: int
    size: int


@dataclasses.dataclass(frozen=True)
class ParamLayout:
    """How the unconstrained vector ``u`` maps onto the free parameters of ``lights``."""

    blocks: tuple[_Block, ...]
    free: tuple[tuple[str, ...], ...]  # per light
    gauges: tuple[str, ...]
    exposure: bool
    size: int

    @classmethod
    def build(cls, lights: Sequence, free: Sequence[Sequence[str]], exposure: bool = False
              ) -> ParamLayout:
        blocks, gauges, start = [], [], 0
        for i, (light, names) in enumerate(zip(lights, free)):
            bad = sorted({n for n in names if not hasattr(light, n)}
                         | (set() if isinstance(light, SpotLight) else _NEEDS_SPOT & set(names)))
            if bad:
                raise ValueError(f"light {i} is a {type(light).__name__}: it has no "
                                 f"{', '.join(bad)} to fit")
            for name in FREE_NAMES:
                if name not in names:
                    continue
                size = {"attenuation": 3, "diffuse": 3, "position": 3, "direction": 2}.get(
                    name, 1)
                if name == "attenuation" and ("diffuse" in names or exposure):
                    size = 2
                    gauges.append(f"light {i}: the attenuation's value at the lit "
                                  "pixels' mean distance kept at its first guess; the light's "
                                  "intensity carries the brightness scale")
                if name == "diffuse" and exposure:
                    size = 2
                    gauges.append(f"light {i}: geometric mean of diffuse kept at its first "
                                  "guess; the exposure gain carries the brightness scale")
                blocks.append(_Block(i, name, start, size))
                start += size
        if exposure:
            blocks.append(_Block(-1, "gain", start, 1))
            start += 1
        return cls(tuple(blocks), tuple(tuple(n) for n in free), tuple(gauges), exposure, start)

    # -- forward map ---------------------------------------------------------------------
    def initial(self, lights: Sequence, refs=None) -> jnp.ndarray:
        """Unconstrained vector of the first guess; ``refs`` the attenuation's reference
        distance per light (:func:`reference_distances`; 1 when not given)."""
        u = np.zeros(self.size)
        for b in self.blocks:
            if b.light < 0:
                continue
            lt = lights[b.light]
            names = self.free[b.light]
            c_phi = math.cos(float(lt.phi) / 2)
            c_theta = math.cos(float(lt.theta) / 2)
            if b.name == "phi":
                if "theta" in names:
                    u[b.start] = _logit((c_phi - _C_EPS) / (1 - 2 * _C_EPS))
                else:
                    u[b.start] = _logit((c_phi - _C_EPS) / max(c_theta - _C_EPS, 1e-12))
            elif b.name == "theta":
                u[b.start] = _logit((c_theta - c_phi) / max(_C_TOP - c_phi, 1e-12))
            elif b.name == "falloff":
                u[b.start] = math.log(max(float(lt.falloff), 1e-3))
            elif b.name == "attenuation":
                d_ref = 1.0 if refs is None else float(refs[b.light])
                level, half_p, frac = attenuation_shape(lt.attenuation, d_ref)
                shape = [_logit(min(max(x, _ATT_START), 1 - _ATT_START))
                         for x in (half_p, frac)]
                u[b.start + b.size - 2:b.start + b.size] = shape
                if b.size == 3:
                    u[b.start] = level
            elif b.name == "diffuse":
                vals = np.maximum(np.asarray(lt.diffuse, np.float64), 1e-3)
                logs = np.log(vals)
                if b.size == 2:
                    u[b.start:b.start + 2] = logs[:2] - logs.mean()
                else:
                    u[b.start:b.start + 3] = logs
            elif b.name == "position":
                u[b.start:b.start + 3] = np.asarray(lt.position)
            # direction: u = 0 is the first guess
        return device_array(u, jnp.result_type(float))

    def lights(self, u: jnp.ndarray, base: Sequence, refs=None) -> tuple[list, jnp.ndarray]:
        """(lights with the free parameters replaced, exposure gain); ``refs`` as for
        :meth:`initial`."""
        out = list(base)
        gain = jnp.asarray(1.0, u.dtype)
        for i, light in enumerate(base):
            vals = {}
            names = self.free[i]
            mine = {b.name: u[b.start:b.start + b.size] for b in self.blocks if b.light == i}
            c_phi = jnp.cos(light.phi / 2)
            if "phi" in mine:
                if "theta" in names:
                    c_phi = _C_EPS + (1 - 2 * _C_EPS) * jax.nn.sigmoid(mine["phi"][0])
                else:
                    c_theta0 = jnp.cos(light.theta / 2)
                    c_phi = _C_EPS + (c_theta0 - _C_EPS) * jax.nn.sigmoid(mine["phi"][0])
                vals["phi"] = 2 * jnp.arccos(c_phi)
            if "theta" in mine:
                c_theta = c_phi + (_C_TOP - c_phi) * jax.nn.sigmoid(mine["theta"][0])
                vals["theta"] = jnp.minimum(2 * jnp.arccos(c_theta), vals.get("phi", light.phi))
            if "falloff" in mine:
                vals["falloff"] = jnp.exp(jnp.clip(mine["falloff"][0], -30.0, 30.0))
            if "attenuation" in mine:
                m = mine["attenuation"]
                d_ref = jnp.asarray(1.0 if refs is None else refs[i], u.dtype)
                if m.shape[0] == 2:  # D(d_ref) held at the first guess's
                    a0 = light.attenuation
                    level = a0[0] + a0[1] * d_ref + a0[2] * d_ref**2
                else:
                    level = jnp.exp(jnp.clip(m[0], -60.0, 60.0))
                vals["attenuation"] = _attenuation(level, m[-2:], d_ref)
            if "diffuse" in mine:
                m = mine["diffuse"]
                if m.shape[0] == 2:
                    logs = jnp.log(jnp.maximum(light.diffuse, 1e-3))
                    m = jnp.concatenate([m, -jnp.sum(m, keepdims=True)]) + jnp.mean(logs)
                vals["diffuse"] = jnp.exp(m)
            if "position" in mine:
                vals["position"] = mine["position"]
            if "direction" in mine:
                d0, e1, e2 = _basis(light.direction)
                m = mine["direction"]
                d = d0 + m[0] * e1 + m[1] * e2
                vals["direction"] = d / jnp.linalg.norm(d)
            if vals:
                out[i] = _replace(light, vals)
        for b in self.blocks:
            if b.name == "gain":
                gain = jnp.exp(u[b.start])
        return out, gain

    def shape_coordinates(self) -> list[int]:
        """Indices of the attenuation shape coordinates (the last two of each attenuation
        block): held in the solve's first stage (see :func:`difflight._solve.solve`)."""
        return [k for b in self.blocks if b.name == "attenuation"
                for k in range(b.start + b.size - 2, b.start + b.size)]

    def bounded_coordinates(self) -> list[int]:
        """Indices of the coordinates mapped through a sigmoid onto a bounded range (the cone
        angles' cosines, the attenuation shape): where one has run far out (``|u| >``
        :data:`SATURATED`) the parameter sits at its bound for every practical purpose (see
        :class:`difflight._solve_loop.StopRule`)."""
        out = []
        for b in self.blocks:
            if b.name in ("theta", "phi"):
                out.append(b.start)
            elif b.name == "attenuation":
                out.extend(range(b.start + b.size - 2, b.start + b.size))
        return out

    # -- names ---------------------------------------------------------------------------
    def u_names(self) -> list[str]:
        """One name per unconstrained coordinate (for identifiability reports)."""
        names = []
        for b in self.blocks:
            prefix = "" if b.light < 0 else f"light{b.light}."
            if b.size == 1:
                names.append(prefix + b.name)
            else:
                names.extend(f"{prefix}{b.name}[{k}]" for k in range(b.size))
        return names

    def natural(self, u: jnp.ndarray, base: Sequence, refs=None) -> jnp.ndarray:
        """Flat vector of natural values of the free parameters (angles in degrees)."""
        return self.values(*self.lights(u, base, refs))

    def values(self, lights: Sequence, gain) -> jnp.ndarray:
        """:meth:`natural` of given lights (and exposure gain)."""
        parts = []
        for i, names in enumerate(self.free):
            for name in FREE_NAMES:
                if name not in names:
                    continue
                v = getattr(lights[i], name)
                if name in ("theta", "phi"):
                    v = jnp.degrees(v)
                parts.append(jnp.atleast_1d(v))
        if self.exposure:
            parts.append(jnp.atleast_1d(gain))
        return jnp.concatenate(parts)

    def from_natural(self, nat: jnp.ndarray, base: Sequence) -> tuple[list, jnp.ndarray]:
        """Inverse of :meth:`natural`: lights (and gain) with the free fields set directly
        from natural values (angles in degrees). No transforms: for diagnostics at the
        solution, where bounded transforms would hide a parameter sitting on its bound."""
        out, k = list(base), 0
        for i, names in enumerate(self.free):
            vals = {}
            for name in FREE_NAMES:
                if name not in names:
                    continue
                if name in ("theta", "phi", "falloff"):
                    v = nat[k]
                    vals[name] = jnp.radians(v) if name != "falloff" else v
                    k += 1
                else:
                    vals[name] = nat[k:k + 3]
                    k += 3
            if vals:
                out[i] = _replace(base[i], vals)
        gain = nat[k] if self.exposure else jnp.asarray(1.0, nat.dtype)
        return out, gain

    def with_held(self, lights: Sequence, skip: Sequence[str] = ()) -> ParamLayout:
        """The layout with every parameter each light has set free: the fit's free ones
        and those it held (:func:`held_names`) but ``skip``. For diagnostics in natural
        coordinates (:meth:`values`, :meth:`from_natural`); the transforms from ``u`` are
        not meant for it."""
        free = [tuple(n for n in FREE_NAMES if n in names or (
            n in held_names(lt, names) and n not in skip))
                for lt, names in zip(lights, self.free)]
        return ParamLayout.build(lights, free, self.exposure)

    def gauge_vectors(self, nat: np.ndarray) -> np.ndarray:
        """(q, m) directions in natural space that leave every image unchanged: the length of
        a free direction; intensity against attenuation; exposure gain against either."""
        keys = self.natural_names()
        q = len(keys)
        where = {}
        for j, (i, key, c) in enumerate(keys):
            where.setdefault((i, key), []).append(j)
        vecs = []

        def vec(pairs):
            v = np.zeros(q)
            for (i, key), sign in pairs:
                idx = where[(i, key)]
                v[idx] = sign * nat[idx]
            return v

        for i, names in enumerate(self.free):
            if "direction" in names:
                vecs.append(vec([((i, "direction"), 1.0)]))
            if "diffuse" in names and "attenuation" in names:
                vecs.append(vec([((i, "diffuse"), 1.0), ((i, "attenuation"), 1.0)]))
            if self.exposure and "diffuse" in names:
                vecs.append(vec([((-1, "gain"), 1.0), ((i, "diffuse"), -1.0)]))
            elif self.exposure and "attenuation" in names:
                vecs.append(vec([((-1, "gain"), 1.0), ((i, "attenuation"), 1.0)]))
        return np.stack(vecs, 1) if vecs else np.zeros((q, 0))

    def natural_names(self) -> list[tuple[int, str, int | None]]:
        """(light, key, component) per natural value; keys as in the JSON result."""
        out = []
        for i, names in enumerate(self.free):
            for name in FREE_NAMES:
                if name not in names:
                    continue
                key = {"theta": "theta_deg", "phi": "phi_deg"}.get(name, name)
                if name in ("theta", "phi", "falloff"):
                    out.append((i, key, None))
                else:
                    out.extend((i, key, k) for k in range(3))
        if self.exposure:
            out.append((-1, "gain", None))
        return out


def _replace(light, vals: dict):
    """A copy of ``light`` with some fields replaced (traced values are fine)."""
    import equinox as eqx

    keys = list(vals)
    return eqx.tree_at(lambda lt: [getattr(lt, k) for k in keys], light,
                       [device_array(vals[k], getattr(light, k).dtype) for k in keys])
