"""Issue 11's photo: attenuation from an oblique wall lit by a close spot, on targets that
difflight did not render, fitted through the CLI with per-pixel shading.

The targets come from an independent float64 numpy evaluation of the D3D9 formula (reference
section 1) at the points where pixel rays hit the wall: at the pixel centres (``centre``) or
averaged over 4 x 4 stratified sub-pixel rays (``4x4``, as a sensor integrates), then as a
photo: 1% Gaussian noise, 8-bit sRGB. Truth: Theta 30, Phi 50, Falloff 1.5, attenuation
(0.3, 0.4, 0.5), light colour 1 (known). First guesses: ``rough`` Theta 20, Phi 60,
Falloff 1, attenuation (1, 0, 0); ``near`` Theta 27, Phi 54, Falloff 1.2, attenuation
(0.5, 0.2, 0.5); the rest of the scene known. Each target is fitted with
``fit-light-params --shading pixel --free theta,phi,falloff,attenuation`` at ``--samples`` 1
and 4.

    python experiments/exact_photo.py [--quick] [--out-dir experiments/results]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from common import RESULTS, cli, machine, photo, write_text

import difflight as dl

TRUTH = dict(theta=30.0, phi=50.0, falloff=1.5, attenuation=(0.3, 0.4, 0.5))
GUESSES = {"rough": dict(theta=20.0, phi=60.0, falloff=1.0, attenuation=(1.0, 0.0, 0.0)),
           "near": dict(theta=27.0, phi=54.0, falloff=1.2, attenuation=(0.5, 0.2, 0.5))}
LIGHT_POS, LIGHT_DIR = (-0.7, -0.6, 0.0), (0.75, 0.6, 0.0)  # 50 deg incidence
EYE, LOOK = (-2.6, -1.5, 0.0), (0.0, 0.0, 0.0)  # the wall seen 60 degrees off its normal
ALBEDO = 0.7

SCENE = """[camera]
eye = {eye}
target = {look}
up = [0.0, 0.0, 1.0]
fov_deg = 45.0
width = {res}
height = {res}

[[materials]]
name = "wall"
diffuse = [{albedo}, {albedo}, {albedo}]

[[meshes]]
kind = "quad"
center = [0.0, 0.0, 0.0]
normal = [0.0, -1.0, 0.0]
up = [0.0, 0.0, 1.0]
size = [4.0, 4.0]
subdivisions = {subdiv}
material = "wall"

[[lights]]
type = "spot"
position = {pos}
direction = {dir}
diffuse = [1.0, 1.0, 1.0]
theta_deg = {theta}
phi_deg = {phi}
falloff = {falloff}
attenuation = {attenuation}

[render]
shading = "pixel"
saturate = false
"""


def scene_text(res: int, subdiv: int, light: dict) -> str:
    fmt = lambda v: json.dumps(list(v))  # noqa: E731
    return SCENE.format(eye=fmt(EYE), look=fmt(LOOK), res=res, albedo=ALBEDO, subdiv=subdiv,
                        pos=fmt(LIGHT_POS), dir=fmt(LIGHT_DIR), theta=light["theta"],
                        phi=light["phi"], falloff=light["falloff"],
                        attenuation=fmt(light["attenuation"]))


def exact_image(camera: dl.Camera, samples: int) -> np.ndarray:
    """D3D9 colour at the wall point of every sub-pixel ray, averaged per pixel (float64)."""
    sub = camera.subsampled(samples)
    h, w, f = sub.height, sub.width, float(sub.focal)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5, indexing="xy")
    d = np.stack([(jj - w / 2) / f, -(ii - h / 2) / f, -np.ones_like(jj)], -1) @ np.asarray(
        sub.rotation, np.float64)
    eye = np.asarray(sub.eye, np.float64)
    t = -eye[1] / d[..., 1]
    p = eye + t[..., None] * d
    on_wall = (t > 0) & (np.abs(p[..., 0]) <= 2.0) & (np.abs(p[..., 2]) <= 2.0)
    to_light = np.asarray(LIGHT_POS) - p
    dist = np.linalg.norm(to_light, axis=-1)
    to_light /= dist[..., None]
    a0, a1, a2 = TRUTH["attenuation"]
    atten = 1.0 / (a0 + a1 * dist + a2 * dist**2)
    rho = -to_light @ (np.asarray(LIGHT_DIR) / np.linalg.norm(LIGHT_DIR))
    ct, cp = math.cos(math.radians(TRUTH["theta"]) / 2), math.cos(math.radians(TRUTH["phi"]) / 2)
    ramp = np.clip((rho - cp) / (ct - cp), 0.0, 1.0) ** TRUTH["falloff"]
    spot = np.where(rho > ct, 1.0, np.where(rho <= cp, 0.0, ramp))
    lambert = np.maximum(-to_light[..., 1], 0.0)  # normal (0, -1, 0)
    value = np.where(on_wall, ALBEDO * atten * spot * lambert, 0.0)
    value = value.reshape(camera.height, samples, camera.width, samples).mean(axis=(1, 3))
    return np.repeat(value[..., None], 3, -1)


def run(quick: bool, out_dir: str, draws: int) -> dict:
    res, subdiv = (64, 16) if quick else (192, 32)
    rows = []
    rng = np.random.default_rng(11)
    with tempfile.TemporaryDirectory() as tmp:
        scenes = {}
        for name, guess in GUESSES.items():
            scenes[name] = os.path.join(tmp, f"{name}.toml")
            with open(scenes[name], "w") as f:
                f.write(scene_text(res, subdiv, guess))
        camera = dl.load_scene(scenes["near"]).camera
        # Draw -1: 8-bit quantisation only (no added noise), where the bias shows; then the
        # noise draws.
        for target_kind, target_samples, draw in [(k, n, i) for k, n in (("centre", 1),
                                                                          ("4x4", 4))
                                                  for i in range(-1, draws)]:
            clean = exact_image(camera, target_samples)
            assert 0.3 < clean.max() < 1.0  # the light's own scale: no exposure to fit
            image = photo(clean, rng, 0.0 if draw < 0 else 0.01)
            target = os.path.join(tmp, f"{target_kind}.png")
            dl.write_image(target, image, overwrite=True)
            configs = (("near", 1), ("near", 4)) if draw else (("near", 1), ("near", 4),
                                                                ("rough", 1), ("rough", 4))
            if quick and draw < 0:
                continue
            for guess, fit_samples in configs[:1] if quick else configs:
                out = os.path.join(tmp, f"{target_kind}-{draw}-{guess}-{fit_samples}.json")
                cmd = cli("fit", target, "--scene", scenes[guess], "--shading", "pixel",
                          "--free", "theta,phi,falloff,attenuation", "--samples",
                          str(fit_samples), "--out", out, "--quiet", "--force")
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, capture_output=True, text=True)
                wall = time.perf_counter() - t0
                doc = json.load(open(out)) if os.path.exists(out) else {}
                rows.append({"target": target_kind, "draw": draw, "guess": guess,
                             "fit_samples": fit_samples,
                             "exit": proc.returncode, "wall_s": wall, "doc": doc,
                             "stderr": proc.stderr.strip()[-300:]})
    return {"res": res, "subdivisions": subdiv, "rows": rows}


def draw_name(row: dict) -> str:
    return "8-bit" if row["draw"] < 0 else str(row["draw"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--draws", type=int, default=8, help="noise draws per target")
    ap.add_argument("--out-dir", default=RESULTS)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = run(args.quick, args.out_dir, 1 if args.quick else args.draws)
    lines = [f"# exact_photo ({machine()})", "",
             f"Command: `python experiments/exact_photo.py{' --quick' if args.quick else ''}` "
             f"({time.perf_counter() - t0:.0f} s). {__doc__.split(chr(10) + chr(10))[1]}",
             f"Image {out['res']}x{out['res']}, wall {out['subdivisions']}x"
             f"{out['subdivisions']} cells.", "",
             "Draw `8-bit` is quantisation alone (no added noise): the bias; draw 0 is the "
             "first 1% noise draw.", "",
             "| target | draw | guess | fit --samples | exit | status | it | theta | phi "
             "| falloff | a0 | a1 | a2 | max att. rel. err | a sd (reported) | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        if r["draw"] > 0:
            continue
        doc = r["doc"]
        if not doc:
            lines.append(f"| {r['target']} | {draw_name(r)} | {r['guess']} | "
                         f"{r['fit_samples']} | {r['exit']} | "
                         f"failed: {r['stderr']} |" + " |" * 10)
            continue
        light = doc["lights"][0]
        att = np.asarray(light["attenuation"])
        err = np.abs(att / np.asarray(TRUTH["attenuation"]) - 1.0)
        sd = [float("nan") if v is None else v for v in doc["std"][0]["attenuation"]]
        r["max_att_rel_err"] = float(err.max())
        lines.append(
            f"| {r['target']} | {draw_name(r)} | {r['guess']} | {r['fit_samples']} | "
            f"{r['exit']} | {doc['status']} | "
            f"{doc['iterations']} | {light['theta_deg']:.2f} | {light['phi_deg']:.2f} | "
            f"{light['falloff']:.3f} | {att[0]:.4f} | {att[1]:.4f} | {att[2]:.4f} | "
            f"{100 * err.max():.2f}% | {', '.join(f'{v:.4f}' for v in sd)} | {r['wall_s']:.1f} |")
    lines += ["", f"Truth: {TRUTH}. First guesses: {GUESSES}.", "",
              f"## Over {max(r['draw'] for r in out['rows']) + 1} noise draws (guess `near`)",
              "", "Per target and fit setting: the largest relative error of the three "
              "attenuation terms in each draw (median and worst over the draws), how many "
              "draws have all three within 2%, and how many have all three within 2 reported "
              "sd.", "",
              "| target | fit --samples | fits | median max error | worst max error | all within "
              "2% | all within 2 sd |", "|---|---|---|---|---|---|---|"]
    for target in ("centre", "4x4"):
        for n in (1, 4):
            sel = [r for r in out["rows"] if r["target"] == target and r["fit_samples"] == n
                   and r["guess"] == "near" and r["doc"] and r["draw"] >= 0]
            if not sel:
                continue
            errs, within_sd = [], 0
            for r in sel:
                att = np.asarray(r["doc"]["lights"][0]["attenuation"])
                sd = np.asarray([np.inf if v is None else v
                                 for v in r["doc"]["std"][0]["attenuation"]])
                diff = np.abs(att - np.asarray(TRUTH["attenuation"]))
                errs.append(float(np.max(diff / np.asarray(TRUTH["attenuation"]))))
                within_sd += bool(np.all(diff <= 2 * sd))
            errs = np.asarray(errs)
            lines.append(f"| {target} | {n} | {len(sel)} | {100 * np.median(errs):.2f}% | "
                         f"{100 * errs.max():.2f}% | {int(np.sum(errs <= 0.02))}/{len(sel)} | "
                         f"{within_sd}/{len(sel)} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.quick:
        write_text(args.out_dir, "exact_photo.md", text)
        write_text(args.out_dir, "exact_photo.json", json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
