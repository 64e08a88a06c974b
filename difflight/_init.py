"""A first guess from the image (``FitOptions(init="auto")``, the default): the pipeline's
step between reading the targets and building the problem (:mod:`difflight._problem`).

On the known geometry every fitted pixel has a world position, normal and albedo (the
fragments' render cache applied to the vertices, in numpy). Dividing the target's brightness
by what a unit, unattenuated, uncut light would give there (``albedo * cos(incidence) /
d^2``, with the scene's light position) leaves the spot profile times a constant:

* the beam's axis (when ``direction`` is free): the profile-weighted mean direction of the
  brightest pixels as seen from the light;
* the cone: ``rho``, the cosine off the axis, against the normalised profile, binned
  (:func:`_cone`). D3D9's profile is ``((rho - cos(phi/2)) / (cos(theta/2) -
  cos(phi/2)))^falloff`` in the penumbra, 0 outside the outer cone and 1 inside the inner
  one: the levels where the binned profile leaves 0 and reaches 1 give the two cone
  cosines, and the slope of log profile against the log of that ratio the falloff;
* the brightness: the least-squares scale of this model against the target, put into the
  attenuation's level (or the light's colour, whichever is free; an exposure gain starts at
  1). The attenuation's shape stays the guess's: starting it on a corner of its simplex
  (constant or inverse-square, whichever scored better) put the solve at false stationary
  points where a share's sigmoid had saturated (E3).

The position and type of the light always come from the scene. The guess replaces the
scene's only where it is better: both are scored on the same per-pixel model, and a guess
that cannot be made (one light only; too few lit pixels, no penumbra) keeps the scene's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ._lights import PointLight, SpotLight
from ._params import _replace
from ._targets import scene_extra

__all__ = ["INITS", "auto_guess"]

INITS: tuple[str, ...] = ("auto", "scene")
_MIN_PIXELS = 50  # lit pixels needed to estimate anything
_BINS = 96  # bins of the off-axis cosine for the profile
_EDGES = (0.02, 0.97)  # profile levels read as the outer and the inner cone


def scene_pixels(target, vmap) -> dict:
    """World position, unit normal and albedo (luminance) at every pixel the geometry
    covers (more than half), from the render cache ``vmap``; computed once per scene (kept
    with its fragments): ``index`` the flat pixel indices, ``pos``, ``nrm``, ``albedo``."""
    def make():
        coef = np.asarray(vmap.coef, np.float64)
        h, w = coef.shape[:2]
        coef = coef.reshape(h * w, -1)
        vert = np.asarray(vmap.vertex).reshape(h * w, -1)
        cover = coef.sum(-1)
        index = np.flatnonzero(cover > 0.5)
        coef, vert = coef[index] / cover[index, None], vert[index]
        mesh = target.scene.mesh

        def at(values):
            v = np.asarray(values, np.float64)[vert]  # (P, U, ...)
            return np.einsum("pu,pu...->p...", coef, v)

        nrm = at(mesh.normals)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        albedo = np.broadcast_to(np.asarray(mesh.material.diffuse, np.float64),
                                 np.shape(mesh.vertices)).mean(-1)
        return {"index": index, "pos": at(mesh.vertices), "nrm": nrm, "albedo": at(albedo)}
    return scene_extra(target.scene, "pixel_geometry", make)


def _pixel_geometry(target, vmap):
    """(positions, normals, albedo, RGB) of the covered pixels that the target fits."""
    px = scene_pixels(target, vmap)
    keep = np.asarray(target.mask).reshape(-1)[px["index"]]
    img = np.asarray(target.image, np.float64).reshape(-1, 3)[px["index"][keep]]
    return px["pos"][keep], px["nrm"][keep], px["albedo"][keep], img


class _Seen:
    """What the light's position fixes about each fitted pixel: distance ``d``, unit
    direction ``v`` from the light, and ``geo = albedo * cos(incidence)``."""

    def __init__(self, position, pos, nrm, albedo):
        to = pos - np.asarray(position, np.float64)
        self.d = np.linalg.norm(to, axis=-1)
        self.v = to / np.maximum(self.d, 1e-12)[:, None]
        self.geo = albedo * np.maximum(-np.einsum("pc,pc->p", nrm, self.v), 0.0)


def _spot(rho, c_theta, c_phi, falloff):
    x = np.clip((rho - c_phi) / max(c_theta - c_phi, 1e-9), 0.0, 1.0)
    return x**falloff


def _cone(rho, prof):
    """(cos(theta/2), cos(phi/2), falloff) from the profile against ``rho``, or None: the
    pixels binned by ``rho`` (median profile per bin, so noise and texture average out);
    ``cos(phi/2)`` where the binned profile last sits below _EDGES[0] going inwards,
    ``cos(theta/2)`` where it first reaches _EDGES[1], the falloff the least-squares slope
    of log profile against log ``(rho - cos(phi/2)) / (cos(theta/2) - cos(phi/2))`` between."""
    lo, hi = np.percentile(rho, [0.5, 99.5])
    if not hi > lo:
        return None
    edges = np.linspace(lo, hi, _BINS + 1)
    idx = np.clip(np.searchsorted(edges, rho) - 1, 0, _BINS - 1)
    centre = 0.5 * (edges[1:] + edges[:-1])
    counts = np.bincount(idx, minlength=_BINS)
    med = np.full(_BINS, np.nan)
    for k in np.flatnonzero(counts >= 3):
        med[k] = np.median(prof[idx == k])
    have = np.isfinite(med)
    if have.sum() < 8:
        return None
    c, m = centre[have], np.maximum.accumulate(np.nan_to_num(med[have]))  # monotone in rho
    dark, full = m <= _EDGES[0], m >= _EDGES[1]
    if not full.any() or full.all():
        return None
    c_theta = float(c[np.argmax(full)])
    below = dark & (c < c_theta)
    c_phi = float(c[below][-1]) if below.any() else float(c[0]) - (c[1] - c[0])
    if not c_theta - c_phi > 1e-7:
        return None
    x = (c - c_phi) / (c_theta - c_phi)
    ok = (x > 0.05) & (x < 0.95) & (m > 0.02) & (m < 0.98)
    falloff = 1.0
    if ok.sum() >= 3:
        lx, lp = np.log(x[ok]), np.log(m[ok])
        falloff = float(np.clip(np.sum(lx * lp) / np.sum(lx * lx), 0.2, 8.0))
    return min(c_theta, 1.0 - 1e-7), max(c_phi, 1e-3), falloff


def _model(light, seen: _Seen):
    """Per-pixel diffuse brightness of ``light`` (luminance, D3D9 profile)."""
    a = np.asarray(light.attenuation, np.float64)
    d = seen.d
    brightness = float(np.mean(np.asarray(light.diffuse)))
    out = seen.geo * brightness / np.maximum(a[0] + d * (a[1] + a[2] * d), 1e-12)
    if isinstance(light, SpotLight):
        axis = np.asarray(light.direction, np.float64)
        rho = seen.v @ (axis / np.linalg.norm(axis))
        out = out * _spot(rho, math.cos(float(light.theta) / 2),
                          math.cos(float(light.phi) / 2), float(light.falloff))
    return out


def _score(light, seen: _Seen, lum) -> float:
    return float(np.sum((_model(light, seen) - lum) ** 2))


def auto_guess(light, targets: Sequence, maps: Sequence, free: Sequence[str], *,
               brightness: str | None) -> tuple[object, str]:
    """(first guess, what was done) for one ``light`` fitted to ``targets`` (``maps`` their
    vertex maps); ``brightness`` the free parameter that carries the scale (``attenuation``,
    ``diffuse``, ``gain`` or None). Returns the scene's light where no better guess exists."""
    if not isinstance(light, (SpotLight, PointLight)):
        return light, "scene (no position: nothing to estimate from)"
    parts = [_pixel_geometry(t, vm) for t, vm in zip(targets, maps)]
    pos, nrm, albedo, img = (np.concatenate(x) for x in zip(*parts))
    lum = img.mean(-1)
    if pos.shape[0] < _MIN_PIXELS:
        return light, "scene (too few fitted pixels)"
    seen = _Seen(light.position, pos, nrm, albedo)
    v = seen.v
    geo = seen.geo / np.maximum(seen.d**2, 1e-12)
    ok = geo > 1e-3 * geo.max()
    if ok.sum() < _MIN_PIXELS:
        return light, "scene (the light faces away from the fitted pixels)"
    prof = np.where(ok, lum / np.where(ok, geo, 1.0), 0.0)
    peak = np.percentile(prof[ok], 99.0)
    if not peak > 0:
        return light, "scene (the target is black)"
    prof = prof / peak
    guess, done = light, []
    if isinstance(light, SpotLight):
        axis = np.asarray(light.direction, np.float64)
        axis = axis / np.linalg.norm(axis)
        if "direction" in free:
            bright = ok & (prof > 0.5)
            if bright.sum() >= _MIN_PIXELS:
                m = (v[bright] * prof[bright, None]).sum(0)
                axis = m / np.linalg.norm(m)
                done.append("axis")
        cone = _cone(v @ axis, prof)
        vals = {"direction": axis}
        if cone is not None:
            c_theta, c_phi, falloff = cone
            if "phi" in free:
                vals["phi"] = 2 * math.acos(c_phi)
                if "theta" not in free:
                    vals["phi"] = max(vals["phi"], float(light.theta) * 1.001)
                done.append("phi")
            if "theta" in free:
                th = 2 * math.acos(c_theta)
                vals["theta"] = min(th, vals.get("phi", float(light.phi)) * 0.999)
                done.append("theta")
            if "falloff" in free:
                vals["falloff"] = falloff
                done.append("falloff")
        guess = _replace(light, {k: np.asarray(x, np.float64) for k, x in vals.items()})
    score = None
    if brightness in ("attenuation", "diffuse"):  # an exposure gain stays at 1
        m = _model(guess, seen)
        scale = float(np.sum(m * lum) / max(np.sum(m * m), 1e-300))
        if scale > 0 and math.isfinite(scale):
            if brightness == "attenuation":
                guess = _replace(guess, {"attenuation": np.asarray(guess.attenuation) / scale})
            else:
                guess = _replace(guess, {"diffuse": np.asarray(guess.diffuse) * scale})
            score = float(np.sum((scale * m - lum) ** 2))
            done.append("brightness")
    if not done:
        return light, "scene (no lit penumbra to read the cone from)"
    mine = score if score is not None else _score(guess, seen, lum)
    if mine >= _score(light, seen, lum):
        return light, f"scene (the image's estimate of {', '.join(done)} fitted worse)"
    return guess, "auto: " + ", ".join(done) + " from the image"
