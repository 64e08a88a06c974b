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

import difflight as dl

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import EIGHT_BIT, photo  # noqa: E402

from difflight._diagnostics import bic
from difflight._select import spill_guess

HERE = os.path.dirname(os.path.abspath(__file__))
FREE = ("theta", "phi", "falloff", "attenuation")


def wall(res: int, subdiv: int, lights, tilt_deg: float = 35.0) -> dl.Scene:
    t = math.radians(tilt_deg)
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 45.0, "x", res, res)
    mesh = dl.quad((0, 0, 0), (math.sin(t), -math.cos(t), 0.0), (0, 0, 1), (3.5, 3.5), subdiv,
                   dl.Material(diffuse=(0.7,) * 3))
    return dl.plan_scene(dl.Scene(camera=cam, mesh=mesh, lights=tuple(lights),
                                  global_ambient=jnp.zeros(3), background=jnp.zeros(3)))


def spot(theta, phi, falloff=1.0, pos=(0.0, -1.3, 0.0), direction=(0.0, 1.0, 0.0),
         diffuse=1.0, att=(0.2, 0.1, 1.0)):
    return dl.SpotLight(pos, direction, diffuse=(diffuse,) * 3, theta=math.radians(theta),
                        phi=math.radians(phi), falloff=falloff, attenuation=att)




def targets():
    """(name, true lights, model that rendered it, first guess lights for 1 and 2 spots)."""
    guess = spot(18, 60, 1.0)
    return [
        ("flat-top spot", [spot(40, 50, 1.0)], "d3d9", guess),
        ("bell spot", [spot(10, 60, 1.0)], "paper", guess),
        ("spot plus spill", [spot(10, 18, 1.0), spot(30, 90, 1.5, diffuse=0.25)], "d3d9",
         guess),
        ("two lights", [spot(20, 40, 1.0, pos=(-0.5, -1.3, 0.0), direction=(-0.3, 1, 0)),
                        spot(20, 40, 1.0, pos=(0.6, -1.3, 0.2), direction=(0.35, 1, 0.1))],
         "d3d9", guess),
    ]


def candidates(name, guess, true_lights):
    """(label, lights, free per light) of the 1- and 2-spot candidates."""
    one = ([guess], [FREE])
    if name == "two lights":  # two separate lights need their positions free
        g2 = [dl.SpotLight(lt.position + jnp.array([0.1, 0.0, -0.1]), lt.direction,
                           diffuse=lt.diffuse, theta=math.radians(15), phi=math.radians(50),
                           falloff=1.0, attenuation=(0.5, 0.1, 0.5)) for lt in true_lights]
        f = FREE + ("diffuse", "position", "direction")
        two = (g2, [f, f])
    else:
        two = ([guess, spill_guess(guess)], [FREE, FREE + ("diffuse",)])
    return [("1 spot", *one), ("2 spots", *two)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out-dir", default=os.path.join(HERE, "results"))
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
        for model in models:
            for label, lights, free in candidates(name, guess, true_lights):
                r = dl.fit(target, scene, model=model, lights=lights, free=free,
                           max_steps=300, levels=EIGHT_BIT)
                k = r.identifiability["rank"]
                score = bic(r.rss, r.n_residuals, k)
                und = sorted({u.split(".")[-1].split("[")[0] for u in
                              r.identifiability["undetermined"]})
                rows.append((score, model, label, k, r))
                lines.append(f"| {model} | {label} | {r.status.value} | {k} / "
                             f"{r.identifiability['n_free']} | {r.metrics['rmse']:.5f} | "
                             f"{score:.0f} | {', '.join(und) or 'none'} |")
                print(f"{name}: {model} {label}: {r.status.value} bic {score:.0f}",
                      flush=True)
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
    light = spot(20, 40, 1.0)
    fine = wall(res, 16 if args.quick else 128, [light])
    truth = np.asarray(dl.render(fine, shading="pixel"))
    sigma = 0.01 * float(truth.max())
    coarsest = None
    for cells in ((4, 8, 16) if args.quick else (4, 8, 16, 32, 48, 64, 96, 128)):
        img = np.asarray(dl.render(wall(res, cells, [light]), shading="vertex"))
        err = float(np.sqrt(np.mean((img - truth) ** 2)))
        if err < sigma and coarsest is None:
            coarsest = cells
        lines.append(f"| {cells} | {(cells + 1) ** 2} | {err:.5f} | {err / sigma:.2f} |")
    lines += ["", f"Coarsest wall under the noise: **{coarsest} cells per side**" if coarsest
              else "No tested wall is under the noise."]
    text = "\n".join(lines) + "\n"
    os.makedirs(args.out_dir, exist_ok=True)
    with open(os.path.join(args.out_dir, "model_size.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
