"""Sections ``render``, ``scaling``, ``memory`` and ``floor`` of ``experiments/bench.py``:
render timings of the cached and recomputing paths, log-log slopes, XLA's memory analysis
and RSS, and this machine's bandwidth / FLOP floor under each fit iteration and render."""

from __future__ import annotations

import math
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_core import Bench, Table, mb, ms_cell, num, say, slope, time_call


def section_render(b: Bench, md: list[str]) -> dict:
    transposed = b.case(*b.cfg["cases"][0])["vmap"].t_vertex is not None  # vertex_map's default
    default_name, other_name = ("transposed", "plain") if transposed else ("plain", "transposed")
    t = Table(md, "Render (median ms)",
              ["pixels", "faces", "K", "U", "cached fwd", "cached fwd+bwd",
               f"cached fwd+bwd, {other_name} map", "cached fwd+bwd, unchecked",
               "recompute fwd", "recompute fwd+bwd",
               "recompute / cached (fwd+bwd)", "empty call"],
              "cached: VertexMap of fragments rasterized once (the fitter's path); recompute: "
              "`dl.render(scene, light)` rasterizing in every call. fwd+bwd: gradient of "
              "mean(img^2) w.r.t. position, direction, theta, phi, falloff, attenuation. "
              f"The default VertexMap on this backend is the {default_name} one; "
              f"'{other_name} map': `vertex_map(..., transpose={other_name == 'transposed'})`. "
              "The plain map's backward scatters every pixel reference into its vertex; the "
              "transposed one gathers per vertex row and scatters one sum per row. "
              "unchecked: `render(..., check_domain=False)` (no guards on the light's "
              "values; what the fitter uses). empty call: the cached path's arguments into a "
              "jitted function returning one scalar (dispatch and synchronisation alone). "
              "'(1 call)': the first call took > 5 s, recorded from that call alone.")
    rows = []
    for res, n in b.cfg["cases"]:
        r = b.render(res, n)
        rows.append(r)
        ratio = r["recompute_bwd"]["ms"] / r["cached_bwd"]["ms"]
        t.row([f"{res}x{res}", r["faces"], r["K"], r["U"], ms_cell(r["cached_fwd"]),
               ms_cell(r["cached_bwd"]), ms_cell(r.get("cached_bwd_other")),
               ms_cell(r.get("cached_bwd_unchecked")),
               ms_cell(r["recompute_fwd"]), ms_cell(r["recompute_bwd"]), f"x{ratio:.0f}",
               ms_cell(r.get("empty_call"))])
    return {"rows": rows, "default_map": default_name, "other_map": other_name}


SCALING_QUANTITIES = (("cached fwd", "render", "cached_fwd"),
                      ("cached fwd+bwd", "render", "cached_bwd"),
                      ("recompute fwd+bwd", "render", "recompute_bwd"),
                      ("fit solve (2nd)", "fit", "solve"))


def scaling_points(b: Bench, source: str, key: str) -> dict:
    pts = {}
    if source == "render":
        for (res, n), r in b.renders.items():
            if r.get(key):
                pts[(res * res, r["faces"])] = r[key]["ms"] / 1e3
    else:
        for (res, n), f in b.fits.items():
            s = f["runs"][-1]
            pts[(res * res, f["faces"])] = s["time_s"]["solve"]
    return pts


def section_scaling(b: Bench, md: list[str]) -> dict:
    t = Table(md, "Scaling (log-log slopes; 1 = linear)",
              ["quantity", "slope vs pixels (at faces)", "slope vs faces (at pixels)"],
              "Least-squares slope of log time against log pixels with the faces fixed, and "
              "against log faces with the pixels fixed, from the render and fit tables. The "
              "issue wants cost linear in each (slope <= 1), not in their product.")
    out: dict = {"slopes": {}, "largest": {}}
    for label, source, key in SCALING_QUANTITIES:
        pts = scaling_points(b, source, key)
        pixels = sorted({p for p, _ in pts})
        faces = sorted({f for _, f in pts})
        vs_pix = {f: slope([p for p in pixels if (p, f) in pts],
                           [pts[(p, f)] for p in pixels if (p, f) in pts]) for f in faces}
        vs_fac = {p: slope([f for f in faces if (p, f) in pts],
                           [pts[(p, f)] for f in faces if (p, f) in pts]) for p in pixels}
        out["slopes"][label] = {"vs_pixels_at_faces": vs_pix, "vs_faces_at_pixels": vs_fac}
        t.row([label, ", ".join(f"{num(s, '.2f')} ({f})" for f, s in vs_pix.items())
               or f"no data ({source} not run)",
               ", ".join(f"{num(s, '.2f')} ({int(math.isqrt(p))}^2)"
                         for p, s in vs_fac.items()) or f"no data ({source} not run)"])
        if len(pixels) >= 2 and len(faces) >= 2:
            p0, p1, f0, f1 = pixels[0], pixels[-1], faces[0], faces[-1]
            if all(k in pts for k in ((p0, f0), (p1, f0), (p0, f1), (p1, f1))):
                t00 = pts[(p0, f0)]
                out["largest"][label] = {
                    "pixels": p1, "faces": f1, "measured_s": pts[(p1, f1)],
                    "product_prediction_s": t00 * (p1 / p0) * (f1 / f0),
                    "additive_prediction_s": pts[(p1, f0)] + pts[(p0, f1)] - t00,
                    "smallest_s": t00}
    if out["largest"]:
        t2 = Table(md, "Largest case vs predictions",
                   ["quantity", "case", "smallest case s", "measured s",
                    "O(pixels x faces) prediction s", "measured / product", "additive "
                    "prediction s"],
                   "product prediction = t(smallest) x (pixels ratio) x (faces ratio); additive "
                   "= t(max pixels, min faces) + t(min pixels, max faces) - t(smallest).")
        for label, v in out["largest"].items():
            t2.row([label, f"{int(math.isqrt(v['pixels']))}^2, {v['faces']} faces",
                    num(v["smallest_s"], ".4f"), num(v["measured_s"], ".4f"),
                    num(v["product_prediction_s"], ".3g"),
                    num(v["measured_s"] / v["product_prediction_s"], ".2g"),
                    num(v["additive_prediction_s"], ".4f")])
    return out


def fit_memory(b: Bench, res: int, n: int) -> dict:
    """Memory of one fit at (res, n): RSS (peak and current) before and after its first call.

    Extend with XLA's view once the compiled solve is reachable through the public API:
    lower it, then ``.compile().memory_analysis()`` (temp, argument, output, code bytes)."""
    f = b.fit(res, n)
    a = f["runs"][0]
    return {"res": res, "faces": f["faces"], "xla": None,
            **{k: a[k] for k in ("peak_rss_before_mb", "peak_rss_after_mb", "rss_before_mb",
                                 "rss_after_mb")}}


def section_memory(b: Bench, md: list[str]) -> dict:
    n = b.cfg["mid_n"]
    t = Table(md, f"Memory: XLA buffers of the jitted render functions (n = {n}; MB)",
              ["function", "pixels", "faces", "temporaries", "arguments", "outputs", "code",
               "compile s"],
              "From `jax.jit(f).lower(args).compile().memory_analysis()`; '-' where the "
              "backend reports nothing.")
    rows = []
    for res in b.cfg["res"]:
        r = b.render(res, n)
        for name in ("cached_fwd", "cached_bwd", "recompute_fwd", "recompute_bwd"):
            m = r[name].get("memory") or {}
            rows.append({"function": name, "res": res, "faces": r["faces"], **m,
                         "compile_s": r[name]["compile_s"]})
            t.row([name.replace("_bwd", " fwd+bwd").replace("_fwd", " fwd"), f"{res}x{res}",
                   r["faces"], mb(m.get("temp_size_in_bytes")),
                   mb(m.get("argument_size_in_bytes")), mb(m.get("output_size_in_bytes")),
                   mb(m.get("generated_code_size_in_bytes")), f"{r[name]['compile_s']:.2f}"])
    t2 = Table(md, f"Memory: one fit per resolution (n = {n}; MB)",
               ["pixels", "faces", "peak RSS before", "peak RSS after", "RSS before",
                "RSS after"],
               "Process RSS around the first fit of that size (peak = ru_maxrss, a high-water "
               "mark of the whole run so far; RSS = VmRSS now).")
    fits = []
    for res in b.cfg["res"]:
        m = fit_memory(b, res, n)
        fits.append(m)
        t2.row([f"{res}x{res}", m["faces"], num(m["peak_rss_before_mb"], ".0f"),
                num(m["peak_rss_after_mb"], ".0f"), num(m["rss_before_mb"], ".0f"),
                num(m["rss_after_mb"], ".0f")])
    return {"render": rows, "fit": fits}


def measure_machine(cfg: dict) -> dict:
    reps = 5
    n = cfg["bw_mb"] * 2**20 // 4
    x = jnp.ones((n,), jnp.float32)
    scale = jax.jit(lambda x: x * jnp.float32(1.0001))
    bw_jax = 2 * x.nbytes / (time_call(scale, x, repeats=reps)["ms"] / 1e3)
    del x
    src = np.ones((n,), np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - t0)
    bw_np = 2 * src.nbytes / statistics.median(times)
    del src, dst
    m = cfg["matmul"]
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(k1, (m, m), jnp.float32)
    c = jax.random.normal(k2, (m, m), jnp.float32)
    mm = jax.jit(lambda a, c: a @ c)
    rate = 2 * m**3 / (time_call(mm, a, c, repeats=reps)["ms"] / 1e3)
    return {"array_mb": cfg["bw_mb"], "bw_jax_Bps": bw_jax, "bw_numpy_Bps": bw_np,
            "bw_Bps": max(bw_jax, bw_np), "matmul_n": m, "flops_per_s": rate}


def fit_floor(hw: int, u: int, v: int, p: int) -> tuple[float, float]:
    """(bytes, FLOPs) of one LM iteration with a materialised Jacobian (see the markdown)."""
    nbytes = hw * u * 8 + hw * 3 * 4 * 2 + 2 * hw * 3 * (p + 1) * 4
    flops = 2 * hw * u * 3 * (p + 1) + 2 * hw * 3 * p * p + 100 * v * (p + 1)
    return nbytes, flops


def render_floor(hw: int, u: int, v: int) -> tuple[float, float]:
    """(bytes, FLOPs) of one cached fwd+bwd render."""
    return 2 * hw * u * 8 + 2 * hw * 3 * 4, 2 * 2 * hw * u * 3 + 100 * v * 2


def section_floor(b: Bench, md: list[str]) -> dict:
    m = measure_machine(b.cfg)
    say(md, "", "## Floor: what this machine can do", "",
        f"Memory bandwidth (read + write of a {m['array_mb']} MB float32 array): jitted "
        f"`x * 1.0001` {m['bw_jax_Bps'] / 1e9:.1f} GB/s, numpy copy "
        f"{m['bw_numpy_Bps'] / 1e9:.1f} GB/s (BW = the larger); float32 matmul "
        f"{m['matmul_n']}^3: {m['flops_per_s'] / 1e9:.1f} GFLOP/s (rate).", "",
        "Per fit iteration (LM, materialised Jacobian, VertexMap path; HW pixels, U vertex "
        "references per pixel, V vertices, P free parameters):", "",
        "* bytes = HW·U·8 (VertexMap: int32 index + float32 coef, read once) + HW·3·4·2 "
        "(target + mask) + 2·HW·3·(P+1)·4 (residuals + Jacobian written, read again for JᵀJ)",
        "* FLOPs = 2·HW·U·3·(P+1) (forward + P tangents through `apply`) + 2·HW·3·P² (JᵀJ) "
        "+ 100·V·(P+1) (vertex lighting)",
        "* floor = max(bytes / BW, FLOPs / rate); measured = 2nd solve / iterations",
        "", "Per cached fwd+bwd render: bytes = 2·HW·U·8 + 2·HW·3·4 (VertexMap read forward "
        "and backward, image written, its cotangent read), FLOPs = 2·2·HW·U·3 + 100·V·2.")
    out: dict = {"machine": m, "fit": [], "render": []}
    if b.fits:
        t = Table(md, "Floor: fit iterations", ["pixels", "faces", "U", "P", "MB / it",
                                                 "MFLOP / it", "floor ms", "measured ms / it",
                                                 "measured / floor"])
        for (res, n), f in sorted(b.fits.items()):
            s = f["runs"][-1]
            p = s["n_free"]
            nbytes, flops = fit_floor(res * res, f["U"], f["V"], p)
            floor = max(nbytes / m["bw_Bps"], flops / m["flops_per_s"])
            meas = s["time_s"]["solve"] / max(s["iterations"], 1)
            out["fit"].append({"res": res, "faces": f["faces"], "U": f["U"], "P": p,
                               "bytes": nbytes, "flops": flops, "floor_s": floor,
                               "measured_s": meas, "ratio": meas / floor})
            t.row([f"{res}x{res}", f["faces"], f["U"], p, f"{nbytes / 1e6:.1f}",
                   f"{flops / 1e6:.1f}", f"{floor * 1e3:.3f}", f"{meas * 1e3:.2f}",
                   f"x{meas / floor:.0f}"])
    if b.renders:
        t = Table(md, "Floor: cached fwd+bwd render", ["pixels", "faces", "U", "MB",
                                                        "MFLOP", "floor ms", "measured ms",
                                                        "measured / floor"])
        for (res, n), r in sorted(b.renders.items()):
            nbytes, flops = render_floor(res * res, r["U"], r["V"])
            floor = max(nbytes / m["bw_Bps"], flops / m["flops_per_s"])
            meas = r["cached_bwd"]["ms"] / 1e3
            out["render"].append({"res": res, "faces": r["faces"], "U": r["U"],
                                  "bytes": nbytes, "flops": flops, "floor_s": floor,
                                  "measured_s": meas, "ratio": meas / floor})
            t.row([f"{res}x{res}", r["faces"], r["U"], f"{nbytes / 1e6:.1f}",
                   f"{flops / 1e6:.1f}", f"{floor * 1e3:.3f}", f"{meas * 1e3:.2f}",
                   f"x{meas / floor:.0f}"])
    return out
