"""Second-call times of ``dl.fit`` on the realistic targets (Blender Cycles and Mitsuba 3
renders, ``bench_realistic``) from the rough first guess, every default: the status, and the
medians over ``--repeats`` warm calls of the whole call, the solve and the diagnostics.

To compare two versions, run it once per checkout, alternating, on the same machine:
``PYTHONPATH=/path/to/other/checkout python experiments/whole_call.py`` imports that
checkout's ``difflight`` (the first line printed says which).

    python experiments/whole_call.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

from bench_realistic import DATA, _guess_light, realistic_targets

import difflight as dl


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print(f"difflight from {os.path.dirname(dl.__file__)}")
    print("| target | status | whole call s | solve s | diagnostics s |")
    print("|---|---|---|---|---|")
    for t in realistic_targets(False):
        path = os.path.join(DATA, t["dir"], t["name"])
        scene = dl.load_scene(path + ".toml")
        lights = [_guess_light(scene, t["guess"])]
        runs = []
        for k in range(args.repeats + 1):  # the first compiles
            t0 = time.perf_counter()
            r = dl.fit(path + ".exr", scene, lights=lights)
            if k:
                runs.append((time.perf_counter() - t0, r.time_s["solve"],
                             r.time_s["diagnostics"]))
        med = [statistics.median(x[i] for x in runs) for i in range(3)]
        print(f"| {t['name']} | {r.status.value} | {med[0]:.3f} | {med[1]:.3f} | "
              f"{med[2]:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
