"""Correctness of the accelerator path: float32 on the default device (the GPU where there is
one) against a float64 reference on the CPU, for values and gradients.

For each (resolution, faces) case of the benchmark scene (``common.bench_scene``) it
compares ``render`` (fragments recomputed in the call) and the cached VertexMap render, their
gradients with respect to the spot's parameters (of ``mean(image^2)``), and one fit of
theta, phi and diffuse, by ``|a - b| / |b|`` (2-norms) and, for the fit, the parameter
differences. float32 arithmetic should land far under 1e-3 on values and gradients.

Usage::

    python experiments/gpu_check.py            # cases 64^2 x 512 faces ... 256^2 x 8192
    python experiments/gpu_check.py --quick    # one tiny case (test suite)
    python experiments/gpu_check.py --json OUT.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from common import bench_scene, spot_params, with_params  # noqa: E402

import difflight as dl  # noqa: E402


def _cast(tree, dtype, device):
    def f(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return jax.device_put(x.astype(dtype), device)
        if isinstance(x, jax.Array):
            return jax.device_put(x, device)
        return x
    return jax.tree.map(f, tree)


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def _flat(tree) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(tree)])


def _outputs(scene, device):
    """Images, gradients and a fit of ``scene`` on ``device`` (in the scene's dtype)."""
    light = scene.lights[0]
    p0 = spot_params(light)
    with jax.default_device(device):
        frags = dl.rasterize_scene(scene)
        vm = dl.vertex_map(frags, scene.mesh.faces)
        loss = lambda img: jnp.mean(img**2)  # noqa: E731
        rec = lambda p: dl.render(scene, with_params(light, p))  # noqa: E731
        cac = lambda p: dl.render(scene, with_params(light, p), fragments=vm)  # noqa: E731
        out = {"recompute": rec(p0), "cached": cac(p0),
               "recompute_grad": jax.grad(lambda p: loss(rec(p)))(p0),
               "cached_grad": jax.grad(lambda p: loss(cac(p)))(p0)}
        dt = scene.mesh.vertices.dtype
        guess = dl.SpotLight(light.position, light.direction, diffuse=jnp.full(3, 0.8, dt),
                             theta=jnp.asarray(math.radians(18.0), dt),
                             phi=jnp.asarray(math.radians(58.0), dt), falloff=light.falloff,
                             attenuation=light.attenuation)
        fit = dl.fit(np.asarray(out["cached"]), scene, free="theta,phi,diffuse",
                     lights=[guess])
        out["fit"] = (math.degrees(float(fit.lights[0].theta)),
                      math.degrees(float(fit.lights[0].phi)),
                      float(np.mean(np.asarray(fit.lights[0].diffuse))), fit.status.value)
    return out


def check(res: int, subdiv: int) -> dict:
    cpu = jax.devices("cpu")[0]
    dev = jax.devices()[0]
    with jax.default_device(cpu):
        scene64 = bench_scene(res, subdiv)
    scene32 = _cast(scene64, jnp.float32, dev)
    ref = _outputs(scene64, cpu)
    got = _outputs(scene32, dev)
    row = {"res": res, "faces": 2 * subdiv * subdiv, "device": str(dev.device_kind)}
    for k in ("recompute", "cached"):
        row[f"{k}_rel"] = _rel(got[k], ref[k])
        row[f"{k}_grad_rel"] = _rel(_flat(got[k + "_grad"]), _flat(ref[k + "_grad"]))
    row["fit_dtheta_deg"] = got["fit"][0] - ref["fit"][0]
    row["fit_dphi_deg"] = got["fit"][1] - ref["fit"][1]
    row["fit_ddiffuse"] = got["fit"][2] - ref["fit"][2]
    row["fit_status"] = f"{got['fit'][3]} / {ref['fit'][3]}"
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cases = [(32, 8)] if args.quick else [(64, 16), (128, 64), (256, 64)]
    print(f"# {jax.devices()[0].device_kind} float32 vs CPU float64 (jax {jax.__version__})")
    print("| pixels | faces | recompute img | recompute grad | cached img | cached grad | "
          "fit d theta deg | fit d phi deg | fit d diffuse | status (dev / ref) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for res, n in cases:
        r = check(res, n)
        rows.append(r)
        print(f"| {res}x{res} | {r['faces']} | {r['recompute_rel']:.1e} | "
              f"{r['recompute_grad_rel']:.1e} | {r['cached_rel']:.1e} | "
              f"{r['cached_grad_rel']:.1e} | {r['fit_dtheta_deg']:+.1e} | "
              f"{r['fit_dphi_deg']:+.1e} | {r['fit_ddiffuse']:+.1e} | {r['fit_status']} |",
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    worst = max(max(r[k] for k in r if k.endswith("_rel")) for r in rows)
    print(f"worst relative error {worst:.1e} ({'ok' if worst < 1e-3 else 'TOO LARGE'})")
    return 0 if worst < 1e-3 else 1


if __name__ == "__main__":
    sys.exit(main())
