"""Build the least-squares problem of a fit (the pipeline's first stage, see
:mod:`difflight._fit`): residuals of the renders against the targets, and their Jacobian in
one pass (the fitter's inner loop).

:func:`build_problem` reads and checks the targets (:mod:`difflight._targets`), lays out the
free parameters (:mod:`difflight._params`) and gives one :class:`_Problem` per target group,
Jacobi-preconditioned at the first guess.

The residuals are ``gain * render(lights) - target`` in linear radiance over the fitted
pixels, with the fragments of each target's scene computed once (geometry and camera are
fixed), so one residual evaluation is per-vertex lighting plus a gather. The free parameters
are mapped through smooth bounded transforms (:mod:`difflight._params`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _covariance, _normal
from ._arrays import device_array
from ._export import exportable
from ._init import auto_guess, scene_pixels
from ._options import FitOptions
from ._params import ParamLayout, parse_free
from ._renderer import apply_vertex_map, light_vertices, lighting_options, render
from ._scene import Scene
from ._shading import VertexMap, slot_map, vertex_map
from ._targets import Target, prepare_targets, scene_extra

# Jacobi preconditioning: the solver coordinates' Jacobian columns have this norm at the
# first guess (see :meth:`Setup.problem`).
COLUMN_NORM = 30.0


class _Problem(eqx.Module):
    scenes: tuple[Scene, ...]
    fragments: tuple
    targets: tuple[jax.Array, ...]
    masks: tuple[jax.Array, ...]  # (H, W, 3) 1 where a channel is fitted as a plain residual
    censored: tuple[jax.Array, ...]  # (H, W, 3) 1 where a channel sits at the black level
    black: tuple[jax.Array, ...]  # () linear value below which a channel reads as code 0
    sigma: jax.Array  # () noise level for the censored residuals
    refs: jax.Array  # (lights,) attenuation reference distance per light (_params)
    base: tuple
    u0: jax.Array
    scale: jax.Array  # solver coordinates z: u = u0 + z / scale (Jacobi preconditioning)
    keep: jax.Array  # (p,) 1 for a coordinate the solver moves, 0 for one held (a stage)
    layout: ParamLayout = eqx.field(static=True)
    model: str = eqx.field(static=True)
    shading: str = eqx.field(static=True)
    saturate: bool = eqx.field(static=True)
    # the tile side of the solve's sandwich stationarity test (0: none; _solve_loop.StopRule)
    stop_tile: int = eqx.field(static=True)
    # () 1.0 in the censored stage, else 0.0: traced, so both stages run one compiled solve
    tobit: jax.Array
    # per target: the vertex-space normal equations (_normal.Gram) and the values of their
    # M per channel (E, 3); None where the solve runs on the pixel residuals (pixel shading,
    # the censored stage)
    grams: tuple | None = None
    gram_vals: tuple | None = None

    def to_u(self, z):
        return self.u0 + z / self.scale

    def renders_of(self, lights, gain):
        return [gain * render(s, lights, fragments=f, model=self.model, shading=self.shading,
                              saturate=self.saturate, check_domain=False)
                for s, f in zip(self.scenes, self.fragments)]

    def renders(self, u):
        return self.renders_of(*self.lights(u))

    def lights(self, u):
        """(lights, exposure gain) at unconstrained parameters ``u``."""
        return self.layout.lights(u, self.base, self.refs)

    def residuals_of(self, imgs):
        """One residual per channel of each target, in order: ``img - target`` on fitted
        channels; with ``tobit`` on, a channel censored at the black level (never also
        fitted plainly) has ``sigma sqrt(-2 log Phi((black - img) / sigma))`` instead (the
        censored-Gaussian likelihood, as a least-squares residual): a model brighter than
        the black level there is penalised, a darker one is not. Other channels are 0."""
        def plain(imgs):
            return [(img - t) * m for img, t, m in zip(imgs, self.targets, self.masks)]

        def with_censored(imgs):
            out = []
            for r, img, c, b in zip(plain(imgs), imgs, self.censored, self.black):
                nll = -2.0 * jax.scipy.special.log_ndtr((b - img) / self.sigma)
                out.append(r + self.sigma * jnp.sqrt(jnp.maximum(nll, 0.0) + 1e-30) * c)
            return out

        r = jax.lax.cond(self.tobit > 0, with_censored, plain, imgs)
        return jnp.concatenate([x.reshape(-1) for x in r])

    def is_censored(self) -> bool:
        """Whether the censored stage's residuals are on (host side)."""
        return bool(np.asarray(self.tobit) > 0)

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
            lights_of = self.lights
        if not all(isinstance(f, VertexMap) for f in self.fragments):
            def res(v):
                r = self.residuals_of(self.renders_of(*lights_of(v)))
                return r, r

            jac, r = jax.jacfwd(res, has_aux=True)(u)
            return r, jac

        (dqs, dgain), (qs, gain) = self._vertex_values_and_jac(u, lights_of)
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
        return r, dr[:, None] * jnp.concatenate(rows, 0)

    def _vertex_values_and_jac(self, u, lights_of):
        """((d colours / du per scene, d gain / du), (colours per scene (V, 3), gain)):
        the per-vertex lighting and its p tangents in one forward pass."""
        def vertex_values(v):
            lights, gain = lights_of(v)
            return [gain * light_vertices(sc, lights, **lighting_options(
                sc, self.model, self.saturate, bool(sc.specular), False))
                for sc in self.scenes], gain

        return jax.jacfwd(lambda v: (vertex_values(v),) * 2, has_aux=True)(u)

    def residual_count(self) -> int:
        """Residual rows, masked ones included (one per channel of every pixel)."""
        return sum(math.prod(m.shape[-3:]) for m in self.masks)

    def pixel_terms(self, u):
        """:meth:`normal_terms` from the pixel residuals and their Jacobian (one pass):
        any shading, either stage."""
        r, jac = self.residuals_and_jac(u)
        jac = jac * (self.keep / self.scale)
        scores = _covariance.tile_sums(jac * r[:, None], [m.shape[-3:-1] for m in self.masks],
                                       self.stop_tile)
        return 0.5 * jnp.dot(r, r), jac.T @ r, jac.T @ jac, scores

    def normal_terms(self, u):
        """``(loss, J^T r, J^T J, tile scores)`` of the plain residuals at ``u``, with the
        Jacobian in the solver's coordinates ``z`` (held ones zero), from the vertex-space
        normal equations (:mod:`difflight._normal`; needs :attr:`grams`)."""
        return _normal.problem_terms(self, self._vertex_values_and_jac(u, self.lights))


# Fields of _Problem that differ between the images of a batch (stacked on a leading axis).
_BATCHED = ("targets", "masks", "censored", "black", "sigma", "refs", "scale", "keep", "u0",
            "gram_vals")


def _fields(problem: _Problem) -> tuple:
    return tuple(getattr(problem, k) for k in _BATCHED)


def _merge(problem: _Problem, fields) -> _Problem:
    return dataclasses.replace(problem, **dict(zip(_BATCHED, fields)))


def stack(problems: Sequence[_Problem]) -> _Problem:
    fields = [jax.tree.map(lambda *xs: jnp.stack(xs), *[getattr(p, k) for p in problems])
              for k in _BATCHED]
    return _merge(problems[0], fields)


def unstack(problem: _Problem, i: int) -> _Problem:
    return _merge(problem, jax.tree.map(lambda x: x[i], _fields(problem)))


def noise_rows(residual: np.ndarray, fit_values: np.ndarray) -> np.ndarray:
    """The residuals to estimate the noise level from: where the fit is clearly above black
    (more than 3 times the residuals' RMS). Residuals where image or model sit at the black
    level are censored (noise clipped at 0 has a third of the variance), so pooling them
    would understate the noise. One rule for the censored stage and the diagnostics."""
    r = np.asarray(residual, np.float64)
    rough = math.sqrt(float(np.mean(r**2))) if r.size else 0.0
    return np.asarray(fit_values) > 3 * rough


def holding(problem: _Problem, held) -> _Problem:
    """The problem with coordinates ``held`` (indices) kept where they are."""
    keep = np.ones(problem.u0.shape[-1])
    keep[list(held)] = 0.0
    return dataclasses.replace(problem, keep=device_array(
        np.broadcast_to(keep, problem.u0.shape), problem.u0.dtype))


def restarted(problem: _Problem, u) -> _Problem:
    """The problem started again at ``u``, every coordinate free and preconditioned there."""
    ones = device_array(np.ones(u.shape, u.dtype))
    fresh = dataclasses.replace(problem, u0=u, keep=ones, scale=ones)
    return precondition(fresh, ["restart"], check=False)


def with_censoring(problem: _Problem, u) -> _Problem:
    """The problem with censored residuals switched on, the noise level estimated from the
    plain residuals at ``u`` (see :func:`noise_rows`), and ``u`` as the start."""
    r, imgs = evaluate(problem, u)
    r = np.asarray(r)
    fit_vals = np.concatenate([np.asarray(x).reshape(-1) for x in imgs])
    used = np.concatenate([np.asarray(m).reshape(-1) for m in problem.masks]) > 0
    ok = noise_rows(r[used], fit_vals[used])
    sigma = (math.sqrt(float(np.mean(r[used][ok] ** 2))) if ok.sum() > 10
             else math.sqrt(float(np.mean(r[used] ** 2))))
    return dataclasses.replace(problem, tobit=device_array(1.0, u.dtype), u0=u,
                               sigma=device_array(max(sigma, 1e-6), u.dtype), grams=None,
                               gram_vals=None)


@eqx.filter_jit
def evaluate(problem: _Problem, u):
    """(residuals, renders) at ``u``."""
    imgs = problem.renders(u)
    return problem.residuals_of(imgs), imgs


@exportable
def _first_look(problem: _Problem, u0):
    """At the first guess: the brightest fitted pixel of each target's render, and the
    Jacobian's column norms (one compiled call; cacheable)."""
    peaks = jnp.stack([jnp.max(img * m) for img, m in zip(problem.renders(u0), problem.masks)])
    return peaks, jnp.linalg.norm(problem.residuals_and_jac(u0)[1], axis=0)


def _render_cache(target: Target, shading: str):
    """Fixed-geometry render cache of the fragments prepare_targets rasterized: the
    VertexMap for Gouraud, the SlotMap (the live slots alone) for pixel shading."""
    frags = target.fragments
    if shading != "vertex":
        return scene_extra(target.scene, "slot_map", lambda: slot_map(frags))
    return scene_extra(target.scene, "vertex_map",
                       lambda: vertex_map(frags, target.scene.mesh.faces, transpose=False,
                                          samples=target.scene.raster.samples))


@dataclasses.dataclass
class Setup:
    """The checked inputs of a fit: the prepared targets, the parameter layout, the first
    guess (``base``), the free names per light and the resolved render settings.
    :meth:`problem` builds the preconditioned problem of a group of its targets."""

    targets: list[Target]
    layout: ParamLayout
    base: list
    free: list[tuple[str, ...]]
    model: str
    shading: str
    saturate: bool
    init: str = "scene"  # how the first guess was made (difflight._init)
    covariance: str = _covariance.ROBUST  # FitOptions.covariance and covariance_tile
    covariance_tile: int | None = None
    normal_equations: bool = True  # FitOptions.normal_equations
    _normal_used: bool = False  # whether the last problem built has the normal equations
    _caches: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def censored(self) -> bool:
        """Whether any target has channels at the black level (the censored stage runs)."""
        return any(t.censored.any() for t in self.targets)

    def settings(self, options: FitOptions) -> dict:
        """Everything that shaped the fit, resolved (JSON values)."""
        first = self.targets[0].scene
        return options.settings() | {
            "shading": self.shading, "saturate": self.saturate,
            "ftol": options.ftol_for(self.layout.initial(self.base).dtype),
            "free": [list(f) for f in self.free], "first_guess": self.init,
            "samples": first.raster.samples,
            "psf_sigma_px": first.raster.psf_sigma_px, "pixel_area": first.raster.pixel_area,
            "normal_equations": self._normal_used}

    def _cache_of(self, t: Target):
        key = id(t.fragments)  # targets of one scene share its fragments: one render cache
        if key not in self._caches:
            self._caches[key] = _render_cache(t, self.shading)
        return self._caches[key]

    def problem(self, group: Sequence[Target]) -> _Problem:
        """The preconditioned problem of fitting ``group`` jointly (see
        :func:`precondition`)."""
        refs = reference_distances(group, [_render_cache(t, "vertex") for t in group],
                                   self.base)
        u0 = self.layout.initial(self.base, refs)
        ones = device_array(np.ones(u0.shape, u0.dtype))
        problem = _Problem(
            u0=u0, scale=ones, keep=ones,
            refs=device_array(refs, u0.dtype), scenes=tuple(t.scene.content() for t in group),
            fragments=tuple(self._cache_of(t) for t in group),
            targets=tuple(device_array(t.image) for t in group),
            masks=tuple(device_array(t.mask[..., None] & ~t.censored, np.float32)
                        for t in group),
            censored=tuple(device_array(t.censored, np.float32) for t in group),
            black=tuple(device_array(t.black, np.float32) for t in group),
            sigma=device_array(1.0, jnp.result_type(float)),
            tobit=device_array(0.0, jnp.result_type(float)), base=tuple(self.base),
            layout=self.layout, model=self.model, shading=self.shading,
            saturate=bool(self.saturate), stop_tile=self._stop_tile(group))
        grams = self._grams(group, problem.stop_tile)
        self._normal_used = grams is not None
        if grams is not None:
            problem = dataclasses.replace(
                problem, grams=tuple(g for g, _ in grams),
                gram_vals=tuple(device_array(_normal.values(host, t.mask[..., None]
                                                            & ~t.censored), u0.dtype)
                                for (_, host), t in zip(grams, group)))
        return precondition(problem, [t.source for t in group])

    def _grams(self, group: Sequence[Target], stop_tile: int):
        """The normal equations' (Gram, Host) per target (:func:`difflight._normal.for_targets`),
        or None: not asked for, or pixel shading."""
        if not (self.normal_equations and self.shading == "vertex"):
            return None
        return _normal.for_targets(group, [self._cache_of(t) for t in group], stop_tile)

    def _stop_tile(self, group: Sequence[Target]) -> int:
        """The tile side the reported sandwich would use for ``group`` (the first of
        :func:`difflight._covariance.tile_candidates` with enough tiles holding fitted rows
        for every free coordinate); 0 where none has, or the Gauss-Newton covariance is
        asked for."""
        if self.covariance != _covariance.ROBUST:
            return 0
        keep = np.concatenate([np.broadcast_to(t.mask[..., None] | t.censored,
                                               t.image.shape).reshape(-1) for t in group])
        p = self.layout.size
        for side, rows in _covariance.tile_candidates([t.image.shape for t in group], keep,
                                                      self.covariance_tile):
            if _covariance.enough_tiles(np.unique(rows).size, p):
                return int(side)
        return 0


def reference_distances(group: Sequence[Target], maps: Sequence[VertexMap], lights
                        ) -> np.ndarray:
    """Per light, the mean distance from the light to the fitted pixels, weighted by the
    targets' brightness (where the attenuation is seen: its reference distance, see
    :mod:`difflight._params`); 1 for a light without a position."""
    sums = np.zeros(len(lights))
    weights = 0.0
    for t, vm in zip(group, maps):
        px = scene_pixels(t, vm)
        w = (np.clip(np.asarray(t.image, np.float64), 0.0, None).mean(-1)
             * t.mask).reshape(-1)[px["index"]]
        weights += w.sum()
        for i, lt in enumerate(lights):
            if hasattr(lt, "position"):
                d = np.linalg.norm(px["pos"] - np.asarray(lt.position, np.float64), axis=-1)
                sums[i] += (w * d).sum()
    out = sums / weights if weights > 0 else np.zeros(len(lights))
    return np.where(out > 1e-6, out, 1.0)


def free_lists(free, n_lights: int) -> list[tuple[str, ...]]:
    """``free`` (names, a comma-separated string, or one such per light) as one tuple of
    names per light."""
    if isinstance(free, str) or (free and isinstance(free[0], str)):
        return [parse_free(free)] * n_lights
    free_per = [parse_free(f) for f in free]
    if len(free_per) != n_lights:
        raise ValueError(f"free lists {len(free_per)} lights but there are {n_lights}")
    return free_per


def build_problem(targets, scene, options: FitOptions, *, free, lights=None) -> Setup:
    """Read and check the targets and lay out the free parameters (see :class:`Setup`)."""
    prepared = prepare_targets(targets, scene, options.mask, options.levels,
                               options.colourspace)
    first_scene = prepared[0].scene
    shading = first_scene.shading if options.shading is None else options.shading
    base = list(first_scene.lights if lights is None else lights)
    if not base:
        raise ValueError("the scene has no [[lights]]: give a first guess of the light to fit")
    free_per = free_lists(free, len(base))
    layout = ParamLayout.build(base, free_per, options.exposure)  # checks free first
    init = "scene"
    if options.init == "auto":
        if len(base) == 1:
            names = free_per[0]
            brightness = next((n for n in ("attenuation", "diffuse") if n in names),
                              "gain" if options.exposure else None)
            maps = [_render_cache(t, "vertex") for t in prepared]
            base[0], init = auto_guess(base[0], prepared, maps, names, brightness=brightness)
        else:
            init = "scene (auto reads one light only)"
    saturate = first_scene.saturate if options.saturate is None else options.saturate
    return Setup(targets=prepared, layout=layout, base=base, free=free_per,
                 model=options.model, shading=shading, saturate=bool(saturate), init=init,
                 covariance=options.covariance, covariance_tile=options.covariance_tile,
                 normal_equations=options.normal_equations)


def precondition(problem: _Problem, sources, check: bool = True) -> _Problem:
    """Jacobi preconditioning: scale each coordinate so the Jacobian's columns have equal norm
    at the first guess (Marquardt's scaling; optimistix damps with the identity). The norm
    COLUMN_NORM sets optimistix LM's initial damping (lambda = 1) to 1 / COLUMN_NORM^2 of
    the Gauss-Newton curvature, so the first steps are close to Gauss-Newton steps."""
    peaks, col = (np.asarray(x) for x in _first_look(problem, problem.u0))
    if check and float(np.max(peaks)) <= 1e-6:
        where = "" if len(sources) != 1 else f"{sources[0]}: "
        raise ValueError(f"{where}the first-guess light lights none of the fitted pixels: it "
                         "points away, is outside the view, or its cone falls between the "
                         "vertices of a coarse mesh (more subdivisions or --shading pixel)")
    top = float(np.max(col))
    fallback = top if top > 0 else 1.0  # no gradient at all: unit scale
    col = np.where(col > 1e-8 * top, col, fallback) / COLUMN_NORM
    return dataclasses.replace(problem, scale=device_array(col, problem.u0.dtype))
