"""difflight benchmark: every speed and memory figure the performance issue asks for, one run.

Writes ``experiments/results/bench.md`` (tables) and ``bench.json`` (every figure); with
``--tag gpu`` (the default tag is ``jax.default_backend()``) the files are ``bench-gpu.md`` and
``bench-gpu.json``. Each table is printed as soon as it is measured (a partial run is useful);
the files are written at the end, atomically. Only numbers from this run are reported.

Scene (``common.bench_scene``): a 3x3 wall facing the camera, ``n x n`` cells (2 n^2
faces), one spot light (theta 25 deg, phi 50 deg, falloff 1, attenuation (0.2, 0, 1), diffuse
1); resolutions 128, 256, 512 and n in 16, 64, 128, 256 (512 ... 131072 faces).

Sections (``--sections``, a comma list; default all):

* ``render``: forward and forward+backward (gradient of mean(img^2) w.r.t. the spot's
  position, direction, theta, phi, falloff, attenuation) of the ``cached`` path (fragments
  rasterized once and turned into a VertexMap: the fitter's path) and the ``recompute`` path
  (``dl.render(scene, light)``, rasterizing inside every call, as when geometry changes).
  Median ms; the scene and the VertexMap are jit arguments (not baked-in constants).
* ``fit``: ``dl.fit(target, scene, free="theta,phi,diffuse")`` from theta 18, phi 58,
  diffuse 0.8, noise-free target; time split, iterations, status, errors; run twice (the
  second reuses what the first compiled).
* ``first_fit``: ``difflight fit`` (the CLI) in a fresh process at 256^2 on the demo scene,
  with an empty and then a warm persistent cache (``DIFFLIGHT_CACHE_DIR``): process wall time,
  the JSON's time split and the child's peak RSS (``os.wait4``).
* ``scaling``: log-log slopes of time vs pixels (faces fixed) and vs faces (pixels fixed) from
  the render and fit tables (1 = linear); the largest case against the O(pixels x faces)
  prediction.
* ``memory``: XLA's ``memory_analysis()`` (temporaries, arguments, outputs, code) of the
  jitted fwd+bwd functions at n = 64, RSS around one fit per resolution (``fit_memory``) and
  the process's peak RSS after each section.
* ``batch``: ``dl.fit_batch`` (vmapped solves) at batch sizes 1, 8, 32 vs ``dl.fit`` one image
  after another: images per second and speed-up (skipped if ``dl.fit_batch`` is missing);
  ``difflight fit --batch`` over 64 and 1,024 PNG photos at 256^2 from a rough first guess
  (fits per second from ``batch.json``; 1,024 only within ``stream_budget_s``), and
  ``dl.fit_batch`` in child processes with 1, 2 and 4 forced host devices (sharded).
  Run the new tables alone with ``--sections batch --batch-res none --tag batch-cpu``;
  ``--batch-stream 1024 --batch-devices none`` runs one list length with no time budget.
* ``peers``: the tests' naive dense soft rasterizer (all faces at all pixels) where pixels x
  faces <= 1.5e8 and res <= 256, and Mitsuba 3 through ``experiments/peer_mitsuba.py`` (if
  importable and ``available()``), compared with difflight's 256^2 fit.
* ``realistic``: targets difflight did not render (Blender Cycles and Mitsuba 3) from the
  rough first guess a user would write, init auto and scene, against scipy least_squares on
  the same per-pixel model and ``select_model`` against one fit (``bench_realistic.py``).
  Run it on its own with a tag: ``--sections realistic --tag realistic-cpu``.
* ``floor``: this machine's memory bandwidth and float32 matmul rate, and from them a lower
  bound on each fit iteration and each cached fwd+bwd render (formulas in the markdown).

This file is the driver (options, the section registry, the targets summary); the sections
live in ``bench_speed.py`` (render, scaling, memory, floor), ``bench_fits.py`` (fit,
first_fit, batch, longrun), ``bench_peers.py`` (peers) and ``bench_realistic.py``
(realistic), the helpers and the state they
share in ``bench_core.py``.

Usage::

    python experiments/bench.py                        # full CPU run (~15 min on 2 cores)
    python experiments/bench.py --quick --out-dir /tmp # tiny sizes (test suite)
    python experiments/bench.py --sections render,floor
    python experiments/bench.py --tag gpu              # on a GPU machine: bench-gpu.md/json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback

import jax
from bench_core import Bench, clean, machine_info, peak_rss_mb, say, write_atomic
from bench_fits import section_batch, section_first_fit, section_fit, section_longrun
from bench_peers import section_peers
from bench_realistic import section_realistic
from bench_speed import section_floor, section_memory, section_render, section_scaling
from common import RESULTS

SECTIONS = ("render", "fit", "first_fit", "scaling", "memory", "batch", "peers", "floor",
            "longrun", "realistic")


def config(quick: bool, repeats: int | None) -> dict:
    if quick:
        # An L-shaped grid (one slope each way) keeps the test suite's run short.
        return dict(res=(32, 48), subdiv=(4, 8), cases=((32, 4), (32, 8), (48, 4)),
                    repeats=repeats or 2, mid_n=4, ref_res=48,
                    batch_sizes=(1, 4), batch_res=(32, 48), seq_max=2, first_fit_res=48,
                    stream_res=32, stream_subdiv=8, stream_sizes=(4,), stream_budget_s=60,
                    scale_batch=4, scale_devices=(1, 2),
                    first_fit_subdiv=8, bw_mb=16, matmul=256)
    res, subdiv = (128, 256, 512), (16, 64, 128, 256)
    return dict(res=res, subdiv=subdiv, cases=tuple((r, n) for r in res for n in subdiv),
                repeats=repeats or 10,
                mid_n=64, ref_res=256, batch_sizes=(1, 8, 32), batch_res=(128, 256), seq_max=8,
                stream_res=256, stream_subdiv=64, stream_sizes=(64, 1024), stream_budget_s=600,
                scale_batch=16, scale_devices=(1, 2, 4), first_fit_res=256, first_fit_subdiv=64,
                bw_mb=256, matmul=2048)


def targets_md(b: Bench, results: dict, quick: bool) -> list[str]:
    lines = ["", "## Targets", ""]
    if quick:
        lines += ["(--quick: small sizes, not the targets' sizes.)", ""]
    gpu = results["machine"]["backend"] == "gpu"
    ref, n = b.cfg["ref_res"], b.cfg["mid_n"]
    cmp_ = results.get("peers", {}).get("comparison")
    if cmp_:
        lines.append(f"- CPU: {ref}^2 fit >= 10x faster than Mitsuba at equal or better error: "
                     f"x{cmp_['ratio_total']:.1f} (whole fit call, compiled code reused), "
                     f"x{cmp_['ratio_first_fit']:.1f} (first fit in the process), "
                     f"x{cmp_['ratio_solve']:.1f} (solve); errors "
                     f"{cmp_['difflight_max_angle_err_deg']:.2g} vs "
                     f"{cmp_['mitsuba_max_angle_err_deg']:.2g} deg: "
                     f"{'met' if cmp_['target_met'] else 'NOT met'}")
    else:
        mi = results.get("peers", {}).get("mitsuba", {}).get("status", "peers not run")
        lines.append(f"- CPU: {ref}^2 fit >= 10x faster than Mitsuba: not measured ({mi})")
    ff = results.get("first_fit", {})
    if "warm" in ff:
        w = ff["warm"]["wall_s"]
        lines.append(f"- CPU: first fit with a warm cache < 5 s: {w:.2f} s process wall "
                     f"({'met' if w < 5 else 'NOT met'})")
    else:
        lines.append("- CPU: first fit with a warm cache < 5 s: not measured")
    note = "" if gpu else " (GPU target; this run is on " + results["machine"]["backend"] + ")"
    f = b.fits.get((ref, n))
    if f:
        s = f["runs"][-1]["time_s"]["solve"] * 1e3
        tot = f["runs"][-1]["time_s"]["total"] * 1e3
        lines.append(f"- GPU: {ref}^2 fit < 20 ms: {s:.1f} ms solve, {tot:.0f} ms whole "
                     f"`dl.fit` call with diagnostics (2nd fit){note}"
                     + (f": {'met' if s < 20 else 'NOT met'}" if gpu else ""))
    else:
        lines.append(f"- GPU: {ref}^2 fit < 20 ms: not measured")
    big = max(b.cfg["cases"], key=lambda c: (c[0], c[1]))
    r = b.renders.get(big)
    if r and r.get("recompute_bwd"):
        ms = r["recompute_bwd"]["ms"]
        lines.append(f"- GPU: {big[0]}^2 fwd+bwd, {r['faces']} faces, recomputed < 5 ms: "
                     f"{ms:.1f} ms{note}" + (f": {'met' if ms < 5 else 'NOT met'}" if gpu else ""))
    else:
        lines.append("- GPU: 512^2 fwd+bwd recomputed < 5 ms: not measured")
    return lines


RUNNERS = {"render": section_render, "fit": section_fit, "first_fit": section_first_fit,
           "scaling": section_scaling, "memory": section_memory, "batch": section_batch,
           "peers": section_peers, "floor": section_floor, "longrun": section_longrun,
           "realistic": section_realistic}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (test suite)")
    ap.add_argument("--out-dir", default=RESULTS)
    ap.add_argument("--tag", default=None, help="file-name tag (default: the JAX backend)")
    ap.add_argument("--sections", default=",".join(SECTIONS),
                    help=f"comma list among {','.join(SECTIONS)}")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 10)")
    ap.add_argument("--cases", default=None,
                    help="comma list of RESxN cases replacing the full grid, e.g. "
                         "128x64,256x64,512x64,512x16,512x256 (keep one resolution with "
                         "several N and one N with several resolutions for the slopes)")
    ap.add_argument("--batch-res", default=None,
                    help="comma list of batch resolutions, or none (skip the vmapped table)")
    ap.add_argument("--batch-stream", default=None,
                    help="comma list of --batch list lengths (no time budget when given)")
    ap.add_argument("--stream-res", type=int, default=None,
                    help="resolution of the --batch photos (default 256; a 10,000-entry "
                         "memory run at 32)")
    ap.add_argument("--batch-devices", default=None,
                    help="comma list of forced host device counts, or none (skip the table)")
    args = ap.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        ap.error(f"unknown section(s) {', '.join(bad)}; expected among {', '.join(SECTIONS)}")
    sections = [s for s in SECTIONS if s in sections]  # scaling and floor after their inputs
    tag = args.tag or jax.default_backend()
    stem = "bench" if tag == "cpu" else f"bench-{tag}"
    cfg = config(args.quick, args.repeats)
    cfg["quick"] = args.quick
    if args.cases:
        try:
            cases = tuple(tuple(int(v) for v in c.lower().split("x")) for c in
                          args.cases.split(","))
        except ValueError:
            ap.error(f"--cases: expected RESxN items, got {args.cases!r}")
        if any(len(c) != 2 for c in cases):
            ap.error(f"--cases: expected RESxN items, got {args.cases!r}")
        cfg["cases"] = cases
        cfg["res"] = tuple(sorted({r for r, _ in cases}))
        cfg["subdiv"] = tuple(sorted({n for _, n in cases}))
    if args.batch_stream:
        cfg["stream_sizes"] = tuple(int(v) for v in args.batch_stream.split(","))
        cfg["stream_budget_s"] = float("inf")
    if args.stream_res:
        cfg["stream_res"] = args.stream_res
        cfg["stream_subdiv"] = max(8, min(64, args.stream_res // 4))
    if args.batch_devices:
        cfg["scale_devices"] = () if args.batch_devices == "none" else tuple(
            int(v) for v in args.batch_devices.split(","))
    if args.batch_res:  # "none": only the streaming and device-scaling tables
        cfg["batch_res"] = () if args.batch_res == "none" else tuple(
            int(v) for v in args.batch_res.split(","))
    b = Bench(cfg)
    mach = machine_info()
    cmd = "python experiments/bench.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md: list[str] = []
    say(md, f"# difflight benchmark ({tag})", "",
        f"Machine: {mach['processor']} ({mach['machine']}), {mach['cpu_count']} cores, "
        f"jax {mach['jax']}, backend {mach['backend']}, device {mach['device_kind']}, "
        f"{mach['dtype']}. Command: `{cmd.strip()}`. Sections: {', '.join(sections)}.")
    results: dict = {"machine": mach, "config": cfg, "command": cmd.strip(),
                     "sections_run": sections, "section_wall_s": {},
                     "peak_rss_mb_after": {}, "errors": {}}
    t_all = time.perf_counter()
    for name in sections:
        t0 = time.perf_counter()
        try:
            results[name] = RUNNERS[name](b, md)
        except Exception as e:  # noqa: BLE001 - record, go on with the other sections
            traceback.print_exc()
            results["errors"][name] = f"{type(e).__name__}: {e}"
            say(md, "", f"## {name}", "", f"FAILED: {type(e).__name__}: {e}")
        results["section_wall_s"][name] = time.perf_counter() - t0
        results["peak_rss_mb_after"][name] = peak_rss_mb()
        say(md, "", f"(section {name}: {results['section_wall_s'][name]:.1f} s, peak RSS "
            f"{results['peak_rss_mb_after'][name]:.0f} MB)")
    results["total_wall_s"] = time.perf_counter() - t_all
    say(md, *targets_md(b, results, args.quick), "",
        f"Total: {results['total_wall_s']:.0f} s.")
    os.makedirs(args.out_dir, exist_ok=True)
    write_atomic(os.path.join(args.out_dir, f"{stem}.md"), "\n".join(md) + "\n")
    write_atomic(os.path.join(args.out_dir, f"{stem}.json"),
                 json.dumps(clean(results), indent=1, allow_nan=False) + "\n")
    return 1 if results["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
