"""Section ``realistic`` of ``experiments/bench.py``: fits of targets difflight did not render
(Blender Cycles, ``data/blender``; Mitsuba 3, ``data/mitsuba``) from the rough first guess a
user would write, with ``init="auto"`` (the default) and ``init="scene"``; against scipy's
``least_squares`` on the same per-pixel model in the same run, and ``select_model`` (the CLI's
``--model all``) against one fit.

The right answer for a target is the D3D9 spot closest to it in the image
(``make_blender_targets.image_space_equivalent``: least squares over the pixels in numpy,
independent of difflight): the renderers' ramps are not D3D9's, so the nominal cone (Blender's
spot size and blend, Mitsuba's cutoff and beam width) is shown beside it.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import time

import numpy as np
from bench_core import Bench, Table, num, say
from make_blender_targets import TARGETS as CYCLES
from make_blender_targets import cast_pixels, d3d9_ramp, image_space_equivalent, smoothstep_profile
from make_mitsuba_targets import TARGETS as MITSUBA

import difflight as dl

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.normpath(os.path.join(HERE, "..", "data"))
ROUGH = dict(theta_deg=20.0, phi_deg=80.0, falloff=1.0, attenuation=(1.0, 0.0, 0.0))


def _mitsuba_profile(cutoff_deg: float, beam_deg: float):
    c, b = math.radians(cutoff_deg), math.radians(beam_deg)

    def profile(rho):
        a = np.arccos(np.clip(rho, -1.0, 1.0))
        return np.clip((c - a) / (c - b), 0.0, 1.0)
    return profile


def realistic_targets(quick: bool) -> list[dict]:
    """name, image, scene, quads, light position and direction, nominal and best D3D9 cone,
    and the rough first guess (Blender's scenes hold one; Mitsuba's get ROUGH)."""
    out = []
    for name, t in CYCLES.items():
        doc = json.load(open(os.path.join(DATA, "blender", f"{name}.json")))
        eq = doc["d3d9_equivalent"]
        out.append(dict(name=name, renderer="cycles", dir="blender", quads=t.quads,
                        position=t.position, direction=t.direction, res=doc["resolution"][0],
                        profile=smoothstep_profile(t),
                        nominal=dict(phi_deg=t.spot_size_deg, theta_deg=eq["nominal_theta_deg"]),
                        best=eq.get("image_space") or image_space_equivalent(
                            t.quads, t.position, t.direction, smoothstep_profile(t), eq,
                            doc["resolution"][0]), guess=None))
    for name, t in MITSUBA.items():
        doc = json.load(open(os.path.join(DATA, "mitsuba", f"{name}.json")))
        lt = t.light
        nominal = dict(phi_deg=2 * lt.cutoff_angle, theta_deg=2 * lt.beam_width,
                       falloff=doc["d3d9_equivalent"]["falloff"])
        profile = _mitsuba_profile(lt.cutoff_angle, lt.beam_width)
        best = image_space_equivalent(t.quads, lt.position, lt.direction, profile, nominal,
                                      doc["resolution"][0])
        out.append(dict(name=name, renderer="mitsuba", dir="mitsuba", quads=t.quads,
                        profile=profile,
                        position=lt.position, direction=lt.direction,
                        res=doc["resolution"][0], nominal=nominal, best=best, guess=ROUGH))
    return out[:1] if quick else out


def _guess_light(scene, guess: dict | None):
    lt = scene.lights[0]
    if guess is None:
        return lt
    return dl.SpotLight(lt.position, lt.direction, diffuse=lt.diffuse,
                        theta=math.radians(guess["theta_deg"]),
                        phi=math.radians(guess["phi_deg"]), falloff=guess["falloff"],
                        attenuation=guess["attenuation"])


# -- the per-pixel model for scipy --------------------------------------------------------

def pixel_model(t: dict):
    """(residual function of (phi, theta, falloff, a0, a1, a2), target vector): the same
    per-pixel D3D9 model as difflight's pixel shading at pixel centres (numpy ray casting)."""
    image = np.asarray(dl.read_image(os.path.join(DATA, t["dir"], f"{t['name']}.exr")),
                       np.float64)[..., :3].mean(-1).reshape(-1)
    seen, rho, geo, d = cast_pixels(t["quads"], t["position"], t["direction"], t["res"])
    target = image[seen]

    def residual(x):
        phi, theta, falloff, a0, a1, a2 = x
        return geo * d3d9_ramp(rho, phi, theta, falloff) / (a0 + a1 * d + a2 * d * d) - target

    return residual, target


def scipy_fit(t: dict, guess: dict) -> dict:
    from scipy.optimize import least_squares

    residual, _ = pixel_model(t)
    a = guess["attenuation"]
    x0 = [guess["phi_deg"], guess["theta_deg"], guess["falloff"], *a]
    t0 = time.perf_counter()
    sol = least_squares(residual, x0, bounds=([1, 0.1, 0.05, 0, 0, 0],
                                              [179, 178, 20, np.inf, np.inf, np.inf]),
                        x_scale="jac")
    dt = time.perf_counter() - t0
    return {"seconds": dt, "nfev": int(sol.nfev), "njev": int(sol.njev or 0),
            "phi_deg": float(sol.x[0]), "theta_deg": float(sol.x[1]),
            "falloff": float(sol.x[2]), "status": int(sol.status)}


def _fit_row(t: dict, init: str) -> dict:
    path = os.path.join(DATA, t["dir"], f"{t['name']}")
    scene = dl.load_scene(path + ".toml")
    lights = [_guess_light(scene, t["guess"])]
    opts = dl.FitOptions(init=init)
    runs = []
    for _ in range(2):  # the second call reuses what the first compiled
        t0 = time.perf_counter()
        r = dl.fit(path + ".exr", scene, opts, lights=lights)
        runs.append((r, time.perf_counter() - t0))
    r, wall = runs[-1]
    lt = r.lights[0]
    th, ph = math.degrees(float(lt.theta)), math.degrees(float(lt.phi))
    best = t["best"]
    ok = abs(ph - best["phi_deg"]) <= 1.0 and abs(th - best["theta_deg"]) <= 2.0
    return {"target": t["name"], "renderer": t["renderer"], "res": t["res"], "init": init,
            "first_guess": r.settings.get("first_guess"), "status": r.status.value,
            "iterations": r.iterations, "theta_deg": th, "phi_deg": ph,
            "falloff": float(lt.falloff), "right": ok, "time_s": r.time_s,
            "first_call_s": runs[0][1], "wall_s": wall}


def section_realistic(b: Bench, md: list[str]) -> dict:
    quick = b.cfg["quick"]
    targets = realistic_targets(quick)
    t = Table(md, "Realistic targets: fits from a rough first guess",
              ["target", "renderer", "pixels", "init", "status", "iterations", "theta",
               "phi", "falloff", "best D3D9 theta / phi", "nominal theta / phi", "right",
               "setup", "solve", "diagnostics", "whole call (2nd)", "1st call"],
              "Targets not rendered by difflight. First guess: Blender's scenes hold theta "
              "20, phi 70, falloff 1, attenuation (1, 0, 0); Mitsuba's get theta 20, phi 80, "
              "falloff 1, attenuation (1, 0, 0). Free: theta, phi, falloff, attenuation "
              "(the defaults). 'right': phi within 1 and theta within 2 degrees of the best "
              "D3D9 light for the image (numpy least squares over the pixels, independent of "
              "difflight). Times in seconds from `FitResult.time_s` of the second call; "
              "'whole call' is its wall time, '1st call' the first call's (compiling).")
    rows = []
    for tg in targets:
        for init in (("auto",) if quick else ("auto", "scene")):
            row = _fit_row(tg, init)
            rows.append(row)
            ts = row["time_s"]
            best, nom = tg["best"], tg["nominal"]
            t.row([row["target"], row["renderer"], f"{row['res']}^2", init, row["status"],
                   row["iterations"], f"{row['theta_deg']:.2f}", f"{row['phi_deg']:.2f}",
                   f"{row['falloff']:.3f}",
                   f"{best['theta_deg']:.2f} / {best['phi_deg']:.2f}",
                   f"{nom['theta_deg']:.2f} / {nom['phi_deg']:.2f}",
                   "yes" if row["right"] else "NO", num(ts.get("setup"), ".3f"),
                   num(ts.get("solve"), ".3f"), num(ts.get("diagnostics"), ".3f"),
                   num(row["wall_s"], ".3f"), num(row["first_call_s"], ".2f")])
    peers = []
    try:
        import scipy  # noqa: F401

        p = Table(md, "scipy least_squares on the same per-pixel model (same run)",
                  ["target", "pixels", "scipy s", "scipy evaluations", "scipy theta / phi",
                   "difflight whole call s", "ratio"],
                  "`scipy.optimize.least_squares` (TRF, bounds, 2-point Jacobian, x_scale "
                  "'jac') of the D3D9 per-pixel model at pixel centres (numpy ray casting), "
                  "from the same rough guess, against difflight's whole second `fit` call "
                  "with init auto.")
        for tg in targets:
            guess = tg["guess"] or dict(theta_deg=20.0, phi_deg=70.0, falloff=1.0,
                                        attenuation=(1.0, 0.0, 0.0))
            s = scipy_fit(tg, guess)
            ours = next(r for r in rows if r["target"] == tg["name"] and r["init"] == "auto")
            s |= {"target": tg["name"], "difflight_s": ours["wall_s"],
                  "ratio": s["seconds"] / ours["wall_s"]}
            peers.append(s)
            p.row([tg["name"], f"{tg['res']}^2", f"{s['seconds']:.2f}", s["nfev"],
                   f"{s['theta_deg']:.2f} / {s['phi_deg']:.2f}", f"{ours['wall_s']:.3f}",
                   f"x{s['ratio']:.1f}"])
    except ImportError:
        say(md, "", "(scipy not installed: no scipy comparison)")
    select = _select_vs_one(targets[0], md, quick)
    if not quick:
        select = [select, _select_vs_one(dict(name="two_spots_wall", dir="mitsuba",
                                              guess=None), md, quick)]
    auto = [r for r in rows if r["init"] == "auto"]
    its = [r["iterations"] for r in auto]
    summary = {"median_iterations_auto": statistics.median(its), "max_iterations_auto": max(its),
               "all_right_auto": all(r["right"] for r in auto),
               "median_whole_call_s_auto": statistics.median(r["wall_s"] for r in auto),
               "median_ratio_scipy": (statistics.median(p["ratio"] for p in peers)
                                      if peers else None)}
    say(md, "", f"Summary (init auto): median {summary['median_iterations_auto']} and max "
        f"{summary['max_iterations_auto']} iterations (targets <= 15 and <= 25); right answer "
        f"on {sum(r['right'] for r in auto)} of {len(auto)}; median whole second call "
        f"{summary['median_whole_call_s_auto']:.3f} s"
        + (f"; median x{summary['median_ratio_scipy']:.1f} scipy" if peers else "") + ".")
    return {"rows": rows, "scipy": peers, "select_model": select, "summary": summary}


def _select_vs_one(tg: dict, md: list[str], quick: bool) -> dict:
    """``dl.select_model`` (every model, one and two lights: the CLI's --model all; --quick:
    d3d9 alone, one light, so the test suite compiles no second model) against one default
    fit of the same target, both the second call in this process."""
    kw = dict(models=("d3d9",), max_lights=1) if quick else {}
    path = os.path.join(DATA, tg["dir"], tg["name"])
    scene = dl.load_scene(path + ".toml")
    lights = [_guess_light(scene, tg["guess"])]
    times = {}
    for label, call in (("one fit", lambda: dl.fit(path + ".exr", scene, lights=lights)),
                        ("select_model", lambda: dl.select_model(path + ".exr", scene,
                                                                 free=dl.DEFAULT_FREE, **kw))):
        for k in range(2):
            t0 = time.perf_counter()
            out = call()
            times[label, k] = time.perf_counter() - t0
    ratio = times["select_model", 1] / times["one fit", 1]
    best = out.candidates[0]
    say(md, "", f"## --model all against one fit ({tg['name']})", "",
        f"`dl.select_model` (every model; the CLI's `--model all`): first call "
        f"{times['select_model', 0]:.2f} s, second {times['select_model', 1]:.2f} s; one fit: "
        f"first {times['one fit', 0]:.2f} s, second {times['one fit', 1]:.3f} s; ratio of the "
        f"second calls x{ratio:.1f} (target <= 6); chose {best.model} with "
        f"{best.lights} light(s); {len(out.candidates)} candidates fitted.", "", "```",
        out.ranking(), "```", "",
        "Fitted lights of the choice: " + "; ".join(
            f"theta {math.degrees(float(lt.theta)):.2f}, phi {math.degrees(float(lt.phi)):.2f}"
            f", direction ({', '.join(f'{float(x):.3f}' for x in lt.direction)})"
            for lt in best.result.lights))
    return {"target": tg["name"], "times_s": {f"{a} {k}": v for (a, k), v in times.items()},
            "ratio": ratio, "chosen": [best.model, best.lights], "table": out.table(),
            "notes": list(out.notes), "floor_rmse": out.floor_rmse}
