"""Section ``peers`` of ``experiments/bench.py``: the tests' naive dense soft rasterizer
and Mitsuba 3 (``experiments/peer_mitsuba.py``) against difflight."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
from bench_core import FREE, Bench, Table, compile_fn, ms_cell, num, say, time_call
from common import naive_raster, spot_params, with_params

import difflight as dl

DENSE_MAX_ENTRIES = 1.5e8  # pixels x faces of the dense peer (~6 GB peak at 1.3e8)
DENSE_MAX_RES = 256  # 512^2 x 512 faces is 1.3e8 too, but ~1.5 min a call: left out


def dense_functions(edges: dict):
    """The dense peer's render and its gradient; ``edges["interior"]``: the scene's shared
    edges (``naive_raster.interior_edges``, from concrete geometry), read when tracing."""
    def image(p, scene):
        mesh, cam, s = scene.mesh, scene.camera, scene.raster
        colours = dl.shade_vertices(mesh.vertices, mesh.normals, mesh.material,
                                    with_params(scene.lights[0], p))
        return naive_raster().naive_render_colours(
            mesh.vertices, mesh.faces, cam, colours, scene.background, sigma=s.sigma,
            gamma=s.gamma, eps=s.eps, interior=edges["interior"])

    return image, jax.grad(lambda p, s: jnp.mean(image(p, s) ** 2))


def mitsuba_peer(res: int, quick: bool) -> dict:
    try:
        import peer_mitsuba
    except ImportError as e:
        return {"status": f"skipped: cannot import peer_mitsuba ({e})"}
    try:
        reason = peer_mitsuba.available()
    except Exception as e:  # noqa: BLE001
        return {"status": f"skipped: available() raised {e!r}"}
    if reason is not None:
        return {"status": f"skipped: {reason}"}
    t0 = time.perf_counter()
    # In a child process: Dr.Jit's libLLVM beside XLA's in this one crashes XLA's compiler.
    out = dict(peer_mitsuba.mitsuba_fit_in_child(res=res, quick=quick))
    out["call_wall_s"] = time.perf_counter() - t0
    out["status"] = "ok"
    return out


def section_peers(b: Bench, md: list[str]) -> dict:
    edges: dict = {}
    dense_img, dense_bwd = dense_functions(edges)
    t = Table(md, "Peers: naive dense soft rasterizer (ms)",
              ["pixels", "faces", "dense fwd", "dense fwd+bwd", "dense / cached fwd",
               "dense / cached fwd+bwd", "dense / recompute fwd", "dense / recompute fwd+bwd"],
              "`tests/naive_raster.py` (every face at every pixel, O(pixels x faces) memory), "
              f"where pixels x faces <= {DENSE_MAX_ENTRIES:.1e} and res <= {DENSE_MAX_RES}; "
              "cached / recompute from the render table.")
    out: dict = {"dense": []}
    for res, n in b.cfg["cases"]:
        faces = 2 * n * n
        if res * res * faces > DENSE_MAX_ENTRIES or res > DENSE_MAX_RES:
            continue
        r = b.render(res, n)
        scene = b.case(res, n)["scene"]
        edges["interior"] = naive_raster().interior_edges(scene.mesh.vertices, scene.mesh.faces,
                                                          scene.camera)
        p0 = spot_params(scene.lights[0])
        row = {"res": res, "faces": faces}
        for name, f in (("dense_fwd", dense_img), ("dense_bwd", dense_bwd)):
            compiled, t_c, mem = compile_fn(f, p0, scene)
            row[name] = time_call(compiled, p0, scene, repeats=min(b.cfg["repeats"], 3))
            row[name].update(compile_s=t_c, memory=mem)
            del compiled
        for a, c in (("fwd", "cached_fwd"), ("bwd", "cached_bwd"),
                     ("fwd", "recompute_fwd"), ("bwd", "recompute_bwd")):
            row[f"dense_{a}_over_{c}"] = row[f"dense_{a}"]["ms"] / r[c]["ms"]
        out["dense"].append(row)
        t.row([f"{res}x{res}", faces, ms_cell(row["dense_fwd"]), ms_cell(row["dense_bwd"])]
              + [f"x{row[k]:.0f}" for k in ("dense_fwd_over_cached_fwd",
                                            "dense_bwd_over_cached_bwd",
                                            "dense_fwd_over_recompute_fwd",
                                            "dense_bwd_over_recompute_bwd")])

    res, n = b.cfg["ref_res"], b.cfg["mid_n"]
    mi = mitsuba_peer(res, b.cfg.get("quick", False))
    out["mitsuba"] = mi
    if mi["status"] != "ok":
        say(md, "", "## Peers: Mitsuba 3", "", f"Mitsuba 3: {mi['status']}.")
        return out
    f = b.fit(res, n)
    a, a2 = f["runs"]
    ts, ts2 = a["time_s"], a2["time_s"]
    r = b.render(res, n)
    t2 = Table(md, f"Peers: Mitsuba 3 vs difflight, {res}x{res} fit",
               ["renderer", "fit s", "iterations", "theta err deg", "phi err deg",
                "intensity rel err", "render fwd ms", "render fwd+bwd ms"],
               f"difflight: section 'fit' at {res}x{res}, {f['faces']} faces, free {FREE}; "
               "fit s = the whole `dl.fit` call of the second fit in this process (setup: "
               "rasterizing and the VertexMap; solve; diagnostics), with the first fit's "
               "total (which also traces and compiles, from a warm persistent cache where "
               "there is one) and the solve alone in brackets. Mitsuba: "
               f"`peer_mitsuba.mitsuba_fit(res={res})` (variant {mi.get('variant')}, "
               f"spp {mi.get('spp')}): its optimisation loop, Dr.Jit's kernel cache warm.")
    t2.row(["difflight", f"{ts2['total']:.3f} (1st {ts['total']:.2f}; solve {ts2['solve']:.3f})",
            a["iterations"], f"{a['theta_err_deg']:.2g}", f"{a['phi_err_deg']:.2g}",
            f"{a['diffuse_rel_err']:.2g}", ms_cell(r["cached_fwd"]), ms_cell(r["cached_bwd"])])
    t2.row(["mitsuba", num(mi.get("fit_s"), ".3f"), mi.get("iterations"),
            num(mi.get("err_theta_deg"), ".2g"), num(mi.get("err_phi_deg"), ".2g"),
            num(mi.get("err_intensity_rel"), ".2g"), num(mi.get("render_fwd_ms"), ".2f"),
            num(mi.get("render_fwd_bwd_ms"), ".2f")])
    ratio = mi["fit_s"] / ts2["total"]
    ratio_first = mi["fit_s"] / ts["total"]
    ratio_solve = mi["fit_s"] / ts2["solve"]
    dl_err = max(a["theta_err_deg"], a["phi_err_deg"])
    mi_err = max(abs(mi["err_theta_deg"]), abs(mi["err_phi_deg"]))
    met = ratio >= 10 and dl_err <= mi_err
    out["comparison"] = {"difflight_fit_s": ts2["total"], "difflight_first_fit_s": ts["total"],
                         "difflight_solve_s": ts2["solve"], "mitsuba_fit_s": mi["fit_s"],
                         "ratio_total": ratio, "ratio_first_fit": ratio_first,
                         "ratio_solve": ratio_solve, "difflight_max_angle_err_deg": dl_err,
                         "mitsuba_max_angle_err_deg": mi_err, "target_met": met}
    say(md, "", f"Mitsuba fit time / difflight fit time: x{ratio:.1f} (whole `dl.fit` call, "
        f"compiled code reused), x{ratio_first:.1f} (difflight's first fit in the process), "
        f"x{ratio_solve:.1f} (solve only); max cone-angle error difflight {dl_err:.2g} deg, "
        f"Mitsuba {mi_err:.2g} deg. Target (>= 10x faster at equal or better error): "
        f"{'met' if met else 'NOT met'}.")
    return out
