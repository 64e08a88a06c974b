"""Goodness of fit against the target's own noise (``FitResult.goodness``, issue 15): does it
separate right fits from wrong ones on targets difflight did not render?

Targets: the Blender Cycles and Mitsuba 3 renders of ``data/blender`` and ``data/mitsuba``
(linear EXR, nearly noise-free) and 8-bit sRGB PNG versions of them with Gaussian noise of
1% of the peak added in linear (a few draws), fitted from the rough first guess
(``experiments/bench_realistic.py``: the scenes' own for Blender, theta 20 / phi 80 for
Mitsuba) with the default options. Then deliberately wrong fits, started from the right
fit's light with one thing held wrong: theta at the transform floor (its smallest value,
0.16 degrees), phi 5 degrees wider than the best D3D9 answer, the position 5 cm off to the
side. The right answer is the D3D9 spot closest to the image (``image_space_equivalent``,
numpy least squares over the pixels, independent of difflight); a default fit is "right" with
phi within 1 and theta within 2 degrees of it, as in ``bench_realistic``; the deliberately
wrong fits are wrong whatever their angles.

Each row: the fit's status, theta / phi error, R^2, the noise estimate and the goodness
numbers (chi2_red, autocorrelation, blob fraction), and for comparison chi2_red against the
first estimate tried (2x2 difference, one sd in code values for the whole image, mapped to
linear per pixel).

    python experiments/goodness_check.py [--quick] [--draws 3] [--out-dir experiments/results]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np
from bench_realistic import DATA, _guess_light, realistic_targets
from common import RESULTS, machine, write_text

import difflight as dl
from difflight import estimate_noise, goodness

# the theta transform's smallest value: cos(theta/2) <= 1 - 1e-6 (difflight._params._C_TOP)
THETA_FLOOR_DEG = math.degrees(2 * math.acos(1.0 - 1e-6))
NOISE = 0.01  # Gaussian, in linear, times the target's peak
PHI_OFF_DEG = 5.0
POSITION_OFF = 0.05  # scene units (metres): 5 cm along the wall's horizontal axis


def _noisy_png(exr: np.ndarray, path: str, rng: np.random.Generator) -> None:
    noisy = exr + rng.normal(0.0, NOISE * float(exr.max()), exr.shape)
    dl.write_image(path, np.clip(noisy, 0.0, 1.0).astype(np.float32), bit_depth=8)


def _replace(light, **kw):
    vals = dict(position=light.position, direction=light.direction, diffuse=light.diffuse,
                theta=light.theta, phi=light.phi, falloff=light.falloff,
                attenuation=light.attenuation)
    vals.update(kw)
    return dl.SpotLight(**vals)


def _row(tg: dict, target: str, encoding: str, fit_kind: str, res: dl.FitResult) -> dict:
    lt = res.lights[0]
    th, ph = math.degrees(float(lt.theta)), math.degrees(float(lt.phi))
    best = tg["best"]
    g = res.goodness
    held = res.identifiability.held
    code = goodness(res.images, res.targets, res.identifiability.rank,
                    noise=[estimate_noise(t.image, t.mask, t.censored, model="code",
                                          highpass="2x2") for t in res.targets])
    t0 = time.process_time()
    for _ in range(5):
        goodness(res.images, res.targets, res.identifiability.rank)
    cost = (time.process_time() - t0) / 5
    # a held parameter is wrong by construction, whatever the angles
    right = (fit_kind == "default" and abs(ph - best["phi_deg"]) <= 1.0
             and abs(th - best["theta_deg"]) <= 2.0)
    return dict(target=tg["name"], file=target, encoding=encoding, fit=fit_kind,
                status=res.status.value, dtheta=th - best["theta_deg"],
                dphi=ph - best["phi_deg"], right=right,
                r2=res.metrics.r2 if res.metrics else math.nan,
                noise_sd=g.noise_sd[0] if g else math.nan,
                floor=g.floor_fraction[0] if g else math.nan,
                chi2=g.chi2_red if g else math.nan, autocorr=g.autocorr if g else math.nan,
                blob=g.blob_fraction if g else math.nan, chi2_code=code.chi2_red,
                chi2_model=g.chi2_model if g else math.nan,
                held=max(held.values()) if held else math.nan,
                held_over=bool(res.identifiability.held_above),
                held_top=max(held, key=held.get).split(".")[-1] if held else "",
                by_held=res.message.startswith("the solver met its tolerance, but"),
                goodness_s=cost, pixels=int(res.targets[0].mask.sum()))


def _fits(tg: dict, path: str, encoding: str, label: str, wrong: bool) -> list[dict]:
    """The default fit of ``path``, then (``wrong``) the three deliberately wrong ones."""
    scene = dl.load_scene(os.path.join(DATA, tg["dir"], tg["name"] + ".toml"))
    first = [_guess_light(scene, tg["guess"])]
    res = dl.fit(path, scene, lights=first)
    rows = [_row(tg, label, encoding, "default", res)]
    rows[0]["x_default"] = 1.0
    if not wrong:
        return rows
    lt, best = res.lights[0], tg["best"]
    opts = dl.FitOptions(init="scene")
    side = np.cross(np.asarray(lt.direction, np.float64), [0.0, 0.0, 1.0])
    side = side / max(np.linalg.norm(side), 1e-12)
    cases = [
        ("theta held at floor", _replace(lt, theta=math.radians(THETA_FLOOR_DEG)),
         "phi,falloff,attenuation"),
        (f"phi held +{PHI_OFF_DEG:g}", _replace(lt, phi=math.radians(best["phi_deg"]
                                                                  + PHI_OFF_DEG)),
         "theta,falloff,attenuation"),
        (f"position held {100 * POSITION_OFF:g} cm off",
         _replace(lt, position=np.asarray(lt.position) + POSITION_OFF * side),
         "theta,phi,falloff,attenuation"),
    ]
    for kind, light, free in cases:
        rows.append(_row(tg, label, encoding, kind, dl.fit(path, scene, opts, lights=[light],
                                                           free=free)))
        rows[-1]["x_default"] = rows[-1]["chi2"] / rows[0]["chi2"]
    return rows


def _fmt(x: float, spec: str) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def table(rows: list[dict]) -> list[str]:
    out = ["| target | file | encoding | fit | status | theta err | phi err | right | R^2 | "
           "noise sd | at floor | chi2_red | x default | autocorr | blob | "
           "chi2_red (2x2, code sd) | held: top group, score |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['target']} | {r['file']} | {r['encoding']} | {r['fit']} | "
                   f"{r['status']} | {r['dtheta']:+.2f} | {r['dphi']:+.2f} | "
                   f"{'yes' if r['right'] else 'NO'} | {r['r2']:.4f} | "
                   f"{_fmt(r['noise_sd'], '.3g')} | {_fmt(r['floor'], '.2f')} | "
                   f"{_fmt(r['chi2'], '.3g')} | {_fmt(r.get('x_default'), '.2g')} | "
                   f"{_fmt(r['autocorr'], '.2f')} | "
                   f"{_fmt(r['blob'], '.3f')} | {_fmt(r['chi2_code'], '.3g')} | "
                   f"{r['held_top']} {_fmt(r['held'], '.2g')} |")
    return out


def separation(rows: list[dict]) -> list[str]:
    """Per encoding, the ranges of each number on right and wrong fits, and the misses and
    false alarms of a few candidate thresholds."""
    out = ["", "### What the fits end with (the default check: a fit inconsistent with the "
           "image is solved again and ends local_minimum or model_mismatch)", "",
           "| encoding | right fits not ending `converged` (false alarms) | wrong fits ending "
           "`converged` (misses) | wrong fits' chi2_model, min / median / max |",
           "|---|---|---|---|"]
    for enc in dict.fromkeys(r["encoding"] for r in rows):
        ok = [r for r in rows if r["encoding"] == enc and r["right"]]
        bad = [r for r in rows if r["encoding"] == enc and not r["right"]]
        cm = np.array([r["chi2_model"] for r in bad], float)
        out.append(f"| {enc} | {sum(r['status'] != 'converged' for r in ok)} of {len(ok)} | "
                   f"{sum(r['status'] == 'converged' for r in bad)} of {len(bad)} | "
                   + (f"{np.min(cm):.3g} / {np.median(cm):.3g} / {np.max(cm):.3g} |"
                      if cm.size else "- |"))
    for enc in dict.fromkeys(r["encoding"] for r in rows):
        sub = [r for r in rows if r["encoding"] == enc
               and (r["status"] == "converged" or r["by_held"])]
        ok = [r for r in sub if r["right"]]
        bad = [r for r in sub if not r["right"]]
        out += ["", f"### {enc}: {len(ok)} right and {len(bad)} wrong fits whose solve "
                "converged", ""]
        out += ["| number | right fits: min / median / max | wrong fits: min / median / max |",
                "|---|---|---|"]
        for key in ("chi2", "autocorr", "blob", "chi2_code", "r2", "held"):
            def rng(rs, k=key):
                v = np.array([r[k] for r in rs], float)
                return ("-" if not v.size else
                        f"{np.min(v):.3g} / {np.median(v):.3g} / {np.max(v):.3g}")
            out.append(f"| {key} | {rng(ok)} | {rng(bad)} |")
        out += ["", "| flag when | false alarms (right fits flagged) | misses (wrong fits "
                "not flagged) |", "|---|---|---|"]
        for label, test in _RULES:
            fa = sum(bool(test(r)) for r in ok)
            miss = sum(not test(r) for r in bad)
            out.append(f"| {label} | {fa} of {len(ok)} | {miss} of {len(bad)} |")
    return out


_RULES = [
    ("chi2_red > 1.5", lambda r: r["chi2"] > 1.5),
    ("chi2_red > 2", lambda r: r["chi2"] > 2.0),
    ("chi2_red > 3", lambda r: r["chi2"] > 3.0),
    ("autocorr > 0.3", lambda r: r["autocorr"] > 0.3),
    ("autocorr > 0.5", lambda r: r["autocorr"] > 0.5),
    ("autocorr > 0.6", lambda r: r["autocorr"] > 0.6),
    ("blob > 0.1", lambda r: r["blob"] > 0.1),
    ("blob > 0.25", lambda r: r["blob"] > 0.25),
    ("chi2_red > 2 and autocorr > 0.5", lambda r: r["chi2"] > 2.0 and r["autocorr"] > 0.5),
    ("chi2_red > 3 or autocorr > 0.6", lambda r: r["chi2"] > 3.0 or r["autocorr"] > 0.6),
    ("held above its line (0.3 direction, else 0.07, position unscored; difflight._held)",
     lambda r: r["held_over"]),
]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one target, one noise draw")
    p.add_argument("--draws", type=int, default=3, help="noise draws per target (PNG)")
    p.add_argument("--out-dir", default=RESULTS)
    args = p.parse_args(argv)
    dl.enable_persistent_cache()
    targets = realistic_targets(args.quick)
    draws = 1 if args.quick else args.draws
    rng = np.random.default_rng(15)
    rows: list[dict] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for tg in targets:
            exr = os.path.join(DATA, tg["dir"], tg["name"] + ".exr")
            rows += _fits(tg, exr, "linear EXR", "exr", wrong=True)
            image = dl.read_image(exr)
            for k in range(draws):
                png = os.path.join(tmp, f"{tg['name']}-{k}.png")
                _noisy_png(image, png, rng)
                rows += _fits(tg, png, "8-bit sRGB, 1% noise", f"png draw {k}", wrong=k == 0)
            print(f"{tg['name']}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    wall = time.perf_counter() - t0
    md = ["# Goodness of fit against the target's own noise", "",
          f"Machine: {machine()}. Command: `python experiments/goodness_check.py"
          f"{' --quick' if args.quick else ''}`; {wall:.0f} s.", "",
          __doc__.split("\n\n")[1].replace("\n", " "), "",
          "Columns: theta/phi err = fitted minus the best D3D9 answer (degrees); noise sd = "
          "median over the fitted channels (linear); at floor = share of them at the "
          "quantisation/rounding floor; chi2_red, autocorr, blob = `FitResult.goodness` "
          "(`chi2_red`, `autocorr`, `blob_fraction`); chi2_red (2x2, code sd) = chi2_red "
          "against the 2x2 difference's one sd in code values; x default = chi2_red over "
          "that of the default fit of the same file; held = the held group of parameters "
          "whose setting free would lower chi2_model most, to first order, and by how much "
          "per degree of freedom (`identifiability.held`; above 0.3 for the direction, "
          "0.07 for the rest (the position is not scored), a converged fit ends "
          "model_mismatch).", ""]
    md += table(rows)
    md += ["", "## Separation (fits whose solve converged: `converged`, or `model_mismatch` "
           "from the held check)"] + separation(rows)
    for n_px in sorted({r["pixels"] for r in rows}):
        cost = [r["goodness_s"] for r in rows if r["pixels"] == n_px]
        md += ["", f"Cost of `goodness` (noise estimate included; CPU time, median of "
               f"{len(cost)} fits) at {n_px} fitted pixels: {np.median(cost) * 1e3:.1f} ms."]
    text = "\n".join(md) + "\n"
    print(text)
    write_text(args.out_dir, "goodness-check.md", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
