"""Where ``dl.fit_batch``'s time goes at 256^2 on the default device (issue 16: what limits
fits per second): the vmapped solve against the per-fit host work (setup, diagnostics),
for batches of 32 and 128, then a cProfile of one batch of 32.

Usage::

    python experiments/batch_profile.py
"""

from __future__ import annotations

import cProfile
import math
import pstats
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import bench_scene

import difflight as dl


def spot(base: dl.SpotLight, theta: float, phi: float) -> dl.SpotLight:
    return dl.SpotLight(base.position, base.direction, base.diffuse, base.ambient,
                        jnp.asarray(math.radians(theta)), jnp.asarray(math.radians(phi)),
                        base.falloff, base.attenuation)


def main() -> int:
    print(jax.devices())
    scene = bench_scene(256, 64)
    base = scene.lights[0]
    guess = [spot(base, 22, 52)]
    rng = np.random.default_rng(0)
    targets = []
    for n in (32, 128):
        while len(targets) < n:
            theta, phi = rng.uniform((20, 45), (30, 55))
            targets.append(np.asarray(dl.render(scene, spot(base, theta, phi))))
        for k in range(2):
            t0 = time.perf_counter()
            rs = dl.fit_batch(targets[:n], scene, free="theta,phi,diffuse", lights=guess)
            wall = time.perf_counter() - t0
            ts = rs[0].time_s
            diag = sum(r.time_s["diagnostics"] for r in rs)
            its = statistics.median(r.iterations for r in rs)
            print(f"n={n} call {k}: wall {wall:.2f} s, {n / wall:.1f} fits/s; setup "
                  f"{ts['setup']:.3f} compile {ts.get('compile', 0):.2f} solve "
                  f"{ts['solve']:.3f} diagnostics total {diag:.3f} (per fit "
                  f"{1e3 * diag / n:.1f} ms); iterations median {its}", flush=True)
    prof = cProfile.Profile()
    prof.enable()
    dl.fit_batch(targets[:32], scene, free="theta,phi,diffuse", lights=guess)
    prof.disable()
    pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
    return 0


if __name__ == "__main__":
    sys.exit(main())
