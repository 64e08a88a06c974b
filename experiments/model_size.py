"""E4: no more model than the scene needs.

For targets of growing richness (a flat-topped spot, a bell-shaped spot, a spot plus a wide
spill, two separate lights), each as an 8-bit sRGB photo with 1% noise, fit every lighting
model with one and with two spot lights and let BIC (with the number of *identifiable*
parameters) choose. Also list what each fit reports as undetermined (attenuation on a frontal
wall, Theta in the paper model), and find the coarsest wall tessellation whose per-vertex
(Gouraud) error stays under the photo's noise.

Writes ``experiments/results/model_size.md``. Usage::

    python experiments/model_size.py            # full
    python experiments/model_size.py --quick    # small, for the test suite
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import (
    EIGHT_BIT,
    RESULTS,
    param_name,
    photo,
    spot,
    wall_scene,
    with_lights,
    write_text,
)

import difflight as dl

FREE = ("theta", "phi", "falloff", "attenuation")


def wall(res: int, subdiv: int, lights, tilt_deg: float = 35.0) -> dl.Scene:
    return wall_scene(res, subdiv, lights, tilt_deg=tilt_deg, size=3.5, fov_deg=45.0)


def spot_at(theta, phi, falloff=1.0, pos=(0.0, -1.3, 0.0), direction=(0.0, 1.0, 0.0),
            diffuse=1.0, att=(0.2, 0.1, 1.0)) -> dl.SpotLight:
    return spot(theta, phi, falloff=falloff, attenuation=att, position=pos,
                direction=direction, diffuse=diffuse)


def targets():
    """(name, true lights, model that rendered it, first guess light)."""
    guess = spot_at(18, 60, 1.0)
    return [
        ("flat-top spot", [spot_at(40, 50, 1.0)], "d3d9", guess),
        ("bell spot", [spot_at(10, 60, 1.0)], "paper", guess),
        ("spot plus spill", [spot_at(10, 18, 1.0), spot_at(30, 90, 1.5, diffuse=0.25)], "d3d9",
         guess),
        ("two lights", [spot_at(20, 40, 1.0, pos=(-0.5, -1.3, 0.0), direction=(-0.3, 1, 0)),
                        spot_at(20, 40, 1.0, pos=(0.6, -1.3, 0.2), direction=(0.35, 1, 0.1))],
         "d3d9", guess),
    ]


def candidates(name, target, scene, guess, true_lights, models, options):
    """``dl.select_model``'s candidates with its defaults (one spot per model; two where one
    stays above the model-error floor: a second spot aimed at unexplained light off the
    first's axis, else a spill; the winner rechecked), best first, and for two separate
    lights an extra two-spot fit near the true places with position and direction free
    too (not part of the selection: scored beside it)."""
    sel = dl.select_model(target, with_lights(scene, [guess]), options, models=models,
                          max_lights=2, free=FREE)
    extra = []
    if name == "two lights":
        g2 = [dl.SpotLight(lt.position + jnp.array([0.1, 0.0, -0.1]), lt.direction,
                           diffuse=lt.diffuse, theta=math.radians(15), phi=math.radians(50),
                           falloff=1.0, attenuation=(0.5, 0.1, 0.5)) for lt in true_lights]
        f = FREE + ("diffuse", "position", "direction")
        r = dl.fit(target, scene, options.replace(model="d3d9"), free=[f, f], lights=g2)
        extra.append(dl.Candidate.of("d3d9", 2, r, sel.floor_rmse ** 2))
    return sel, extra


def _deg(x) -> float:
    return math.degrees(float(x))


def judge(c, true_lights, truth_model: str) -> dict:
    """Is candidate ``c`` right? Its spots matched to the true lights (the order with the
    smallest total Phi error); wrong where the number of spots differs, or Phi is more than
    1 degree or Theta more than 2 degrees off (Theta skipped for ``paper``/``opengl``, where
    it is a gauge or absent, and where it is undetermined), or, in the truth's own model,
    theta, phi or falloff is more than 4 reported sd off. ``silent``: wrong and ``converged``
    (exit 0)."""
    import itertools

    r = c.result
    out = {"spots_right": c.lights == len(true_lights), "err": "", "max_sd": None,
           "wrong": c.lights != len(true_lights)}
    if out["spots_right"]:
        fitted = r.light_dicts()
        best = None
        for perm in itertools.permutations(range(len(true_lights))):
            cost = sum(abs(fitted[i]["phi_deg"] - _deg(true_lights[j].phi))
                       for i, j in enumerate(perm))
            if best is None or cost < best[0]:
                best = (cost, perm)
        errs, zs, wrong = [], [], False
        for i, j in enumerate(best[1]):
            lt, f, sd = true_lights[j], fitted[i], r.std[i]
            truth = {"theta_deg": _deg(lt.theta), "phi_deg": _deg(lt.phi),
                     "falloff": float(lt.falloff)}
            ep = f["phi_deg"] - truth["phi_deg"]
            use_theta = c.model not in ("paper", "opengl") and sd.get("theta_deg") is not None
            et = f["theta_deg"] - truth["theta_deg"] if use_theta else None
            wrong |= abs(ep) > 1.0 or (et is not None and abs(et) > 2.0)
            if c.model == truth_model:
                for key in ("theta_deg", "phi_deg", "falloff"):
                    s_ = sd.get(key)
                    if s_ and math.isfinite(s_) and (key != "theta_deg" or use_theta):
                        zs.append(abs(f[key] - truth[key]) / s_)
            errs.append(f"phi {ep:+.2f}" + ("" if et is None else f", theta {et:+.2f}"))
        z = max(zs) if zs else None
        out.update(err="; ".join(errs), max_sd=z, wrong=wrong or (z is not None and z > 4))
    out["silent"] = bool(out["wrong"] and r.status.value == "converged")
    return out


def goodness_cell(r) -> str:
    g = r.goodness
    if g is None:
        return "n/a"
    return f"{g.chi2_model:.3g} / {g.autocorr:.2f}" + ("" if g.consistent else " !")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out-dir", default=RESULTS)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    res, subdiv = (32, 12) if args.quick else (128, 48)
    models = ("d3d9",) if args.quick else dl.MODELS
    cases = targets()[:1] if args.quick else targets()
    rng = np.random.default_rng(0)
    lines = [f"# E4: no more model than the scene needs ({platform.machine()}, "
             f"{os.cpu_count()} cores, jax {jax.__version__}, {jax.default_backend()})", "",
             "Command: `python experiments/model_size.py" + (" --quick" if args.quick else "")
             + f"`. Targets: {res}x{res} renders of a wall turned 35 degrees, "
             f"{subdiv}x{subdiv} cells, as 8-bit sRGB photos with 1% Gaussian noise. "
             "`dl.select_model` with its defaults (free: " + ", ".join(FREE) + "): every "
             "model with one spot; two-spot candidates only where the best one-spot fit is "
             "above the model-error floor (1% of the peak), the second spot aimed at "
             "unexplained light off the first's axis (both spots then free direction) or a "
             "spill on the same axis, and diffuse free; BIC = n ln(max(RSS/n, floor^2)) + "
             "k ln(n), k = identifiable parameters; the winner rechecked (solved again where "
             "its goodness check finds it inconsistent with the image). For two separate "
             "lights an extra two-spot d3d9 fit from near the true places with position and "
             "direction free is scored beside the selection (`extra`, not part of it).", ""]
    choice_rows = []
    for name, true_lights, truth_model, guess in cases:
        scene = wall(res, subdiv, true_lights)
        target = photo(np.asarray(dl.render(scene, model=truth_model)), rng)
        lines += [f"## {name} (rendered with `{truth_model}`, "
                  f"{len(true_lights)} light{'s' if len(true_lights) > 1 else ''})", "",
                  "| model | spots | status | k (identifiable / free) | RMSE | BIC | "
                  "chi2_model / autocorr | undetermined |", "|---|---|---|---|---|---|---|---|"]
        options = dl.FitOptions(max_steps=300, levels=EIGHT_BIT)
        sel, extra = candidates(name, target, scene, guess, true_lights, models, options)
        for c, tag in [(c, "") for c in sel.candidates] + [(c, " (extra)") for c in extra]:
            r, label = c.result, "1 spot" if c.lights == 1 else "2 spots"
            und = sorted({param_name(u) for u in r.identifiability.undetermined})
            lines.append(f"| {c.model}{tag} | {label} | {r.status.value} | {c.n_params} / "
                         f"{r.identifiability.n_free} | "
                         f"{f'{r.metrics.rmse:.5f}' if r.metrics else '-'} | "
                         f"{c.bic:.0f} | {goodness_cell(r)} | {', '.join(und) or 'none'} |")
            print(f"{name}: {c.model}{tag} {label}: {r.status.value} bic {c.bic:.0f}",
                  flush=True)
        top = sel.candidates[0]
        verdict = judge(top, true_lights, truth_model)
        label = "1 spot" if top.lights == 1 else "2 spots"
        lines += ["", f"BIC prefers **{top.model}, {label}** with {top.n_params} "
                  f"identifiable parameters; it ends `{top.result.status.value}`"
                  + (f" ({'silent failure' if verdict['silent'] else 'wrong, but not exit 0'}"
                     ")" if verdict["wrong"] else "") + "."]
        lines += [f"Model-error floor RMSE {sel.floor_rmse:.5f}." + "".join(
            f" {n}." for n in sel.notes), ""]
        if extra:
            e = extra[0]
            lines += [f"The extra position-free fit ({e.result.status.value}, BIC "
                      f"{e.bic:.0f}) would rank "
                      + ("first" if e.bic < top.bic else "below the selection's choice")
                      + f" ({e.bic - top.bic:+.0f}).", ""]
        choice_rows.append((name, truth_model, len(true_lights), top, verdict))
    lines += ["## Summary", "", "Silent failure: the returned winner ends `converged` (exit 0) "
              "but has the wrong number of spots, Phi more than 1 degree or Theta more than 2 "
              "degrees off the truth (Theta not compared in `paper`/`opengl`), or (in the "
              "truth's model) theta, phi or falloff more than 4 reported sd off.", "",
              "| target | truth | BIC choice | identifiable parameters | status | "
              "spots right | cone error (deg) | max err / sd | silent failure |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, truth, n, top, v in choice_rows:
        label = "1 spot" if top.lights == 1 else "2 spots"
        lines.append(f"| {name} | {truth}, {n} light{'s' if n > 1 else ''} | {top.model}, "
                     f"{label} | {top.n_params} | {top.result.status.value} | "
                     f"{'yes' if v['spots_right'] else 'no'} | {v['err'] or 'n/a'} | "
                     f"{'n/a' if v['max_sd'] is None else format(v['max_sd'], '.1f')} | "
                     f"{'**yes**' if v['silent'] else 'no'} |")
    lines += ["", f"Fits took {(time.perf_counter() - t_start) / 60:.1f} min wall (2-core CPU "
              "shared with other jobs)."]

    # -- tessellation: coarsest wall whose Gouraud error stays under the noise -------------
    lines += ["", "## Tessellation: Gouraud error against the photo's noise", "",
              "Truth: per-pixel lighting on a 128-cell wall; the same light with per-vertex "
              "lighting on coarser walls (no fit: the model error itself), against the "
              "noise of the 8-bit + 1% photo (sigma = 1% of the peak).", "",
              "| wall cells | vertices | RMSE of per-vertex vs per-pixel | RMSE / noise sigma |",
              "|---|---|---|---|"]
    light = spot_at(20, 40, 1.0)
    fine = wall(res, 16 if args.quick else 128, [light])
    truth = np.asarray(dl.render(fine, shading="pixel"))
    sigma = 0.01 * float(truth.max())
    coarsest = None
    for cells in ((4, 8) if args.quick else (4, 8, 16, 32, 48, 64, 96, 128)):
        img = np.asarray(dl.render(wall(res, cells, [light]), shading="vertex"))
        err = float(np.sqrt(np.mean((img - truth) ** 2)))
        if err < sigma and coarsest is None:
            coarsest = cells
        lines.append(f"| {cells} | {(cells + 1) ** 2} | {err:.5f} | {err / sigma:.2f} |")
    lines += ["", f"Coarsest wall under the noise: **{coarsest} cells per side**" if coarsest
              else "No tested wall is under the noise."]
    text = "\n".join(lines) + "\n"
    write_text(args.out_dir, "model_size.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
