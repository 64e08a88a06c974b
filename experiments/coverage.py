"""Coverage of the reported uncertainties (issue 15): how often does the truth lie within 1
and 2 reported standard deviations of the fit, on targets difflight did not render?

Targets (each independent of difflight's renderer):

* ``numpy``: issue 11's oblique wall (``experiments/exact_photo.py``): a float64 numpy
  evaluation of the D3D9 formula at the wall points of 4 x 4 sub-pixel rays per pixel.
  Truth: theta 30, phi 50, falloff 1.5, attenuation (0.3, 0.4, 0.5), light colour known;
  fitted per pixel (``shading="pixel"``) with theta, phi, falloff and attenuation free from
  the rough guess theta 20, phi 60, falloff 1, attenuation (1, 0, 0).
* ``mitsuba``: Mitsuba 3's spot on the oblique wall (``data/mitsuba/spot_oblique``), and
  ``cycles``: Blender Cycles' (``data/blender/cycles_oblique``), fitted with the default
  options from the rough guess of ``experiments/bench_realistic.py``. Their truth is the
  D3D9 light closest to the render with the fit's free set (``image_space_equivalent`` with
  the attenuation free, numpy least squares over the pixels of the renderer's own spot
  profile, independent of difflight): theta, phi and falloff (the attenuation terms' scale
  follows the profile's unit intensity, not the render's, so they are not compared).
  Until session 11 the truth held the attenuation at the renderers' inverse square, which
  the fit does not: that moved Cycles' theta by 0.33 degrees, 2.6 reported sd (the line
  "D3D9 equivalents" below gives both).

Encodings of each target: linear EXR (float32) plus Gaussian noise; 8-bit sRGB PNG; JPEG at
quality 95 and 80 (PIL, 4:2:0). Noise: Gaussian, sd 1% of the target's peak, added in linear
before encoding, a new draw for every fit (``--draws``, 50 by default). Each fit is
``dl.fit(path, scene, ...)`` on the written file, so the file's reading is part of it.

Per parameter and encoding: the share of fits whose truth lies within 1 and 2 reported sd,
for the reported (robust, ``FitOptions.covariance="robust"``) and the Gauss-Newton sd
(``identifiability.std_gauss_newton``) of the same fits; a Gaussian estimate would give 68%
and 95%. Silent: fits that ended ``converged`` (exit 0) with phi more than 1 degree or theta
more than 2 degrees off, or a parameter more than 4 reported sd off.

    python experiments/coverage.py [--quick] [--draws 50] [--targets numpy,mitsuba,cycles]
                                   [--samples 4] [--pixel-area]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time

import numpy as np
from bench_realistic import DATA, _guess_light, realistic_targets
from common import RESULTS, machine, md_table, write_text
from exact_photo import GUESSES, TRUTH, exact_image, scene_text
from make_blender_targets import image_space_equivalent

import difflight as dl

NOISE = 0.01
ENCODINGS = ("exr", "png", "jpeg95", "jpeg80")
SOURCES = {"mitsuba": "spot_oblique", "cycles": "cycles_oblique"}


def encode(clean: np.ndarray, encoding: str, path_stem: str, rng) -> str:
    """Write ``clean`` (linear) plus 1% noise as ``encoding``; returns the path."""
    noisy = clean + rng.normal(0.0, NOISE * float(clean.max()), clean.shape)
    if encoding == "exr":
        path = path_stem + ".exr"
        dl.write_image(path, np.maximum(noisy, 0.0).astype(np.float32))
        return path
    if encoding == "png":
        path = path_stem + ".png"
        dl.write_image(path, np.clip(noisy, 0.0, 1.0).astype(np.float32), bit_depth=8)
        return path
    from PIL import Image

    quality = int(encoding.removeprefix("jpeg"))
    codes = np.round(dl.linear_to_srgb(np.clip(noisy, 0.0, 1.0)) * 255.0).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(codes).save(buf, format="JPEG", quality=quality)
    path = path_stem + ".jpg"
    with open(path, "wb") as f:
        f.write(buf.getvalue())
    return path


def targets(names: list[str], quick: bool, tmp: str) -> list[dict]:
    """name, clean linear image, scene, first guess, fit options, truth {param: value}."""
    out = []
    real = {t["name"]: t for t in realistic_targets(False)}
    for key, name in SOURCES.items():
        if key not in names:
            continue
        tg = real[name]
        scene = dl.load_scene(os.path.join(DATA, tg["dir"], name + ".toml"))
        clean = dl.read_image(os.path.join(DATA, tg["dir"], name + ".exr"))
        eq = image_space_equivalent(tg["quads"], tg["position"], tg["direction"],
                                    tg["profile"], tg["best"], tg["res"],
                                    free_attenuation=True)
        out.append(dict(name=key, clean=clean, scene=scene,
                        lights=[_guess_light(scene, tg["guess"])], options=dl.FitOptions(),
                        truth={k: eq[k] for k in ("theta_deg", "phi_deg", "falloff")},
                        held={k: tg["best"][k] for k in ("theta_deg", "phi_deg")}))
    if "numpy" in names:
        res, subdiv = (64, 16) if quick else (192, 32)
        path = os.path.join(tmp, "numpy.toml")
        with open(path, "w") as f:
            f.write(scene_text(res, subdiv, GUESSES["rough"]))
        scene = dl.load_scene(path)
        truth = {"theta_deg": TRUTH["theta"], "phi_deg": TRUTH["phi"],
                 "falloff": TRUTH["falloff"]}
        truth.update({f"attenuation[{k}]": a for k, a in enumerate(TRUTH["attenuation"])})
        out.append(dict(name="numpy", clean=exact_image(scene.camera, 4), scene=scene,
                        lights=None, options=dl.FitOptions(shading="pixel"), truth=truth))
    return out


PARAMS = ("theta_deg", "phi_deg", "falloff", "attenuation[0]", "attenuation[1]",
          "attenuation[2]")


def fitted(res: dl.FitResult) -> dict:
    """{param: (value, reported sd, Gauss-Newton sd)} of light 0."""
    lt = res.light_dicts()[0]
    sd = res.std[0] if res.std else {}
    ident = res.identifiability
    gn = dict(zip(ident.names, ident.std_gauss_newton))
    out = {}
    for key in PARAMS:
        base, _, idx = key.partition("[")
        if idx:
            k = int(idx[:-1])
            value, s = lt[base][k], (sd.get(base) or [None] * 3)[k]
        else:
            value, s = lt[key], sd.get(key)
        out[key] = (float(value), s, gn.get(f"light0.{key}"))
    return out


def pseudo_truth(tg: dict, tmp: str) -> dict:
    """The fit of the noise-free render (linear EXR) with the same options and first guess:
    the parameters the model converges to as the noise vanishes (the pseudo-true values of
    a misspecified model)."""
    path = os.path.join(tmp, f"{tg['name']}-clean.exr")
    dl.write_image(path, tg["clean"].astype(np.float32))
    res = dl.fit(path, tg["scene"], tg["options"], lights=tg["lights"])
    return {k: v[0] for k, v in fitted(res).items()}


def equivalents_line(rows: list[dict]) -> str:
    """The renderers' truths: the D3D9 equivalent with the fit's free set, and with the
    attenuation held at inverse square (the bench's 'best')."""
    seen: dict = {}
    for r in rows:
        if r.get("held_value") and r["target"] not in seen:
            seen[r["target"]] = (r["truth_value"], r["held_value"])
    parts = [f"{name}: theta {t['theta_deg']:.3f}, phi {t['phi_deg']:.3f}, falloff "
             f"{t['falloff']:.3f} (attenuation held: theta {h['theta_deg']:.3f}, phi "
             f"{h['phi_deg']:.3f})" for name, (t, h) in seen.items()]
    return ("D3D9 equivalents (the truth of each renderer's target, attenuation free): "
            + "; ".join(parts) + ".") if parts else ""


def _z(err: float, sd) -> float | None:
    return None if sd in (None, 0) else err / sd


def one(tg: dict, encoding: str, draw: int, tmp: str, rng) -> dict:
    path = encode(tg["clean"], encoding, os.path.join(tmp, f"{tg['name']}-{draw}"), rng)
    t0 = time.perf_counter()
    res = dl.fit(path, tg["scene"], tg["options"], lights=tg["lights"])
    wall = time.perf_counter() - t0
    vals = fitted(res)
    row = dict(target=tg["name"], encoding=encoding, draw=draw, status=res.status.value,
               value={k: v[0] for k, v in vals.items()}, sd={k: v[1] for k, v in vals.items()},
               sd_gn={k: v[2] for k, v in vals.items()},
               covariance=res.identifiability.covariance, wall_s=wall,
               truth_value=tg["truth"], held_value=tg.get("held"))
    for label, ref in (("truth", tg["truth"]), ("pseudo", tg["pseudo"])):
        err = {k: vals[k][0] - x for k, x in ref.items()}
        row[label] = {"err": err, "z": {k: _z(e, vals[k][1]) for k, e in err.items()},
                      "z_gn": {k: _z(e, vals[k][2]) for k, e in err.items()}}
    t, ps = row["truth"], row["pseudo"]
    wrong = (abs(t["err"]["phi_deg"]) > 1.0 or abs(t["err"]["theta_deg"]) > 2.0
             or any(x is not None and abs(x) > 4.0 for x in t["z"].values())
             or any(x is not None and abs(x) > 4.0 for k, x in ps["z"].items()
                    if k not in t["z"]))
    g = res.goodness
    row.update(silent=res.status.value == "converged" and wrong, wrong=wrong,
               chi2_model=None if g is None else g.chi2_model,
               autocorr=None if g is None else g.autocorr)
    return row


def _share(zs: list, k: float) -> str:
    zs = [z for z in zs if z is not None]
    if not zs:
        return "-"
    return f"{100.0 * np.mean(np.abs(zs) <= k):.0f}%"


def tables(rows: list[dict], ref: str) -> list[str]:
    head = ["target", "encoding", "fits", "converged", "flagged", "silent", "parameter",
            "within 1 sd", "within 2 sd", "GN within 1 sd", "GN within 2 sd",
            "median |err|", "median sd", "median GN sd", "undetermined"]
    body = []
    for name in dict.fromkeys(r["target"] for r in rows):
        for enc in dict.fromkeys(r["encoding"] for r in rows if r["target"] == name):
            group = [r for r in rows if r["target"] == name and r["encoding"] == enc]
            conv = sum(r["status"] == "converged" for r in group)
            silent = sum(r["silent"] for r in group)
            for i, p in enumerate(group[0][ref]["err"]):
                z = [r[ref]["z"][p] for r in group]
                z_gn = [r[ref]["z_gn"][p] for r in group]
                sds = [r["sd"][p] for r in group if r["sd"][p] is not None]
                gns = [r["sd_gn"][p] for r in group if r["sd_gn"][p] is not None]
                first = i == 0
                body.append([
                    name if first else "", enc if first else "", len(group) if first else "",
                    conv if first else "", len(group) - conv if first else "",
                    silent if first else "", p, _share(z, 1), _share(z, 2), _share(z_gn, 1),
                    _share(z_gn, 2),
                    f"{np.median([abs(r[ref]['err'][p]) for r in group]):.3g}",
                    f"{np.median(sds):.3g}" if sds else "-",
                    f"{np.median(gns):.3g}" if gns else "-",
                    sum(r["sd"][p] is None for r in group)])
    return md_table(head, body)


def summary(rows: list[dict], ref: str) -> list[str]:
    """Pooled coverage over every (fit, parameter)."""
    out = []
    for label, key in (("reported (robust)", "z"), ("Gauss-Newton", "z_gn")):
        zs = [r[ref][key][p] for r in rows for p in r[ref][key]]
        out.append(f"- {label} sd: within 1 sd in {_share(zs, 1)} and within 2 sd in "
                   f"{_share(zs, 2)} of {len(zs)} (fit, parameter) pairs "
                   f"({sum(z is None for z in zs)} undetermined, counted apart).")
    return out


def silent_line(rows: list[dict]) -> str:
    silent = [r for r in rows if r["silent"]]
    return (f"Silent failures (exit 0, wrong): {len(silent)} of {len(rows)} fits"
            + ("." if not silent else ": " + "; ".join(
                f"{r['target']} {r['encoding']} draw {r['draw']}" for r in silent[:12]) + "."))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small images, 2 draws")
    p.add_argument("--draws", type=int, default=50)
    p.add_argument("--targets", default="numpy,mitsuba,cycles")
    p.add_argument("--encodings", default=",".join(ENCODINGS))
    p.add_argument("--samples", type=int, default=1,
                   help="sub-pixel samples per side of the fits (the scene's sensor; the numpy "
                        "target integrates 4 x 4 rays); results go to coverage-samplesN.md "
                        "when not 1")
    p.add_argument("--pixel-area", action="store_true",
                   help="fit with the sensor's pixel-area correction (docs/fitting.md#photos); "
                        "results go to coverage-pixelarea.md")
    p.add_argument("--out-dir", default=RESULTS)
    p.add_argument("--from-rows", metavar="JSONL",
                   help="make the tables from the rows a run wrote (coverage-rows.jsonl, or "
                        "its .part while it runs) instead of fitting")
    args = p.parse_args(argv)
    names = args.targets.split(",")
    encodings = args.encodings.split(",")
    draws = 2 if args.quick else args.draws
    rng = np.random.default_rng(15)
    rows: list[dict] = []
    t0 = time.perf_counter()
    os.makedirs(args.out_dir, exist_ok=True)
    stem = "coverage" + ("" if args.samples == 1 else f"-samples{args.samples}") + (
        "-pixelarea" if args.pixel_area else "")
    log = os.path.join(args.out_dir, f"{stem}-rows.jsonl")
    if args.from_rows:
        with open(args.from_rows) as f:
            rows = [json.loads(line) for line in f if line.strip()]
    else:
        dl.enable_persistent_cache()
        with tempfile.TemporaryDirectory() as tmp, open(log + ".part", "w") as rows_file:
            for tg in targets(names, args.quick, tmp):
                tg["scene"] = dl.with_sensor(tg["scene"], args.samples, None, args.pixel_area)
                tg["pseudo"] = pseudo_truth(tg, tmp)
                for enc in encodings:
                    for k in range(draws):
                        rows.append(one(tg, enc, k, tmp, rng))
                        rows_file.write(json.dumps(rows[-1]) + "\n")
                        rows_file.flush()
                    print(f"{tg['name']} {enc}: {len(rows)} fits, "
                          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
        os.replace(log + ".part", log)
    wall = time.perf_counter() - t0 if not args.from_rows else sum(r["wall_s"] for r in rows)
    cmd = "python experiments/coverage.py" + (" --quick" if args.quick else "") + (
        f" --draws {args.draws}" if args.draws != 50 and not args.quick else "") + (
        f" --targets {args.targets}" if args.targets != "numpy,mitsuba,cycles" else "") + (
        f" --samples {args.samples}" if args.samples != 1 else "") + (
        " --pixel-area" if args.pixel_area else "")
    tiles = sorted({(r["covariance"].get("method"), r["covariance"].get("tile_px"))
                    for r in rows}, key=str)
    md = ["# Coverage of the reported uncertainties", "",
          f"Machine: {machine()}. Command: `{cmd}`; {wall:.0f} s, {len(rows)} fits "
          f"(median {np.median([r['wall_s'] for r in rows]):.2f} s each).", "",
          __doc__.split("\n\n", 1)[1].rsplit("\n\n", 1)[0], "",
          "Covariances used: " + ", ".join(f"{m} ({t} px tiles)" if t else str(m)
                                           for m, t in tiles) + ".", "",
          silent_line(rows), "", equivalents_line(rows), "",
          "## Against the truth", "",
          "The numpy target's six parameters; the renderers' D3D9-equivalent theta, phi "
          "and falloff.",
          ""] + summary(rows, "truth") + [""] + tables(rows, "truth") + [
          "", "## Against the pseudo-truth (the fit of the noise-free render)", "",
          "What the sandwich is built to cover: the scatter of the fit about the value the "
          "same model and options reach on the noise-free target.", ""] + summary(
              rows, "pseudo") + [""] + tables(rows, "pseudo") + [
          "", "'flagged': fits that did not end `converged` (exit 1). 'undetermined': fits "
          "that reported no sd for the parameter."]
    text = "\n".join(md) + "\n"
    print(text)
    write_text(args.out_dir, f"{stem}.md", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
