"""Fit difflight's spot models to independent Mitsuba 3 renders (``data/mitsuba/``).

The targets come from a physically based renderer with an inverse-square spot whose beam is
linear in *angle* between ``beam_width`` and ``cutoff_angle`` (half angles), one with a floor
that bounces light onto the wall (see ``experiments/make_mitsuba_targets.py``). No model here
is Mitsuba's, so this tests what a user fitting a real light would get: do the fitted D3D9
full cone angles match ``2 beam_width`` and ``2 cutoff_angle``, and does the attenuation come
out dominated by its quadratic term?

Writes ``experiments/results/fit_mitsuba.md``. Usage::

    python experiments/fit_mitsuba.py            # all targets, all four models
    python experiments/fit_mitsuba.py --quick    # one target, d3d9 only (test suite)
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from common import DATA, RESULTS, fit_row, write_text

import difflight as dl

MITSUBA = os.path.join(DATA, "mitsuba")
NAMES = ("spot_wall", "spot_wall_floor", "spot_oblique")


def fit_target(name: str, model: str, free: str, samples: int = 1) -> dict:
    with open(os.path.join(MITSUBA, f"{name}.json")) as f:
        meta = json.load(f)
    scene = dl.with_sensor(dl.load_scene(os.path.join(MITSUBA, f"{name}.toml")), samples)
    res = dl.fit(os.path.join(MITSUBA, f"{name}.exr"), scene,
                 dl.FitOptions(model=model, max_steps=300), free=free)
    row = fit_row(res)
    a = row["attenuation"]
    eq = meta["d3d9_equivalent"]
    return {"target": name, "model": model, "samples": samples, "status": row["status"],
            "iterations": row["iterations"], "theta_deg": row["theta_deg"],
            "phi_deg": row["phi_deg"], "falloff": row["falloff"],
            "expected_theta": eq["theta_deg"], "expected_phi": eq["phi_deg"],
            "expected_falloff": eq["falloff"], "quadratic_share": a[2] / sum(a),
            "attenuation": a, "rmse_rel": row["rmse"] / meta["max_value"],
            "undetermined": row["undetermined"], "solve_s": row["solve_s"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out-dir", default=RESULTS)
    args = ap.parse_args(argv)
    names = NAMES[:1] if args.quick else NAMES
    models = ("d3d9",) if args.quick else dl.MODELS
    free = "theta,phi,falloff,attenuation"
    rows = [fit_target(n, m, free) for n in names for m in models]
    # Mitsuba's box pixel filter integrates over the pixel: the same, with 4 x 4 sub-pixels.
    rows += [fit_target(n, "d3d9", free, samples=4) for n in ([] if args.quick else names)]
    cmd = "python experiments/fit_mitsuba.py" + (" --quick" if args.quick else "")
    lines = ["# Fitting Mitsuba 3 renders", "",
             f"Command: `{cmd}`. Targets: `data/mitsuba/*.exr` (Mitsuba 3 `scalar_rgb`, path "
             "tracer, 128x128, 512 spp); scenes `data/mitsuba/*.toml` (same camera and "
             "geometry, pixel shading, rough first guess); free: " + free + ". Expected "
             "theta/phi are 2 beam_width / 2 cutoff_angle; the expected falloff is the "
             "least-squares D3D9 match of Mitsuba's linear-in-angle ramp.", "",
             "| target | model | samples | status | it | theta (expected) | phi (expected) "
             "| falloff (expected) | a2 / (a0+a1+a2) | RMSE / peak | undetermined |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        und = ", ".join(u.split(".")[-1] for u in r["undetermined"]) or "none"
        lines.append(f"| {r['target']} | {r['model']} | {r['samples']} | {r['status']} | "
                     f"{r['iterations']} | "
                     f"{r['theta_deg']:.2f} ({r['expected_theta']:.0f}) | {r['phi_deg']:.2f} "
                     f"({r['expected_phi']:.0f}) | {r['falloff']:.3f} "
                     f"({r['expected_falloff']:.3f}) | {r['quadratic_share']:.3f} | "
                     f"{r['rmse_rel']:.4f} | {und} |")
    text = "\n".join(lines) + "\n"
    write_text(args.out_dir, "fit_mitsuba.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
