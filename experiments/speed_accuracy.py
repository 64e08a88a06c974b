"""E2: speed against accuracy, one point per fitting configuration.

The truth is a photo-like target: per-pixel lighting on a finely tessellated (128-cell) wall
turned 35 degrees, spot theta 25, phi 50, falloff 1.3, attenuation (0.3, 0.2, 1). Around a
baseline (256x256, 64-cell wall, vertex shading, LM, float32) one factor changes at a time:
wall tessellation (8-256 cells), vertex against pixel shading, image resolution (64-512),
solver (LM, Gauss-Newton, Dogleg, BFGS, Adam), float32 against float64 (a subprocess with
x64 on). Each point: solve time after compilation (median of repeats) against the parameter
error (max of |theta|, |phi| errors, degrees) and the image error (RMSE of the fitted render
against the clean truth, relative to the peak). The noise floor of an 8-bit photo with 1%
noise: image error 1% of the peak, and the cone-angle standard deviation the baseline fit
reports on such a photo. GPU points need the lent device (see issue 5); none were available
when this was run.

Writes ``experiments/results/speed_accuracy.md`` and ``speed_accuracy.png``. Usage::

    python experiments/speed_accuracy.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys

import jax
import numpy as np
from common import EIGHT_BIT, RESULTS, photo, spot, wall_scene, write_text

import difflight as dl

FREE = "theta,phi,falloff,attenuation"
POSITION = (0, -1.3, 0)


def scene(res: int, cells: int, shading: str = "vertex") -> dl.Scene:
    """The wall turned 35 degrees (3.5 x 3.5, ``cells`` per side, 45 degree view) and the
    true spot."""
    truth = spot(25, 50, falloff=1.3, attenuation=(0.3, 0.2, 1.0), position=POSITION)
    return wall_scene(res, cells, [truth], tilt_deg=35.0, size=3.5, fov_deg=45.0,
                      shading=shading)


def run_point(cfg: dict) -> dict:
    """Fit one configuration (in this process)."""
    truth = np.asarray(dl.render(scene(cfg["res"], cfg.get("truth_cells", 128), "pixel")))
    s = scene(cfg["res"], cfg["cells"], cfg["shading"])
    guess = spot(18, 58, falloff=1.0, attenuation=(0.5, 0.1, 0.5), position=POSITION)
    times = []
    for _ in range(cfg["repeats"]):
        r = dl.fit(truth, s, dl.FitOptions(solver=cfg["solver"], max_steps=400), free=FREE,
                   lights=[guess])
        times.append(r.time_s["solve"])
    lt = r.lights[0]
    err = max(abs(math.degrees(float(lt.theta)) - 25), abs(math.degrees(float(lt.phi)) - 50))
    img = r.images[0]
    return {**cfg, "time_s": statistics.median(times), "param_err_deg": err,
            "image_err": float(np.sqrt(np.mean((img - truth) ** 2)) / truth.max()),
            "status": r.status.value, "iterations": r.iterations,
            "dtype": str(r.lights[0].theta.dtype)}


def noise_floor(res: int, truth_cells: int, cells: int = 64) -> float:
    """Cone-angle std the baseline fit (``cells``: 64, the full run's baseline) reports on
    an 8-bit + 1% photo of the truth (a std, not a time: no compile warm-up needed)."""
    truth = np.asarray(dl.render(scene(res, truth_cells), shading="pixel"))
    r = dl.fit(photo(truth, np.random.default_rng(0)), scene(res, cells),
               dl.FitOptions(levels=EIGHT_BIT, max_steps=400), free=FREE)
    return max(r.std[0]["theta_deg"] or 0.0, r.std[0]["phi_deg"] or 0.0)


def configs(quick: bool) -> list[dict]:
    base = {"res": 48 if quick else 256, "cells": 16 if quick else 64, "shading": "vertex",
            "solver": "lm", "repeats": 1 if quick else 2,
            "truth_cells": 32 if quick else 128}  # the target's own (finer) tessellation
    if quick:  # the test suite's smoke run: one float32 point (and the float64 one)
        return [base]
    out = [base]
    out += [{**base, "cells": c} for c in (8, 16, 32, 128, 256)]
    out += [{**base, "shading": "pixel", "cells": c} for c in (16, 64)]
    out += [{**base, "res": r} for r in (64, 128, 512)]
    out += [{**base, "solver": s} for s in ("gn", "dogleg", "bfgs", "adam")]
    return out


def label(p: dict) -> str:
    return (f"{p['res']}px {p['cells']}c {p['shading'][0]} {p['solver']} "
            f"{'f64' if '64' in p['dtype'] else 'f32'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out-dir", default=RESULTS)
    ap.add_argument("--point", help=argparse.SUPPRESS)  # internal: one config as JSON
    args = ap.parse_args(argv)
    if args.point:
        print("POINT " + json.dumps(run_point(json.loads(args.point))))
        return 0
    points = []
    for cfg in configs(args.quick):
        p = run_point(cfg)
        points.append(p)
        print(label(p), f"{p['time_s']:.3f}s", f"{p['param_err_deg']:.4f}deg",
              f"{p['image_err']:.5f}", p["status"], flush=True)
    # float64: a fresh process with x64 on (a process-wide JAX switch).
    cfg = configs(args.quick)[0]
    env = dict(os.environ, JAX_ENABLE_X64="1")
    out = subprocess.run([sys.executable, __file__, "--point", json.dumps(cfg)], env=env,
                         capture_output=True, text=True, check=True).stdout
    p = json.loads(next(line for line in out.splitlines() if line.startswith("POINT "))[6:])
    points.append(p)
    print(label(p), f"{p['time_s']:.3f}s", flush=True)
    floor_deg = noise_floor(cfg["res"], cfg["truth_cells"], cfg["cells"] if args.quick else 64)
    floor_img = 0.01
    # Pareto front: no other point is at least as fast and at least as accurate (both errors).
    def dominated(a):
        return any(b is not a and b["time_s"] <= a["time_s"]
                   and b["param_err_deg"] <= a["param_err_deg"]
                   and b["image_err"] <= a["image_err"] for b in points)

    for p in points:
        p["pareto"] = not dominated(p)
    within = [p for p in points if p["param_err_deg"] <= 2 * floor_deg
              and p["image_err"] <= floor_img and p["status"] == "converged"]
    cheapest = min(within, key=lambda p: p["time_s"]) if within else None

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharex=True)
    for ax, key, floor, name in ((axes[0], "param_err_deg", 2 * floor_deg,
                                  "cone-angle error (deg)"),
                                 (axes[1], "image_err", floor_img, "image RMSE / peak")):
        for p in points:
            ax.scatter(p["time_s"], max(p[key], 1e-7), c="C3" if p["pareto"] else "C0",
                       s=30, zorder=3)
            ax.annotate(label(p), (p["time_s"], max(p[key], 1e-7)), fontsize=6,
                        xytext=(3, 2), textcoords="offset points")
        ax.axhline(floor, color="k", ls="--", lw=0.8, label="8-bit photo noise floor")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("solve time after compilation (s, log)")
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    fig.suptitle("speed against accuracy (red: Pareto front); "
                 f"{platform.machine()} CPU, {os.cpu_count()} cores, jax {jax.__version__}")
    fig.tight_layout()
    os.makedirs(args.out_dir, exist_ok=True)
    fig.savefig(os.path.join(args.out_dir, "speed_accuracy.png"), dpi=80)
    lines = ["# E2: speed against accuracy", "",
             "Command: `python experiments/speed_accuracy.py" + (" --quick" if args.quick
                                                                 else "") + "` on "
             f"{platform.machine()}, {os.cpu_count()} CPU cores, jax {jax.__version__} "
             "(cpu). No GPU point: the lent device could not be started in this session.",
             "", "![speed against accuracy](speed_accuracy.png)", "",
             "| configuration | solve (s) | iterations | cone-angle err (deg) | image RMSE / "
             "peak | status | Pareto |", "|---|---|---|---|---|---|---|"]
    for p in sorted(points, key=lambda p: p["time_s"]):
        lines.append(f"| {label(p)} | {p['time_s']:.3f} | {p['iterations']} | "
                     f"{p['param_err_deg']:.4f} | {p['image_err']:.5f} | {p['status']} | "
                     f"{'yes' if p['pareto'] else ''} |")
    lines += ["", f"Noise floor of an 8-bit photo with 1% noise: cone angles "
              f"{floor_deg:.4f} deg (the std the baseline fit reports on such a photo; "
              "within the floor means error <= 2 std), image 1% of the peak.", "",
              ("Cheapest configuration within the noise floor: **" + label(cheapest)
               + f"** ({cheapest['time_s']:.3f} s)." if cheapest else
               "No configuration is within the noise floor.")]
    vertex = {p["cells"]: p for p in points if p["shading"] == "vertex" and p["solver"] == "lm"
              and p["res"] == cfg["res"] and "32" in p["dtype"]}
    if vertex:
        coarse = min(vertex)
        lines += ["", f"Per-vertex lighting on a coarse mesh is fast and biased: at {coarse} "
                  f"cells the cone angles are off by {vertex[coarse]['param_err_deg']:.3f} deg "
                  f"and the image by {100 * vertex[coarse]['image_err']:.2f}% of the peak, "
                  f"against {vertex[max(vertex)]['param_err_deg']:.4f} deg and "
                  f"{100 * vertex[max(vertex)]['image_err']:.3f}% at {max(vertex)} cells."]
    text = "\n".join(lines) + "\n"
    write_text(args.out_dir, "speed_accuracy.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
