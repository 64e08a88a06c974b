"""The diagnostics' share of one 256^2 fit on this machine (issue 14's whole call): the
benchmark wall (``common.bench_scene(256, 64)``), a photo-like target of it (1% noise,
8-bit), theta, phi, falloff, attenuation and diffuse free, no recheck. Prints the median of
7 warm calls of ``FitResult.time_s["diagnostics"]`` and of the whole call.

A check of the machinery on difflight's own render, not a result. To compare two versions
of the code, run it from each checkout in turn, alternating::

    PYTHONPATH=/path/to/old python experiments/diagnostics_time.py
    PYTHONPATH=/path/to/new python experiments/diagnostics_time.py
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np
from common import bench_scene, photo

import difflight as dl

FREE = "theta,phi,falloff,attenuation,diffuse"


def main() -> int:
    scene = bench_scene(256, 64)
    target = photo(np.asarray(dl.render(scene)), np.random.default_rng(0))
    options = dl.FitOptions(recheck=False)
    dl.fit(target, scene, options, free=FREE)  # compiles
    diag, whole = [], []
    for _ in range(7):
        t0 = time.perf_counter()
        r = dl.fit(target, scene, options, free=FREE)
        whole.append(time.perf_counter() - t0)
        diag.append(r.time_s["diagnostics"])
    print(f"{dl.__file__}: diagnostics median {1e3 * statistics.median(diag):.1f} ms, whole "
          f"call {1e3 * statistics.median(whole):.0f} ms ({r.status.value}, "
          f"{r.iterations} iterations; SSIM {r.metrics.ssim:.6f}, phi sd "
          f"{r.std[0]['phi_deg']:.6f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
