"""Sections ``fit``, ``first_fit``, ``batch`` and ``longrun`` of ``experiments/bench.py``:
fits in this process, the first fit in a fresh process (the CLI, cold and warm persistent
cache), batched fits against one after another, and many fits in one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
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
from common import cli, demo_scenes, photo, with_params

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
    out = {"rows": []}
    if b.cfg["batch_res"]:
        out = _vmapped(b, md)
    return out | section_batch_stream(b, md)


def _vmapped(b: Bench, md: list[str]) -> dict:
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


# The realistic first guess of the README's "How well it works": the rough guess a user writes.
ROUGH = dict(theta=20.0, phi=75.0)
SCALE_CHILD = """
import json, sys, time
import difflight as dl
import jax
dl.enable_persistent_cache(sys.argv[1])
targets, scene = sys.argv[3:], dl.load_scene(sys.argv[2])
out = {"devices": [str(d) for d in jax.local_devices()], "runs": {}}
for label, vec in (("sharded", True), ("sequential", False)):
    if vec is False and jax.local_device_count() > 1:
        continue
    walls = []
    for _ in range(2):  # the first compiles (or loads from the persistent cache)
        t0 = time.perf_counter()
        res = dl.fit_batch(targets, scene, dl.FitOptions(vectorize=vec))
        walls.append(time.perf_counter() - t0)
    out["runs"][label] = {"first_s": walls[0], "second_s": walls[1],
                          "converged": sum(r.converged for r in res),
                          "iterations": [r.iterations for r in res]}
print(json.dumps(out))
"""


def _photo_targets(folder: str, res: int, subdiv: int, n: int,
                   truths: dict | None = None) -> tuple[list[str], str]:
    """``n`` 8-bit PNG photos (1% noise) of the demo scene at ``res``^2 with the spot's cone
    spread over theta 20..30 and phi 45..55, and the rough first guess; their paths.
    ``truths`` (if given) gets each path's true (theta, phi) in degrees."""
    true_path, guess_path = demo_scenes(folder, res, subdiv=subdiv, **ROUGH)
    with open(guess_path) as f:
        text = f.read().replace("attenuation = [0.2, 0.0, 1.0]", "attenuation = [1.0, 0.0, 0.0]")
    with open(guess_path, "w") as f:
        f.write(text)
    scene = dl.load_scene(true_path)
    true = scene.lights[0]
    vm = dl.vertex_map(dl.rasterize_scene(scene), scene.mesh.faces)  # rasterized once
    render = jax.jit(lambda th, ph: dl.render(scene, with_params(true, (
        true.position, true.direction, th, ph, true.falloff, true.attenuation)), fragments=vm))
    rng = np.random.default_rng(16)
    paths = []
    for k in range(n):
        th, ph = 20.0 + 10.0 * rng.random(), 45.0 + 10.0 * rng.random()
        path = os.path.join(folder, f"t{k:05d}.png")
        dl.write_image(path, photo(np.asarray(render(np.radians(th), np.radians(ph))), rng))
        paths.append(path)
        if truths is not None:
            truths[os.path.normpath(path)] = (th, ph)
    return paths, guess_path


def _spread(samples: list[dict], key: str, fmt: str) -> str:
    vals = [m[key] for m in samples if m.get(key) is not None]
    if not vals:
        return "-"
    return ", ".join(format(v, fmt) for v in (vals[0], max(vals), vals[-1]))


def _verdicts(docs: list[tuple[str, dict]], truths: dict) -> dict:
    """Right (phi within 1, theta within 2 degrees of the truth), wrong but flagged (status
    not converged, or the angle off undetermined), and silent (converged, off, unflagged)."""
    out = {"right": 0, "flagged": 0, "silent": 0}
    for target, doc in docs:
        th, ph = truths[os.path.normpath(target)]
        lt = doc["lights"][0]
        off = {"theta_deg": abs(lt["theta_deg"] - th) > 2.0,
               "phi_deg": abs(lt["phi_deg"] - ph) > 1.0}
        if not any(off.values()):
            out["right"] += 1
            continue
        undetermined = doc.get("identifiability", {}).get("undetermined", [])
        flagged = doc["status"] != "converged" or all(
            f"light0.{k}" in undetermined for k, bad in off.items() if bad)
        out["flagged" if flagged else "silent"] += 1
    return out


def _stream(b: Bench, md: list[str], folder: str, paths: list[str], guess: str,
            truths: dict) -> list:
    """``difflight fit --batch`` over the first N photos (a fresh process, warm cache)."""
    res = b.cfg["stream_res"]
    t = Table(md, f"Streaming batches (`difflight fit --batch`, {res}x{res}, one device)",
              ["entries", "process wall s", "fits/s (batch.json)", "fit s", "converged",
               "right / flagged / silent", "median iterations", "batch size", "devices",
               "memory maps (first, max, last)", "RSS MB (first, max, last)"],
              f"8-bit PNG photos (1% noise) of the demo scene, theta 20..30, phi 45..55; the "
              f"rough first guess theta {ROUGH['theta']:g}, phi {ROUGH['phi']:g}, falloff 1, "
              "attenuation (1, 0, 0) in one scene file; default options (init auto, free "
              "theta,phi,falloff,attenuation, recheck on). A warm-up list of one full chunk "
              "(the CLI's batch size: 8 per device) fills the persistent cache first. "
              "fits/s = fitted entries / seconds inside the fit calls (batch.json "
              "`fits_per_s`); process wall includes start-up and reading. "
              "Right: phi within 1 and theta within 2 degrees of the photo's cone; flagged: "
              "off, but not `converged` or the angle off undetermined; silent: the rest. "
              "Memory: the process's maps and RSS after its first chunk, the largest and "
              "the last of batch.json's `memory` samples (about 100 over the run).")
    # This process already holds most of a GPU's memory (JAX preallocates 75% of it): the
    # child allocates as it goes (the CLI's default since session 21; before, the child could
    # not make its cuBLAS and cuSOLVER handles on an H100, and crashed or failed every fit).
    env = dict(os.environ, DIFFLIGHT_CACHE_DIR=os.path.join(folder, "cache"),
               XLA_PYTHON_CLIENT_PREALLOCATE="false")
    rows = []
    sizes = list(b.cfg["stream_sizes"])
    # The warm-up is one full chunk: the vmapped solve is compiled per batch size, so a
    # smaller warm-up left the first chunk of the timed run compiling (session 21, H100).
    warm = min(8 * jax.local_device_count(), len(paths))
    for run, n in enumerate([warm] + sizes):
        tag = "warm" if run == 0 else n  # its own folders: the timed run fits every entry
        lst = os.path.join(folder, f"list{tag}.txt")
        with open(lst, "w") as f:
            f.write("".join(f"{p} {guess}\n" for p in paths[:n]))
        out = os.path.join(folder, f"out{tag}")
        r = run_child(cli("fit", "--batch", lst, "--out-dir", out, "--quiet"), env=env)
        if r["rc"] not in (0, 1):
            raise RuntimeError(f"difflight fit --batch failed: {r['stderr_tail']}")
        with open(os.path.join(out, "batch.json")) as f:
            summary = json.load(f)
        iters, docs = [], []
        for e in summary["entries"]:
            with open(os.path.join(out, e["name"] + ".json")) as f:
                doc = json.load(f)
            iters.append(doc["iterations"])
            docs.append((e["target"], doc))
        verdicts = _verdicts(docs, truths)
        row = {"entries": n, "process_wall_s": r["wall_s"], "peak_rss_mb": r["peak_rss_mb"],
               "fits_per_s": summary["fits_per_s"], "fit_s": summary["fit_s"],
               "counts": summary["counts"], "median_iterations": float(np.median(iters)),
               "batch_size": summary["batch_size"], "devices": summary["devices"],
               "memory": summary.get("memory", []), "verdicts": verdicts}
        if run == 0:
            continue  # the warm-up
        rows.append(row)
        t.row([n, f"{r['wall_s']:.1f}", f"{row['fits_per_s']:.2f}", f"{row['fit_s']:.1f}",
               f"{summary['counts'].get('converged', 0)}/{n}",
               "{right} / {flagged} / {silent}".format(**verdicts),
               f"{row['median_iterations']:g}",
               row["batch_size"], len(row["devices"]),
               _spread(row["memory"], "memory_maps", "d"),
               _spread(row["memory"], "rss_mb", ".0f")])
        if n != sizes[-1]:
            budget = b.cfg["stream_budget_s"]
            nxt = sizes[sizes.index(n) + 1]
            if nxt / row["fits_per_s"] > budget:
                say(md, f"(skipped {nxt} entries: {nxt / row['fits_per_s']:.0f} s predicted, "
                    f"over this run's {budget:g} s budget)")
                rows.append({"entries": nxt, "skipped": "over budget"})
                break
    return rows


def _scaling(b: Bench, md: list[str], folder: str, paths: list[str], guess: str) -> list:
    """``dl.fit_batch`` in child processes with 1, 2 and 4 forced host CPU devices."""
    n = b.cfg["scale_batch"]
    t = Table(md, f"Forced host devices (`dl.fit_batch`, {n} photos, "
              f"{b.cfg['stream_res']}x{b.cfg['stream_res']})",
              ["devices", "mode", "1st call s", "2nd call s", "fits/s (2nd)", "converged",
               "max iterations"],
              "Each row a fresh process with `XLA_FLAGS=--xla_force_host_platform_device_count="
              "D` (JAX_PLATFORMS=cpu) running `dl.fit_batch(photos, rough_guess_scene, "
              "dl.FitOptions(vectorize=...))` twice (1st: compile or cache load); 'sharded' is "
              "the vmapped solve split over the D devices (one device: plain vmap), "
              "'sequential' one fit after another. The forced devices share this machine's "
              f"{os.cpu_count()} cores.")
    rows = []
    cache = os.path.join(folder, "cache")
    for d in b.cfg["scale_devices"]:
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={d}")
        p = subprocess.run([sys.executable, "-c", SCALE_CHILD, cache, guess, *paths[:n]],
                           capture_output=True, text=True, env=env)
        if p.returncode:
            raise RuntimeError(f"scaling child ({d} devices) failed: {p.stderr[-2000:]}")
        doc = json.loads(p.stdout.strip().splitlines()[-1])
        for mode, r in doc["runs"].items():
            rows.append({"devices": len(doc["devices"]), "mode": mode, **r,
                         "fits_per_s": n / r["second_s"]})
            t.row([len(doc["devices"]), mode, f"{r['first_s']:.1f}", f"{r['second_s']:.1f}",
                   f"{n / r['second_s']:.2f}", f"{r['converged']}/{n}",
                   max(r["iterations"])])
    return rows


def section_batch_stream(b: Bench, md: list[str]) -> dict:
    """Streaming ``--batch`` runs and forced-host-device scaling (part of section batch)."""
    res, n = b.cfg["stream_res"], max(b.cfg["stream_sizes"] + (b.cfg["scale_batch"],))
    if not b.cfg["scale_devices"]:
        n = max(b.cfg["stream_sizes"])
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        truths: dict = {}
        paths, guess = _photo_targets(folder, res, b.cfg["stream_subdiv"], n, truths)
        say(md, "", f"({n} photos rendered and written in {time.perf_counter() - t0:.1f} s)")
        scaling = _scaling(b, md, folder, paths, guess) if b.cfg["scale_devices"] else []
        stream = _stream(b, md, folder, paths, guess, truths)
    return {"stream": stream, "scaling": scaling}


def section_longrun(b: Bench, md: list[str]) -> dict:
    """Memory maps and RSS over many fits in one process (experiments/bench_longrun.py)."""
    import bench_longrun

    quick = b.cfg["quick"]
    say(md, "", "## Long run (`experiments/bench_longrun.py`)", "",
        bench_longrun.__doc__.split("\n\n")[1].replace("\n", " "))
    lines = bench_longrun.longrun(12 if quick else 1000, 4 if quick else 30)
    md.extend(lines)
    return {"lines": lines}
