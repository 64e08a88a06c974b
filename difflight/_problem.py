"""The least-squares problem of a fit: residuals of the renders against the targets, and
their Jacobian in one pass (the fitter's inner loop; see :mod:`difflight._fit`).

The residuals are ``gain * render(lights) - target`` in linear radiance over the fitted
pixels, with the fragments of each target's scene computed once (geometry and camera are
fixed), so one residual evaluation is per-vertex lighting plus a gather. The free parameters
are mapped through smooth bounded transforms (:mod:`difflight._params`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

from ._params import ParamLayout
from ._renderer import apply_vertex_map, light_vertices, lighting_options, render
from ._scene import Scene
from ._shading import VertexMap


class _Problem(eqx.Module):
    scenes: tuple[Scene, ...]
    fragments: tuple
    targets: tuple[jax.Array, ...]
    masks: tuple[jax.Array, ...]  # (H, W, 3) 1 where a channel is fitted as a plain residual
    censored: tuple[jax.Array, ...]  # (H, W, 3) 1 where a channel sits at the black level
    black: tuple[jax.Array, ...]  # () linear value below which a channel reads as code 0
    sigma: jax.Array  # () noise level for the censored residuals
    base: tuple
    u0: jax.Array
    scale: jax.Array  # solver coordinates z: u = u0 + z / scale (Jacobi preconditioning)
    layout: ParamLayout = eqx.field(static=True)
    model: str = eqx.field(static=True)
    shading: str = eqx.field(static=True)
    saturate: bool = eqx.field(static=True)
    tobit: bool = eqx.field(static=True, default=False)

    def to_u(self, z):
        return self.u0 + z / self.scale

    def renders_of(self, lights, gain):
        return [gain * render(s, lights, fragments=f, model=self.model, shading=self.shading,
                              saturate=self.saturate, check_domain=False)
                for s, f in zip(self.scenes, self.fragments)]

    def renders(self, u):
        return self.renders_of(*self.layout.lights(u, self.base))

    def residuals_of(self, imgs):
        """Plain residuals ``img - target`` on fitted channels; with ``tobit``, channels
        censored at the black level add ``sigma sqrt(-2 log Phi((black - img) / sigma))``
        (the censored-Gaussian likelihood, as a least-squares residual): a model brighter
        than the black level there is penalised, a darker one is not."""
        r = [((img - t) * m).reshape(-1) for img, t, m in zip(imgs, self.targets, self.masks)]
        if self.tobit:
            for img, c, b in zip(imgs, self.censored, self.black):
                nll = -2.0 * jax.scipy.special.log_ndtr((b - img) / self.sigma)
                r.append((self.sigma * jnp.sqrt(jnp.maximum(nll, 0.0) + 1e-30) * c).reshape(-1))
        return jnp.concatenate(r)

    def residuals(self, u, args=None):
        """Residuals at unconstrained parameters ``u`` (flat)."""
        return self.residuals_of(self.renders(u))

    def residuals_and_jac(self, u, lights_of=None):
        """(residuals, Jacobian d residuals / d u) at ``u`` in one pass; ``lights_of(u) ->
        (lights, gain)`` defaults to the layout's transforms from unconstrained coordinates.

        With Gouraud shading over :class:`VertexMap` s the p tangents go through the
        per-vertex lighting only (V points, cheap), and each map is applied once to the
        values and the tangents together: one gather of 3 (p + 1) channels per pixel
        reference instead of p + 1 gathers of 3 (what ``jax.jacfwd`` of :meth:`residuals`
        does). Exact: ``render`` is linear in the vertex colours for fixed fragments.
        """
        if lights_of is None:
            lights_of = lambda v: self.layout.lights(v, self.base)  # noqa: E731
        if not all(isinstance(f, VertexMap) for f in self.fragments):
            def res(v):
                r = self.residuals_of(self.renders_of(*lights_of(v)))
                return r, r

            jac, r = jax.jacfwd(res, has_aux=True)(u)
            return r, jac

        def vertex_values(v):
            lights, gain = lights_of(v)
            return [gain * light_vertices(sc, lights, **lighting_options(
                sc, self.model, self.saturate, bool(sc.specular), False))
                for sc in self.scenes], gain

        (dqs, dgain), (qs, gain) = jax.jacfwd(lambda v: (vertex_values(v),) * 2,
                                              has_aux=True)(u)
        gains = jnp.concatenate([gain[None], dgain])  # (1 + p,)
        imgs, dimgs = [], []
        for sc, vm, q, dq in zip(self.scenes, self.fragments, qs, dqs):
            both = jnp.concatenate([q[..., None], dq], -1)  # (V, 3, 1 + p)
            bg = jnp.asarray(sc.background, q.dtype)[:, None] * gains  # (3, 1 + p)
            out = apply_vertex_map(sc, vm, both, bg)  # (H, W, 3, 1 + p)
            imgs.append(out[..., 0])
            dimgs.append(out[..., 1:])
        # Each residual depends on one channel of one pixel (residuals_of is elementwise), so
        # its Jacobian row is its derivative in that channel times the channel's tangents.
        r, dr = jax.jvp(self.residuals_of, (imgs,), ([jnp.ones_like(x) for x in imgs],))
        rows = [d.reshape(-1, d.shape[-1]) for d in dimgs]
        if self.tobit:
            rows = rows + rows  # the censored rows follow the plain ones, same pixel order
        return r, dr[:, None] * jnp.concatenate(rows, 0)


# Fields of _Problem that differ between the images of a batch (stacked on a leading axis).
_BATCHED = ("targets", "masks", "censored", "black", "sigma", "scale", "u0")


def _fields(problem: _Problem) -> tuple:
    return tuple(getattr(problem, k) for k in _BATCHED)


def _merge(problem: _Problem, fields) -> _Problem:
    return dataclasses.replace(problem, **dict(zip(_BATCHED, fields)))


def _stack(problems: Sequence[_Problem]) -> _Problem:
    fields = [jax.tree.map(lambda *xs: jnp.stack(xs), *[getattr(p, k) for p in problems])
              for k in _BATCHED]
    return _merge(problems[0], fields)


def _unstack(problem: _Problem, i: int) -> _Problem:
    return _merge(problem, jax.tree.map(lambda x: x[i], _fields(problem)))
