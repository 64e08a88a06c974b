"""What the sensor settings cost: render and fit time at 256^2 against ``samples`` (N x N
sub-pixels) and ``psf_sigma_px``, on the demo wall (64 x 64 cells), float32.

    python experiments/bench_sensor.py [--quick]

Columns: rasterize (fragments once), cached vertex-shading forward+backward through the
VertexMap, per-pixel forward render with cached fragments, and a whole second ``dl.fit``
call (theta, phi free, from the demo's first guess on a target of the same settings).
Medians of repeated calls after compilation.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
from common import DATA, RESULTS, machine, median_ms, write_text

import difflight as dl


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    res, repeats = (48, 2) if args.quick else (256, 5)
    base = dl.load_scene(os.path.join(DATA, "demo_guess.toml"))
    cam = base.camera
    if args.quick:
        cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", res, res)
    truth = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(25),
                         phi=math.radians(50), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
    rows = ["| samples | psf (px) | rasterize (ms) | cached fwd+bwd (ms) | pixel fwd (ms) "
            "| 2nd fit call (ms) | fit iterations |", "|---|---|---|---|---|---|---|"]
    for samples, psf in ((1, 0.0), (1, 1.0), (2, 0.0), (2, 1.0), (4, 0.0)):
        scene = dl.with_sensor(dl.plan_scene(dl.Scene(
            camera=cam, mesh=base.mesh, lights=base.lights, global_ambient=base.global_ambient,
            background=base.background)), samples, psf)
        t_r = median_ms(lambda: dl.rasterize_scene(scene).weights,
                        repeats=max(1, repeats // 2))
        frags = dl.rasterize_scene(scene)
        vmap = dl.vertex_map(frags, scene.mesh.faces, samples=samples)

        def loss(theta, s=scene, v=vmap):
            lt = dl.SpotLight(truth.position, truth.direction, theta=theta, phi=truth.phi)
            return jnp.sum(dl.render(s, lt, fragments=v, check_domain=False) ** 2)

        grad = jax.jit(jax.value_and_grad(loss))
        t_b = median_ms(lambda: grad(jnp.float32(0.4)), repeats=repeats)
        t_p = median_ms(lambda: dl.render(scene, truth, shading="pixel", fragments=frags),
                        repeats=repeats)
        target = dl.render(scene, truth)
        dl.fit(target, scene, free="theta,phi")  # compile
        t0 = time.perf_counter()
        result = dl.fit(target, scene, free="theta,phi")
        t_f = 1e3 * (time.perf_counter() - t0)
        rows.append(f"| {samples} | {psf:g} | {t_r:.1f} | {t_b:.2f} | {t_p:.1f} | {t_f:.0f} | "
                    f"{result.iterations} |")
        print(rows[-1], file=sys.stderr)
    text = "\n".join([f"# bench_sensor ({machine()})", "",
                      f"Command: `python experiments/bench_sensor.py"
                      f"{' --quick' if args.quick else ''}`, {res}x{res}, "
                      f"{base.mesh.num_faces} faces, medians of {repeats}.", "", *rows]) + "\n"
    print(text)
    if not args.quick:
        write_text(RESULTS, "bench_sensor.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
