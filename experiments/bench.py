"""difflight benchmark: every speed and memory figure the performance issue asks for, one run.

Writes ``experiments/results/bench.md`` (tables) and ``bench.json`` (every figure); with
``--tag gpu`` (the default tag is ``jax.default_backend()``) the files are ``bench-gpu.md`` and
``bench-gpu.json``. Each table is printed as soon as it is measured (a partial run is useful);
the files are written at the end, atomically. Only numbers from this run are reported.

Scene (``bench_render.make_scene``): a 3x3 wall facing the camera, ``n x n`` cells (2 n^2
faces), one spot light (theta 25 deg, phi 50 deg, falloff 1, attenuation (0.2, 0, 1), diffuse
1); resolutions 128, 256, 512 and n in 16, 64, 128, 256 (512 ... 131072 faces).

Sections (``--sections``, a comma list; default all):

* ``render``: forward and forward+backward (gradient of mean(img^2) w.r.t. the spot's
  position, direction, theta, phi, falloff, attenuation) of the ``cached`` path (fragments
  rasterized once and turned into a VertexMap: the fitter's path) and the ``recompute`` path
  (``dl.render(scene, light)``, rasterizing inside every call, as when geometry changes).
  Median ms; the scene and the VertexMap are jit arguments (not baked-in constants).
* ``fit``: ``dl.fit(target, scene, free="theta,phi,diffuse")`` from theta 18, phi 58,
  diffuse 0.8, noise-free target; time split, iterations, status, errors; run twice (the
  second reuses what the first compiled).
* ``first_fit``: ``difflight fit`` (the CLI) in a fresh process at 256^2 on the demo scene,
  with an empty and then a warm persistent cache (``DIFFLIGHT_CACHE_DIR``): process wall time,
  the JSON's time split and the child's peak RSS (``os.wait4``).
* ``scaling``: log-log slopes of time vs pixels (faces fixed) and vs faces (pixels fixed) from
  the render and fit tables (1 = linear); the largest case against the O(pixels x faces)
  prediction.
* ``memory``: XLA's ``memory_analysis()`` (temporaries, arguments, outputs, code) of the
  jitted fwd+bwd functions at n = 64, RSS around one fit per resolution (``fit_memory``) and
  the process's peak RSS after each section.
* ``batch``: ``dl.fit_batch`` (vmapped solves) at batch sizes 1, 8, 32 vs ``dl.fit`` one image
  after another: images per second and speed-up (skipped if ``dl.fit_batch`` is missing).
* ``peers``: the tests' naive dense soft rasterizer (all faces at all pixels) where pixels x
  faces <= 1.5e8 and res <= 256, and Mitsuba 3 through ``experiments/peer_mitsuba.py`` (if
  importable and ``available()``), compared with difflight's 256^2 fit.
* ``floor``: this machine's memory bandwidth and float32 matmul rate, and from them a lower
  bound on each fit iteration and each cached fwd+bwd render (formulas in the markdown).

Usage::

    python experiments/bench.py                        # full CPU run (~15 min on 2 cores)
    python experiments/bench.py --quick --out-dir /tmp # tiny sizes (test suite)
    python experiments/bench.py --sections render,floor
    python experiments/bench.py --tag gpu              # on a GPU machine: bench-gpu.md/json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from bench_render import make_scene, spot_params, with_params  # noqa: E402
from naive_raster import interior_edges, naive_render_colours  # noqa: E402

SECTIONS = ("render", "fit", "first_fit", "scaling", "memory", "batch", "peers", "floor",
            "longrun")
FREE = "theta,phi,diffuse"
TRUE_THETA, TRUE_PHI = 25.0, 50.0
GUESS_THETA, GUESS_PHI, GUESS_DIFFUSE = 18.0, 58.0, 0.8
DENSE_MAX_ENTRIES = 1.5e8  # pixels x faces of the dense peer (~6 GB peak at 1.3e8)
DENSE_MAX_RES = 256  # 512^2 x 512 faces is 1.3e8 too, but ~1.5 min a call: left out
SLOW_S = 5.0  # a first call slower than this is recorded from that one call
CELL_BUDGET_S = 3.0  # repeats shrink so that one timing cell takes about this long
TIME_BIN = "/usr/bin/time"
MEM_FIELDS = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
              "generated_code_size_in_bytes")


def config(quick: bool, repeats: int | None) -> dict:
    if quick:
        # An L-shaped grid (one slope each way) keeps the test suite's run short.
        return dict(res=(32, 48), subdiv=(4, 8), cases=((32, 4), (32, 8), (48, 4)),
                    repeats=repeats or 2, mid_n=4, ref_res=48,
                    batch_sizes=(1, 4), batch_res=(32, 48), seq_max=2, first_fit_res=48,
                    first_fit_subdiv=8, bw_mb=16, matmul=256)
    res, subdiv = (128, 256, 512), (16, 64, 128, 256)
    return dict(res=res, subdiv=subdiv, cases=tuple((r, n) for r in res for n in subdiv),
                repeats=repeats or 10,
                mid_n=64, ref_res=256, batch_sizes=(1, 8, 32), batch_res=(128, 256), seq_max=8,
                first_fit_res=256, first_fit_subdiv=64, bw_mb=256, matmul=2048)


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------

def peak_rss_mb() -> float:
    """This process's peak RSS so far (ru_maxrss: KB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2**20 if sys.platform == "darwin" else r / 1024


def current_rss_mb() -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def machine_info() -> dict:
    dev = jax.devices()[0]
    return {"processor": platform.processor() or platform.machine(),
            "machine": platform.machine(), "platform": platform.platform(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "backend": jax.default_backend(),
            "device_kind": getattr(dev, "device_kind", str(dev)),
            "dtype": str(jnp.asarray(1.0).dtype)}


def compile_fn(f, *args):
    """(compiled executable, compile seconds, memory analysis or None)."""
    t0 = time.perf_counter()
    compiled = jax.jit(f).lower(*args).compile()
    return compiled, time.perf_counter() - t0, memory_of(compiled)


def memory_of(compiled) -> dict | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - backends without it raise various errors
        return None
    if m is None:
        return None
    out = {k: int(getattr(m, k)) for k in MEM_FIELDS if getattr(m, k, None) is not None}
    return out or None


def time_call(fn, *args, repeats: int) -> dict:
    """Median ms of ``fn(*args)`` after one untimed call; slow calls: that one call only."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    if first > SLOW_S:
        return {"ms": first * 1e3, "repeats": 1, "single": True}
    n = max(1, min(repeats, int(CELL_BUDGET_S / max(first, 1e-6))))
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {"ms": statistics.median(times) * 1e3, "repeats": n, "single": False}


def ms_cell(t: dict | None) -> str:
    if t is None:
        return "-"
    return f"{t['ms']:.2f}" + (" (1 call)" if t.get("single") else "")


def num(x, fmt: str = ".3g") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:{fmt}}"


def mb(x) -> str:
    return "-" if x is None else f"{x / 2**20:.1f}"


def slope(xs, ys) -> float | None:
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x and y and y > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    lx, ly = np.array(pts).T
    return float(np.polyfit(lx, ly, 1)[0])


class Table:
    """A markdown table printed row by row as it is filled."""

    def __init__(self, out: list[str], title: str, header: list[str], note: str = ""):
        self.out = out
        lines = ["", f"## {title}", ""] + ([note, ""] if note else []) + [
            "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        self.emit(lines)

    def emit(self, lines):
        for line in lines:
            print(line, flush=True)
        self.out.extend(lines)

    def row(self, cells):
        self.emit(["| " + " | ".join(str(c) for c in cells) + " |"])


def say(out: list[str], *lines: str) -> None:
    for line in lines:
        print(line, flush=True)
    out.extend(lines)


def clean(x):
    """JSON-safe copy: numpy scalars to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_atomic(path: str, text: str) -> None:
    d = os.path.dirname(path) or "."
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ------------------------------------------------------------------------------------------
# Shared state: scenes, VertexMaps, render timings and fits, each computed once
# ------------------------------------------------------------------------------------------

class Bench:
    def __init__(self, cfg: dict):
        self.cfg = cfg
        self.cases: dict = {}
        self.renders: dict = {}
        self.fits: dict = {}

    def case(self, res: int, n: int) -> dict:
        key = (res, n)
        if key not in self.cases:
            t0 = time.perf_counter()
            scene = make_scene(res, n)
            t1 = time.perf_counter()
            frags = jax.block_until_ready(dl.rasterize_scene(scene))
            t2 = time.perf_counter()
            vmap_ = jax.block_until_ready(dl.vertex_map(frags, scene.mesh.faces))
            t3 = time.perf_counter()
            # The other form of the map (plain <-> vertex-grouped transpose), timed against
            # the backend's default in the render table.
            other = jax.block_until_ready(dl.vertex_map(
                frags, scene.mesh.faces, transpose=vmap_.t_vertex is None))
            t4 = time.perf_counter()
            self.cases[key] = {
                "scene": scene, "vmap": vmap_, "vmap_other": other,
                "vertex_map_other_s": t4 - t3, "K": int(frags.pix_to_face.shape[-1]),
                "U": int(vmap_.coef.shape[-1]), "V": int(scene.mesh.vertices.shape[0]),
                "faces": int(scene.mesh.faces.shape[0]), "plan_s": t1 - t0,
                "rasterize_s": t2 - t1, "vertex_map_s": t3 - t2}
            del frags
        return self.cases[key]

    # -- render ----------------------------------------------------------------------------

    def render(self, res: int, n: int, recompute: bool = True) -> dict:
        key = (res, n)
        if key in self.renders and (self.renders[key]["recompute_bwd"] or not recompute):
            return self.renders[key]
        c = self.case(res, n)
        scene, vmap_ = c["scene"], c["vmap"]
        p0 = spot_params(scene.lights[0])
        fns = render_functions()
        row = self.renders.get(key) or {"res": res, "pixels": res * res, "faces": c["faces"],
                                        "K": c["K"], "U": c["U"], "V": c["V"]}
        reps = self.cfg["repeats"]
        for name in ("cached_fwd", "cached_bwd", "cached_bwd_other", "cached_bwd_unchecked",
                     "recompute_fwd", "recompute_bwd"):
            if row.get(name) is not None or (name.startswith("recompute") and not recompute):
                row.setdefault(name, None)
                continue
            args = ((p0, scene, c["vmap_other"]) if name == "cached_bwd_other" else
                    (p0, scene, vmap_) if name.startswith("cached") else (p0, scene))
            compiled, t_c, mem = compile_fn(fns[name.removesuffix("_other")], *args)
            row[name] = time_call(compiled, *args, repeats=reps)
            row[name]["compile_s"] = t_c
            row[name]["memory"] = mem
            del compiled
        if row.get("empty_call") is None:
            # The same arguments into a function that returns one scalar: what a call costs
            # before any rendering (argument flattening, dispatch, synchronisation).
            compiled, _, _ = compile_fn(lambda p, s, v: p[2], p0, scene, vmap_)
            row["empty_call"] = time_call(compiled, p0, scene, vmap_, repeats=reps)
        self.renders[key] = row
        return row

    # -- fit -------------------------------------------------------------------------------

    def fit(self, res: int, n: int) -> dict:
        key = (res, n)
        if key not in self.fits:
            c = self.case(res, n)
            scene = c["scene"]
            true = scene.lights[0]
            # The cached render equals dl.render(scene) (the VertexMap is exact) without
            # compiling the rasterizing path once more for the target.
            target = np.asarray(dl.render(scene, fragments=c["vmap"]))
            runs = []
            for _ in range(2):
                runs.append(fit_once(target, scene, guess_light(true)))
            self.fits[key] = {"res": res, "pixels": res * res, "faces": c["faces"],
                              "U": c["U"], "V": c["V"], "runs": runs}
        return self.fits[key]


def render_functions() -> dict:
    def cached(p, scene, vmap_):
        return dl.render(scene, with_params(scene.lights[0], p), fragments=vmap_)

    def unchecked(p, scene, vmap_):
        return dl.render(scene, with_params(scene.lights[0], p), fragments=vmap_,
                         check_domain=False)

    def recompute(p, scene):
        return dl.render(scene, with_params(scene.lights[0], p))

    def loss(img):
        return jnp.mean(img**2)

    return {"cached_fwd": cached,
            "cached_bwd": jax.grad(lambda p, s, v: loss(cached(p, s, v))),
            "cached_bwd_unchecked": jax.grad(lambda p, s, v: loss(unchecked(p, s, v))),
            "recompute_fwd": recompute,
            "recompute_bwd": jax.grad(lambda p, s: loss(recompute(p, s)))}


def guess_light(true: dl.SpotLight) -> dl.SpotLight:
    return dl.SpotLight(true.position, true.direction, diffuse=(GUESS_DIFFUSE,) * 3,
                        theta=math.radians(GUESS_THETA), phi=math.radians(GUESS_PHI),
                        falloff=true.falloff, attenuation=true.attenuation)


def n_free(r) -> int:
    ident = getattr(r, "identifiability", None) or {}
    if ident.get("n_free"):
        return int(ident["n_free"])
    if ident.get("singular_values"):
        return len(ident["singular_values"])
    return 5  # theta, phi, diffuse (RGB)


def fit_summary(r, theta=TRUE_THETA, phi=TRUE_PHI) -> dict:
    lt = r.lights[0]
    d = np.asarray(lt.diffuse, np.float64)
    its = getattr(r, "iterations", getattr(r, "steps", None))
    return {"status": getattr(r.status, "value", str(r.status)), "iterations": int(its),
            "time_s": {k: float(v) for k, v in r.time_s.items()}, "n_free": n_free(r),
            "theta_err_deg": abs(math.degrees(float(lt.theta)) - theta),
            "phi_err_deg": abs(math.degrees(float(lt.phi)) - phi),
            "diffuse_rel_err": float(np.max(np.abs(d - 1.0)))}


def fit_once(target, scene, guess) -> dict:
    rss0, now0 = peak_rss_mb(), current_rss_mb()
    t0 = time.perf_counter()
    r = dl.fit(target, scene, free=FREE, lights=[guess])
    wall = time.perf_counter() - t0
    out = fit_summary(r)
    out.update(wall_s=wall, peak_rss_before_mb=rss0, peak_rss_after_mb=peak_rss_mb(),
               rss_before_mb=now0, rss_after_mb=current_rss_mb())
    return out


# ------------------------------------------------------------------------------------------
# Sections
# ------------------------------------------------------------------------------------------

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


def section_fit(b: Bench, md: list[str]) -> dict:
    t = Table(md, f"Fit of {FREE} (seconds)",
              ["pixels", "faces", "status", "iterations", "setup", "compile", "solve",
               "total", "2nd solve", "2nd total", "ms / iteration", "theta err deg",
               "phi err deg", "diffuse rel err"],
              f"`dl.fit(target, scene, free=\"{FREE}\", lights=[guess])`, noise-free target "
              f"(theta {TRUE_THETA:g}, phi {TRUE_PHI:g}, diffuse 1), guess theta "
              f"{GUESS_THETA:g}, phi {GUESS_PHI:g}, diffuse {GUESS_DIFFUSE:g}; LM, default "
              "tolerances. Columns from `FitResult.time_s`; '2nd': the same fit again in this "
              "process. ms / iteration = 2nd solve / iterations.")
    rows = []
    for res, n in b.cfg["cases"]:
        f = b.fit(res, n)
        rows.append(f)
        a, s = f["runs"]
        ts, ts2 = a["time_s"], s["time_s"]
        t.row([f"{res}x{res}", f["faces"], a["status"], a["iterations"],
               num(ts.get("setup"), ".2f"), num(ts.get("compile"), ".2f"),
               num(ts["solve"], ".3f"), num(ts["total"], ".2f"), num(ts2["solve"], ".3f"),
               num(ts2["total"], ".2f"),
               num(1e3 * ts2["solve"] / max(s["iterations"], 1), ".1f"),
               f"{a['theta_err_deg']:.2g}", f"{a['phi_err_deg']:.2g}",
               f"{a['diffuse_rel_err']:.2g}"])
    return {"rows": rows}


def run_child(cmd: list[str], env=None) -> dict:
    """Run ``cmd`` in its own process: wall seconds, exit code and *its* peak RSS.

    ``os.wait4`` gives the child's ru_maxrss, but on Linux a child spawned from this process
    inherits this process's high-water mark at spawn (the exec carries the old mm's peak
    over), so that figure is only an upper bound. Where GNU ``/usr/bin/time`` exists it wraps
    the command (its own child starts from a small process) and its ``%M`` is reported."""
    wrap = os.path.exists(TIME_BIN)
    with tempfile.TemporaryFile() as err, tempfile.TemporaryDirectory() as d:
        mfile = os.path.join(d, "maxrss")
        full = [TIME_BIN, "-f", "%M", "-o", mfile] + cmd if wrap else cmd
        t0 = time.perf_counter()
        p = subprocess.Popen(full, env=env, stdout=subprocess.DEVNULL, stderr=err)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        tail = err.read().decode(errors="replace")[-2000:]
        kb = None
        if wrap:
            try:
                kb = float(open(mfile).read().split()[-1])
            except (OSError, ValueError, IndexError):
                kb = None
    wait4_kb = ru.ru_maxrss / (1024 if sys.platform == "darwin" else 1)
    return {"wall_s": wall, "rc": p.returncode,
            "peak_rss_mb": (kb if kb is not None else wait4_kb) / 1024,
            "rss_method": "/usr/bin/time %M" if kb is not None else "os.wait4 (upper bound)",
            "wait4_maxrss_mb": wait4_kb / 1024, "stderr_tail": tail if p.returncode else ""}


WARM_RUNS = 3


def first_fit(res: int, subdiv: int, quick: bool = False) -> dict:
    """First fit in a fresh process (the CLI), empty and then warm persistent cache
    (WARM_RUNS times; "warm" is the median run)."""
    out: dict = {"res": res, "subdivisions": subdiv, "free": FREE}
    with tempfile.TemporaryDirectory() as d:
        demo = open(os.path.join(HERE, "..", "data", "demo_scene.toml")).read()
        demo = (demo.replace("width = 256", f"width = {res}")
                .replace("height = 256", f"height = {res}")
                .replace("subdivisions = 64", f"subdivisions = {subdiv}"))
        scene_true = os.path.join(d, "true.toml")
        open(scene_true, "w").write(demo)
        guess = (demo.replace("theta_deg = 25.0", f"theta_deg = {GUESS_THETA}")
                 .replace("phi_deg = 50.0", f"phi_deg = {GUESS_PHI}")
                 .replace("diffuse = [1.0, 1.0, 1.0]", f"diffuse = [{GUESS_DIFFUSE}, "
                          f"{GUESS_DIFFUSE}, {GUESS_DIFFUSE}]"))
        scene_guess = os.path.join(d, "guess.toml")
        open(scene_guess, "w").write(guess)
        target = os.path.join(d, "target.exr")
        env = dict(os.environ, DIFFLIGHT_CACHE_DIR=os.path.join(d, "cache"))
        r = run_child([sys.executable, "-m", "difflight._cli", "render", scene_true, "--out",
                       target, "--quiet"], env=env)
        out["render_child"] = r
        if r["rc"]:
            raise RuntimeError(f"difflight render failed: {r['stderr_tail']}")
        labels = ["cold"] + [f"warm {i + 1}" for i in range(WARM_RUNS if not quick else 1)]
        for label in labels:
            result = os.path.join(d, f"{label.replace(' ', '_')}.json")
            r = run_child([sys.executable, "-m", "difflight._cli", "fit", target, "--scene",
                           scene_guess, "--free", FREE, "--out", result, "--quiet",
                           "--force"], env=env)
            if r["rc"]:
                raise RuntimeError(f"difflight fit ({label}) failed: {r['stderr_tail']}")
            doc = json.load(open(result))
            r["time_s"] = doc.get("time_s", {})
            r["status"] = doc.get("status")
            r["iterations"] = doc.get("iterations")
            r["label"] = label
            out.setdefault("runs", []).append(r)
    out["cold"] = out["runs"][0]
    warm = sorted(out["runs"][1:], key=lambda r: r["wall_s"])
    out["warm"] = warm[len(warm) // 2]  # the median run (this machine is shared and noisy)
    return out


def section_first_fit(b: Bench, md: list[str]) -> dict:
    res, sub = b.cfg["first_fit_res"], b.cfg["first_fit_subdiv"]
    ff = first_fit(res, sub, quick=b.cfg.get("quick", False))
    found = {k for r in ff["runs"] for k in r["time_s"]} - {"total"}
    order = ("setup", "compile", "solve", "diagnostics")
    keys = [k for k in order if k in found] + sorted(found - set(order))
    t = Table(md, "First fit in a fresh process",
              ["cache", "process wall s", "fit total s"] + [f"{k} s" for k in keys]
              + ["startup + I/O s", "peak RSS MB", "status", "iterations"],
              f"`python -m difflight._cli fit target.exr --scene guess.toml --free {FREE}` on "
              f"the demo scene at {res}x{res} ({sub}x{sub} cells), each in its own process; "
              "'cold': empty DIFFLIGHT_CACHE_DIR, 'warm': the same folder again (the target "
              "uses the median warm run). startup + I/O = "
              "process wall - fit total (imports, reading, writing). Peak RSS of the child: "
              "GNU time's %M where present, else os.wait4 (an upper bound: the child inherits "
              "this process's high-water mark).")
    for r in ff["runs"]:
        tot = r["time_s"].get("total")
        t.row([r["label"], f"{r['wall_s']:.2f}", num(tot, ".2f")]
              + [num(r["time_s"].get(k), ".2f") for k in keys]
              + [num(r["wall_s"] - tot if tot is not None else None, ".2f"),
                 f"{r['peak_rss_mb']:.0f}", r["status"], r["iterations"]])
    return ff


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

    Extend with XLA's view once the solver's entry point settles, e.g.
    ``difflight._solve._compile_solve(problem, z0, cfg)`` / ``eqx.filter_jit(...).lower(...)``
    then ``.compile().memory_analysis()`` (temp, argument, output, code bytes)."""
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


def section_batch(b: Bench, md: list[str]) -> dict:
    if not hasattr(dl, "fit_batch"):
        say(md, "", "## Batched fits", "", "not available: `difflight.fit_batch` is missing.")
        return {"status": "not available"}
    n = b.cfg["mid_n"]
    sizes = b.cfg["batch_sizes"]
    t = Table(md, f"Batched fits (`dl.fit_batch`, n = {n})",
              ["pixels", "batch", "1st call s", "2nd call s", "images/s (2nd)",
               "sequential images/s", "speed-up", "converged", "max theta err",
               "max phi err"],
              f"Targets with true theta 20..30 and phi 45..55 (one light each), the same "
              f"guess; free {FREE}. Batch: wall time of `dl.fit_batch(targets, scene, ...)` "
              "(1st includes compile; images/s from the 2nd). Sequential: `dl.fit` one image "
              "after another after a warm-up fit (wall time, compile included as a fit pays "
              "it); speed-up = batch images/s / sequential images/s.")
    out = {"rows": []}
    for res in b.cfg["batch_res"]:
        c = b.case(res, n)
        scene = c["scene"]
        true = scene.lights[0]
        bmax = max(sizes)
        thetas = np.linspace(20.0, 30.0, bmax)
        phis = 45.0 + 10.0 * (np.arange(bmax) * 7 % bmax) / max(bmax - 1, 1)
        render = jax.jit(lambda th, ph, s, v: dl.render(
            s, with_params(s.lights[0], (s.lights[0].position, s.lights[0].direction, th, ph,
                                         s.lights[0].falloff, s.lights[0].attenuation)),
            fragments=v))
        targets = [np.asarray(render(jnp.radians(th), jnp.radians(ph), scene, c["vmap"]))
                   for th, ph in zip(thetas, phis)]
        guess = guess_light(true)
        dl.fit(targets[0], scene, free=FREE, lights=[guess])  # warm-up
        seq = []
        for k in range(min(bmax, b.cfg["seq_max"])):
            t0 = time.perf_counter()
            r = dl.fit(targets[k], scene, free=FREE, lights=[guess])
            seq.append({"wall_s": time.perf_counter() - t0, "solve_s": r.time_s["solve"]})
        seq_rate = len(seq) / sum(s["wall_s"] for s in seq)
        seq_solve_rate = len(seq) / sum(s["solve_s"] for s in seq)
        for size in sizes:
            walls = []
            for _ in range(2):
                t0 = time.perf_counter()
                results = dl.fit_batch(targets[:size], scene, free=FREE, lights=[guess],
                                       vectorize=True)
                walls.append(time.perf_counter() - t0)
            sums = [fit_summary(r, th, ph) for r, th, ph in zip(results, thetas, phis)]
            rate = size / walls[1]
            row = {"res": res, "batch": size, "first_s": walls[0], "second_s": walls[1],
                   "images_per_s": rate, "sequential_images_per_s": seq_rate,
                   "sequential_solve_images_per_s": seq_solve_rate,
                   "speedup": rate / seq_rate, "time_s": sums[0]["time_s"],
                   "converged": sum(s["status"] == "converged" for s in sums),
                   "max_theta_err_deg": max(s["theta_err_deg"] for s in sums),
                   "max_phi_err_deg": max(s["phi_err_deg"] for s in sums)}
            out["rows"].append(row)
            t.row([f"{res}x{res}", size, f"{walls[0]:.2f}", f"{walls[1]:.2f}", f"{rate:.2f}",
                   f"{seq_rate:.2f}", f"x{row['speedup']:.2f}", f"{row['converged']}/{size}",
                   f"{row['max_theta_err_deg']:.2g}", f"{row['max_phi_err_deg']:.2g}"])
    return out


def dense_functions(edges: dict):
    """The dense peer's render and its gradient; ``edges["interior"]``: the scene's shared
    edges (``naive_raster.interior_edges``, from concrete geometry), read when tracing."""
    def image(p, scene):
        mesh, cam, s = scene.mesh, scene.camera, scene.raster
        colours = dl.shade_vertices(mesh.vertices, mesh.normals, mesh.material,
                                    with_params(scene.lights[0], p))
        return naive_render_colours(mesh.vertices, mesh.faces, cam, colours, scene.background,
                                    sigma=s.sigma, gamma=s.gamma, eps=s.eps,
                                    interior=edges["interior"])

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
        edges["interior"] = interior_edges(scene.mesh.vertices, scene.mesh.faces, scene.camera)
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


def targets_md(b: Bench, results: dict, quick: bool) -> list[str]:
    lines = ["", "## Targets", ""]
    if quick:
        lines += ["(--quick: small sizes, not the targets' sizes.)", ""]
    gpu = results["machine"]["backend"] == "gpu"
    ref, n = b.cfg["ref_res"], b.cfg["mid_n"]
    cmp_ = results.get("peers", {}).get("comparison")
    if cmp_:
        lines.append(f"- CPU: {ref}^2 fit >= 10x faster than Mitsuba at equal or better error: "
                     f"x{cmp_['ratio_total']:.1f} (whole fit call, compiled code reused), "
                     f"x{cmp_['ratio_first_fit']:.1f} (first fit in the process), "
                     f"x{cmp_['ratio_solve']:.1f} (solve); errors "
                     f"{cmp_['difflight_max_angle_err_deg']:.2g} vs "
                     f"{cmp_['mitsuba_max_angle_err_deg']:.2g} deg: "
                     f"{'met' if cmp_['target_met'] else 'NOT met'}")
    else:
        mi = results.get("peers", {}).get("mitsuba", {}).get("status", "peers not run")
        lines.append(f"- CPU: {ref}^2 fit >= 10x faster than Mitsuba: not measured ({mi})")
    ff = results.get("first_fit", {})
    if "warm" in ff:
        w = ff["warm"]["wall_s"]
        lines.append(f"- CPU: first fit with a warm cache < 5 s: {w:.2f} s process wall "
                     f"({'met' if w < 5 else 'NOT met'})")
    else:
        lines.append("- CPU: first fit with a warm cache < 5 s: not measured")
    note = "" if gpu else " (GPU target; this run is on " + results["machine"]["backend"] + ")"
    f = b.fits.get((ref, n))
    if f:
        s = f["runs"][-1]["time_s"]["solve"] * 1e3
        tot = f["runs"][-1]["time_s"]["total"] * 1e3
        lines.append(f"- GPU: {ref}^2 fit < 20 ms: {s:.1f} ms solve, {tot:.0f} ms whole "
                     f"`dl.fit` call with diagnostics (2nd fit){note}"
                     + (f": {'met' if s < 20 else 'NOT met'}" if gpu else ""))
    else:
        lines.append(f"- GPU: {ref}^2 fit < 20 ms: not measured")
    big = max(b.cfg["cases"], key=lambda c: (c[0], c[1]))
    r = b.renders.get(big)
    if r and r.get("recompute_bwd"):
        ms = r["recompute_bwd"]["ms"]
        lines.append(f"- GPU: {big[0]}^2 fwd+bwd, {r['faces']} faces, recomputed < 5 ms: "
                     f"{ms:.1f} ms{note}" + (f": {'met' if ms < 5 else 'NOT met'}" if gpu else ""))
    else:
        lines.append("- GPU: 512^2 fwd+bwd recomputed < 5 ms: not measured")
    return lines


def section_longrun(b: Bench, md: list[str]) -> dict:
    """Memory maps and RSS over many fits in one process (experiments/bench_longrun.py)."""
    import bench_longrun

    quick = b.cfg["quick"]
    say(md, "", "## Long run (`experiments/bench_longrun.py`)", "",
        bench_longrun.__doc__.split("\n\n")[1].replace("\n", " "))
    lines = bench_longrun.longrun(12 if quick else 1000, 4 if quick else 30)
    md.extend(lines)
    return {"lines": lines}


RUNNERS = {"render": section_render, "fit": section_fit, "first_fit": section_first_fit,
           "scaling": section_scaling, "memory": section_memory, "batch": section_batch,
           "peers": section_peers, "floor": section_floor, "longrun": section_longrun}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (test suite)")
    ap.add_argument("--out-dir", default=RESULTS)
    ap.add_argument("--tag", default=None, help="file-name tag (default: the JAX backend)")
    ap.add_argument("--sections", default=",".join(SECTIONS),
                    help=f"comma list among {','.join(SECTIONS)}")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 10)")
    ap.add_argument("--cases", default=None,
                    help="comma list of RESxN cases replacing the full grid, e.g. "
                         "128x64,256x64,512x64,512x16,512x256 (keep one resolution with "
                         "several N and one N with several resolutions for the slopes)")
    ap.add_argument("--batch-res", default=None, help="comma list of batch resolutions")
    args = ap.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        ap.error(f"unknown section(s) {', '.join(bad)}; expected among {', '.join(SECTIONS)}")
    sections = [s for s in SECTIONS if s in sections]  # scaling and floor after their inputs
    tag = args.tag or jax.default_backend()
    stem = "bench" if tag == "cpu" else f"bench-{tag}"
    cfg = config(args.quick, args.repeats)
    cfg["quick"] = args.quick
    if args.cases:
        try:
            cases = tuple(tuple(int(v) for v in c.lower().split("x")) for c in
                          args.cases.split(","))
        except ValueError:
            ap.error(f"--cases: expected RESxN items, got {args.cases!r}")
        if any(len(c) != 2 for c in cases):
            ap.error(f"--cases: expected RESxN items, got {args.cases!r}")
        cfg["cases"] = cases
        cfg["res"] = tuple(sorted({r for r, _ in cases}))
        cfg["subdiv"] = tuple(sorted({n for _, n in cases}))
    if args.batch_res:
        cfg["batch_res"] = tuple(int(v) for v in args.batch_res.split(","))
    b = Bench(cfg)
    mach = machine_info()
    cmd = "python experiments/bench.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md: list[str] = []
    say(md, f"# difflight benchmark ({tag})", "",
        f"Machine: {mach['processor']} ({mach['machine']}), {mach['cpu_count']} cores, "
        f"jax {mach['jax']}, backend {mach['backend']}, device {mach['device_kind']}, "
        f"{mach['dtype']}. Command: `{cmd.strip()}`. Sections: {', '.join(sections)}.")
    results: dict = {"machine": mach, "config": cfg, "command": cmd.strip(),
                     "sections_run": sections, "section_wall_s": {},
                     "peak_rss_mb_after": {}, "errors": {}}
    t_all = time.perf_counter()
    for name in sections:
        t0 = time.perf_counter()
        try:
            results[name] = RUNNERS[name](b, md)
        except Exception as e:  # noqa: BLE001 - record, go on with the other sections
            traceback.print_exc()
            results["errors"][name] = f"{type(e).__name__}: {e}"
            say(md, "", f"## {name}", "", f"FAILED: {type(e).__name__}: {e}")
        results["section_wall_s"][name] = time.perf_counter() - t0
        results["peak_rss_mb_after"][name] = peak_rss_mb()
        say(md, "", f"(section {name}: {results['section_wall_s'][name]:.1f} s, peak RSS "
            f"{results['peak_rss_mb_after'][name]:.0f} MB)")
    results["total_wall_s"] = time.perf_counter() - t_all
    say(md, *targets_md(b, results, args.quick), "",
        f"Total: {results['total_wall_s']:.0f} s.")
    os.makedirs(args.out_dir, exist_ok=True)
    write_atomic(os.path.join(args.out_dir, f"{stem}.md"), "\n".join(md) + "\n")
    write_atomic(os.path.join(args.out_dir, f"{stem}.json"),
                 json.dumps(clean(results), indent=1, allow_nan=False) + "\n")
    return 1 if results["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
