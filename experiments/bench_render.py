"""Render benchmark: forward and forward+backward (gradient w.r.t. the spot's parameters).

Three renderers on the demo layout (a wall facing the camera, one spot light):
* ``cached``: tiled rasterizer, fragments computed once (fixed geometry) and turned into a
  ``VertexMap``, then per-vertex lighting + one sparse gather (the fitter's path);
* ``frags``: the same cached ``Fragments`` used directly (interpolate + blend);
* ``recompute``: tiled rasterizer run inside every call (geometry may change);
* ``dense``: the naive dense SoftRas reference of the tests (all faces at all pixels), skipped
  where its O(pixels x faces) temporaries would not fit comfortably in memory.

Prints a markdown table of medians (ms) and the ratios the core issue asks for. Usage::

    python experiments/bench_render.py            # full table
    python experiments/bench_render.py --quick    # tiny sizes, for the test suite
"""

from __future__ import annotations

import argparse
import os
import platform
import sys

import jax
import jax.numpy as jnp
from common import bench_scene, median_ms, naive_raster, spot_params, with_params

import difflight as dl

DENSE_MAX_ENTRIES = 1.5e8  # pixels x faces; 128x128 x 8192 faces is 1.3e8 (~6 GB peak)


def bench_case(res: int, subdiv: int, repeats: int, dense: bool) -> dict:
    scene = bench_scene(res, subdiv)
    light = scene.lights[0]
    frags = dl.rasterize_scene(scene)
    vmap_ = dl.vertex_map(frags, scene.mesh.faces)
    p0 = spot_params(light)

    def loss_of(image):
        return jnp.mean(image**2)

    cached_fwd = jax.jit(lambda p: dl.render(scene, with_params(light, p), fragments=vmap_))
    cached_bwd = jax.jit(jax.grad(lambda p: loss_of(
        dl.render(scene, with_params(light, p), fragments=vmap_))))
    frags_fwd = jax.jit(lambda p: dl.render(scene, with_params(light, p), fragments=frags))
    frags_bwd = jax.jit(jax.grad(lambda p: loss_of(
        dl.render(scene, with_params(light, p), fragments=frags))))
    recompute_fwd = jax.jit(lambda p: dl.render(scene, with_params(light, p)))
    recompute_bwd = jax.jit(jax.grad(lambda p: loss_of(dl.render(scene, with_params(light, p)))))
    row = {"res": res, "faces": 2 * subdiv * subdiv, "K": int(frags.pix_to_face.shape[-1])}
    row["cached_fwd"] = median_ms(cached_fwd, p0, repeats=repeats)
    row["cached_bwd"] = median_ms(cached_bwd, p0, repeats=repeats)
    row["frags_fwd"] = median_ms(frags_fwd, p0, repeats=repeats)
    row["frags_bwd"] = median_ms(frags_bwd, p0, repeats=repeats)
    row["recompute_fwd"] = median_ms(recompute_fwd, p0, repeats=repeats)
    row["recompute_bwd"] = median_ms(recompute_bwd, p0, repeats=repeats)
    entries = res * res * 2 * subdiv * subdiv
    if dense and entries <= DENSE_MAX_ENTRIES:
        mesh, cam = scene.mesh, scene.camera
        s = scene.raster
        nr = naive_raster()
        interior = nr.interior_edges(mesh.vertices, mesh.faces, cam)

        def dense_image(p):
            colours = dl.shade_vertices(mesh.vertices, mesh.normals, mesh.material,
                                        with_params(light, p))
            return nr.naive_render_colours(mesh.vertices, mesh.faces, cam, colours,
                                        scene.background, sigma=s.sigma, gamma=s.gamma,
                                        eps=s.eps, interior=interior)

        dense_fwd = jax.jit(dense_image)
        dense_bwd = jax.jit(jax.grad(lambda p: loss_of(dense_image(p))))
        reps = max(1, min(repeats, 3))
        row["dense_fwd"] = median_ms(dense_fwd, p0, repeats=reps)
        row["dense_bwd"] = median_ms(dense_bwd, p0, repeats=reps)
    else:
        row["dense_fwd"] = row["dense_bwd"] = None
    return row


def fmt(x):
    return "skipped" if x is None else f"{x:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-dense", action="store_true", help="skip the dense reference")
    args = ap.parse_args(argv)
    if args.quick:
        cases, repeats = [(32, 4), (32, 8)], 2
    else:
        cases, repeats = [(128, 16), (128, 64), (128, 90), (256, 16), (256, 64), (256, 90)], \
            args.repeats
    print(f"# bench_render on {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__} ({jax.default_backend()}), float32, "
          f"median of {repeats}", flush=True)
    print("| pixels | faces | K | cached fwd ms | cached fwd+bwd ms | frags fwd ms | "
          "frags fwd+bwd ms | recompute fwd ms | recompute fwd+bwd ms | dense fwd ms | "
          "dense fwd+bwd ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for res, subdiv in cases:
        row = bench_case(res, subdiv, repeats, dense=not args.no_dense)
        rows.append(row)
        print(f"| {res}x{res} | {row['faces']} | {row['K']} | {fmt(row['cached_fwd'])} | "
              f"{fmt(row['cached_bwd'])} | {fmt(row['frags_fwd'])} | {fmt(row['frags_bwd'])} | "
              f"{fmt(row['recompute_fwd'])} | "
              f"{fmt(row['recompute_bwd'])} | {fmt(row['dense_fwd'])} | "
              f"{fmt(row['dense_bwd'])} |", flush=True)
    by = {(r["res"], r["faces"]): r for r in rows}
    print()
    for res in sorted({r["res"] for r in rows}):
        sizes = sorted(f for (rr, f) in by if rr == res)
        if len(sizes) >= 2:
            a, b = by[(res, sizes[-2])], by[(res, sizes[-1])]
            print(f"- {res}x{res}: faces x{b['faces'] / a['faces']:.2f} "
                  f"({a['faces']} -> {b['faces']}) costs cached fwd "
                  f"x{b['cached_fwd'] / a['cached_fwd']:.2f}, cached fwd+bwd "
                  f"x{b['cached_bwd'] / a['cached_bwd']:.2f}, recompute fwd "
                  f"x{b['recompute_fwd'] / a['recompute_fwd']:.2f}")
        for f in sizes:
            r = by[(res, f)]
            if r["dense_fwd"] is not None:
                print(f"- {res}x{res}, {f} faces: dense / cached = "
                      f"x{r['dense_fwd'] / r['cached_fwd']:.0f} forward, "
                      f"x{r['dense_bwd'] / r['cached_bwd']:.0f} forward+backward")
    return 0


if __name__ == "__main__":
    sys.exit(main())
