"""PEER benchmark: Mitsuba 3 (``llvm_ad_rgb``) fits the bench spot light with its OWN gradients.

What is measured. On difflight's benchmark scene (``experiments/common.py``'s
``bench_scene``) Mitsuba renders a target at the TRUE spot parameters (4x the fit's spp,
another seed), then starts from a wrong guess and runs its own differentiable rendering loop:
``mi.render(scene, params, spp, seed=it)``, image MSE against the target, ``dr.backward``,
``mi.ad.Adam`` step, ``params.update(opt)``. The spot's ``cutoff_angle``, ``beam_width`` and
``intensity`` are optimized straight through ``mi.traverse(scene)``. Reported: wall time of the
fit loop (Python tracing and LLVM kernel compilation of the first iterations included; also
without the first 2 iterations and the per-iteration median), iterations, the final errors in
D3D9 terms (FULL-angle degrees, relative intensity), and the median time of one forward render
and of one forward+backward at the fit's spp.

Scene (same as difflight's bench): camera eye (0, -3, 0) looking at the origin, up +z, fov 39.6
deg along x, res x res pixels, box filter; a 3x3 diffuse wall (albedo 0.7) at the origin facing
-y, which fills the whole view (no silhouette edge); one spot at (0.05, -1.2, 0.02) pointing +y.
Integrator ``direct``: direct light only. A spot is a delta light, so the only randomness is the
pixel-sample jitter (the estimate at a pixel is deterministic given its sample positions). The
Mitsuba dictionaries reuse ``make_mitsuba_targets`` (``CAMERA``, ``WALL``, ``quad_to_world``,
``_emitter``). Its ``mitsuba_scene_dict`` is not used: it switches to ``scalar_rgb`` and uses the
``path`` integrator.

Mapping d3d9 <-> Mitsuba. difflight's bench light has theta = 25 deg, phi = 50 deg (FULL cone
angles, D3D9 ramp ``((cos a - cos phi/2) / (cos theta/2 - cos phi/2))^falloff``, falloff 1) and
attenuation (0.2, 0, 1). The peer uses Mitsuba's own physical spot instead: inverse-square
attenuation, HALF angles in degrees, ``cutoff_angle = phi / 2 = 25``, ``beam_width = theta / 2 =
12.5`` and a ramp that is LINEAR IN THE ANGLE, ``(cutoff - a) / (cutoff - beam_width)``. Its
intensity I (W/sr) gives a diffuse surface of albedo rho the radiance ``rho / pi * I * cos / d^2
* profile``. With ``I = pi`` that is ``0.7 cos / d^2``, the same size as difflight's ``0.7 cos /
(0.2 + d^2)`` with diffuse colour 1. Errors are reported as ``|phi_fit - 50|`` with
``phi_fit = 2 cutoff_angle`` and ``|theta_fit - 25|`` with ``theta_fit = 2 beam_width``.

Guess: cutoff 29 deg (phi 58), beam_width 9 deg (theta 18), intensity 0.8 x true.

Differentiability, as found in Mitsuba 3.9.1 / Dr.Jit 1.5. ``mi.traverse`` lists
``light.cutoff_angle`` and ``light.beam_width`` (``Float``, in DEGREES) and
``light.intensity.value`` (``Color3f``) as differentiable, and ``dr.backward`` gives them nonzero
gradients that agree with central finite differences to 0.1% (``--grad-check`` repeats that
comparison). The result's ``differentiable_keys`` lists what ``traverse`` marks differentiable,
and ``first_grads_nonzero`` says whether the fit's first gradients were nonzero. The intensity
is optimized as Mitsuba stores it, an RGB triple (three Adam entries, equal here because scene
and target are grey). The reported value is their mean.

Optimizer: ``mi.ad.Adam`` (Dr.Jit's Adam), learning rate ``lr`` in degrees for both angles and
``lr_intensity_rel * I_guess`` for the intensity. After each step the angles are clamped to
``0.5 <= beam_width <= cutoff_angle - 0.5 <= 89.5``. The defaults (lr 0.25 deg, 0.02 x I_guess,
4 spp) came from a small sweep at 256x256: lr 0.1 to 1.0 all reach errors below 0.02 deg in
130 to 210 iterations, and 1 spp works too. Stopping rule: stop at ``iterations``, or
earlier once every parameter has moved less than ``tol_deg`` (angles) / ``tol_rel`` (intensity,
relative) per iteration for ``patience`` iterations in a row.

Setup. Dr.Jit's LLVM backend needs a shared libLLVM at runtime. On Debian/Ubuntu::

    apt-get install -y libllvm19      # /usr/lib/x86_64-linux-gnu/libLLVM-19.so

If ``DRJIT_LIBLLVM_PATH`` is unset, this module globs the usual Debian paths and sets it to the
newest libLLVM it finds. That has to happen BEFORE ``mitsuba``/``drjit`` is first imported in the
process, because Dr.Jit loads LLVM when it is imported. ``available()`` returns None when
``llvm_ad_rgb`` works and a one-line reason otherwise. Besides the import, variant and backend
checks it runs a 4x4, 2-iteration fit once in a subprocess: an unsuitable libLLVM can abort the
whole process while compiling a kernel. For example, LLVM 15 and 16 cannot compile ``dr.clip``
(``LLVM ERROR: Cannot select ... fminimum``), which is why the fit clamps with ``dr.select``.
LLVM 14 is rejected by Dr.Jit 1.5, and 15.0.6 and 19.1.7 both run this benchmark. Dr.Jit's LLVM
backend uses all cores (``dr.thread_count()``, left at its default and reported).

Caveat about the first iterations: Dr.Jit caches compiled kernels on disk (``~/.drjit``), so
how long the first iterations take depends on whether an earlier run already compiled the same
kernels. ``available()``'s probe fit fills that cache too; on this 2-core box a cold cache
without the probe made the first 256x256 iteration 0.34 s instead of 0.04 to 0.22 s. Every
iteration re-traces the Python render (the loop is not ``dr.freeze``-d), which is
Mitsuba's ordinary usage.

Usage::

    python experiments/peer_mitsuba.py --res 256     # full
    python experiments/peer_mitsuba.py --quick       # 32x32, a few iterations (smoke test)
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time

VARIANT = "llvm_ad_rgb"

LIBLLVM_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
)

# Spot light of difflight's bench scene, in Mitsuba terms (half angles, degrees; W/sr).
POSITION = (0.05, -1.2, 0.02)
DIRECTION = (0.0, 1.0, 0.0)
TRUE = {"cutoff_angle": 25.0, "beam_width": 12.5, "intensity": math.pi}
GUESS = {"cutoff_angle": 29.0, "beam_width": 9.0, "intensity": 0.8 * math.pi}

K_CUT, K_BEAM, K_INT = "light.cutoff_angle", "light.beam_width", "light.intensity.value"
FIT_KEYS = (K_CUT, K_BEAM, K_INT)
MIN_GAP_DEG = 0.5  # beam_width <= cutoff_angle - MIN_GAP_DEG


def find_libllvm() -> str | None:
    """The newest libLLVM shared library among ``LIBLLVM_GLOBS`` (None if there is none)."""
    found = {os.path.realpath(p): p for pat in LIBLLVM_GLOBS for p in glob.glob(pat)}

    def version(path: str) -> tuple[int, ...]:
        m = re.search(r"libLLVM[-.](?:so\.)?(\d+)(?:\.(\d+))?", os.path.basename(path))
        return tuple(int(g) for g in m.groups() if g) if m else (0,)

    if not found:
        return None
    return max(found.values(), key=lambda p: version(os.path.realpath(p)))


def _set_libllvm_path() -> None:
    if not os.environ.get("DRJIT_LIBLLVM_PATH"):
        path = find_libllvm()
        if path:
            os.environ["DRJIT_LIBLLVM_PATH"] = path


_set_libllvm_path()  # at import time: must precede the first `import drjit` / `import mitsuba`


# Result of the crash probe of ``available``: False = not run yet, None = passed, str = reason.
_PROBED: str | None | bool = False
# Set in the child processes that run Mitsuba: only there may drjit load its libLLVM.
_CHILD_ENV = "DIFFLIGHT_MITSUBA_CHILD"


def _backend_reason() -> str | None:
    try:
        import drjit as dr
        import mitsuba as mi
    except Exception as e:
        return f"mitsuba/drjit not importable ({type(e).__name__}: {e})"
    if VARIANT not in mi.variants():
        return f"mitsuba {mi.__version__} was built without the {VARIANT} variant"
    if not dr.has_backend(dr.JitBackend.LLVM):
        path = os.environ.get("DRJIT_LIBLLVM_PATH")
        return ("Dr.Jit's LLVM backend is inactive: no usable libLLVM "
                f"(DRJIT_LIBLLVM_PATH={path or 'unset'}; install one, e.g. "
                "`apt-get install -y libllvm19`, before drjit is first imported)")
    try:
        mi.set_variant(VARIANT)
    except Exception as e:
        return f"mi.set_variant({VARIANT!r}) failed: {type(e).__name__}: {e}"
    return None


def _probe_reason() -> str | None:
    """Check the backend and run a 4x4, 2-iteration fit in a SUBPROCESS, for two reasons:
    an old libLLVM can abort the whole process while compiling a kernel (LLVM 15 and 16 did on
    ``dr.clip``: ``LLVM ERROR: Cannot select ... fminimum``; the fit avoids that op now), and
    with Dr.Jit's libLLVM loaded beside XLA's, XLA's CPU compiler segfaulted on a later
    compilation (seen in the test suite). Nothing of drjit is loaded into the caller."""
    import importlib.util

    if importlib.util.find_spec("mitsuba") is None or importlib.util.find_spec(
            "drjit") is None:
        return "mitsuba/drjit not installed (`pip install mitsuba`)"
    try:
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--probe"],
                              capture_output=True, text=True, timeout=300,
                              env={**os.environ, _CHILD_ENV: "1"})
    except subprocess.TimeoutExpired:
        return "probe fit in a subprocess timed out (300 s)"
    reason = next((ln[len("REASON:"):] for ln in proc.stdout.splitlines()
                   if ln.startswith("REASON:")), None)
    if proc.returncode == 0 and reason is not None:
        return reason or None
    lines = [ln for ln in (proc.stderr + proc.stdout).splitlines() if ln.strip()]
    err = next((ln for ln in lines if "LLVM ERROR" in ln), lines[-1] if lines else "")
    return (f"a tiny {VARIANT} fit fails with libLLVM "
            f"{os.environ.get('DRJIT_LIBLLVM_PATH') or 'found by Dr.Jit'}, exit "
            f"{proc.returncode}: {err.strip()[:160]}; LLVM 19 works (`apt-get install -y "
            f"libllvm19`, DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so)")


def available() -> str | None:
    """None if Mitsuba's ``llvm_ad_rgb`` variant works here, else a one-line reason why not.
    Outside the Mitsuba child processes the check (and a tiny fit) runs once per process in a
    subprocess (about 2 s); inside them it sets the variant."""
    global _PROBED
    if os.environ.get(_CHILD_ENV):
        return _backend_reason()
    if _PROBED is False:
        _PROBED = _probe_reason()
    return _PROBED


def _mitsuba():
    """Mitsuba with the variant set, in THIS process (the one that runs the fit: a child of
    a JAX process, see :func:`mitsuba_fit_in_child`, or this script run on its own)."""
    reason = available()
    if reason is None:
        reason = _backend_reason()
    if reason is not None:
        raise RuntimeError(reason)
    import drjit as dr
    import mitsuba as mi

    return mi, dr


def _mmt():
    import make_mitsuba_targets as mmt  # a sibling module (this folder is on sys.path)

    return mmt


def _probe() -> int:
    """The child side of :func:`_probe_reason` (``--probe``): the backend check and, if it
    passes, a 4x4, 2-iteration fit; prints ``REASON:`` and the reason (empty: it works)."""
    r = _backend_reason()
    if r is None:
        mitsuba_fit(res=4, spp=1, iterations=2, timing_repeats=1)
    print("REASON:" + (r or ""))
    return 0


def scene_dict(mi, res: int, spp: int, cutoff_angle: float, beam_width: float,
               intensity: float) -> dict:
    """Mitsuba dictionary of the bench scene (conventions of ``make_mitsuba_targets``)."""
    mmt = _mmt()
    light = mmt.Light("spot", POSITION, DIRECTION, cutoff_angle, beam_width, intensity)
    wall = mmt.WALL
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": mmt.sensor_dict(mi, res, spp, "independent"),
        "light": mmt._emitter(mi, light),
        "wall": {"type": "rectangle", "to_world": mi.ScalarTransform4f(mmt.quad_to_world(wall)),
                 "bsdf": {"type": "diffuse",
                          "reflectance": {"type": "rgb", "value": [wall.reflectance] * 3}}},
    }


def _values(params) -> dict:
    return {"cutoff_angle": float(params[K_CUT][0]), "beam_width": float(params[K_BEAM][0]),
            "intensity": float(sum(params[K_INT][c][0] for c in range(3)) / 3)}


def _d3d9(v: dict) -> dict:
    """Mitsuba half angles -> D3D9-style full angles (degrees), plus the Mitsuba values."""
    return {"cutoff_angle_deg": v["cutoff_angle"], "beam_width_deg": v["beam_width"],
            "phi_deg": 2 * v["cutoff_angle"], "theta_deg": 2 * v["beam_width"],
            "intensity": v["intensity"]}


def _errors(v: dict) -> tuple[float, float, float]:
    return (abs(2 * v["cutoff_angle"] - 2 * TRUE["cutoff_angle"]),
            abs(2 * v["beam_width"] - 2 * TRUE["beam_width"]),
            abs(v["intensity"] - TRUE["intensity"]) / TRUE["intensity"])


def _clamp(dr, x, lo, hi):
    """Clamp with ``dr.select``: ``dr.clip``/``dr.minimum`` emit ``llvm.minimum``, which LLVM 15
    and 16 cannot compile for x86 (``LLVM ERROR: Cannot select ... fminimum``, an abort)."""
    x = dr.select(x < lo, lo, x)
    return x if hi is None else dr.select(x > hi, hi, x)


def _sync(dr, *xs) -> None:
    dr.eval(*xs)
    dr.sync_thread()


def gradient_check(res: int = 64, spp: int = 16, seed: int = 0, h: float = 0.05) -> dict:
    """``dr.backward`` gradients of the image MSE (vs a target at the truth) at the guess, next
    to central finite differences with the same seed (h in degrees / relative for intensity)."""
    mi, dr = _mitsuba()
    scene = mi.load_dict(scene_dict(mi, res, spp, **TRUE))
    target = mi.TensorXf(mi.render(scene, spp=4 * spp, seed=10_000 + seed))
    params = mi.traverse(scene)

    def set_values(v: dict) -> None:
        params[K_CUT] = mi.Float(v["cutoff_angle"])
        params[K_BEAM] = mi.Float(v["beam_width"])
        params[K_INT] = mi.Color3f(v["intensity"])
        params.update()

    def loss_at(v: dict) -> float:
        set_values(v)
        img = mi.render(scene, spp=spp, seed=seed)
        return float(dr.mean(dr.square(img - target), axis=None).array[0])

    set_values(GUESS)
    for k in FIT_KEYS:
        dr.enable_grad(params[k])
    params.update()
    img = mi.render(scene, params, spp=spp, seed=seed)
    dr.backward(dr.mean(dr.square(img - target), axis=None))
    ad = {"cutoff_angle": float(dr.grad(params[K_CUT])[0]),
          "beam_width": float(dr.grad(params[K_BEAM])[0]),
          # d/dI of the grey triple = sum of the three channel gradients
          "intensity": float(sum(dr.grad(params[K_INT])[c][0] for c in range(3)))}
    out = {}
    for name in ("cutoff_angle", "beam_width", "intensity"):
        step = h * (GUESS[name] if name == "intensity" else 1.0)
        lo, hi = dict(GUESS), dict(GUESS)
        lo[name] -= step
        hi[name] += step
        with dr.suspend_grad():
            fd = (loss_at(hi) - loss_at(lo)) / (2 * step)
        out[name] = {"ad": ad[name], "fd": fd}
    return out


def mitsuba_fit(res: int = 256, spp: int = 4, iterations: int = 200, lr: float = 0.25,
                seed: int = 0, verbose: bool = False, lr_intensity_rel: float = 0.02,
                tol_deg: float = 1e-3, tol_rel: float = 1e-4, patience: int = 10,
                timing_repeats: int = 5) -> dict:
    """Fit the spot's cutoff_angle, beam_width and intensity with Mitsuba's own AD + Adam.

    ``lr`` is Adam's step size in degrees (both angles), ``lr_intensity_rel`` the intensity's
    step size relative to the guessed intensity. Returns a JSON-serializable dict (see the
    module docstring)."""
    mi, dr = _mitsuba()
    if not (0 < MIN_GAP_DEG + GUESS["beam_width"] <= GUESS["cutoff_angle"] < 89.5):
        raise ValueError("bad GUESS")
    # Target: true parameters, 4x spp, another seed; not timed.
    scene = mi.load_dict(scene_dict(mi, res, spp, **TRUE))
    target = mi.TensorXf(mi.render(scene, spp=4 * spp, seed=1_000_003 + seed))
    _sync(dr, target)
    params = mi.traverse(scene)
    differentiable_keys = sorted(k for k in params.keys() if not
                                 (params.flags(k) & mi.ParamFlags.NonDifferentiable.value))
    # Start from the guess.
    params[K_CUT] = mi.Float(GUESS["cutoff_angle"])
    params[K_BEAM] = mi.Float(GUESS["beam_width"])
    params[K_INT] = mi.Color3f(GUESS["intensity"])
    params.update()

    opt = mi.ad.Adam(lr=lr)
    for k in FIT_KEYS:
        opt[k] = params[k]
    opt.set_learning_rate({K_INT: lr_intensity_rel * GUESS["intensity"]})
    params.update(opt)

    times, losses, history = [], [], [_values(params)]
    first_grads: dict = {}
    calm = 0
    it = 0
    for it in range(iterations):
        t0 = time.perf_counter()
        img = mi.render(scene, params, spp=spp, seed=seed * 100_000 + it)
        loss = dr.mean(dr.square(img - target), axis=None)
        dr.backward(loss)
        if it == 0:
            first_grads = {k: dr.grad(opt[k]) for k in FIT_KEYS}
        opt.step()
        cut = _clamp(dr, opt[K_CUT], 2 * MIN_GAP_DEG, 89.5)
        opt[K_CUT] = cut
        opt[K_BEAM] = _clamp(dr, opt[K_BEAM], MIN_GAP_DEG, cut - MIN_GAP_DEG)
        opt[K_INT] = _clamp(dr, opt[K_INT], 1e-6, None)
        params.update(opt)
        _sync(dr, params[K_CUT], params[K_BEAM], params[K_INT])
        times.append(time.perf_counter() - t0)
        losses.append(float(loss.array[0]))
        v = _values(params)
        prev = history[-1]
        history.append(v)
        moved = max(abs(v["cutoff_angle"] - prev["cutoff_angle"]) / tol_deg,
                    abs(v["beam_width"] - prev["beam_width"]) / tol_deg,
                    abs(v["intensity"] - prev["intensity"]) / prev["intensity"] / tol_rel)
        calm = calm + 1 if moved < 1.0 else 0
        if verbose and (it < 5 or it % 10 == 0):
            e = _errors(v)
            print(f"  it {it:4d} loss {losses[-1]:.3e} cutoff {v['cutoff_angle']:.4f} "
                  f"beam {v['beam_width']:.4f} I {v['intensity']:.5f} | err phi {e[0]:.4f} "
                  f"theta {e[1]:.4f} I {e[2]:.2e} | {1e3 * times[-1]:.1f} ms", flush=True)
        if calm >= patience:
            break
    n_iter = it + 1
    fitted = _values(params)
    grads_nonzero = {k: bool(dr.any(dr.abs(g) > 0)) for k, g in first_grads.items()}
    first_grad_values = {k: [float(x) for x in dr.ravel(g)] for k, g in first_grads.items()}

    # Forward and forward+backward timings at the fitted parameters (not part of the fit).
    fwd, fwd_bwd = [], []
    for r in range(timing_repeats + 1):
        t0 = time.perf_counter()
        with dr.suspend_grad():
            img = mi.render(scene, spp=spp, seed=7_000_000 + r)
        _sync(dr, img)
        fwd.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        img = mi.render(scene, params, spp=spp, seed=8_000_000 + r)
        dr.backward(dr.mean(dr.square(img - target), axis=None))
        grads = [dr.grad(opt[k]) for k in FIT_KEYS]
        _sync(dr, *grads)
        fwd_bwd.append(time.perf_counter() - t0)
        for k in FIT_KEYS:
            dr.clear_grad(opt[k])

    # First iteration from which every later iterate stays within 0.1 deg (both full angles)
    # and 1% (intensity): a time-to-accuracy that does not depend on the stopping rule.
    within = [max(e[0], e[1]) < 0.1 and e[2] < 0.01 for e in map(_errors, history[1:])]
    settled = next((i for i in range(len(within)) if all(within[i:])), None)
    e_phi, e_theta, e_int = _errors(fitted)
    g_phi, g_theta, g_int = _errors(GUESS)
    stopped = "max iterations" if calm < patience else (
        f"converged (every parameter moved < {tol_deg} deg / {tol_rel} rel per iteration for "
        f"{patience} iterations)")
    notes = (
        f"integrator direct, independent sampler, box filter; target {4 * spp} spp seed "
        f"{1_000_003 + seed}; fit seeds seed*100000+it; Adam lr {lr} deg (angles), "
        f"{lr_intensity_rel} x I_guess (intensity, RGB triple, reported as its mean); stop: "
        f"{stopped}. cutoff_angle/beam_width are Mitsuba HALF angles in degrees, "
        f"phi = 2 cutoff_angle, theta = 2 beam_width. First-iteration gradients nonzero: "
        f"{grads_nonzero}. Dr.Jit's on-disk kernel cache (~/.drjit, also filled by "
        f"available()'s 4x4 probe fit) can make the first iterations faster than a truly cold "
        f"start; each iteration re-traces the render (no dr.freeze).")
    return {
        "variant": mi.variant(), "mitsuba_version": mi.__version__,
        "drjit_version": dr.__version__, "thread_count": int(dr.thread_count()),
        "libllvm": os.environ.get("DRJIT_LIBLLVM_PATH"),
        "llvm_version": ".".join(map(str, dr.detail.llvm_version())),
        "res": res, "spp": spp, "target_spp": 4 * spp, "iterations": n_iter,
        "max_iterations": iterations, "converged": calm >= patience,
        "lr_deg": lr, "lr_intensity": lr_intensity_rel * GUESS["intensity"],
        "fit_s": sum(times), "fit_s_after_warmup": sum(times[2:]),
        "first_iter_s": times[0], "iter_ms_median": 1e3 * statistics.median(times),
        "render_fwd_ms": 1e3 * statistics.median(fwd[1:]),
        "render_fwd_bwd_ms": 1e3 * statistics.median(fwd_bwd[1:]),
        "true": _d3d9(TRUE), "guess": _d3d9(GUESS), "fitted": _d3d9(fitted),
        "err_phi_deg": e_phi, "err_theta_deg": e_theta, "err_intensity_rel": e_int,
        "guess_err_phi_deg": g_phi, "guess_err_theta_deg": g_theta,
        "guess_err_intensity_rel": g_int,
        "iters_to_0p1deg_1pct": None if settled is None else settled + 1,
        "s_to_0p1deg_1pct": None if settled is None else sum(times[:settled + 1]),
        "loss_first": losses[0], "loss_last": losses[-1],
        "differentiable_keys": differentiable_keys,
        "fitted_keys": list(FIT_KEYS), "first_grads": first_grad_values,
        "first_grads_nonzero": grads_nonzero,
        "notes": notes,
    }


def summary(r: dict) -> str:
    t, f = r["true"], r["fitted"]
    return "\n".join([
        f"# Mitsuba peer fit ({r['variant']}, mitsuba {r['mitsuba_version']}, drjit "
        f"{r['drjit_version']}, {r['thread_count']} threads, libLLVM {r['llvm_version']} "
        f"{r['libllvm']})",
        f"- {r['res']}x{r['res']}, {r['spp']} spp (target {r['target_spp']} spp), "
        f"{r['iterations']} iterations (max {r['max_iterations']}, "
        f"{'converged' if r['converged'] else 'NOT converged'})",
        f"- fit {r['fit_s']:.2f} s (after 2 warm-up iterations {r['fit_s_after_warmup']:.2f} s; "
        f"first iteration {r['first_iter_s']:.2f} s), median iteration "
        f"{r['iter_ms_median']:.1f} ms",
        f"- within 0.1 deg (phi, theta) and 1% (intensity) for good after "
        f"{r['iters_to_0p1deg_1pct']} iterations, "
        + ("never" if r["s_to_0p1deg_1pct"] is None else f"{r['s_to_0p1deg_1pct']:.2f} s"),
        f"- one render at {r['spp']} spp: forward {r['render_fwd_ms']:.1f} ms, forward+backward "
        f"{r['render_fwd_bwd_ms']:.1f} ms",
        f"- phi {t['phi_deg']:.2f} -> fitted {f['phi_deg']:.4f} (err {r['err_phi_deg']:.4f} deg, "
        f"guess err {r['guess_err_phi_deg']:.2f})",
        f"- theta {t['theta_deg']:.2f} -> fitted {f['theta_deg']:.4f} (err "
        f"{r['err_theta_deg']:.4f} deg, guess err {r['guess_err_theta_deg']:.2f})",
        f"- intensity {t['intensity']:.5f} -> fitted {f['intensity']:.5f} (rel err "
        f"{r['err_intensity_rel']:.2e}, guess rel err {r['guess_err_intensity_rel']:.2f})",
        f"- differentiable keys (mi.traverse): {', '.join(r['differentiable_keys'])}; "
        f"first-iteration gradients nonzero: {r['first_grads_nonzero']}",
    ])


def mitsuba_fit_in_child(res: int = 256, quick: bool = False, timeout: float = 900) -> dict:
    """:func:`mitsuba_fit` in a child process (this script with ``--json``).

    Call this, not :func:`mitsuba_fit`, from a process that also runs JAX: Dr.Jit loads its own
    libLLVM, and with two LLVMs in one process XLA's CPU compiler was seen to segfault on its
    next compilation (the test suite crashed in a later test's render)."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "mitsuba.json")
        cmd = [sys.executable, os.path.abspath(__file__), "--json", out]
        cmd += ["--quick"] if quick else ["--res", str(res)]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                           env={**os.environ, _CHILD_ENV: "1"})
        if p.returncode != 0 or not os.path.exists(out):
            tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
            raise RuntimeError(f"peer_mitsuba child failed ({p.returncode}): {tail[0]}")
        with open(out) as fh:
            return json.load(fh)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--lr", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="32x32, few iterations (smoke test)")
    ap.add_argument("--grad-check", action="store_true",
                    help="also compare AD gradients with finite differences (64x64)")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--json", default=None, help="also write the result JSON here")
    ap.add_argument("--probe", action="store_true", help=argparse.SUPPRESS)  # see _probe
    args = ap.parse_args(argv)
    if args.probe:
        return _probe()
    reason = available()
    if reason is not None:
        print(f"mitsuba peer skipped: {reason}")
        return 0
    res = 32 if args.quick else args.res
    iterations = args.iterations or (30 if args.quick else 200)
    spp = args.spp or 4
    r = mitsuba_fit(res=res, spp=spp, iterations=iterations, lr=args.lr, seed=args.seed,
                    verbose=args.verbose, timing_repeats=2 if args.quick else 5)
    if args.grad_check:
        r["gradient_check"] = gradient_check()
    print(summary(r))
    if "gradient_check" in r:
        print("- gradient check (64x64, 16 spp, at the guess): " + "; ".join(
            f"{k} AD {g['ad']:.4e} FD {g['fd']:.4e}" for k, g in r["gradient_check"].items()))
    print()
    print(json.dumps(r, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(r, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
