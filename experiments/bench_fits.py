"""Sections ``fit``, ``first_fit``, ``batch`` and ``longrun`` of ``experiments/bench.py``:
fits in this process, the first fit in a fresh process (the CLI, cold and warm persistent
cache), batched fits against one after another, and many fits in one process."""

from __future__ import annotations

import json
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_core import (
    FREE,
    GUESS_DIFFUSE,
    GUESS_PHI,
    GUESS_THETA,
    TRUE_PHI,
    TRUE_THETA,
    Bench,
    Table,
    fit_summary,
    guess_light,
    num,
    run_child,
    say,
)
from common import cli, demo_scenes, with_params

import difflight as dl


def section_fit(b: Bench, md: list[str]) -> dict:
    t = Table(md, f"Fit of {FREE} (seconds)",
              ["pixels", "faces", "status", "iterations", "setup", "compile", "solve",
               "total", "2nd solve", "2nd total", "ms / iteration", "theta err deg",
               "phi err deg", "diffuse rel err"],
              f"`dl.fit(target, scene, free=\"{FREE}\", lights=[guess])`, noise-free target "
              f"(theta {TRUE_THETA:g}, phi {TRUE_PHI:g}, diffuse 1), guess theta "
              f"{GUESS_THETA:g}, phi {GUESS_PHI:g}, diffuse {GUESS_DIFFUSE:g}; LM, default "
              "tolerances. Columns from `FitResult.time_s`; '2nd': the same fit again in this "
              "process. ms / iteration = 2nd solve / iterations.")
    rows = []
    for res, n in b.cfg["cases"]:
        f = b.fit(res, n)
        rows.append(f)
        a, s = f["runs"]
        ts, ts2 = a["time_s"], s["time_s"]
        t.row([f"{res}x{res}", f["faces"], a["status"], a["iterations"],
               num(ts.get("setup"), ".2f"), num(ts.get("compile"), ".2f"),
               num(ts["solve"], ".3f"), num(ts["total"], ".2f"), num(ts2["solve"], ".3f"),
               num(ts2["total"], ".2f"),
               num(1e3 * ts2["solve"] / max(s["iterations"], 1), ".1f"),
               f"{a['theta_err_deg']:.2g}", f"{a['phi_err_deg']:.2g}",
               f"{a['diffuse_rel_err']:.2g}"])
    return {"rows": rows}


WARM_RUNS = 3


def first_fit(res: int, subdiv: int, quick: bool = False) -> dict:
    """First fit in a fresh process (the CLI), empty and then warm persistent cache
    (WARM_RUNS times; "warm" is the median run)."""
    out: dict = {"res": res, "subdivisions": subdiv, "free": FREE}
    with tempfile.TemporaryDirectory() as d:
        scene_true, scene_guess = demo_scenes(d, res, subdiv=subdiv, theta=GUESS_THETA,
                                              phi=GUESS_PHI, diffuse=GUESS_DIFFUSE)
        target = os.path.join(d, "target.exr")
        env = dict(os.environ, DIFFLIGHT_CACHE_DIR=os.path.join(d, "cache"))
        r = run_child(cli("render", scene_true, "--out", target, "--quiet"), env=env)
        out["render_child"] = r
        if r["rc"]:
            raise RuntimeError(f"difflight render failed: {r['stderr_tail']}")
        labels = ["cold"] + [f"warm {i + 1}" for i in range(WARM_RUNS if not quick else 1)]
        for label in labels:
            result = os.path.join(d, f"{label.replace(' ', '_')}.json")
            r = run_child(cli("fit", target, "--scene", scene_guess, "--free", FREE, "--out",
                              result, "--quiet", "--force"), env=env)
            if r["rc"]:
                raise RuntimeError(f"difflight fit ({label}) failed: {r['stderr_tail']}")
            with open(result) as f:
                doc = json.load(f)
            r["time_s"] = doc.get("time_s", {})
            r["status"] = doc.get("status")
            r["iterations"] = doc.get("iterations")
            r["label"] = label
            out.setdefault("runs", []).append(r)
    out["cold"] = out["runs"][0]
    warm = sorted(out["runs"][1:], key=lambda r: r["wall_s"])
    out["warm"] = warm[len(warm) // 2]  # the median run (this machine is shared and noisy)
    return out


def section_first_fit(b: Bench, md: list[str]) -> dict:
    res, sub = b.cfg["first_fit_res"], b.cfg["first_fit_subdiv"]
    ff = first_fit(res, sub, quick=b.cfg.get("quick", False))
    found = {k for r in ff["runs"] for k in r["time_s"]} - {"total"}
    order = ("setup", "compile", "solve", "diagnostics")
    keys = [k for k in order if k in found] + sorted(found - set(order))
    t = Table(md, "First fit in a fresh process",
              ["cache", "process wall s", "fit total s"] + [f"{k} s" for k in keys]
              + ["startup + I/O s", "peak RSS MB", "status", "iterations"],
              f"`difflight fit target.exr --scene guess.toml --free {FREE}` on "
              f"the demo scene at {res}x{res} ({sub}x{sub} cells), each in its own process; "
              "'cold': empty DIFFLIGHT_CACHE_DIR, 'warm': the same folder again (the target "
              "uses the median warm run). startup + I/O = "
              "process wall - fit total (imports, reading, writing). Peak RSS of the child: "
              "GNU time's %M where present, else os.wait4 (an upper bound: the child inherits "
              "this process's high-water mark).")
    for r in ff["runs"]:
        tot = r["time_s"].get("total")
        t.row([r["label"], f"{r['wall_s']:.2f}", num(tot, ".2f")]
              + [num(r["time_s"].get(k), ".2f") for k in keys]
              + [num(r["wall_s"] - tot if tot is not None else None, ".2f"),
                 f"{r['peak_rss_mb']:.0f}", r["status"], r["iterations"]])
    return ff


def section_batch(b: Bench, md: list[str]) -> dict:
    if not hasattr(dl, "fit_batch"):
        say(md, "", "## Batched fits", "", "not available: `difflight.fit_batch` is missing.")
        return {"status": "not available"}
    n = b.cfg["mid_n"]
    sizes = b.cfg["batch_sizes"]
    t = Table(md, f"Batched fits (`dl.fit_batch`, n = {n})",
              ["pixels", "batch", "1st call s", "2nd call s", "images/s (2nd)",
               "sequential images/s", "speed-up", "converged", "max theta err",
               "max phi err"],
              f"Targets with true theta 20..30 and phi 45..55 (one light each), the same "
              f"guess; free {FREE}. Batch: wall time of `dl.fit_batch(targets, scene, ...)` "
              "(1st includes compile; images/s from the 2nd). Sequential: `dl.fit` one image "
              "after another after a warm-up fit (wall time, compile included as a fit pays "
              "it); speed-up = batch images/s / sequential images/s.")
    out = {"rows": []}
    for res in b.cfg["batch_res"]:
        c = b.case(res, n)
        scene = c["scene"]
        true = scene.lights[0]
        bmax = max(sizes)
        thetas = np.linspace(20.0, 30.0, bmax)
        phis = 45.0 + 10.0 * (np.arange(bmax) * 7 % bmax) / max(bmax - 1, 1)
        render = jax.jit(lambda th, ph, s, v: dl.render(
            s, with_params(s.lights[0], (s.lights[0].position, s.lights[0].direction, th, ph,
                                         s.lights[0].falloff, s.lights[0].attenuation)),
            fragments=v))
        targets = [np.asarray(render(jnp.radians(th), jnp.radians(ph), scene, c["vmap"]))
                   for th, ph in zip(thetas, phis)]
        guess = guess_light(true)
        dl.fit(targets[0], scene, free=FREE, lights=[guess])  # warm-up
        seq = []
        for k in range(min(bmax, b.cfg["seq_max"])):
            t0 = time.perf_counter()
            r = dl.fit(targets[k], scene, free=FREE, lights=[guess])
            seq.append({"wall_s": time.perf_counter() - t0, "solve_s": r.time_s["solve"]})
        seq_rate = len(seq) / sum(s["wall_s"] for s in seq)
        seq_solve_rate = len(seq) / sum(s["solve_s"] for s in seq)
        for size in sizes:
            walls = []
            for _ in range(2):
                t0 = time.perf_counter()
                results = dl.fit_batch(targets[:size], scene, dl.FitOptions(vectorize=True),
                                       free=FREE, lights=[guess])
                walls.append(time.perf_counter() - t0)
            sums = [fit_summary(r, th, ph) for r, th, ph in zip(results, thetas, phis)]
            rate = size / walls[1]
            row = {"res": res, "batch": size, "first_s": walls[0], "second_s": walls[1],
                   "images_per_s": rate, "sequential_images_per_s": seq_rate,
                   "sequential_solve_images_per_s": seq_solve_rate,
                   "speedup": rate / seq_rate, "time_s": sums[0]["time_s"],
                   "converged": sum(s["status"] == "converged" for s in sums),
                   "max_theta_err_deg": max(s["theta_err_deg"] for s in sums),
                   "max_phi_err_deg": max(s["phi_err_deg"] for s in sums)}
            out["rows"].append(row)
            t.row([f"{res}x{res}", size, f"{walls[0]:.2f}", f"{walls[1]:.2f}", f"{rate:.2f}",
                   f"{seq_rate:.2f}", f"x{row['speedup']:.2f}", f"{row['converged']}/{size}",
                   f"{row['max_theta_err_deg']:.2g}", f"{row['max_phi_err_deg']:.2g}"])
    return out


def section_longrun(b: Bench, md: list[str]) -> dict:
    """Memory maps and RSS over many fits in one process (experiments/bench_longrun.py)."""
    import bench_longrun

    quick = b.cfg["quick"]
    say(md, "", "## Long run (`experiments/bench_longrun.py`)", "",
        bench_longrun.__doc__.split("\n\n")[1].replace("\n", " "))
    lines = bench_longrun.longrun(12 if quick else 1000, 4 if quick else 30)
    md.extend(lines)
    return {"lines": lines}
