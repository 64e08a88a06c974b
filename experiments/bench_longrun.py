"""Long runs in one process: memory maps and RSS over many fits.

Two runs of ``dl.fit`` in one process, on a 32x32 wall (theta, phi free), each fit from a
scene object loaded from its own scene file:

* ``same structure``: every file has the same content (the batch of photos case);
* ``new structures``: the wall's subdivisions cycle through 15 values, so every fit of a
  new value compiles new programs (about 1,300 maps each); at the start of a fit difflight
  frees its caches (as ``dl.clear_caches()`` does) once the process holds over 40,000 maps,
  well under the kernel's limit. This run frees them at 12,000 maps instead, with the same
  test and ``dl.clear_caches()`` just before each fit (the threshold has no public setting),
  so that it is crossed within a few minutes of compiling.

    python experiments/bench_longrun.py [--fits 1000] [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np
from common import RESULTS, machine, write_text

import difflight as dl

SCENE = """[camera]
eye = [0.0, -3.0, 0.0]
target = [0.0, 0.0, 0.0]
fov_deg = 39.6
width = 32
height = 32

[[meshes]]
kind = "quad"
center = [0.0, 0.0, 0.0]
normal = [0.0, -1.0, 0.0]
up = [0.0, 0.0, 1.0]
size = [3.0, 3.0]
subdivisions = {subdiv}

[[lights]]
type = "spot"
position = [0.0, -1.2, 0.0]
direction = [0.0, 1.0, 0.0]
theta_deg = 20.0
phi_deg = 55.0
"""


def memory_maps() -> int:
    """This process's memory maps (Linux)."""
    with open("/proc/self/maps", "rb") as f:
        return sum(1 for _ in f)


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        line = next(x for x in f if x.startswith("VmRSS"))
    return int(line.split()[1]) / 1024


def run(fits: int, structures: int, folder: str, limit: int | None = None) -> list[dict]:
    """``fits`` fits cycling through ``structures`` wall subdivisions; the caches freed before
    a fit once the process holds over ``limit`` memory maps (None: difflight's own test)."""
    truth = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(25),
                         phi=math.radians(50))
    marks, t0 = [], time.perf_counter()
    targets: dict = {}
    every = max(1, fits // 10)
    for i in range(fits):
        subdiv = 8 + (i % structures)
        path = os.path.join(folder, f"s{i}.toml")
        with open(path, "w") as f:
            f.write(SCENE.format(subdiv=subdiv))
        scene = dl.load_scene(path)
        if subdiv not in targets:
            targets[subdiv] = np.asarray(dl.render(scene, truth))
        if limit is not None and memory_maps() > limit:
            dl.clear_caches()  # what the fit's own test does above its threshold
        result = dl.fit(targets[subdiv], scene, free="theta,phi")
        assert result.status.value == "converged", result.message
        os.remove(path)
        if (i + 1) % every == 0 or i == 0:
            marks.append({"fits": i + 1, "maps": memory_maps(), "rss_mb": rss_mb(),
                          "s": time.perf_counter() - t0})
    return marks


def table(marks: list[dict]) -> list[str]:
    rows = ["| fits | memory maps | RSS (MB) | elapsed (s) |", "|---|---|---|---|"]
    rows += [f"| {m['fits']} | {m['maps']} | {m['rss_mb']:.0f} | {m['s']:.1f} |" for m in marks]
    return rows


def longrun(fits: int, structure_fits: int) -> list[str]:
    """Both runs; markdown lines."""
    lines = []
    with tempfile.TemporaryDirectory() as folder:
        for title, n, structures, limit in (
                ("same structure", fits, 1, None),
                ("new structures (threshold 12,000 maps)", structure_fits, 15, 12_000)):
            marks = run(n, structures, folder, limit)
            lines += ["", f"## {title}: {n} fits", ""] + table(marks)
            print("\n".join(lines[-len(marks) - 4:]), flush=True)
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", type=int, default=1000)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    fits = 12 if args.quick else args.fits
    lines = [f"# bench_longrun ({machine()})", "",
             f"Command: `python experiments/bench_longrun.py{' --quick' if args.quick else ''}"
             "`."] + longrun(fits, 4 if args.quick else 30)
    text = "\n".join(lines) + "\n"
    if not args.quick:
        write_text(RESULTS, "bench_longrun.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
