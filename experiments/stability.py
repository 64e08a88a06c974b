"""E3, where methods fail: convergence maps of every solver, and named failure cases.

1. Convergence maps. Every solver (lm, gn, dogleg, bfgs, adam) fits the same self-rendered
   96x96 target (d3d9, vertex shading, 32x32-cell wall turned 40 degrees so that every free
   parameter is identifiable; true theta 25, phi 50 degrees, falloff 1.3, attenuation
   (0.3, 0.2, 1), light 1.2 in front of the wall) from a grid of initial (theta, phi) and a
   spread of initial light positions. Free: theta, phi, falloff, attenuation, position (the
   direction is held at its true value). A start succeeds when the status is ``converged``
   and both cone angles are within 0.1 degree of the truth. The same ``max_steps`` for all.
2. Named failure cases, fitted with ``lm``: what the fitter reports (status, message,
   undetermined parameters, or the one-line ValueError) against the truth, and whether the
   failure was loud (not converged, the wrong parameter flagged undetermined, or raised) or
   silent (converged, nothing flagged about it, but wrong by more than 1 degree).

Writes ``stability.md``, ``stability.json`` and ``stability-maps.png`` to ``--out-dir``::

    python experiments/stability.py            # full (~10-20 minutes on 2 CPU cores)
    python experiments/stability.py --quick    # tiny grid, 2 solvers, 2 cases (test suite)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import sys
import time

import jax
import numpy as np
from common import EIGHT_BIT, RESULTS, fit_row, machine, param_name, photo, spot, wall_scene

import difflight as dl

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")
TILT = 40.0
DIST = 1.2
TRUE = dict(theta=25.0, phi=50.0, falloff=1.3, attenuation=(0.3, 0.2, 1.0))  # degrees
START = dict(falloff=1.0, attenuation=(0.5, 0.1, 0.5))
TOL_SUCCESS = 0.1  # degrees, convergence maps
TOL_SILENT = 1.0  # degrees, failure cases
STALL = 5  # the ftol window of difflight's solve loop (accepted steps)
PROBLEMS: dict = {}  # failure case name -> (target, scene, guess, truth, options, free)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def frame(tilt_deg: float = TILT):
    """Wall normal (towards the camera), in-plane horizontal tangent and up (z)."""
    t = math.radians(tilt_deg)
    return (np.array([math.sin(t), -math.cos(t), 0.0]), np.array([math.cos(t), math.sin(t), 0.0]),
            np.array([0.0, 0.0, 1.0]))


def light(theta, phi, falloff=TRUE["falloff"], attenuation=TRUE["attenuation"],
          position=(0.0, -DIST, 0.0), direction=(0.0, 1.0, 0.0)) -> dl.SpotLight:
    """A spot from degrees."""
    return spot(theta, phi, falloff=float(falloff), attenuation=tuple(attenuation),
                position=tuple(float(x) for x in position),
                direction=tuple(float(x) for x in direction))


def tilted_wall(res: int, subdiv: int, lt: dl.SpotLight) -> dl.Scene:
    """The wall of every fit here, turned TILT degrees, lit by ``lt``."""
    return wall_scene(res, subdiv, [lt], tilt_deg=TILT)


def aimed(theta, phi, at, direction=(0.0, 1.0, 0.0), **kw) -> dl.SpotLight:
    """A spot DIST from the wall point ``at``, pointing at it along ``direction``."""
    d = _unit(direction)
    return light(theta, phi, position=np.asarray(at, np.float64) - DIST * d, direction=d, **kw)


def _angle(a, b) -> float:
    c = float(np.clip(np.dot(_unit(a), _unit(b)), -1.0, 1.0))
    return math.degrees(math.acos(c))


def _short_error(e: BaseException) -> str:
    """One line for an exception: the ValueError's line, or the runtime check's message."""
    text = str(e)
    m = re.search(r"EquinoxRuntimeError: (.+)", text)
    if m:
        return f"{type(e).__name__}: {m.group(1).strip()}"
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    return f"{type(e).__name__}: {first.strip()}"


def run_fit(target, scene, guess, options: dl.FitOptions, free: str) -> dict:
    """One fit; never raises: the outcome, the fitted light and what the fitter said."""
    t0 = time.perf_counter()
    try:
        r = dl.fit(target, scene, options, free=free, lights=[guess])
    except ValueError as e:
        return {"outcome": "raised", "error": str(e).splitlines()[0],
                "wall_s": time.perf_counter() - t0}
    except Exception as e:  # noqa: BLE001 - a crash is a finding, recorded as one
        return {"outcome": "crash", "error": _short_error(e), "wall_s": time.perf_counter() - t0}
    row = fit_row(r)
    (lt,) = r.light_dicts()
    return {
        "outcome": "fit", "status": row["status"], "message": r.message,
        "status_message": r.status.message, "iterations": row["iterations"],
        "solve_s": row["solve_s"], "wall_s": time.perf_counter() - t0,
        "theta": row["theta_deg"], "phi": row["phi_deg"], "falloff": row["falloff"],
        "attenuation": row["attenuation"], "position": lt["position"],
        "direction": lt["direction"], "undetermined": row["undetermined"],
        "unidentified": list(r.identifiability.unidentified),
        "std": row["std"], "r2": row["r2"], "final_loss": r.loss_history[-1],
        # the last STALL + 1 losses identical: every one of the last STALL steps was rejected
        "stalled": len(r.loss_history) > STALL
        and len(set(r.loss_history[-STALL - 1:])) == 1,
    }


# ------------------------------------------------------------------------------------------
# 1. Convergence maps
# ------------------------------------------------------------------------------------------

def start_grid(quick: bool):
    if quick:
        thetas, phis, n_off = np.array([10.0, 40.0]), np.array([30.0, 70.0]), 1
    else:
        thetas, phis, n_off = np.linspace(2.0, 60.0, 6), np.linspace(10.0, 150.0, 6), 5
    rng = np.random.default_rng(1)
    offsets = [np.zeros(3)]
    for k in range(1, n_off):  # magnitudes 0.1 .. 0.4, random directions (fixed seed)
        offsets.append(0.4 * k / (n_off - 1) * _unit(rng.normal(size=3)))
    return thetas, phis, offsets


def convergence_maps(quick: bool, max_steps: int, res: int, subdiv: int, solvers) -> dict:
    scene = tilted_wall(res, subdiv, light(TRUE["theta"], TRUE["phi"]))
    target = np.asarray(dl.render(scene))
    thetas, phis, offsets = start_grid(quick)
    free = "theta,phi,falloff,attenuation,position"
    out = {"thetas": thetas.tolist(), "phis": phis.tolist(),
           "offsets": [o.tolist() for o in offsets], "free": free, "max_steps": max_steps,
           "runs": {}}
    for solver in solvers:
        t0 = time.perf_counter()
        options = dl.FitOptions(solver=solver, max_steps=max_steps)
        runs = []
        for i, th in enumerate(thetas):
            for j, ph in enumerate(phis):
                if ph < th + 5.0:
                    continue  # masked: not a valid (or a degenerate) first guess
                for k, off in enumerate(offsets):
                    g = light(th, ph, START["falloff"], START["attenuation"],
                              position=np.array([0.0, -DIST, 0.0]) + off)
                    r = run_fit(target, scene, g, options, free)
                    r.update(i=i, j=j, k=k, start_theta=float(th), start_phi=float(ph),
                             offset=float(np.linalg.norm(off)))
                    r["success"] = bool(r["outcome"] == "fit" and r["status"] == "converged"
                                        and abs(r["theta"] - TRUE["theta"]) < TOL_SUCCESS
                                        and abs(r["phi"] - TRUE["phi"]) < TOL_SUCCESS)
                    runs.append(r)
        out["runs"][solver] = runs
        ok = sum(r["success"] for r in runs)
        print(f"  {solver}: {ok}/{len(runs)} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


SD_WRONG = 4.0  # issue 15: a parameter more than 4 reported sd off, not flagged, is wrong


def sd_off(r: dict) -> list[str]:
    """The parameters of a converged map fit more than SD_WRONG reported sd from the truth
    and not flagged undetermined (position: the true (0, -DIST, 0)), as 'name (z sd)'."""
    truth = {"theta_deg": TRUE["theta"], "phi_deg": TRUE["phi"], "falloff": TRUE["falloff"],
             "attenuation": TRUE["attenuation"], "position": (0.0, -DIST, 0.0)}
    fitted = {"theta_deg": r["theta"], "phi_deg": r["phi"], "falloff": r["falloff"],
              "attenuation": r["attenuation"], "position": r["position"]}
    flagged = {n.split(".")[-1] for n in r["undetermined"]}
    out = []
    for key, t in truth.items():
        sd, v = (r.get("std") or {}).get(key), fitted[key]
        if sd is None:
            continue
        for c, (tv, vv, sv) in enumerate(zip(np.atleast_1d(t), np.atleast_1d(v),
                                             np.atleast_1d(sd))):
            name = key if np.ndim(t) == 0 else f"{key}[{c}]"
            if sv is None or name in flagged or key in flagged or not sv > 0:
                continue
            z = abs(float(vv) - float(tv)) / float(sv)
            if z > SD_WRONG:
                out.append(f"{name} ({z:.1f} sd)")
    return out


def summarise_maps(maps: dict) -> dict:
    rows = {}
    for solver, runs in maps["runs"].items():
        fits = [r for r in runs if r["outcome"] == "fit"]
        conv_wrong = [r for r in fits if r["status"] == "converged" and not r["success"]]
        silent = [r for r in conv_wrong
                  if max(abs(r["theta"] - TRUE["theta"]), abs(r["phi"] - TRUE["phi"])) > TOL_SILENT
                  and not any(n.split(".")[-1] in ("theta_deg", "phi_deg")
                              for n in r["undetermined"])]
        off_sd = [(r, sd_off(r)) for r in fits if r["status"] == "converged"]
        off_sd = [(r, o) for r, o in off_sd if o]
        statuses: dict = {}
        for r in runs:
            key = r["status"] if r["outcome"] == "fit" else r["outcome"]
            statuses[key] = statuses.get(key, 0) + 1
        errors = sorted({r["error"] for r in runs if r["outcome"] != "fit"})
        by_off: dict = {}
        for r in runs:
            by_off.setdefault(round(r["offset"], 3), []).append(r["success"])
        rows[solver] = {
            "starts": len(runs), "success": sum(r["success"] for r in runs),
            "median_iterations": statistics.median([r["iterations"] for r in fits])
            if fits else None,
            "median_solve_s": statistics.median([r["solve_s"] for r in fits]) if fits else None,
            "median_iterations_success": statistics.median(
                [r["iterations"] for r in runs if r["success"]])
            if any(r["success"] for r in runs) else None,
            "statuses": statuses, "errors": errors,
            "converged_wrong": len(conv_wrong), "silent": len(silent),
            "sd_wrong": len(off_sd),
            "sd_wrong_examples": [{"start_theta": r["start_theta"], "start_phi": r["start_phi"],
                                   "offset": r["offset"], "success": r["success"], "off": o}
                                  for r, o in off_sd[:3]],
            "converged_wrong_stalled": sum(r["stalled"] for r in conv_wrong),
            "crash_starts": [(r["start_theta"], r["start_phi"], r["offset"]) for r in runs
                             if r["outcome"] == "crash"][:5],
            "silent_runs": [{k: r[k] for k in ("i", "j", "k", "start_theta", "start_phi",
                                               "offset")} for r in silent[:3]],
            "silent_examples": [{k: r[k] for k in ("start_theta", "start_phi", "offset", "theta",
                                                   "phi", "falloff", "undetermined", "r2",
                                                   "iterations", "stalled", "final_loss")}
                                for r in silent[:3]],
            "success_by_offset": {str(o): f"{sum(v)}/{len(v)}" for o, v in sorted(by_off.items())},
        }
    return rows


def plot_maps(maps: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    thetas, phis = np.asarray(maps["thetas"]), np.asarray(maps["phis"])
    solvers = list(maps["runs"])
    fig, axes = plt.subplots(1, len(solvers), figsize=(2.3 * len(solvers) + 0.8, 3.0),
                             squeeze=False)
    im = None
    for ax, solver in zip(axes[0], solvers):
        rate = np.full((len(thetas), len(phis)), np.nan)
        n = np.zeros_like(rate)
        for r in maps["runs"][solver]:
            i, j = r["i"], r["j"]
            rate[i, j] = (0.0 if np.isnan(rate[i, j]) else rate[i, j]) + r["success"]
            n[i, j] += 1
        rate = np.where(n > 0, rate / np.maximum(n, 1), np.nan)
        cmap = plt.get_cmap("viridis").with_extremes(bad="lightgrey")
        im = ax.imshow(np.ma.masked_invalid(rate), origin="lower", vmin=0, vmax=1,
                       cmap=cmap, aspect="auto")
        for i in range(len(thetas)):
            for j in range(len(phis)):
                if n[i, j]:
                    ax.text(j, i, f"{int(round(rate[i, j] * n[i, j]))}", ha="center",
                            va="center", fontsize=6,
                            color="w" if rate[i, j] < 0.5 else "k")
        ax.set_xticks(range(len(phis)), [f"{p:.0f}" for p in phis], fontsize=6)
        ax.set_yticks(range(len(thetas)), [f"{t:.0f}" for t in thetas], fontsize=6)
        ax.set_title(solver, fontsize=8)
        ax.set_xlabel("start phi (deg)", fontsize=7)
        # the truth (25, 50) in grid coordinates
        ax.plot(np.interp(TRUE["phi"], phis, np.arange(len(phis))),
                np.interp(TRUE["theta"], thetas, np.arange(len(thetas))), "r+", ms=6)
    axes[0][0].set_ylabel("start theta (deg)", fontsize=7)
    n_off = len(maps["offsets"])
    fig.suptitle(f"successful starts of {n_off} light positions per cell (grey: invalid start;"
                 f" + truth); max_steps {maps['max_steps']}", fontsize=7)
    fig.colorbar(im, ax=axes[0].tolist(), fraction=0.02, pad=0.01).ax.tick_params(labelsize=6)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# 2. Named failure cases
# ------------------------------------------------------------------------------------------

def failure_cases(res: int, subdiv: int, max_steps: int, names=None) -> list[dict]:
    n, tangent, up = frame(TILT)
    rng = np.random.default_rng(2)
    lm = dl.FitOptions(solver="lm", max_steps=max_steps)
    free = "theta,phi,falloff,attenuation"
    g_th, g_ph = 18.0, 58.0  # the usual first guess of the cone angles

    def spec(name, truth, guess, *, subdiv_=subdiv, target=None, levels=None,
             free_=free, note=""):
        return dict(name=name, truth=truth, guess=guess, subdiv=subdiv_, target=target,
                    levels=levels, free=free_, note=note)

    def tl(**kw):
        return light(TRUE["theta"], TRUE["phi"], **kw)

    specs = []
    # (a) narrow spot between the vertices of a coarse mesh: centred on a cell of an 8x8 wall
    cell = 3.0 / 8
    at = 0.5 * cell * tangent + 0.5 * cell * up
    narrow = aimed(3.0, 6.0, at)
    specs.append(spec("narrow spot (phi 6) between vertices, 8x8 mesh, target vertex-shaded",
                      narrow, aimed(4.0, 10.0, at, falloff=1.0, attenuation=START["attenuation"]),
                      subdiv_=8, note="the target is rendered by the same coarse mesh"))
    specs.append(spec("narrow spot (phi 6) between vertices, 8x8 mesh, target pixel-shaded",
                      narrow, aimed(g_th, g_ph, at, **START), subdiv_=8, target="pixel",
                      note="photo-like target (per-pixel), fitted with vertex shading from "
                      "the usual wide guess"))
    specs.append(spec("theta close to phi (49.5 / 50)",
                      light(49.5, 50.0), light(40.0, 58.0, *START.values())))
    specs.append(spec("falloff near 0 (0.05)", tl(falloff=0.05),
                      light(g_th, g_ph, *START.values())))
    specs.append(spec("falloff very large (30)", tl(falloff=30.0),
                      light(g_th, g_ph, *START.values())))
    specs.append(spec("half the lit pixels clipped, 8-bit", tl(),
                      light(g_th, g_ph, *START.values()), target="clip", levels=EIGHT_BIT))
    specs.append(spec("heavy noise (20%), 8-bit", tl(), light(g_th, g_ph, *START.values()),
                      target="noise", levels=EIGHT_BIT))
    out_at = 1.0 * up  # the view's top edge is at z ~ 1.08: about half the spot is outside
    specs.append(spec("spot partly outside the view", aimed(25.0, 50.0, out_at),
                      aimed(g_th, g_ph, out_at, **START)))
    graze = math.radians(5.0)  # 5 degrees above the wall plane, aimed at the wall centre
    gd = math.cos(graze) * tangent - math.sin(graze) * n
    specs.append(spec("grazing light (5 deg above the wall plane)", aimed(25.0, 50.0, 0 * up, gd),
                      aimed(g_th, g_ph, 0 * up, gd, **START)))
    rot = math.radians(40.0)  # the first guess's direction turned 40 degrees about z
    wd = (math.sin(rot), math.cos(rot), 0.0)
    specs.append(spec("wrong initial direction (40 deg off)", tl(),
                      light(g_th, g_ph, *START.values(), direction=wd),
                      free_=free + ",direction"))
    if names is not None:
        specs = [s for s in specs if any(s["name"].startswith(k) for k in names)]

    rows = []
    for s in specs:
        t0 = time.perf_counter()
        scene = tilted_wall(res, s["subdiv"], s["truth"])
        if s["target"] == "pixel":
            clean = np.asarray(dl.render(scene, shading="pixel"))
        else:
            clean = np.asarray(dl.render(scene))
        target = clean
        if s["target"] == "clip":
            lit = clean.max(-1)
            lit = lit[lit > 0.02 * lit.max()]
            gain = 1.0 / float(np.median(lit))  # half the lit pixels at or above 1
            target = photo(clean * gain, rng, 0.0)
            s["gain"] = gain
        elif s["target"] == "noise":
            target = photo(clean, rng, 0.20)
        options = lm.replace(levels=s["levels"])
        r = run_fit(target, scene, s["guess"], options, s["free"])
        tr = s["truth"]
        row = {"name": s["name"], "note": s["note"], "free": s["free"], "gain": s.get("gain"),
               "true": {"theta": math.degrees(float(tr.theta)), "phi": math.degrees(float(tr.phi)),
                        "falloff": float(tr.falloff),
                        "direction": [float(x) for x in np.asarray(tr.direction)]},
               **r}
        row["verdict"] = verdict(row)
        row["case_s"] = time.perf_counter() - t0
        rows.append(row)
        PROBLEMS[s["name"]] = (target, scene, s["guess"], s["truth"], options, s["free"])
        print(f"  {s['name']}: {row['verdict']} ({row.get('status', row['outcome'])})",
              flush=True)
    return rows


def verdict(row: dict) -> str:
    """ok / loud / silent. Loud: raised, crashed, not converged, or the wrong parameter is
    flagged undetermined. Silent: converged and unflagged but > 1 degree wrong."""
    if row["outcome"] == "raised":
        return "loud (raised)"
    if row["outcome"] == "crash":
        return "loud (crash)"
    t = row["true"]
    errs = {"theta_deg": row["theta"] - t["theta"], "phi_deg": row["phi"] - t["phi"],
            "direction": _angle(row["direction"], t["direction"])}
    row["errors"] = errs
    row["falloff_rel_err"] = row["falloff"] / t["falloff"] - 1.0
    wrong = [k for k, v in errs.items() if abs(v) > TOL_SILENT]
    flagged = {param_name(u) for u in row["undetermined"]}
    if row["status"] != "converged":
        return f"loud ({row['status']})"
    if not wrong:
        return "ok" if not flagged else "ok (flags: " + ", ".join(sorted(flagged)) + ")"
    unflagged = [k for k in wrong if k not in flagged]
    if not unflagged:
        return "loud (flagged " + ", ".join(wrong) + ")"
    return "SILENT (" + ", ".join(unflagged) + " wrong, unflagged)"


# ------------------------------------------------------------------------------------------
# 3. Diagnosis of the silent (and unexplained loud) failures
# ------------------------------------------------------------------------------------------

def _truth_guess(truth: dl.SpotLight, attenuation=None) -> dl.SpotLight:
    return dl.SpotLight(tuple(np.asarray(truth.position, float)),
                        tuple(np.asarray(truth.direction, float)), theta=float(truth.theta),
                        phi=float(truth.phi), falloff=float(truth.falloff),
                        attenuation=tuple(np.asarray(
                            truth.attenuation if attenuation is None else attenuation, float)))


def diagnosis(maps: dict, summary: dict, cases: list[dict], res: int, subdiv: int) -> list[dict]:
    """Refit each silent map failure and each wrong failure case (i) from the same start with
    difflight's ftol stop switched off (ftol=0) and (ii) from the truth: is it the stopping
    rule, a local minimum, or the estimator?"""
    out = []
    scene = tilted_wall(res, subdiv, light(TRUE["theta"], TRUE["phi"]))
    target = np.asarray(dl.render(scene))
    thetas, phis, offsets = start_grid(False) if len(maps["offsets"]) > 1 else start_grid(True)
    for solver, s in summary.items():
        for x, ex in zip(s["silent_runs"], s["silent_examples"]):
            g = light(thetas[x["i"]], phis[x["j"]], START["falloff"], START["attenuation"],
                      position=np.array([0.0, -DIST, 0.0]) + offsets[x["k"]])
            options = dl.FitOptions(solver=solver, max_steps=maps["max_steps"], ftol=0.0)
            r = run_fit(target, scene, g, options, maps["free"])
            out.append({"what": f"map {solver}: start theta {x['start_theta']:.1f}, phi "
                                f"{x['start_phi']:.1f}, offset {x['offset']:.1f}",
                        "before": ex, "variant": "same start, ftol stop off", **r})
    for c in cases:
        wrong = c["outcome"] == "fit" and c["verdict"] != "ok" and not c["verdict"].startswith(
            "ok (")
        if not wrong:
            continue
        target_c, scene_c, guess, truth, options, free = PROBLEMS[c["name"]]
        r = run_fit(target_c, scene_c, guess, options.replace(ftol=0.0), free)
        out.append({"what": c["name"], "before": c, "variant": "same start, ftol stop off", **r})
        att = None
        if c["name"].startswith("half the lit"):  # the exposure gain goes into attenuation
            att = np.asarray(truth.attenuation) / c["gain"]
        r = run_fit(target_c, scene_c, _truth_guess(truth, att), options, free)
        out.append({"what": c["name"], "before": c, "variant": "start at the truth", **r})
    for d in out:
        print(f"  {d['what']} / {d['variant']}: {d.get('status', d['outcome'])}", flush=True)
    return out


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------

def _trim(text: str, n: int = 110) -> str:
    text = text.replace("|", "/")
    return text if len(text) <= n else text[: n - 3] + "..."


def _names(undetermined) -> str:
    return ", ".join(u.replace("light0.", "") for u in undetermined) or "none"


def _fmt(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def write_report(report: dict, out_dir: str, cmd: str, wall_s: float) -> str:
    maps, summary, cases = report["maps"], report["summary"], report["cases"]
    n_cells = len(maps["thetas"]) * len(maps["phis"])
    lines = [
        f"# E3 stability: where methods fail ({report['machine']})", "",
        f"Command: `{cmd}` ({wall_s / 60:.1f} min wall on this shared machine).", "",
        "## 1. Convergence maps", "",
        f"Target: {report['resolution']}x{report['resolution']}, d3d9, vertex shading, wall of "
        f"{report['subdivisions']}x{report['subdivisions']} cells turned {TILT:.0f} deg, light "
        f"{DIST} in front; true theta 25, phi 50 deg, falloff 1.3, attenuation (0.3, 0.2, 1). "
        f"Free: `{maps['free']}` (direction held at the truth). Starts: theta in "
        f"{[round(x, 1) for x in maps['thetas']]} x phi in {[round(x, 1) for x in maps['phis']]}"
        f" deg ({n_cells} cells; cells with phi < theta + 5 masked), falloff 1, attenuation "
        f"(0.5, 0.1, 0.5), and {len(maps['offsets'])} light positions per cell (offsets of "
        f"{', '.join(f'{np.linalg.norm(o):.1f}' for o in maps['offsets'])} units in fixed "
        f"random directions). max_steps = {maps['max_steps']} for every solver, default "
        "tolerances. Success: status `converged` and |theta err|, |phi err| < 0.1 deg. "
        "Medians of iterations and solve time are over all starts that returned a result "
        "(solve time after compilation). *Converged wrong* = status converged but not a "
        "success; *silent* = of those, > 1 deg off with theta/phi not flagged undetermined. "
        f"*> {SD_WRONG:g} sd off* = converged (success or not) with a parameter (theta, phi, "
        "falloff, an attenuation or position component) more than 4 reported sd from the "
        "truth and not flagged undetermined: issue 15's other kind of wrong answer.",
        "", "![maps](stability-maps.png)", "",
        "| solver | success | success rate | median iterations | median iterations (successes)"
        " | median solve (s) | converged wrong (of which stalled) | silent "
        f"| > {SD_WRONG:g} sd off | outcomes | success by offset |",
        "|---|---|---|---|---|---|---|---|---|---|---|"]
    for solver, s in summary.items():
        outc = ", ".join(f"{k} {v}" for k, v in sorted(s["statuses"].items()))
        offs = ", ".join(f"{k}: {v}" for k, v in s["success_by_offset"].items())
        lines.append(
            f"| {solver} | {s['success']}/{s['starts']} | {100 * s['success'] / s['starts']:.0f}%"
            f" | {_fmt(s['median_iterations'], '{:.0f}')} | "
            f"{_fmt(s['median_iterations_success'], '{:.0f}')} | "
            f"{_fmt(s['median_solve_s'], '{:.3f}')} | {s['converged_wrong']} "
            f"({s['converged_wrong_stalled']} stalled) | {s['silent']} | {s['sd_wrong']} | "
            f"{outc} | {offs} |")
    errs = [(solver, e) for solver, s in summary.items() for e in s["errors"]]
    if errs:
        lines += ["", "Exceptions (not results) raised by `dl.fit`:"]
        lines += [f"- {solver}: `{_trim(e, 200)}`" for solver, e in errs]
        for solver, s in summary.items():
            if s["crash_starts"]:
                lines.append(f"- {solver} crash starts (theta, phi, offset; up to 5): " + "; ".join(
                    f"({a:.1f}, {b:.1f}, {c:.1f})" for a, b, c in s["crash_starts"]))
    off = [(solver, x) for solver, s in summary.items() for x in s["sd_wrong_examples"]]
    if off:
        lines += ["", f"Converged fits more than {SD_WRONG:g} sd off, unflagged (up to 3 per "
                  "solver):"]
        lines += [f"- {solver}: start theta {x['start_theta']:.1f}, phi {x['start_phi']:.1f}"
                  f", offset {x['offset']:.1f} (success {x['success']}): "
                  + ", ".join(x["off"]) for solver, x in off]
    sil = [(solver, x) for solver, s in summary.items() for x in s["silent_examples"]]
    if sil:
        lines += ["", "Silent failures in the maps (up to 3 per solver):"]
        for solver, x in sil:
            lines.append(f"- {solver}: start theta {x['start_theta']:.1f}, phi "
                         f"{x['start_phi']:.1f}, offset {x['offset']:.1f} -> converged at "
                         f"theta {x['theta']:.3f}, phi {x['phi']:.3f}, falloff "
                         f"{x['falloff']:.3f}, R^2 {_fmt(x['r2'], '{:.4f}')}, "
                         f"{x['iterations']} iterations, stalled {x['stalled']}, undetermined: "
                         f"{', '.join(x['undetermined']) or 'none'}")
    lines += ["", "## 2. Named failure cases (solver lm, max_steps "
              f"{report['case_max_steps']})", "",
              "Loud: raised a ValueError, crashed, a status other than `converged`, or the "
              "wrong parameter flagged undetermined. SILENT: `converged`, the wrong parameter "
              "not flagged, > 1 deg off. Guess: theta 18, phi 58, falloff 1, attenuation "
              "(0.5, 0.1, 0.5) at the true position and direction unless stated; free: "
              "theta, phi, falloff, attenuation (+ direction in the last case). "
              "theta/phi err in deg, `std` the reported standard deviation.", "",
              "| case | true theta / phi / falloff | fitted theta / phi / falloff | theta err "
              "(std) | phi err (std) | status | what the fitter reports | undetermined | "
              "verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        t = c["true"]
        truth = f"{t['theta']:.1f} / {t['phi']:.1f} / {t['falloff']:.2f}"
        if c["outcome"] != "fit":
            lines.append(f"| {c['name']} | {truth} | - | - | - | {c['outcome']} | "
                         f"`{_trim(c['error'], 160)}` | - | {c['verdict']} |")
            continue
        std = c["std"] or {}

        def e(key, val):
            s = std.get(key)
            return f"{val:+.3f} ({'undet.' if s is None else f'{s:.3f}'})"

        fitted = f"{c['theta']:.2f} / {c['phi']:.2f} / {c['falloff']:.3g}"
        und = ", ".join(u.replace("light0.", "") for u in c["undetermined"]) or "none"
        extra = ""
        if "direction" in c["free"]:
            extra = f"; direction err {c['errors']['direction']:.2f} deg"
        said = c["message"][len(c["status_message"]):].lstrip("; ")
        said = c["status_message"] if c["status"] != "converged" else (said or "-")
        lines.append(f"| {c['name']} | {truth} | {fitted}{extra} | "
                     f"{e('theta_deg', c['theta'] - t['theta'])} | "
                     f"{e('phi_deg', c['phi'] - t['phi'])} | {c['status']} | "
                     f"{_trim(said)} | {und} | {c['verdict']} |")
    notes = [c for c in cases if c["note"]]
    if notes:
        lines += [""] + [f"- {c['name']}: {c['note']}." for c in notes]
    diag = report.get("diagnosis") or []
    if diag:
        lines += ["", "## 3. Diagnosis: the same fits with the ftol stop off, and from the truth",
                  "", "difflight stops when the loss fell by less than ftol over the last "
                  f"{STALL} steps; a run of {STALL} rejected LM steps (loss unchanged) also "
                  "meets that test. *stalled* = the last "
                  f"{STALL} steps left the loss unchanged. Here `ftol=0` switches the test off.",
                  "Final losses of runs whose second (censored) stage estimated a different "
                  "noise level are not comparable.",
                  "", "| failure | before: status, it, theta / phi, stalled | rerun | status | "
                  "iterations | theta / phi / falloff | undetermined | final loss (before -> "
                  "rerun) |", "|---|---|---|---|---|---|---|---|"]
        for d in diag:
            b = d["before"]
            bl = b.get("final_loss")
            before = (f"{b.get('status', 'converged')}, {b.get('iterations')}, "
                      f"{b['theta']:.2f} / {b['phi']:.2f}, {b.get('stalled')}")
            if d["outcome"] != "fit":
                lines.append(f"| {d['what']} | {before} | {d['variant']} | {d['outcome']} | - | "
                             f"`{_trim(d['error'])}` | - | - |")
                continue
            lines.append(f"| {d['what']} | {before} | {d['variant']} | {d['status']} | "
                         f"{d['iterations']} | {d['theta']:.3f} / {d['phi']:.3f} / "
                         f"{d['falloff']:.3g} | {_names(d['undetermined'])} | "
                         f"{_fmt(bl, '{:.4g}')} -> {d['final_loss']:.4g} |")
    lines += ["", "## Findings", ""] + report.get("findings", ["(see the tables)"])
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out_dir, "stability.md"), "w") as f:
        f.write(text)
    return text


def findings(summary: dict, cases: list[dict], diag=()) -> list[str]:
    """Findings computed from the numbers (no hand-written claims about the run)."""
    out = []
    best = max(summary, key=lambda s: summary[s]["success"] / summary[s]["starts"])
    out.append("- Success rates: " + ", ".join(
        f"{s} {100 * v['success'] / v['starts']:.0f}%" for s, v in summary.items())
        + f"; best: {best}.")
    for s, v in summary.items():
        if v["errors"]:
            n = v["statuses"].get("crash", 0) + v["statuses"].get("raised", 0)
            out.append(f"- {s}: {n} of {v['starts']} starts ended in an exception instead of a "
                       f"status: `{_trim(v['errors'][0], 160)}`.")
    for s, v in summary.items():
        if v["converged_wrong"]:
            out.append(f"- {s}: {v['converged_wrong']} starts reported `converged` at a wrong "
                       f"point (> 0.1 deg off); {v['converged_wrong_stalled']} of them stopped "
                       f"after {STALL} steps that left the loss unchanged (rejected steps).")
    sil_m = {s: v["silent"] for s, v in summary.items() if v["silent"]}
    out.append("- Silent failures in the maps (converged, > 1 deg off, theta/phi not flagged): "
               + (", ".join(f"{s} {n}" for s, n in sil_m.items()) if sil_m else "none") + ".")
    sd_m = {s: v["sd_wrong"] for s, v in summary.items() if v["sd_wrong"]}
    out.append(f"- Converged map fits more than {SD_WRONG:g} sd off, unflagged: "
               + (", ".join(f"{s} {n}" for s, n in sd_m.items()) if sd_m else "none") + ".")
    reruns = [d for d in diag if d["variant"] == "same start, ftol stop off"
              and d["what"].startswith("map ")]
    if reruns:
        fixed = [d for d in reruns if d["outcome"] == "fit" and d["status"] == "converged"
                 and abs(d["theta"] - TRUE["theta"]) < TOL_SUCCESS
                 and abs(d["phi"] - TRUE["phi"]) < TOL_SUCCESS]
        out.append(f"- With the ftol stop off, {len(fixed)} of {len(reruns)} silent map "
                   "failures rerun from the same start reach the truth (within 0.1 deg): "
                   "those were stopped early by the stopping rule; the rest sit at a real "
                   "stationary point (often a cone angle or falloff at a bound).")
    for d in diag:
        if d["variant"] != "start at the truth" or d["outcome"] != "fit":
            continue
        b = d["before"]
        if b.get("final_loss") is None:
            continue
        same = max(abs(d["theta"] - b["theta"]), abs(d["phi"] - b["phi"])) < TOL_SILENT
        near = max(abs(d["theta"] - b["true"]["theta"]),
                   abs(d["phi"] - b["true"]["phi"])) < TOL_SILENT
        why = ("it goes back to the same wrong point: the objective's minimum is there (the "
               "estimator with these data), not an optimizer failure" if same else
               "it stays near the truth: the fit from the guess stopped at a worse point "
               "(optimizer/stopping rule)" if near else
               "it ends at yet another point: the data leave the angles loosely determined")
        out.append(f"- {d['what']}: refit from the truth ends at theta {d['theta']:.2f}, phi "
                   f"{d['phi']:.2f} ({d['status']}; undetermined: "
                   f"{', '.join(u.replace('light0.', '') for u in d['undetermined']) or 'none'})"
                   f"; {why}.")
    silent = [c for c in cases if c["verdict"].startswith("SILENT")]
    loud = [c for c in cases if c["verdict"].startswith("loud")]
    out.append(f"- Failure cases: {len(loud)} loud, {len(silent)} silent, "
               f"{len(cases) - len(loud) - len(silent)} fitted correctly (within 1 deg).")
    for c in silent:
        t = c["true"]
        out.append(f"- SILENT: {c['name']}: truth theta {t['theta']:.2f}, phi {t['phi']:.2f}, "
                   f"falloff {t['falloff']:.3g}; reported `converged`, theta {c['theta']:.3f}, "
                   f"phi {c['phi']:.3f}, falloff {c['falloff']:.4g}, undetermined: "
                   f"{', '.join(c['undetermined']) or 'none'}.")
    return out


def compact(report: dict) -> dict:
    """The JSON without the per-start messages of the maps (they repeat the status)."""
    maps = dict(report["maps"])
    maps["runs"] = {solver: [{k: v for k, v in r.items()
                              if k not in ("message", "status_message", "unidentified", "std")}
                             for r in runs] for solver, runs in maps["runs"].items()}
    return dict(report, maps=maps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny grid, 2 solvers, 2 cases")
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--out-dir", default=RESULTS)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    res, subdiv = (48, 16) if args.quick else (96, 32)
    solvers = ("lm", "gn") if args.quick else SOLVERS
    report: dict = {"machine": f"{machine()}, "
                               f"{'float64' if jax.config.jax_enable_x64 else 'float32'}",
                    "resolution": res, "subdivisions": subdiv,
                    "case_max_steps": args.max_steps}
    print("1: convergence maps", flush=True)
    maps = convergence_maps(args.quick, args.max_steps, res, subdiv, solvers)
    report["maps"] = maps
    report["summary"] = summarise_maps(maps)
    print("2: failure cases", flush=True)
    names = ("narrow spot (phi 6) between vertices, 8x8 mesh, target pixel", "theta close") \
        if args.quick else None
    report["cases"] = failure_cases(res, subdiv, args.max_steps, names)
    print("3: diagnosis", flush=True)
    report["diagnosis"] = diagnosis(maps, report["summary"], report["cases"], res, subdiv)
    report["findings"] = findings(report["summary"], report["cases"], report["diagnosis"])
    os.makedirs(args.out_dir, exist_ok=True)
    plot_maps(maps, os.path.join(args.out_dir, "stability-maps.png"))
    cmd = "python experiments/stability.py" + (" --quick" if args.quick else "")
    wall = time.perf_counter() - t_start
    report["wall_s"] = wall
    text = write_report(report, args.out_dir, cmd, wall)
    with open(os.path.join(args.out_dir, "stability.json"), "w") as f:
        json.dump(compact(report), f, default=float)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
