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


def candidates(name, target, scene, guess, true_lights, models, options) -> list:
    """Every (model, 1 or 2 spots) candidate, in that order, as ``dl.Candidate``: those of
    ``dl.select_model`` (one spot; two = hot spot plus a wider, dimmer spill), except that
    for two separate lights the second candidate is two spots near the true places with
    their positions and directions free too."""
    two_lights = name == "two lights"
    sel = dl.select_model(target, with_lights(scene, [guess]), options, models=models,
                          max_lights=1 if two_lights else 2, free=FREE)
    out = []
    for model in models:
        out.append(sel.get(model, 1))
        if not two_lights:
            # a two-spot candidate is fitted only where one spot stays above the floor
            out.extend(c for c in sel.candidates if c.model == model and c.lights == 2)
            continue
        g2 = [dl.SpotLight(lt.position + jnp.array([0.1, 0.0, -0.1]), lt.direction,
                           diffuse=lt.diffuse, theta=math.radians(15), phi=math.radians(50),
                           falloff=1.0, attenuation=(0.5, 0.1, 0.5)) for lt in true_lights]
        f = FREE + ("diffuse", "position", "direction")
        r = dl.fit(target, scene, options.replace(model=model), free=[f, f], lights=g2)
        out.append(dl.Candidate.of(model, 2, r, sel.floor_rmse ** 2))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out-dir", default=RESULTS)
    args = ap.parse_args(argv)
    res, subdiv = (32, 12) if args.quick else (128, 48)
    models = ("d3d9",) if args.quick else dl.MODELS
    cases = targets()[:1] if args.quick else targets()
    rng = np.random.default_rng(0)
    lines = [f"# E4: no more model than the scene needs ({platform.machine()}, "
             f"{os.cpu_count()} cores, jax {jax.__version__}, {jax.default_backend()})", "",
             "Command: `python experiments/model_size.py" + (" --quick" if args.quick else "")
             + f"`. Targets: {res}x{res} renders of a wall turned 35 degrees, "
             f"{subdiv}x{subdiv} cells, as 8-bit sRGB photos with 1% Gaussian noise; every "
             "model fitted with one spot (free: " + ", ".join(FREE) + ") and with two "
             "(second spot also frees diffuse; for two separate lights also position and "
             "direction). BIC = n ln(RSS/n) + k ln(n), k = identifiable parameters.", ""]
    choice_rows = []
    for name, true_lights, truth_model, guess in cases:
        scene = wall(res, subdiv, true_lights)
        target = photo(np.asarray(dl.render(scene, model=truth_model)), rng)
        lines += [f"## {name} (rendered with `{truth_model}`, "
                  f"{len(true_lights)} light{'s' if len(true_lights) > 1 else ''})", "",
                  "| model | spots | status | k (identifiable / free) | RMSE | BIC | "
                  "undetermined |", "|---|---|---|---|---|---|---|"]
        rows = []
        options = dl.FitOptions(max_steps=300, levels=EIGHT_BIT)
        for c in candidates(name, target, scene, guess, true_lights, models, options):
            r, label = c.result, "1 spot" if c.lights == 1 else "2 spots"
            und = sorted({param_name(u) for u in r.identifiability.undetermined})
            rows.append((c.bic, c.model, label, c.n_params, r))
            lines.append(f"| {c.model} | {label} | {r.status.value} | {c.n_params} / "
                         f"{r.identifiability.n_free} | {r.metrics.rmse:.5f} | "
                         f"{c.bic:.0f} | {', '.join(und) or 'none'} |")
            print(f"{name}: {c.model} {label}: {r.status.value} bic {c.bic:.0f}", flush=True)
        rows.sort(key=lambda x: x[0])
        best = rows[0]
        choice_rows.append((name, truth_model, len(true_lights), best[1], best[2], best[3]))
        lines += ["", f"BIC prefers **{best[1]}, {best[2]}** with {best[3]} identifiable "
                  "parameters.", ""]
    lines += ["## Summary", "", "| target | truth | BIC choice | identifiable parameters |",
              "|---|---|---|---|"]
    for name, truth, n, model, label, k in choice_rows:
        lines.append(f"| {name} | {truth}, {n} light{'s' if n > 1 else ''} | {model}, "
                     f"{label} | {k} |")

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
