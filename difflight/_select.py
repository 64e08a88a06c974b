"""Model selection: fit each lighting model with one and two spot lights, rank by BIC with a
model-error floor.

``BIC = n ln(max(RSS / n, s_model^2)) + k ln(n)`` with ``k`` the number of *identifiable*
parameters (the Jacobian's rank at the solution), so a parameter the image cannot determine
costs nothing and earns nothing, and ``s_model = model_error x`` the target's peak (the
99.5th percentile of the fitted pixels' brightest channel). The floor is what a light model
is asked to explain: another renderer's spot (Blender's smoothstep blend, Mitsuba's linear
ramp) differs from every D3D9 spot by a few thousandths of the peak, and two stacked D3D9
spots shaped to that difference lowered the RSS tenfold on a single Cycles spot, which plain
BIC with ~10^5 pixels then chose. Below the floor candidates tie on fit and the one with
fewer parameters wins: that decides the number of spots. So where the best one-spot fit
already reaches the floor no two-spot candidate can win, and none is fitted (the selection's
``notes`` say so): the usual case, one light, costs one fit per model. Above it, the second
spot is a light of its own where the one-spot fit leaves a region of light off its axis
(:func:`separate_spot`), else a spill. Among the candidates with the chosen number of spots
the models are ranked by plain BIC (:func:`_rank`). RSS and n are over the fitted pixels
(:func:`pixel_rss`).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._fit import _inconsistent, fit, recheck
from ._lighting import MODELS
from ._lights import SpotLight
from ._monitor import Monitor
from ._options import DEFAULT_FREE, FitOptions
from ._params import parse_free
from ._result import FitResult

__all__ = ["Candidate", "Selection", "floored_bic", "model_error_floor", "select_model",
           "separate_spot", "spill_guess"]

MODEL_ERROR = FitOptions().model_error  # default floor: 1% of the target's peak (RMSE)


def spill_guess(light: SpotLight) -> SpotLight:
    """A second spot for "hot spot plus spill": same place and axis, a wider cone, dimmer."""
    phi = min(float(light.phi) * 1.6, math.radians(170.0))
    return eqx.tree_at(lambda lt: (lt.phi, lt.theta, lt.diffuse), light,
                       (jnp.asarray(phi, light.phi.dtype),
                        jnp.asarray(0.3 * phi, light.theta.dtype), 0.3 * light.diffuse))


def model_error_floor(result: FitResult, model_error: float = MODEL_ERROR) -> float:
    """The floor ``s_model^2`` of ``RSS / n`` for the targets of ``result``: the mean over
    them (by residual count) of ``(model_error x peak)^2``, with ``peak`` the 99.5th
    percentile of a target's fitted pixels' brightest channel (``Target.peak``)."""
    total, count = 0.0, 0
    for t in result.targets:
        size = 3 * int(np.count_nonzero(t.mask))
        total += size * (model_error * t.peak()) ** 2
        count += size
    return total / count if count else 0.0


def pixel_rss(result: FitResult) -> tuple[float, int]:
    """``(RSS, n)`` of ``fit - target`` over the fitted pixels' channels of every target:
    what the model-error floor bounds. The solve's own ``result.rss`` also holds the
    censored stage's likelihood terms for channels at the black level (8-bit and JPEG
    photos), which are no squared error: scored with them, one-spot fits of JPEG photos of
    one light sat above the floor and gained a dim second spot (E1)."""
    rss, n = 0.0, 0
    for img, t in zip(result.images, result.targets):
        d = (np.asarray(img, np.float64) - np.asarray(t.image, np.float64))[t.mask]
        rss += float(np.sum(d * d))
        n += int(d.size)
    return (rss if math.isfinite(rss) else math.inf), n


def floored_bic(rss: float, n: int, k: int, floor: float = 0.0) -> float:
    """``n ln(max(RSS / n, floor)) + k ln(n)``; ``floor = 0`` is plain BIC."""
    return n * math.log(max(rss / n, floor, 1e-300)) + k * math.log(n)


def separate_spot(result: FitResult, floor: float) -> tuple[SpotLight | None, str]:
    """A second spot aimed at light the one-spot fit ``result`` leaves unexplained, or None,
    and a sentence saying why.

    The unexplained light is the target minus the fit (mean of the channels, smoothed over
    about 1.5 pixels) where it exceeds three times the floor RMSE, on the first target; its
    largest connected region by excess light is taken. Seen from the fitted spot, its
    weighted centre lies ``offset`` off the spot's axis, and its pixels spread over an
    angular radius ``r`` about that centre (sqrt 2 times their RMS angle, a uniform disc's
    radius). Where ``offset > r`` the spot's axis misses the region: a light of its own,
    not a ring of the spot's profile (which is centred on the axis). The seed sits at the
    spot's place, aimed at the centre, with ``phi = 2.5 r``, ``theta = 1.2 r`` and a
    brightness in the ratio of the region's peak to the fit's.
    """
    from scipy import ndimage
    from skimage.measure import label

    from ._init import scene_pixels
    from ._problem import _render_cache

    light = result.lights[0]
    if not (result.targets and result.images and isinstance(light, SpotLight)):
        return None, "no one-spot fit to look at"
    t, fit_img = result.targets[0], np.asarray(result.images[0], np.float64)
    mask = np.asarray(t.mask, bool)
    diff = (np.asarray(t.image, np.float64) - fit_img).mean(-1) * mask
    weight = ndimage.gaussian_filter(mask.astype(np.float64), 1.5)
    smooth = ndimage.gaussian_filter(diff, 1.5) / np.maximum(weight, 1e-12)
    regions = label(mask & (smooth > 3.0 * math.sqrt(floor)), connectivity=2)
    if regions.max() == 0:
        return None, "no region of unexplained light above three times the floor"
    excess = ndimage.sum(np.maximum(smooth, 0.0), regions, np.arange(1, regions.max() + 1))
    best = int(np.argmax(excess)) + 1
    px = scene_pixels(t, _render_cache(t, "vertex"))
    row_of = np.full(mask.size, -1)
    row_of[px["index"]] = np.arange(px["index"].size)  # flat pixel -> row of its geometry
    rows = row_of[np.flatnonzero((regions == best).reshape(-1))]
    rows = rows[rows >= 0]
    if rows.size < 4:
        return None, "the unexplained region is too small"
    w = np.maximum(smooth.reshape(-1)[px["index"][rows]], 0.0)
    p1 = np.asarray(light.position, np.float64)
    d1 = np.asarray(light.direction, np.float64)
    d1 = d1 / np.linalg.norm(d1)
    v = px["pos"][rows] - p1
    v /= np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    centre = (w[:, None] * v).sum(0)
    centre /= np.linalg.norm(centre)
    offset = math.acos(float(np.clip(centre @ d1, -1.0, 1.0)))
    spread = np.arccos(np.clip(v @ centre, -1.0, 1.0))
    radius = math.sqrt(2.0 * float(np.sum(w * spread**2) / np.sum(w)))
    where = (f"the largest region of unexplained light lies {math.degrees(offset):.1f} deg "
             f"off the first spot's axis, radius {math.degrees(radius):.1f} deg")
    if offset <= radius:
        return None, where + ": the axis passes through it (a ring of the spot's profile)"
    peak = float(np.max(fit_img.mean(-1)[mask])) if mask.any() else 0.0
    ratio = float(np.max(smooth[regions == best])) / peak if peak > 0 else 0.5
    phi = min(2.5 * radius, math.radians(170.0))
    seed = SpotLight(light.position, centre, diffuse=float(np.clip(ratio, 0.05, 2.0))
                     * light.diffuse, ambient=light.ambient, specular=light.specular,
                     theta=0.48 * phi, phi=phi, falloff=1.0, attenuation=light.attenuation)
    return seed, where + ": a second spot is aimed at it"


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One (model, number of spots) fit of a selection and its score."""

    model: str
    lights: int
    result: FitResult
    n_params: int  # identifiable parameters (the Jacobian's rank)
    bic: float  # with the model-error floor: decides the number of spots
    plain_bic: float = math.inf  # without it: ranks the models of that number

    @classmethod
    def of(cls, model: str, lights: int, result: FitResult, floor: float = 0.0) -> Candidate:
        """A fit scored as :func:`select_model` scores its candidates (also for fits it
        does not make itself): BIC with the identifiable parameters and the model-error
        ``floor`` of ``RSS / n`` (0: plain BIC) over the fitted pixels (:func:`pixel_rss`),
        inf where the fit ended non-finite."""
        k = int(result.identifiability.rank)
        rss, n = pixel_rss(result)
        ok = math.isfinite(result.rss) and math.isfinite(rss) and n
        return cls(model, lights, result, k, floored_bic(rss, n, k, floor) if ok else math.inf,
                   floored_bic(rss, n, k) if ok else math.inf)

    def row(self) -> dict:
        r = self.result
        rss, n = pixel_rss(r)
        return {"model": self.model, "lights": self.lights, "status": r.status.value,
                "rmse": None if r.metrics is None else r.metrics.rmse, "rss": rss,
                "n": n, "n_params": self.n_params, "bic": self.bic,
                "bic_plain": self.plain_bic}


@dataclasses.dataclass(frozen=True)
class Selection:
    """Every candidate of a model selection, best first (:func:`_rank`: the number of spots
    by the floored BIC, the models of that number by plain BIC). ``best`` is the winner's
    :class:`~difflight.FitResult`; ``floor_rmse`` the model-error floor as an RMSE;
    ``notes`` what was not fitted and why."""

    candidates: tuple[Candidate, ...]
    floor_rmse: float = 0.0
    notes: tuple[str, ...] = ()

    @property
    def best(self) -> FitResult:
        return self.candidates[0].result

    def table(self) -> list[dict]:
        """One row per candidate, best first (the JSON result's ``models``)."""
        return [c.row() for c in self.candidates]

    def ranking(self) -> str:
        """The ranking as a text table (what the CLI prints)."""
        lines = [f"{'rank':>4}  {'model':8} {'spots':>5}  {'status':10} {'RMSE':>10} "
                 f"{'k':>3} {'BIC':>14}"]
        for i, c in enumerate(self.candidates, 1):
            rmse = c.result.metrics.rmse if c.result.metrics is not None else math.nan
            lines.append(f"{i:4d}  {c.model:8} {c.lights:5d}  {c.result.status.value:10} "
                         f"{rmse:10.4g} {c.n_params:3d} {c.bic:14.6g}")
        lines.append(f"model-error floor: RMSE {self.floor_rmse:.4g}")
        return "\n".join(lines + list(self.notes))

    def get(self, model: str, lights: int = 1) -> Candidate:
        for c in self.candidates:
            if c.model == model and c.lights == lights:
                return c
        raise KeyError(f"no candidate {model!r} with {lights} light(s)")


class _Labelled(Monitor):
    """Passes everything on to ``inner``, with each stage named after the candidate."""

    def __init__(self, inner: Monitor, label: str):
        self.inner, self.label = inner, label

    def stage(self, name: str) -> None:
        self.inner.stage(f"[{self.label}] {name}")

    def progress(self, step: int, loss: float) -> None:
        self.inner.progress(step, loss)

    def note(self, text: str) -> None:
        self.inner.note(f"[{self.label}] {text}")

    def should_stop(self) -> bool:
        return self.inner.should_stop()


def select_model(targets, scene, options: FitOptions = FitOptions(), *, models=MODELS,
                 max_lights: int = 2, free=DEFAULT_FREE, monitor: Monitor | None = None,
                 model_error: float | None = None) -> Selection:
    """Fit every (model, number of spots) candidate with ``options`` (its ``model`` is
    replaced by each candidate's) and rank them by BIC with a model-error floor of
    ``model_error`` (default ``options.model_error``) times the target's peak (RMSE; 0 for
    plain BIC; see the module). The candidates are not rechecked (``FitOptions.recheck``);
    the winner is, if ``options.recheck``.

    Every model is fitted with one spot first. Two-spot candidates are fitted only where the
    best one-spot fit is above the floor (otherwise none can score better), from the model's
    one-spot fit (for a spill, the first guess where that did not find its cone) plus a
    second spot that also frees its ``diffuse`` (its share of the light):
    aimed at a region of light the best one-spot fit leaves unexplained off its axis
    (:func:`separate_spot`; both spots then free ``direction`` too), or else a wider, dimmer
    spill on the same axis (:func:`spill_guess`, hot spot plus spill). Work is shared: the
    targets are rasterized once and compiled programs are reused (both are cached by scene);
    the later one-spot candidates start from the fitted light of the first fit of a model
    using both cone angles (d3d9 with the default order) that converged with its cone
    determined (``init="scene"``; from the first guess again where that ends non-finite).
    On the Cycles facing wall that took gltf, paper and opengl from 28, 40 and 81
    iterations to 15, 21 and 69, with RMSEs as low or lower
    (``experiments/results/bench-realistic-cpu.md``).
    Progress stages are labelled with the candidate.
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
    model_error = options.model_error if model_error is None else model_error
    if not (math.isfinite(model_error) and model_error >= 0):
        raise ValueError(f"model_error must be a number >= 0, got {model_error!r}")
    check, options = options.recheck, options.replace(recheck=False)
    starts: dict[tuple[str, int], tuple[list, list]] = {}  # (lights, free) of each candidate
    singles: dict[str, FitResult] = {}
    notes: list[str] = []
    source = None  # the first model using both cone angles whose fit found its cone
    for model in models:
        starts[model, 1] = ([spots[0]], [free])
        opts, origin = options, ""
        if source is not None:
            starts[model, 1] = ([singles[source].lights[0]], [free])
            opts, origin = options.replace(init="scene"), f" (from {source}'s fit)"
        res = _candidate_fit(targets, scene, opts, model, *starts[model, 1], monitor,
                             origin)
        if origin and _failed(res):  # a start unsuited
            starts[model, 1] = ([spots[0]], [free])
            res = _candidate_fit(targets, scene, options, model, *starts[model, 1], monitor)
        singles[model] = res
        if res.status.value == "interrupted":
            break
        if source is None and model in _BOTH_CONES and _cone_fitted(res):
            source = model
            notes.append(f"one-spot candidates after {model} started from its fit")
    floor = model_error_floor(next(iter(singles.values())), model_error)

    def scored(model, n_lights, res):
        return Candidate.of(model, n_lights, res, floor)

    candidates = [scored(m, 1, r) for m, r in singles.items()]
    interrupted = any(r.status.value == "interrupted" for r in singles.values())
    finite = [c for c in candidates if math.isfinite(c.bic)]
    per_pixel = {id(c): pixel_rss(c.result) for c in finite}
    mse = {k: rss / max(n, 1) for k, (rss, n) in per_pixel.items()}
    best_ratio = (min(mse.values()) / floor if finite and floor > 0 else math.inf)
    if max_lights >= 2 and not interrupted and best_ratio <= 1.0:
        best = min(finite, key=lambda c: mse[id(c)])
        notes.append(f"two-spot candidates not fitted: the best one-spot fit ({best.model}, "
                     f"RMSE {math.sqrt(mse[id(best)]):.4g}) is "
                     f"within the model-error floor (RMSE {math.sqrt(floor):.4g}, "
                     f"{100 * model_error:g}% of the peak), so no two-spot model can score "
                     "better")
    elif max_lights >= 2 and not interrupted:
        best = min(finite, key=lambda c: c.bic) if finite else candidates[0]
        separate, why = separate_spot(best.result, floor)
        notes.append(why)
        if separate is None:  # hot spot plus spill: the second spot shares the first's axis
            free2 = [free, tuple(dict.fromkeys(free + ("diffuse",)))]
        else:  # two lights: each aims at its own region, the first's guessed aim is moot
            free2 = [tuple(dict.fromkeys(free + ("direction",))),
                     tuple(dict.fromkeys(free + ("diffuse", "direction")))]
        for model, single in singles.items():
            # From the one-spot fit; a spill pair only where that found its cone, else from
            # the first guess (E4's spot plus spill: d3d9's one spot at phi 180 / theta 0.16
            # / falloff 21 widened to a spill ended at RMSE 0.0206, the guess widened at the
            # truth, 0.0035). A separate pair keeps the fit, which found one of the lights.
            start = spots[0] if _failed(single) or (
                separate is None and not _cone_fitted(single)) else single.lights[0]
            second = spill_guess(start) if separate is None else separate
            starts[model, 2] = ([start, second], free2)
            res = _candidate_fit(targets, scene, options, model, *starts[model, 2], monitor)
            candidates.append(scored(model, 2, res))
            if res.status.value == "interrupted":
                break
    _rank(candidates)
    top = candidates[0]
    if check and _inconsistent(top.result):
        lights, free_top = starts[top.model, top.lights]
        again = recheck(top.result, targets, scene, options.replace(model=top.model),
                        free=free_top, lights=lights, monitor=_Labelled(monitor, "the choice"))
        candidates[0] = scored(top.model, top.lights, again)
        _rank(candidates)
    return Selection(tuple(candidates), floor_rmse=math.sqrt(floor), notes=tuple(notes))


def _rank(candidates: list[Candidate]) -> None:
    """Best first, in place: the number of spots by the floored BIC (then fewer
    parameters); among the candidates with that number, the models by plain BIC. Under the
    floor all fits tie, which is right for adding a light for a tiny gain but would hide a
    clearly better model of the same size (E4: gltf's flat top, chi2 0.97 and structured,
    beat the d3d9 truth's 0.53 by one parameter fewer)."""
    if not candidates:
        return
    count = min(candidates, key=lambda c: (c.bic, c.n_params, c.lights)).lights
    candidates.sort(key=lambda c: (c.lights != count,
                                   c.plain_bic if c.lights == count else c.bic, c.n_params))


# Models whose spot factor uses theta and phi (opengl ignores theta): a fit of one is a
# start for the others, opengl included (from the image with OpenGL's exponent read, tried
# in session 9, it took 37 iterations on the Cycles facing wall against 69, but ended in
# worse minima on E4's flat top and bell: RMSE 0.0257 and 0.0096 against 0.0178 and 0.0077).
_BOTH_CONES = ("d3d9", "paper", "gltf")


def _failed(res: FitResult) -> bool:
    """Ended non-finite or diverged: no start for another candidate."""
    return res.status.value in ("nonfinite", "diverged")


def _cone_fitted(res: FitResult) -> bool:
    """Converged with its cone angles determined and off their bounds: a start for the
    other models (a cone at phi 180 with theta 0 made gltf's smoothstep non-finite)."""
    ident = res.identifiability
    cone = [n for n in (*ident.undetermined, *ident.at_bound)
            if n.startswith("light0.theta") or n.startswith("light0.phi")]
    return res.status.value == "converged" and not cone


def _candidate_fit(targets, scene, options, model, lights, free, monitor,
                   origin: str = "") -> FitResult:
    label = f"{model}, {len(lights)} spot{'s' if len(lights) > 1 else ''}"
    monitor.stage(f"candidate {label}{origin}")
    return fit(targets, scene, options.replace(model=model), free=free, lights=lights,
               monitor=_Labelled(monitor, label))
