"""How well the fitter recovers known lights from images difflight rendered itself.

Measures, in one run, what the fitter issue asks for:

* noise-free targets: cone-angle errors (degrees) and relative errors of Falloff and of the
  attenuation ratios a0/a2, a1/a2 where the image determines them (an oblique wall, and a joint
  fit of two walls at different distances), and what the frontal wall cannot determine;
* 8-bit sRGB quantisation plus 1% Gaussian noise: cone-angle errors;
* calibration over N noisy trials: how often the true value lies within two reported standard
  deviations;
* speed: median solve time of a 256x256 fit with five and with six free parameters after
  compilation, and the first fit in a fresh process with a cold and with a warm persistent
  compilation cache.

Writes ``experiments/results/fit_accuracy.md`` and ``fit_accuracy.json``. Usage::

    python experiments/fit_accuracy.py            # full (several minutes on 2 CPU cores)
    python experiments/fit_accuracy.py --quick    # small sizes, for the test suite
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax.numpy as jnp
import numpy as np
from common import EIGHT_BIT, RESULTS, cli, demo_scenes, fit_row, machine, photo, spot, write_text
from common import wall_scene as _wall_scene

import difflight as dl

# Degrees (full cone angles).
TRUE = dict(theta=25.0, phi=50.0, falloff=1.3, attenuation=(0.3, 0.2, 1.0))
GUESS = dict(theta=18.0, phi=58.0, falloff=1.0, attenuation=(0.5, 0.1, 0.5))
FREE = "theta,phi,falloff,attenuation"


def wall_scene(res: int, subdiv: int, tilt_deg: float = 0.0, distance: float = 1.2,
               light=None) -> dl.Scene:
    """A 3x3 wall at the origin, turned ``tilt_deg`` about z; the spot ``distance`` in front."""
    light = light_of(TRUE, distance) if light is None else light
    return _wall_scene(res, subdiv, [light], tilt_deg=tilt_deg)


def light_of(p: dict, distance: float = 1.2) -> dl.SpotLight:
    return spot(p["theta"], p["phi"], falloff=p["falloff"], attenuation=p["attenuation"],
                position=(0.0, -distance, 0.0))


def errors(res: dl.FitResult) -> dict:
    row = fit_row(res)
    a = np.asarray(row["attenuation"], np.float64)
    at = np.asarray(TRUE["attenuation"], np.float64)
    return {
        "status": row["status"], "iterations": row["iterations"],
        "theta_err_deg": row["theta_deg"] - TRUE["theta"],
        "phi_err_deg": row["phi_deg"] - TRUE["phi"],
        "falloff_rel_err": row["falloff"] / TRUE["falloff"] - 1.0,
        "a0_a2_rel_err": (a[0] / a[2]) / (at[0] / at[2]) - 1.0,
        "a1_a2_rel_err": (a[1] / a[2]) / (at[1] / at[2]) - 1.0,
        "std": row["std"], "undetermined": row["undetermined"], "solve_s": row["solve_s"],
    }


def fmt_err(x: float, digits: int = 4) -> str:
    return f"{x:+.{digits}f}"


def cold_warm_first_fit(res: int) -> dict:
    """First fit in a fresh process (the CLI), with an empty and then a warm JAX cache."""
    out = {}
    with tempfile.TemporaryDirectory() as d:
        scene_true, scene_guess = demo_scenes(d, res)
        target = os.path.join(d, "target.exr")
        subprocess.run(cli("render", scene_true, "--out", target, "--quiet"), check=True)
        env = dict(os.environ, DIFFLIGHT_CACHE_DIR=os.path.join(d, "cache"))
        for label in ("cold", "warm"):
            result = os.path.join(d, f"{label}.json")
            t0 = time.perf_counter()
            subprocess.run(cli("fit", target, "--scene", scene_guess, "--free",
                               "theta,phi,falloff", "--out", result, "--quiet", "--force"),
                           check=True, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            with open(result) as f:
                doc = json.load(f)
            out[label] = {"process_wall_s": wall, **doc["time_s"]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few trials")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--out-dir", default=RESULTS)
    args = ap.parse_args(argv)
    res, subdiv = (48, 16) if args.quick else (256, 64)
    trials = 1 if args.quick else args.trials
    rng = np.random.default_rng(0)
    report: dict = {"machine": f"{machine()}, float32", "resolution": res,
                    "subdivisions": subdiv}
    opts = dl.FitOptions(max_steps=300)

    # -- A: noise-free ----------------------------------------------------------------------
    print("A: noise-free targets", flush=True)
    rows = {}
    for name, tilt in (("frontal", 0.0), ("oblique 60 deg", 60.0)):
        scene = wall_scene(res, subdiv, tilt)
        target = np.asarray(dl.render(scene))
        r = dl.fit(target, scene, opts, free=FREE, lights=[light_of(GUESS)])
        rows[name] = errors(r)
        print(f"  {name}: {rows[name]['status']} it={rows[name]['iterations']}", flush=True)
    report["noise_free"] = rows
    # Several images of one light fitted jointly: the same spot on two walls at distances 1.2
    # and 2.0 (the fitter shares every light parameter between targets).
    wall2 = wall_scene(res, subdiv, 0.0, 1.2)
    far_wall = dl.plan_scene(dl.Scene(
        camera=dl.Camera.look_at((0, -3, 0), (0, 0.8, 0), (0, 0, 1), 39.6, "x", res, res),
        mesh=dl.quad((0, 0.8, 0), (0, -1, 0), (0, 0, 1), (4, 4), subdiv,
                     dl.Material(diffuse=(0.7,) * 3)),
        lights=(light_of(TRUE),), global_ambient=jnp.zeros(3), background=jnp.zeros(3)))
    t2 = np.asarray(dl.render(far_wall))
    rj = dl.fit([np.asarray(dl.render(wall2)), t2], [wall2, far_wall], opts, free=FREE,
                lights=[light_of(GUESS)])
    rows["two walls (distances 1.2 and 2.0)"] = errors(rj)
    print(f"  joint: {rj.status.value} it={rj.iterations}", flush=True)

    # -- B + C: photo-like noise, calibration ----------------------------------------------
    print(f"B/C: {trials} trials with 8-bit sRGB + 1% noise", flush=True)
    calib = {"theta_deg": [], "phi_deg": [], "falloff": []}
    trial_rows = []
    for tilt, label in ((0.0, "frontal"), (60.0, "oblique 60 deg")):
        scene = wall_scene(res, subdiv, tilt)
        clean = np.asarray(dl.render(scene))
        for k in range(trials):
            target = photo(clean, rng, 0.01)
            # As from an 8-bit file: code 0 is censored below half a code step.
            r = dl.fit(target, scene, opts.replace(levels=EIGHT_BIT), free=FREE,
                       lights=[light_of(GUESS)])
            e = errors(r)
            e["wall"] = label
            trial_rows.append(e)
            for key, err in (("theta_deg", e["theta_err_deg"]), ("phi_deg", e["phi_err_deg"]),
                             ("falloff", e["falloff_rel_err"] * TRUE["falloff"])):
                s = e["std"].get(key)
                calib[key].append((label, err, s))
        print(f"  {label}: done", flush=True)
    report["noisy_trials"] = trial_rows

    # -- D: speed ---------------------------------------------------------------------------
    print("D: speed", flush=True)
    scene = wall_scene(res, subdiv, 0.0)
    target = np.asarray(dl.render(scene))
    speed = {}
    # --quick (the test suite's smoke run): the second free set alone (FREE, compiled for
    # sections A-C already); each new free set is another compile of every fit program.
    for free_set in (("theta,phi,falloff,attenuation",) if args.quick else
                     ("theta,phi,falloff,direction", "theta,phi,falloff,attenuation")):
        times, its = [], []
        for _ in range(2 if args.quick else 7):
            r = dl.fit(target, scene, opts, free=free_set, lights=[light_of(GUESS)])
            times.append(r.time_s["solve"])
            its.append(r.iterations)
        n = len(r.identifiability.singular_values)
        speed[free_set] = {"n_free": n, "median_solve_s": statistics.median(times[1:]),
                           "iterations": its[-1], "compile_s": r.time_s["compile"]}
    report["speed"] = speed
    # Two fresh processes: left out of --quick (the test suite's smoke run).
    report["first_fit"] = None if args.quick else cold_warm_first_fit(res)

    # -- E: pixel integration ---------------------------------------------------------------
    # Targets integrated over the pixel as a camera does (4 x 4 sub-pixels, optionally a
    # 0.8-pixel Gaussian blur), noise-free, oblique wall; fitted with and without the same
    # sensor settings.
    print("E: pixel integration", flush=True)
    sensor_rows = []
    res_e = res // 2
    base = wall_scene(res_e, subdiv, 60.0)
    for t_samples, t_psf in ((4, 0.8),) if args.quick else ((4, 0.0), (4, 0.8)):
        target = np.asarray(dl.render(dl.with_sensor(base, t_samples, t_psf)))
        fits = ((1, 0.0), (4, 0.0), (4, t_psf)) if t_psf else ((1, 0.0), (4, 0.0))
        for f_samples, f_psf in fits[-1:] if args.quick else fits:
            scene = dl.with_sensor(base, f_samples, f_psf)
            r = dl.fit(target, scene, opts, free=FREE, lights=[light_of(GUESS)])
            e = errors(r)
            e.update(target_samples=t_samples, target_psf=t_psf, fit_samples=f_samples,
                     fit_psf=f_psf)
            sensor_rows.append(e)
    report["pixel_integration"] = sensor_rows

    # -- write ------------------------------------------------------------------------------
    cmd = "python experiments/fit_accuracy.py" + (" --quick" if args.quick else "")
    lines = [f"# fit_accuracy ({report['machine']})", "",
             f"Command: `{cmd}`. Targets rendered by difflight ({res}x{res}, wall "
             f"{subdiv}x{subdiv} cells, d3d9 model, vertex shading); true spot theta 25, "
             "phi 50, falloff 1.3, attenuation (0.3, 0.2, 1); first guess theta 18, phi 58, "
             "falloff 1, attenuation (0.5, 0.1, 0.5); free: theta, phi, falloff, attenuation.",
             "", "## Noise-free", "",
             "| target | status | iterations | theta err (deg) | phi err (deg) | falloff rel err "
             "| a0/a2 rel err | a1/a2 rel err | undetermined |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, e in report["noise_free"].items():
        und = ", ".join(e["undetermined"]) or "none"
        lines.append(f"| {name} | {e['status']} | {e['iterations']} | "
                     f"{fmt_err(e['theta_err_deg'])} | {fmt_err(e['phi_err_deg'])} | "
                     f"{fmt_err(e['falloff_rel_err'], 5)} | {fmt_err(e['a0_a2_rel_err'], 5)} | "
                     f"{fmt_err(e['a1_a2_rel_err'], 5)} | {und} |")
    lines += ["", f"## 8-bit sRGB + 1% Gaussian noise, {trials} trials per wall", "",
              "| wall | converged | median abs theta err | max abs theta err | median abs phi "
              "err | max abs phi err | theta within 2 std | phi within 2 std | falloff within "
              "2 std |", "|---|---|---|---|---|---|---|---|---|"]
    for label in ("frontal", "oblique 60 deg"):
        rows_ = [e for e in trial_rows if e["wall"] == label]
        th = np.abs([e["theta_err_deg"] for e in rows_])
        ph = np.abs([e["phi_err_deg"] for e in rows_])
        conv = sum(e["status"] == "converged" for e in rows_)

        def cover(key):
            c = [(abs(err) <= 2 * s) for (lab, err, s) in calib[key] if lab == label and s]
            und = sum(1 for (lab, _, s) in calib[key] if lab == label and not s)
            text = f"{100 * np.mean(c):.0f}%" if c else "n/a"
            return text + (f" ({und} undetermined)" if und else "")

        lines.append(f"| {label} | {conv}/{len(rows_)} | {np.median(th):.3f} | {th.max():.3f} "
                     f"| {np.median(ph):.3f} | {ph.max():.3f} | {cover('theta_deg')} | "
                     f"{cover('phi_deg')} | {cover('falloff')} |")
    lines += ["", "## Speed (after compilation; medians)", "",
              "| free | free parameters | iterations | median solve (s) | compile (s) |",
              "|---|---|---|---|---|"]
    for k, v in speed.items():
        lines.append(f"| {k} | {v['n_free']} | {v['iterations']} | {v['median_solve_s']:.3f} "
                     f"| {v['compile_s']:.2f} |")
    ff = report["first_fit"]
    if ff is None:
        lines += ["", "First fit in a fresh process: not measured with --quick."]
    else:
        lines += ["", "First fit in a fresh process (`difflight fit`, free theta,phi,falloff): "
                  f"cold cache {ff['cold']['process_wall_s']:.1f} s wall "
                  f"(compile {ff['cold']['compile']:.2f} s), warm cache "
                  f"{ff['warm']['process_wall_s']:.1f} s wall "
                  f"(compile {ff['warm']['compile']:.2f} s)."]
    lines += ["", f"## Pixel integration ({res_e}x{res_e}, oblique 60 deg, noise-free)", "",
              "Targets rendered with `samples` 4 (and a `psf_sigma_px` blur), fitted with and "
              "without the same settings.", "",
              "| target samples | target psf | fit samples | fit psf | status | it "
              "| theta err (deg) | phi err (deg) | falloff rel err | a0/a2 rel err "
              "| a1/a2 rel err |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in sensor_rows:
        lines.append(f"| {e['target_samples']} | {e['target_psf']:g} | {e['fit_samples']} | "
                     f"{e['fit_psf']:g} | {e['status']} | {e['iterations']} | "
                     f"{fmt_err(e['theta_err_deg'])} | {fmt_err(e['phi_err_deg'])} | "
                     f"{fmt_err(e['falloff_rel_err'], 5)} | {fmt_err(e['a0_a2_rel_err'], 5)} | "
                     f"{fmt_err(e['a1_a2_rel_err'], 5)} |")
    text = "\n".join(lines) + "\n"
    write_text(args.out_dir, "fit_accuracy.md", text)
    write_text(args.out_dir, "fit_accuracy.json", json.dumps(report, indent=1, default=float))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
