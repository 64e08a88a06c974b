"""Shared pieces of ``experiments/bench.py``: the benchmark's settings, measurement helpers
(timing, memory, child processes), markdown tables printed as they fill, and :class:`Bench`,
the state the sections share (scenes, VertexMaps, render timings and fits, each computed
once)."""

from __future__ import annotations

import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import bench_scene, md_row, md_table, spot_params, with_params

import difflight as dl

FREE = "theta,phi,diffuse"
TRUE_THETA, TRUE_PHI = 25.0, 50.0
GUESS_THETA, GUESS_PHI, GUESS_DIFFUSE = 18.0, 58.0, 0.8
SLOW_S = 5.0  # a first call slower than this is recorded from that one call
CELL_BUDGET_S = 3.0  # repeats shrink so that one timing cell takes about this long
TIME_BIN = "/usr/bin/time"
MEM_FIELDS = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
              "generated_code_size_in_bytes")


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
        self.emit(["", f"## {title}", ""] + ([note, ""] if note else []) + md_table(header))

    def emit(self, lines):
        for line in lines:
            print(line, flush=True)
        self.out.extend(lines)

    def row(self, cells):
        self.emit([md_row(cells)])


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
            scene = bench_scene(res, n)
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
        # --quick (the test suite's smoke run) times the variant columns (other map,
        # unchecked, empty call) on the first case only: each compile is seconds on the
        # 2-core CI machine, and the scaling, memory and peers sections do not read them.
        variants = not self.cfg.get("quick") or key == tuple(self.cfg["cases"][0])
        for name in ("cached_fwd", "cached_bwd", "cached_bwd_other", "cached_bwd_unchecked",
                     "recompute_fwd", "recompute_bwd"):
            if not variants and name in ("cached_bwd_other", "cached_bwd_unchecked"):
                row.setdefault(name, None)
                continue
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
        if row.get("empty_call") is None and variants:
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


def fit_summary(r: dl.FitResult, theta=TRUE_THETA, phi=TRUE_PHI) -> dict:
    row = r.row()
    d = np.asarray(r.lights[0].diffuse, np.float64)
    return {"status": row["status"], "iterations": row["iterations"],
            "time_s": {k: float(v) for k, v in r.time_s.items()},
            "n_free": r.identifiability.n_free,
            "theta_err_deg": abs(row["theta_deg"] - theta),
            "phi_err_deg": abs(row["phi_deg"] - phi),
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
