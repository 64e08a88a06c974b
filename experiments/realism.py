"""E1 of issue 4: is the paper's unclamped spot "more realistic" than D3D9's?

The seed paper (Su, Chen, Guo 2006) claims its vertex-shader spot (``paper``: the spot factor
keeps rising toward the axis inside the inner cone, no clamp) looks more like a real light than
Direct3D 9's fixed-function spot (``d3d9``: flat inside the inner cone). We test the claim on
targets standing in for photos of real lights that none of the compared models made:

* a small physically based per-pixel renderer of our own (numpy, below): a Lambertian wall
  (albedo 0.7) seen by the camera of ``data/demo_scene.toml``, lit by a point source with a
  beam profile ``I(angle off axis)``: radiance = albedo/pi * I(alpha) * cos(incidence) / d^2,
  with no saturation. Four beams: (a) flat top with a soft edge (smoothstep in angle 20..25 deg
  half angle), (b) bell (Gaussian in angle, sigma 12 deg), (c) narrow hot spot plus wide dim
  spill (Gaussians 5 deg and 0.15 x 25 deg), (d) a cos^20 lobe;
* Mitsuba 3 renders (``data/mitsuba/spot_wall``, ``spot_wall_floor``: a linear-in-angle spot;
  the second has a floor that bounces light onto the wall).

Every target is used clean (linear float) and "as a photo would arrive": exposure scaled to a
peak of 0.8, 1% Gaussian sensor noise, sRGB 8-bit PNG and JPEG (quality 95), written and
re-read with ``dl.write_image``/``dl.read_image``. Each of d3d9, paper, opengl and gltf is
fitted with one spot and with two (hot spot + wider dimmer spill) by ``dl.select_model``,
from the same first guess, and ranked by BIC with identifiable-parameter counts. A d3d9 fit started
at Theta = 1 deg is added to test whether d3d9 reaches the paper's zero-inner-cone shape.

Writes ``experiments/results/realism.md`` and ``realism-profiles.png``. Usage::

    python experiments/realism.py            # full (10-25 min on 2 shared CPU cores; targets
                                             # left when --budget-min 45 has passed are skipped)
    python experiments/realism.py --from-json  # rewrite realism.md from realism.json only
    python experiments/realism.py --quick    # one beam, clean + JPEG, 32x32 (test suite)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np
from common import DATA, RESULTS, spot, with_lights
from common import wall_scene as _wall_scene
from make_blender_targets import cast_pixels, d3d9_ramp
from make_mitsuba_targets import TARGETS as MITSUBA_TARGETS
from make_mitsuba_targets import WALL as WALL_QUAD

import difflight as dl

MITSUBA = os.path.join(DATA, "mitsuba")

# Geometry of data/demo_scene.toml (3x3 wall in y = 0 facing -y, camera 3 units in front,
# spot 1.2 units in front shining +y).
EYE, LOOK, UP, FOV = (0.0, -3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 39.6
WALL_N, WALL_UP, WALL_SIZE = (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (3.0, 3.0)
LIGHT_POS, LIGHT_DIR = (0.0, -1.2, 0.0), (0.0, 1.0, 0.0)
ALBEDO = 0.7
FREE = ("theta", "phi", "falloff", "attenuation", "diffuse")
GUESS = dict(theta=20.0, phi=60.0, falloff=1.0, attenuation=(0.5, 0.1, 0.5))  # degrees (full)
PHOTO_PEAK, NOISE = 0.8, 0.01


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _gauss(a, s):
    return np.exp(-0.5 * (a / s) ** 2)


# Beam profiles I(alpha), alpha = half angle off the axis in degrees; peak 1.
BEAMS = {
    "flat-top": (lambda a: 1.0 - _smoothstep(20.0, 25.0, a),
                 "flat top, smoothstep edge 20..25 deg (half angle)"),
    "bell": (lambda a: _gauss(a, 12.0), "Gaussian in angle, sigma 12 deg"),
    "hotspot+spill": (lambda a: (_gauss(a, 5.0) + 0.15 * _gauss(a, 25.0)) / 1.15,
                      "Gaussian 5 deg + 0.15 x Gaussian 25 deg"),
    "cos^20": (lambda a: np.cos(np.radians(np.minimum(a, 90.0))) ** 20,
               "cos^20 lobe (half maximum at 15.0 deg)"),
}


def camera_rays(width: int, height: int):
    """Eye and unit ray directions (H, W, 3) through the pixel centres (numpy, own code):
    pixel centres at +0.5, row 0 at the top, horizontal field of view FOV."""
    eye, look, up = (np.asarray(v, np.float64) for v in (EYE, LOOK, UP))
    fwd = (look - eye) / np.linalg.norm(look - eye)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    focal = (width / 2) / math.tan(math.radians(FOV) / 2)
    x = (np.arange(width) + 0.5 - width / 2) / focal
    y = -(np.arange(height)[:, None] + 0.5 - height / 2) / focal
    x, y = np.broadcast_arrays(x[None, :], y)
    d = x[..., None] * right + y[..., None] * true_up + fwd
    return eye, d / np.linalg.norm(d, axis=-1, keepdims=True)


def render_beam(profile, width: int, height: int, intensity: float = 1.0,
                light_pos=LIGHT_POS, light_dir=LIGHT_DIR) -> np.ndarray:
    """Physically based render of the wall: per pixel centre, intersect the camera ray with the
    wall plane; E = I(alpha) cos(incidence) / d^2; radiance = albedo / pi * E (grey, linear).
    ``profile`` None is an isotropic point source (I = 1)."""
    eye, rays = camera_rays(width, height)
    n = np.asarray(WALL_N, np.float64)
    t = -(eye @ n) / (rays @ n)                     # plane through the origin, normal n
    p = eye + t[..., None] * rays
    u = np.cross(np.asarray(WALL_UP), n)
    on_wall = (t > 0) & (np.abs(p @ u) <= WALL_SIZE[0] / 2) & (
        np.abs(p @ np.asarray(WALL_UP)) <= WALL_SIZE[1] / 2)
    to_light = np.asarray(light_pos, np.float64) - p
    d = np.linalg.norm(to_light, axis=-1)
    ldir = to_light / d[..., None]
    cos_inc = np.maximum(ldir @ n, 0.0)
    axis = np.asarray(light_dir, np.float64) / np.linalg.norm(light_dir)
    alpha = np.degrees(np.arccos(np.clip(-(ldir @ axis), -1.0, 1.0)))
    prof = np.ones_like(alpha) if profile is None else profile(alpha)
    radiance = ALBEDO / math.pi * intensity * prof * cos_inc / d**2
    radiance = np.where(on_wall, radiance, 0.0)
    return np.repeat(radiance[..., None], 3, axis=-1).astype(np.float32)


def wall_scene(res: int, subdiv: int = 64) -> dl.Scene:
    """The wall of ``data/demo_scene.toml`` (EYE, FOV, WALL_* above) with the first guess."""
    return _wall_scene(res, subdiv, [guess_spot()], size=WALL_SIZE[0], fov_deg=FOV,
                       albedo=ALBEDO)


def guess_spot(position=LIGHT_POS, direction=LIGHT_DIR, diffuse=1.0, theta=None):
    g = GUESS
    return spot(g["theta"] if theta is None else theta, g["phi"], falloff=g["falloff"],
                attenuation=g["attenuation"], position=position, direction=direction,
                diffuse=diffuse)


def geometry_check(res: int) -> dict:
    """Own renderer vs difflight (pixel shading) for an isotropic point light with
    attenuation (0, 0, 1): difflight = albedo * cos / d^2 = pi x ours."""
    scene = wall_scene(res, 8)
    pl = dl.PointLight(LIGHT_POS, diffuse=(1.0, 1.0, 1.0), attenuation=(0.0, 0.0, 1.0))
    ref = np.asarray(dl.render(scene, [pl], shading="pixel", saturate=False), np.float64)
    own = render_beam(None, res, res).astype(np.float64) * math.pi
    diff = np.abs(ref - own) / np.max(ref)
    rel, med = float(np.max(diff)), float(np.median(diff))
    # Every pixel agrees to float32 rounding (before issue 11 a few near triangle edges
    # differed by up to ~1e-3: the soft rasterizer blended neighbouring faces there).
    return {"max_rel_diff": rel, "median_rel_diff": med, "passed": rel < 1e-5 and med < 1e-6,
            "resolution": res, "subdivisions": 8}


def best_d3d9(quads, position, direction, profile, res: int) -> dict:
    """The D3D9 spot (phi, theta, falloff; full angles in degrees) whose image is closest in
    least squares over the pixels to a beam ``profile(cos off-axis)`` lit on ``quads``
    (direct light, Lambertian, inverse square, the camera of ``data/demo_scene.toml``):
    numpy ray casting (``make_blender_targets.cast_pixels``) and scipy, independent of
    difflight, from four starts, with wide bounds (falloff up to 500, phi up to 180) so that
    a peaked beam's optimum (theta ~ 0, phi 180, the falloff shaping the lobe) is not cut.
    It is the truth a one-spot ``d3d9`` fit of the target is judged against."""
    from scipy.optimize import least_squares

    _, rho, geo, d = cast_pixels(quads, position, direction, res)
    geo = geo / d**2
    target = geo * profile(rho)
    best = None
    for x0 in ([50.0, 40.0, 1.0], [170.0, 1.0, 20.0], [90.0, 1.0, 5.0], [60.0, 20.0, 1.0]):
        sol = least_squares(lambda x: geo * d3d9_ramp(rho, *x) - target, x0,
                            bounds=([1.0, 0.01, 0.05], [180.0, 179.9, 500.0]),
                            x_scale=[1.0, 1.0, 0.1], diff_step=1e-5)
        if best is None or sol.cost < best.cost:
            best = sol
    phi, theta, falloff = (float(x) for x in best.x)
    return {"phi_deg": phi, "theta_deg": theta, "falloff": falloff,
            "rms_over_max": math.sqrt(2 * best.cost / rho.size) / float(target.max())}


def _angle_profile(beam):
    return lambda rho: beam(np.degrees(np.arccos(np.clip(rho, -1.0, 1.0))))


def _mitsuba_profile(cutoff_deg: float, beam_deg: float):
    c, b = math.radians(cutoff_deg), math.radians(beam_deg)
    return lambda rho: np.clip((c - np.arccos(np.clip(rho, -1.0, 1.0))) / (c - b), 0.0, 1.0)


def photo(image: np.ndarray, rng: np.random.Generator, path: str) -> np.ndarray:
    """Exposure to a peak of PHOTO_PEAK, + Gaussian noise (NOISE x peak), written as 8-bit sRGB
    (PNG or JPEG q95 by the extension) and read back as linear."""
    img = image.astype(np.float64) * (PHOTO_PEAK / float(image.max()))
    img = img + rng.normal(0.0, NOISE * PHOTO_PEAK, img.shape)
    dl.write_image(path, np.clip(img, 0.0, 1.0).astype(np.float32))
    return dl.read_image(path)


def make_targets(quick: bool, tmp: str) -> list[dict]:
    """Each: name, variant, image (linear array), path (photo file or None), scene, guess."""
    res = 32 if quick else 128
    rng = np.random.default_rng(0)
    beams = ["bell"] if quick else list(BEAMS)
    variants = ["jpeg"]  # png8 (noise + 8-bit PNG) was cut for time: jpeg includes it
    out = []
    scene = wall_scene(res, 16 if quick else 64)
    for name in beams:
        clean = render_beam(BEAMS[name][0], res, res)
        clean *= 0.5 / float(clean.max())   # clean target peak 0.5 (no clamp reached)
        best = best_d3d9((WALL_QUAD,), LIGHT_POS, LIGHT_DIR, _angle_profile(BEAMS[name][0]),
                         res)
        out.append(dict(name=name, variant="clean", image=clean, path=None, scene=scene,
                        guess=guess_spot(), desc=BEAMS[name][1], best=best))
        for v in variants:
            path = os.path.join(tmp, f"{name}.{ 'png' if v == 'png8' else 'jpg'}")
            out.append(dict(name=name, variant=v, image=photo(clean, rng, path), path=path,
                            scene=scene, guess=guess_spot(), desc=BEAMS[name][1], best=best))
    if not quick:
        for name in ("spot_wall", "spot_wall_floor"):
            sc = dl.load_scene(os.path.join(MITSUBA, f"{name}.toml"))
            (lt,) = sc.lights
            clean = dl.read_image(os.path.join(MITSUBA, f"{name}.exr"))
            g = guess_spot(tuple(np.asarray(lt.position)), tuple(np.asarray(lt.direction)))
            meta = json.load(open(os.path.join(MITSUBA, f"{name}.json")))
            desc = (f"Mitsuba 3, linear-in-angle spot {meta['light']['beam_width_deg']}.."
                    f"{meta['light']['cutoff_angle_deg']} deg"
                    + (", floor bounce" if "floor" in name else ""))
            mt = MITSUBA_TARGETS[name]
            best = best_d3d9(mt.quads, mt.light.position, mt.light.direction,
                             _mitsuba_profile(mt.light.cutoff_angle, mt.light.beam_width),
                             clean.shape[0])
            out.append(dict(name=name, variant="clean", image=clean, path=None, scene=sc,
                            guess=g, desc=desc, best=best))
            for v in variants:
                path = os.path.join(tmp, f"{name}.{'png' if v == 'png8' else 'jpg'}")
                out.append(dict(name=name, variant=v, image=photo(clean, rng, path),
                                path=path, scene=sc, guess=g, desc=desc, best=best))
    out.sort(key=lambda t: t["variant"] != "clean")  # clean first: time cuts hit photos
    for t in out:  # same first guess for all models: brightness matched to the target peak
        probe = np.asarray(dl.render(t["scene"], [t["guess"]], model="d3d9", shading="pixel",
                                     saturate=False))
        t["guess"] = guess_spot(tuple(np.asarray(t["guess"].position)),
                                tuple(np.asarray(t["guess"].direction)),
                                diffuse=float(t["image"].max()) / float(probe.max()))
    return out


def table_row(t: dict, model: str, n_lights: int, res: dl.FitResult, k: int,
            score: float) -> dict:
    """One row of the tables: a fit of target ``t`` with ``n_lights`` spots, its identifiable
    parameters ``k`` and BIC ``score``."""
    row = res.row(0)
    m = res.metrics
    return {"target": t["name"], "variant": t["variant"], "model": model,
            "lights": n_lights, "status": row["status"], "iterations": row["iterations"],
            "rmse": math.nan if m is None else m.rmse,
            "ssim": math.nan if m is None else m.ssim,
            "de2000": math.nan if m is None else m.delta_e2000, "rss": res.rss,
            "n": res.n_residuals, "k": k, "bic": score,
            "theta_deg": row["theta_deg"], "phi_deg": row["phi_deg"], "falloff": row["falloff"],
            "theta2_deg": res.row(1)["theta_deg"] if n_lights == 2 else None,
            "phi2_deg": res.row(1)["phi_deg"] if n_lights == 2 else None,
            "undetermined": list(res.identifiability.undetermined),
            "seconds": res.time_s["total"], "image": np.asarray(res.images[0]),
            **judge(t, model, n_lights, res)}


def judge(t: dict, model: str, n_lights: int, res: dl.FitResult) -> dict:
    """Goodness, the cone against the target's best D3D9 light (``t["best"]``; one-spot
    ``d3d9`` fits only: other models' angles mean other things), and whether the fit is a
    silent failure: ``converged`` (exit 0) and either its cone is wrong (Phi more than 1
    degree or Theta more than 2 degrees off the best D3D9 light, or theta, phi or falloff
    more than 4 reported sd off it) or its own goodness check says inconsistent."""
    g, row, best = res.goodness, res.row(0), t.get("best")
    out = {"chi2_red": None if g is None else g.chi2_red,
           "chi2_model": None if g is None else g.chi2_model,
           "autocorr": None if g is None else g.autocorr,
           "consistent": None if g is None else bool(g.consistent),
           "best_theta_deg": None, "best_phi_deg": None, "best_falloff": None,
           "err_theta_deg": None, "err_phi_deg": None, "max_err_sd": None, "cone_wrong": None}
    if best is not None and model == "d3d9" and n_lights == 1:
        out.update(best_theta_deg=best["theta_deg"], best_phi_deg=best["phi_deg"],
                   best_falloff=best["falloff"])
        et = row["theta_deg"] - best["theta_deg"]
        ep = row["phi_deg"] - best["phi_deg"]
        zs = []
        for key in ("theta_deg", "phi_deg", "falloff"):
            sd = row.get(f"std_{key}")
            if sd is not None and sd > 0 and math.isfinite(sd):
                zs.append(abs(row[key] - best[key]) / sd)
        z = max(zs) if zs else None
        out.update(err_theta_deg=et, err_phi_deg=ep, max_err_sd=z,
                   cone_wrong=bool(abs(ep) > 1.0 or abs(et) > 2.0 or (z is not None and z > 4)))
    reasons = []
    if res.status.value == "converged":
        if out["cone_wrong"]:
            reasons.append("cone" if abs(out["err_phi_deg"]) > 1.0
                           or abs(out["err_theta_deg"]) > 2.0 else "sd")
        if out["consistent"] is False:
            reasons.append("goodness")
    out["silent"] = "+".join(reasons)
    return out


def options(max_steps: int) -> dl.FitOptions:
    return dl.FitOptions(max_steps=max_steps, shading="pixel")


def target_of(t: dict):
    return t["path"] if t["path"] is not None else t["image"]


def fit_models(t: dict, max_lights: int, max_steps: int = 300) -> list[dict]:
    """Every model with one spot (and two: hot spot + spill) by ``dl.select_model``, from the
    target's first guess: one row per candidate, in the order model, spots."""
    sel = dl.select_model(target_of(t), with_lights(t["scene"], [t["guess"]]),
                          options(max_steps), models=dl.MODELS, max_lights=max_lights,
                          free=FREE)
    rows = []
    top = sel.candidates[0]
    for model in dl.MODELS:
        for n in range(1, max_lights + 1):
            try:
                c = sel.get(model, n)
            except KeyError:  # a two-spot candidate below the model-error floor: not fitted
                continue
            rows.append(table_row(t, model, n, c.result, c.n_params, c.bic))
            rows[-1]["winner"] = (model, n) == (top.model, top.lights)
    return rows


def fit_one(t: dict, model: str, guess, max_steps: int = 300) -> dict:
    """One fit with one spot from ``guess``."""
    res = dl.fit(target_of(t), t["scene"], options(max_steps).replace(model=model), free=FREE,
                 lights=[guess])
    c = dl.Candidate.of(model, 1, res, dl.model_error_floor(res))
    return {**table_row(t, model, 1, res, c.n_params, c.bic), "winner": False}


def label(r: dict) -> str:
    return r["model"] + ("" if r["lights"] == 1 else " x2") + r.get("tag", "")


def plot_profiles(targets, rows, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clean = [t for t in targets if t["variant"] == "clean"]
    ncol = min(3, len(clean))
    nrow = math.ceil(len(clean) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.0 * ncol, 3.0 * nrow), squeeze=False)
    colours = {"d3d9": "C0", "paper": "C3", "opengl": "C2", "gltf": "C1"}
    for ax, t in zip(axes.flat, clean):
        img = t["image"][..., 1]
        row = int(np.argmax(img.max(axis=1)))
        peak = float(img.max())
        x = np.arange(img.shape[1])
        ax.plot(x, img[row] / peak, "k-", lw=2.2, label="target")
        for r in rows:
            if r["target"] != t["name"] or r["variant"] != "clean" or r.get("tag"):
                continue
            ls = "-" if r["lights"] == 1 else ":"
            ax.plot(x, r["image"][row, :, 1] / peak, ls, color=colours[r["model"]], lw=1.1,
                    label=label(r))
        ax.set_title(f"{t['name']} (row {row})", fontsize=9)
        ax.set_xlabel("pixel column", fontsize=8)
        ax.set_ylabel("radiance / target peak", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(clean):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)


def fmt(x, spec):
    return "n/a" if x is None or not math.isfinite(x) else format(x, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one beam, clean + JPEG, 32x32")
    ap.add_argument("--out-dir", default=RESULTS)
    ap.add_argument("--budget-min", type=float, default=45.0,
                    help="skip the remaining targets once this much wall time has passed")
    ap.add_argument("--from-json", action="store_true",
                    help="only rewrite realism.md from the realism.json of an earlier run")
    args = ap.parse_args(argv)
    if args.from_json:
        return rewrite_from_json(args)
    dl.enable_persistent_cache()
    t_start = time.perf_counter()
    res = 32 if args.quick else 128
    geo = geometry_check(res)
    print(f"geometry check: max rel diff {geo['max_rel_diff']:.2e}", flush=True)
    rows, skipped = [], []
    max_lights = 1 if args.quick else 2   # --quick: one light only (time)
    steps = 100 if args.quick else 300
    with tempfile.TemporaryDirectory() as tmp:
        targets = make_targets(args.quick, tmp)
        done = []
        for t in targets:
            if time.perf_counter() - t_start > 60 * args.budget_min:
                skipped.append(f"{t['name']}/{t['variant']}")
                continue
            done.append(t)
            for r in fit_models(t, max_lights, max_steps=steps):
                rows.append(r)
                print(f"{t['name']}/{t['variant']} {label(r)}: {r['status']} "
                      f"rmse {r['rmse']:.4g} bic {r['bic']:.1f} k {r['k']} "
                      f"({r['seconds']:.1f} s)", flush=True)
            # d3d9 started at a (nearly) zero inner cone: can d3d9 express the paper's shape?
            if t["variant"] != "clean":
                continue
            g0 = guess_spot(tuple(np.asarray(t["guess"].position)),
                            tuple(np.asarray(t["guess"].direction)),
                            diffuse=float(t["guess"].diffuse[0]), theta=1.0)
            r = fit_one(t, "d3d9", g0, max_steps=steps)
            r["tag"] = " (theta0=1)"
            rows.append(r)
            print(f"{t['name']}/{t['variant']} {label(r)}: {r['status']} theta "
                  f"{r['theta_deg']:.2f} bic {r['bic']:.1f}", flush=True)
    targets = done
    wall = time.perf_counter() - t_start
    os.makedirs(args.out_dir, exist_ok=True)
    plot_profiles(targets, rows, os.path.join(args.out_dir, "realism-profiles.png"))
    text = report(args.quick, targets, rows, geo, wall, skipped, res)
    with open(os.path.join(args.out_dir, "realism.md"), "w") as f:
        f.write(text)
    summary = [{k: v for k, v in r.items() if k != "image"} for r in rows]
    with open(os.path.join(args.out_dir, "realism.json"), "w") as f:
        json.dump({"geometry_check": geo, "rows": summary, "wall_s": wall,
                   "skipped": skipped, "quick": args.quick, "resolution": res,
                   "targets": [{k: t.get(k) for k in ("name", "variant", "desc", "best")}
                               for t in targets]}, f, indent=1)
    print(text)
    return 0


def rewrite_from_json(args) -> int:
    doc = json.load(open(os.path.join(args.out_dir, "realism.json")))
    rows = doc["rows"]
    targets = doc.get("targets")
    if targets is None:  # written before targets were stored: rebuild from the rows
        descs = {k: v[1] for k, v in BEAMS.items()}
        for name in ("spot_wall", "spot_wall_floor"):
            m = json.load(open(os.path.join(MITSUBA, f"{name}.json")))["light"]
            descs[name] = (f"Mitsuba 3, linear-in-angle spot {m['beam_width_deg']}.."
                           f"{m['cutoff_angle_deg']} deg"
                           + (", floor bounce" if "floor" in name else ""))
        targets = []
        for r in rows:
            t = {"name": r["target"], "variant": r["variant"], "desc": descs[r["target"]]}
            if t not in targets:
                targets.append(t)
    quick = doc.get("quick", False)
    text = report(quick, targets, rows, doc["geometry_check"], doc["wall_s"],
                  doc["skipped"], doc.get("resolution", 32 if quick else 128))
    with open(os.path.join(args.out_dir, "realism.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


def findings(targets, rows) -> list[str]:
    """Per target: does paper beat d3d9 (one light) by BIC and by image error?"""
    L = ["## Findings (generated from the table)", ""]
    holds, ties, fails, stuck = [], [], [], []
    for t in targets:
        rs = [r for r in rows if r["target"] == t["name"] and r["variant"] == t["variant"]]
        p = next(r for r in rs if r["model"] == "paper" and r["lights"] == 1)
        d = next(r for r in rs if r["model"] == "d3d9" and r["lights"] == 1
                 and not r.get("tag"))
        d0 = next((r for r in rs if r.get("tag")), None)
        dbest = min([d] + ([d0] if d0 else []), key=lambda r: r["bic"])
        key = f"{t['name']}/{t['variant']}"
        ratio = p["rmse"] / d["rmse"]
        s = (f"`{key}`: BIC paper - d3d9 = {p['bic'] - d['bic']:+.1f}, RMSE paper/d3d9 = "
             f"{ratio:.3f}, SSIM {p['ssim']:.4f} vs {d['ssim']:.4f}, dE2000 "
             f"{p['de2000']:.2f} vs {d['de2000']:.2f}; d3d9 Theta = {d['theta_deg']:.1f} deg"
             + (f" (from Theta0 = 1: {d0['theta_deg']:.1f} deg, BIC - paper "
                f"{d0['bic'] - p['bic']:+.1f})" if d0 else "")
             + f"; best d3d9 vs paper BIC {dbest['bic'] - p['bic']:+.1f}")
        if p["bic"] < d["bic"] and ratio < 0.99:
            holds.append(s)
        elif p["bic"] > d["bic"] and ratio > 1.01:
            fails.append(s)
        else:
            ties.append(s)
        if d0 is not None and d0["rmse"] > 2 * d["rmse"]:
            stuck.append(f"`{key}` (Theta {d0['theta_deg']:.1f} deg, phi {d0['phi_deg']:.1f}, "
                         f"{d0['iterations']} iterations, status {d0['status']}, RMSE "
                         f"{d0['rmse']:.3g} vs {d['rmse']:.3g} from Theta0 = 20)")
    for title, items in (("Claim holds (paper better by BIC and by >1% in RMSE)", holds),
                         ("Tie (the same image within 1% RMSE: d3d9 fits Theta ~ 0; the "
                          "BIC gap is the optimiser's last digits or one parameter)", ties),
                         ("Claim fails (d3d9 better by BIC and by >1% in RMSE)", fails)):
        L.append(f"**{title}:** " + ("none." if not items else ""))
        L += [f"- {x}" for x in items]
        L.append("")
    ln_n = math.log(max(r["n"] for r in rows))
    L += ["Reading: `paper` equals `d3d9` with Theta = 0 times a constant gain (reference "
          "section 2), and d3d9's bounded transform allows Theta -> 0, so every image `paper` "
          "makes `d3d9` makes too. Any BIC edge of `paper` at equal RMSE is one parameter, "
          f"ln(n) = {ln_n:.1f}, not realism: in `paper` Theta is a gauge (absorbed by the "
          "intensity), "
          "while d3d9 pays for Theta unless Theta is itself undetermined at its solution (as it "
          "was in the ties here, which have equal k). Where d3d9 with a fitted "
          "Theta > 0 fits better, the *clamp* (a flat top) is what the beam wants, and the "
          "paper's change hurts. The fair statement of the claim is therefore \"a zero inner "
          "cone fits this beam as well as any inner cone\", which is true for peaked beams "
          "and false for flat-topped ones.", ""]
    if stuck:
        L += ["Fitter note: d3d9 started at Theta0 = 1 deg did not leave its first guess on "
              + "; ".join(stuck) + ". The zero-inner-cone corner is a trap for the solver "
              "(apparently the bounded Theta transform is flat there), not a limit of the "
              "model: the same "
              "model from Theta0 = 20 deg found the flat top.", ""]
    return L


def goodness_cell(r: dict) -> str:
    if r.get("chi2_model") is None:
        return "n/a"
    return (f"{fmt(r['chi2_model'], '.3g')} / {fmt(r['autocorr'], '.2f')}"
            + ("" if r.get("consistent") is not False else " !"))


def error_cell(r: dict) -> str:
    if r.get("err_theta_deg") is None:
        return ""
    return (f"{r['err_theta_deg']:+.2f}, {r['err_phi_deg']:+.2f}; "
            f"{fmt(r['max_err_sd'], '.1f') if r.get('max_err_sd') is not None else 'n/a'}")


def silent_summary(targets, rows) -> list[str]:
    """The silent failures, the returned winners' first, then the other candidates'."""
    L = ["## Silent failures (generated from the table)", ""]
    refs = [t for t in targets if t.get("best")]
    if refs:
        L += ["Best D3D9 light per beam (truth for the one-spot `d3d9` fits; numpy ray casting "
              "and scipy least squares over the clean profile, direct light only, attenuation "
              "(0, 0, 1)): " + "; ".join(
                  f"`{t['name']}` theta {t['best']['theta_deg']:.2f} / phi "
                  f"{t['best']['phi_deg']:.2f} / falloff {t['best']['falloff']:.3g} (RMS "
                  f"{100 * t['best']['rms_over_max']:.2g}% of the peak)"
                  for t in refs if t["variant"] == "clean") + ".", ""]
    groups = (("winners `dl.select_model` returned", lambda r: r.get("winner")),
              ("other candidates (not rechecked by design)",
               lambda r: not r.get("winner") and not r.get("tag")),
              ("`d3d9 (theta0=1)` fits (`dl.fit`, rechecked)", lambda r: r.get("tag")))
    for title, keep in groups:
        rs = [r for r in rows if keep(r) and "silent" in r]
        bad = [r for r in rs if r["silent"]]
        L.append(f"- {title}: {len(bad)} of {len(rs)} silent"
                 + (": " + "; ".join(f"`{r['target']}/{r['variant']}` {label(r)} "
                                     f"({r['silent']}; {goodness_cell(r)}"
                                     + (f"; err {error_cell(r)}" if error_cell(r) else "")
                                     + ")" for r in bad) if bad else "."))
    ref = {t["name"]: t["best"] for t in targets if t.get("best")}
    glt = [r for r in rows if r.get("winner") and r["model"] == "gltf" and r["lights"] == 1
           and r["target"] in ref]
    wide = [r for r in glt if r["status"] == "converged" and (
        abs(r["phi_deg"] - ref[r["target"]]["phi_deg"]) > 1.0
        or abs(r["theta_deg"] - ref[r["target"]]["theta_deg"]) > 2.0)]
    L.append(f"- the cone rule applied to one-spot `gltf` winners too (D3D9's cone with the "
             f"falloff fixed at 2): {len(wide)} of {len(glt)} off"
             + (": " + "; ".join(f"`{r['target']}/{r['variant']}` theta "
                                 f"{r['theta_deg'] - ref[r['target']]['theta_deg']:+.2f}, phi "
                                 f"{r['phi_deg'] - ref[r['target']]['phi_deg']:+.2f}"
                                 for r in wide) if wide else "") + ".")
    one_lobe = [r for r in rows if r.get("winner") and r["target"] != "hotspot+spill"]
    two = [r for r in one_lobe if r["lights"] == 2 and r["status"] == "converged"]
    L.append(f"- by E4's spot-count rule (the winner `converged` with two spots for a one-lobe "
             f"beam of one light; `hotspot+spill` left out, its two lobes being what `x2` "
             f"models): {len(two)} of {len(one_lobe)}"
             + (": " + "; ".join(f"`{r['target']}/{r['variant']}` {label(r)} (second spot "
                                 f"theta {fmt(r['theta2_deg'], '.1f')} / phi "
                                 f"{fmt(r['phi2_deg'], '.1f')})" for r in two) if two else "")
             + ".")
    return L + [""]


def report(quick, targets, rows, geo, wall, skipped, res) -> str:
    cmd = "python experiments/realism.py" + (" --quick" if quick else "")
    machine = (f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}, jax "
               f"{jax.__version__} ({jax.default_backend()}), float32")
    seen = {}
    for t in targets:
        seen.setdefault(t["name"], t["desc"])
    L = ["# E1: is the paper's unclamped spot more realistic than D3D9's?", "",
         f"Command: `{cmd}` ({wall / 60:.1f} min wall). Machine: {machine}.", "",
         "Targets were made by renderers that are none of the compared models: our own numpy "
         f"physically based per-pixel renderer ({res}x{res}, camera and wall of "
         "`data/demo_scene.toml`, spot 1.2 in front, radiance = albedo/pi x I(alpha) cos / "
         "d^2, no saturation) and Mitsuba 3 (`data/mitsuba`). Variants: `clean` (linear "
         "float; own targets scaled to peak 0.5), `jpeg` (exposure to peak 0.8, 1% Gaussian "
         "noise, sRGB 8-bit, JPEG quality 95; a separate PNG variant was cut for time), all "
         "re-read with "
         "`dl.read_image`. The own renderer's pixel values are exact per pixel centre (no "
         "antialiasing). Fits: free `" + ",".join(FREE) + "`, pixel shading, "
         f"{16 if quick else 64}-subdivision wall, LM <= {100 if quick else 300} steps"
         f"{', one light only' if quick else ''}, one first guess per target for every model "
         "(theta 20, phi 60 full "
         "angles, falloff 1, attenuation (0.5, 0.1, 0.5), brightness matched to the peak); "
         "`x2` = two spots by `dl.select_model`'s defaults (fitted only where the best "
         "one-spot fit is above the model-error floor, 1% of the peak; the second spot aimed "
         "at unexplained light off the first's axis, else a wider, dimmer spill on it; "
         "diffuse free too); the winner is rechecked. BIC = n ln(max(RSS/n, floor^2)) + "
         "k ln(n), k = identifiable parameters "
         "(Jacobian rank; the gauges intensity x attenuation and, in `paper`, Theta x "
         "intensity cost nothing). `d3d9 (theta0=1)`: d3d9 started from Theta = 1 deg.", "",
         f"Renderer geometry check (isotropic point light, attenuation (0,0,1), difflight pixel "
         f"shading vs own renderer x pi, {geo['resolution']}x{geo['resolution']}): max relative "
         f"difference {geo['max_rel_diff']:.2e} (median {geo['median_rel_diff']:.1e}; "
         "bound 1e-5) -> "
         f"{'PASS' if geo['passed'] else 'FAIL'}.", "",
         "Skipped for time: " + (", ".join(skipped) or "none") + ".", "",
         "Beams: " + "; ".join(f"`{k}`: {v}" for k, v in seen.items()) + ".", ""]
    # Summary: paper vs d3d9 per target.
    L += ["## Summary: preferred model and paper vs d3d9 (one light)", "",
          "| target | variant | preferred (lowest BIC) | its status | silent | best 1-light | "
          "BIC paper - d3d9 | RMSE paper / d3d9 | d3d9 theta (deg) | best D3D9 theta / phi | "
          "d3d9(theta0=1) theta, BIC - paper |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in targets:
        rs = [r for r in rows if r["target"] == t["name"] and r["variant"] == t["variant"]]
        best = min((r for r in rs if not r.get("tag")), key=lambda r: (r["bic"], r["k"]))
        best1 = min((r for r in rs if r["lights"] == 1 and not r.get("tag")),
                    key=lambda r: (r["bic"], r["k"]))
        p = next(r for r in rs if r["model"] == "paper" and r["lights"] == 1)
        d = next(r for r in rs if r["model"] == "d3d9" and r["lights"] == 1 and not r.get("tag"))
        d0 = next((r for r in rs if r.get("tag")), None)
        d0s = "n/a" if d0 is None else (f"{d0['theta_deg']:.2f}, "
                                        f"{fmt(d0['bic'] - p['bic'], '+.1f')}")
        win = next((r for r in rs if r.get("winner")), best)
        ref = t.get("best")
        refs = "n/a" if not ref else f"{ref['theta_deg']:.2f} / {ref['phi_deg']:.2f}"
        L.append(f"| {t['name']} | {t['variant']} | {label(win)} | {win['status']} | "
                 f"{win.get('silent') or 'no'} | {label(best1)} | "
                 f"{fmt(p['bic'] - d['bic'], '+.1f')} | {fmt(p['rmse'] / d['rmse'], '.3f')} | "
                 f"{d['theta_deg']:.2f} | {refs} | {d0s} |")
    L += ["", "## All fits", "",
          "| target | variant | model | status | it | RMSE | SSIM | mean dE2000 | k | BIC | "
          "dBIC | theta | phi | falloff | returned | chi2_model / autocorr | theta, phi err "
          "(deg; sd) | silent | s |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
          "---|---|---|---|---|---|"]
    for t in targets:
        rs = [r for r in rows if r["target"] == t["name"] and r["variant"] == t["variant"]]
        b0 = min(r["bic"] for r in rs if not r.get("tag"))
        for r in rs:
            th = f"{r['theta_deg']:.1f}" + (
                f" / {r['theta2_deg']:.1f}" if r["lights"] == 2 else "")
            ph = f"{r['phi_deg']:.1f}" + (f" / {r['phi2_deg']:.1f}" if r["lights"] == 2 else "")
            L.append(f"| {t['name']} | {t['variant']} | {label(r)} | {r['status']} | "
                     f"{r['iterations']} | {r['rmse']:.3g} | {r['ssim']:.4f} | "
                     f"{r['de2000']:.3f} | {r['k']} | {fmt(r['bic'], '.1f')} | "
                     f"{fmt(r['bic'] - b0, '+.1f')} | {th} | {ph} | {r['falloff']:.3g} | "
                     f"{'yes' if r.get('winner') else ''} | {goodness_cell(r)} | "
                     f"{error_cell(r)} | {r.get('silent') or 'no'} | {r['seconds']:.0f} |")
    L += ["", "theta / phi: fitted full cone angles in degrees (first / second spot); dBIC: "
          "BIC minus the target's lowest; returned: the candidate `dl.select_model` returned "
          "(the only one it rechecks: the other candidates are reported as their solve ended). "
          "chi2_model / autocorr: the goodness check (`!` = inconsistent: chi2_model > 3 and "
          "autocorr > 0.6). theta, phi err: a one-spot `d3d9` fit minus the target's best D3D9 "
          "light (see below), and the largest |error| / reported sd over theta, phi and "
          "falloff. silent: the fit ended `converged` (exit 0) and `cone` (Phi > 1 or Theta "
          "> 2 degrees off the best D3D9 light), `sd` (within those but a parameter more than "
          "4 reported sd off it) or `goodness` (its own check says inconsistent). Profiles: "
          "`realism-profiles.png` (row through the spot centre, clean targets; solid one "
          "light, dotted two).", ""]
    L += silent_summary(targets, rows)
    L += findings(targets, rows)
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
