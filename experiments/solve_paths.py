"""The solve through the vertex-space normal equations (``FitOptions(normal_equations=True)``,
the default) against the solve through the pixel residuals' Jacobian (``False``), on the
realistic targets (Blender Cycles and Mitsuba 3 renders, ``bench_realistic``) fitted with
Gouraud shading (``shading="vertex"``, D3D9's per-vertex lighting on the scenes' 64 x 64
cell meshes; their files ask for per-pixel shading, where both paths are one) from the rough
first guess a user would write, init auto.

Each target is fitted once per path to compile, then ``--repeats`` times per path,
alternating, in one process. Prints and writes ``results/solve_paths-<tag>.md`` (tag: the
default backend, or ``--tag``): iterations, medians of the solve's and the whole call's
seconds, and how far the two paths' fitted theta, phi and falloff lie apart.

Usage::

    python experiments/solve_paths.py [--repeats 5] [--tag cpu] [--out-dir DIR]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import jax
from bench_core import machine_info, write_atomic
from bench_realistic import DATA, _guess_light, realistic_targets

import difflight as dl

HERE = os.path.dirname(os.path.abspath(__file__))


def _fit(path: str, scene, lights, normal: bool):
    t0 = time.perf_counter()
    r = dl.fit(path + ".exr", scene, dl.FitOptions(normal_equations=normal,
                                                             shading="vertex"), lights=lights)
    return r, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tag", default=None)
    ap.add_argument("--out-dir", default=os.path.join(HERE, "results"))
    args = ap.parse_args(argv)
    tag = args.tag or jax.default_backend()
    lines = [f"# Solve paths: vertex-space normal equations against the pixel Jacobian "
             f"({tag})", "", f"Machine: {machine_info()}. Command: `python "
             f"experiments/solve_paths.py --repeats {args.repeats}"
             f"{' --tag ' + args.tag if args.tag else ''}`.", "",
             "Realistic targets (not rendered by difflight) with Gouraud shading, from the "
             "rough first guess, init auto, every other default. Medians over the warm "
             "calls, the two paths alternating. "
             "'apart': the largest difference between the two paths' fitted theta, phi "
             "(degrees) and falloff.", "",
             "| target | pixels | status (normal / pixel) | iterations (normal / pixel) | "
             "solve s normal | solve s pixel | solve ratio | whole call s normal | "
             "whole call s pixel | whole ratio | apart theta / phi / falloff |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    ratios = []
    for t in realistic_targets(False):
        path = os.path.join(DATA, t["dir"], t["name"])
        scene = dl.load_scene(path + ".toml")
        lights = [_guess_light(scene, t["guess"])]
        runs = {True: [], False: []}
        last = {}
        for normal in (True, False):
            last[normal] = _fit(path, scene, lights, normal)[0]  # compiles
        for _ in range(args.repeats):
            for normal in (True, False):
                r, wall = _fit(path, scene, lights, normal)
                runs[normal].append((r.time_s["solve"], wall))
                last[normal] = r
        med = {k: (statistics.median(s for s, _ in v), statistics.median(w for _, w in v))
               for k, v in runs.items()}
        a, b = last[True].lights[0], last[False].lights[0]
        apart = (abs(math.degrees(float(a.theta) - float(b.theta))),
                 abs(math.degrees(float(a.phi) - float(b.phi))),
                 abs(float(a.falloff) - float(b.falloff)))
        ratios.append(med[False][1] / med[True][1])
        row = (f"| {t['name']} | {t['res']}^2 | {last[True].status.value} / "
               f"{last[False].status.value} | {last[True].iterations} / "
               f"{last[False].iterations} | {med[True][0]:.3f} | {med[False][0]:.3f} | "
               f"x{med[False][0] / med[True][0]:.1f} | {med[True][1]:.3f} | "
               f"{med[False][1]:.3f} | x{med[False][1] / med[True][1]:.2f} | "
               f"{apart[0]:.1e} / {apart[1]:.1e} / {apart[2]:.1e} |")
        lines.append(row)
        print(row, flush=True)
    tail = f"Median whole-call ratio (pixel / normal): x{statistics.median(ratios):.2f}."
    lines += ["", tail]
    print("\n" + tail)
    os.makedirs(args.out_dir, exist_ok=True)
    write_atomic(os.path.join(args.out_dir, f"solve_paths-{tag}.md"), "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
