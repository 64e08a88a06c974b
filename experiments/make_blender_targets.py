"""Fitting targets rendered by Blender Cycles (``bpy``), independent of difflight and Mitsuba.

Same camera, quads and albedos as ``make_mitsuba_targets.py``; one Blender spot light (a point
source: radius 0) per target. For every target NAME the script writes, into ``--out-dir``
(default ``data/blender``):

* ``NAME.exr``: the Cycles render, linear RGB float32 (box filter, no denoising);
* ``NAME.toml``: a difflight scene with the same camera and geometry and a rough FIRST GUESS
  spot light (the first guess a user would write: theta 20, phi 70, falloff 1, attenuation
  (1, 0, 0), at the true position and direction);
* ``NAME.json``: the Blender light, its D3D9 equivalent, render settings and timing.

Blender's spot. ``spot_size`` is the FULL cone angle (D3D9's phi). Cycles' profile is
``smoothstep((cos a - cos(size/2)) / ((1 - cos(size/2)) blend))``: 0 at the cone, 1 from
``cos(theta/2) = cos(phi/2) + (1 - cos(phi/2)) blend`` inwards, so the nominal inner cone is
that theta; D3D9's ramp is a power of the same cosine ratio, and the least-squares D3D9 ramp
(theta, falloff; phi fixed) is stored as ``d3d9_equivalent``. A point/spot light of power P
watts has radiant intensity P / (4 pi) W/sr, so a diffuse surface gets radiance
``albedo / pi * P / (4 pi) * cos / d^2``: D3D9 diffuse ``P / (4 pi^2)`` with attenuation
(0, 0, 1).

``bpy`` is a heavy wheel (~1 GB) pinned to one Python; it need not share difflight's
environment: the render runs in ``--blender-python`` (default: this interpreter), which only
needs ``bpy`` (``experiments/blender_render.py``). Usage::

    python -m venv /tmp/bpyenv && /tmp/bpyenv/bin/pip install bpy
    python experiments/make_blender_targets.py --blender-python /tmp/bpyenv/bin/python

Every run also checks the geometry: a point light off-centre rendered by Cycles and by
difflight must give the same brightest pixel and normalised images within a few percent.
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
from dataclasses import dataclass

import numpy as np
from make_mitsuba_targets import (
    CAMERA,
    FLOOR,
    OBLIQUE_WALL,
    WALL,
    _difflight_render,
    _peak,
    scene_toml,
)

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.normpath(os.path.join(HERE, "..", "data", "blender"))
ROUGH = {"theta_deg": 20.0, "phi_deg": 70.0, "falloff": 1.0, "attenuation": [1.0, 0.0, 0.0],
         "diffuse": [1.0, 1.0, 1.0]}


@dataclass(frozen=True)
class Target:
    name: str
    description: str
    quads: tuple
    direction: tuple[float, float, float]
    spot_size_deg: float
    spot_blend: float
    max_bounces: int
    position: tuple[float, float, float] = (0.0, -1.2, 0.0)
    power: float = 40.0


TARGETS = {
    "cycles_wall": Target("cycles_wall", "3x3 wall (albedo 0.7) facing the camera, spot 1.2 in "
                          "front, size 50, blend 0.75, direct light only", (WALL,),
                          (0.0, 1.0, 0.0), 50.0, 0.75, 0),
    "cycles_oblique": Target("cycles_oblique", "the wall turned 50 deg about z, spot size 60, "
                             "blend 0.8, direct light only", (OBLIQUE_WALL,), (0.0, 1.0, 0.0),
                             60.0, 0.8, 0),
    "cycles_wall_floor": Target("cycles_wall_floor", "the wall plus a floor (albedo 0.5) below "
                                "the view, spot tilted down, size 44, blend 0.6, 4 bounces",
                                (WALL, FLOOR), (0.0, 1.0, -0.15), 44.0, 0.6, 4),
}


def nominal_theta(size_deg: float, blend: float) -> float:
    c_phi = math.cos(math.radians(size_deg) / 2)
    return math.degrees(2 * math.acos(c_phi + (1 - c_phi) * blend))


def d3d9_equivalent(t: Target) -> dict:
    """Least-squares D3D9 ramp ((rho - c_phi)/(c_theta - c_phi))^F against Cycles'
    smoothstep, uniform in rho over the penumbra (phi fixed at the spot size)."""
    c_phi = math.cos(math.radians(t.spot_size_deg) / 2)
    c_in = c_phi + (1 - c_phi) * t.spot_blend
    rho = np.linspace(c_phi, 1.0, 6001)
    x = np.clip((rho - c_phi) / (c_in - c_phi), 0, 1)
    target = x * x * (3 - 2 * x)
    best = None
    for theta in np.linspace(0.2, t.spot_size_deg - 0.05, 600):
        c_th = math.cos(math.radians(theta) / 2)
        y = np.clip((rho - c_phi) / (c_th - c_phi), 0, 1)
        for f in np.linspace(0.5, 4.0, 141):
            err = float(np.sum((y**f - target) ** 2))
            if best is None or err < best[0]:
                best = (err, theta, f, float(np.max(np.abs(y**f - target))))
    intensity = t.power / (4 * math.pi)
    return {"diffuse": [intensity / math.pi] * 3, "attenuation": [0.0, 0.0, 1.0],
            "phi_deg": t.spot_size_deg, "theta_deg": round(best[1], 3),
            "falloff": round(best[2], 3), "ramp_max_error": round(best[3], 4),
            "nominal_theta_deg": round(nominal_theta(t.spot_size_deg, t.spot_blend), 3)}


def _pixel_rays(res: int):
    """(eye, unit ray directions (res*res, 3)) through the pixel centres of CAMERA."""
    eye = np.asarray(CAMERA["eye"], float)
    fwd = np.asarray(CAMERA["target"], float) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(CAMERA["up"], float))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = math.tan(math.radians(CAMERA["fov_deg"]) / 2)
    s = (np.arange(res) + 0.5) / res * 2 - 1
    x, y = np.meshgrid(s * half, -s * half)
    d = fwd + x[..., None] * right + y[..., None] * up
    return eye, (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)


def cast_pixels(quads, position, direction, res: int):
    """Ray-cast CAMERA's pixel centres onto ``quads`` (numpy, independent of difflight):
    ``seen`` (res*res,) the pixels that hit a quad and, for those, the cosine ``rho`` off the
    light's axis, ``geo = albedo * cos(incidence)`` and the distance ``d`` to the light."""
    from make_mitsuba_targets import quad_frame

    eye, rays = _pixel_rays(res)
    best_t = np.full(rays.shape[0], np.inf)
    hit = np.zeros((rays.shape[0], 3))
    nrm = np.zeros((rays.shape[0], 3))
    alb = np.zeros(rays.shape[0])
    for q in quads:
        right, up, n = quad_frame(q)
        denom = rays @ n
        t = ((np.asarray(q.center) - eye) @ n) / np.where(np.abs(denom) > 1e-12, denom, np.nan)
        p = eye + t[:, None] * rays
        rel = p - np.asarray(q.center)
        inside = (np.abs(rel @ right) <= q.size[0] / 2) & (np.abs(rel @ up) <= q.size[1] / 2)
        take = inside & (t > 0) & (t < best_t)
        best_t[take], hit[take], nrm[take], alb[take] = t[take], p[take], n, q.reflectance
    seen = np.isfinite(best_t)
    to = hit[seen] - np.asarray(position, float)
    d = np.linalg.norm(to, axis=-1)
    v = to / d[:, None]
    axis = np.asarray(direction, float) / np.linalg.norm(direction)
    geo = alb[seen] * np.maximum(-(nrm[seen] * v).sum(-1), 0.0)
    return seen, v @ axis, geo, d


def d3d9_ramp(rho, phi_deg: float, theta_deg: float, falloff: float):
    c_phi, c_theta = math.cos(math.radians(phi_deg) / 2), math.cos(math.radians(theta_deg) / 2)
    return np.clip((rho - c_phi) / max(c_theta - c_phi, 1e-9), 0.0, 1.0) ** falloff


def image_space_equivalent(quads, position, direction, profile, nominal: dict,
                           res: int = 128, free_attenuation: bool = False) -> dict:
    """The D3D9 spot (phi, theta, falloff) whose image is closest, in least squares over
    the pixels, to a renderer's spot profile ``profile(cos off-axis)`` on ``quads`` (direct
    light, Lambertian, the same camera): the best any D3D9 light can do, which the fit
    should find, as against the renderer's nominal cone (the two differ where the ramp
    shapes do). Computed by ray casting in numpy, independent of difflight.

    By default the attenuation is held at the renderer's inverse square and the brightness
    at the profile's. With ``free_attenuation`` the three attenuation terms are fitted too
    (they carry the brightness), as difflight's default fit frees them: the projection with
    the fit's own free set, which is what a fit converges to as the noise vanishes (the
    pseudo-true values of a misspecified model). The terms' scale follows the profile's unit
    intensity, not the render's, so only the cone and falloff are comparable."""
    from scipy.optimize import least_squares

    _, rho, geo, d = cast_pixels(quads, position, direction, res)
    target = geo / d**2 * profile(rho)
    x0 = [nominal["phi_deg"], nominal["theta_deg"], nominal.get("falloff", 1.0)]
    lo, hi, scale = [1.0, 0.1, 0.1], [179.0, 178.0, 20.0], [1.0, 1.0, 0.1]
    if free_attenuation:
        x0, lo, hi = x0 + [0.0, 0.0, 1.0], lo + [0.0] * 3, hi + [np.inf] * 3
        scale = "jac"

    def d3d9(x):
        att = x[3] + d * (x[4] + x[5] * d) if free_attenuation else d**2
        return geo * d3d9_ramp(rho, *x[:3]) / att - target

    sol = least_squares(d3d9, x0, bounds=(lo, hi), x_scale=scale, diff_step=1e-4)
    phi, theta, falloff = (float(x) for x in sol.x[:3])
    out = {"phi_deg": round(phi, 3), "theta_deg": round(theta, 3),
           "falloff": round(falloff, 3),
           "rms_over_max": round(float(np.sqrt(np.mean(sol.fun**2)) / target.max()), 5)}
    if free_attenuation:
        out["attenuation"] = [float(a) for a in sol.x[3:]]
    return out


def smoothstep_profile(t: Target):
    c_phi = math.cos(math.radians(t.spot_size_deg) / 2)
    width = (1 - c_phi) * t.spot_blend

    def profile(rho):
        x = np.clip((rho - c_phi) / width, 0.0, 1.0)
        return x * x * (3 - 2 * x)
    return profile


def _spec(quads, light: dict, res: int, samples: int, bounces: int, seed: int = 0) -> dict:
    return {"camera": {k: list(v) if isinstance(v, tuple) else v for k, v in CAMERA.items()},
            "res": res, "samples": samples, "seed": seed, "max_bounces": bounces,
            "quads": [{"center": q.center, "normal": q.normal, "up": q.up, "size": q.size,
                       "reflectance": q.reflectance} for q in quads],
            "light": light}


def render_cycles(python: str, spec: dict) -> tuple[np.ndarray, dict]:
    import difflight as dl

    with tempfile.TemporaryDirectory() as tmp:
        sp, out = os.path.join(tmp, "spec.json"), os.path.join(tmp, "out.exr")
        with open(sp, "w") as fh:
            json.dump(spec, fh)
        run = subprocess.run([python, os.path.join(HERE, "blender_render.py"), sp, out],
                             capture_output=True, text=True)
        if run.returncode != 0 or not os.path.exists(out):
            raise RuntimeError(f"Blender render failed:\n{run.stdout[-2000:]}\n"
                               f"{run.stderr[-2000:]}")
        info = json.loads([ln for ln in run.stdout.splitlines() if ln.startswith("{")][-1])
        img = np.asarray(dl.read_image(out), np.float64)[..., :3]
    return img, info


def geometry_check(python: str, res: int = 64, samples: int = 64) -> dict:
    """Cycles vs difflight on the facing wall lit by an off-centre point light."""
    light = {"type": "point", "position": [0.6, -1.0, 0.3], "power": 4 * math.pi}
    cyc, _ = render_cycles(python, _spec((WALL,), light, res, samples, 0))
    with tempfile.TemporaryDirectory() as tmp:
        p = os.path.join(tmp, "check.toml")
        with open(p, "w") as fh:
            fh.write(scene_toml((WALL,), [{"type": "point", "position": light["position"],
                                           "diffuse": [1.0, 1.0, 1.0],
                                           "attenuation": [0.0, 0.0, 1.0]}], res, "check"))
        dif = _difflight_render(p)
    c_n, d_n = cyc / cyc.max(), dif / dif.max()
    lit = (c_n.mean(-1) > 0.05) & (d_n.mean(-1) > 0.05)
    rel = np.abs(c_n - d_n)[lit] / d_n[lit]
    (ac, _), (ad, _) = _peak(cyc), _peak(dif)
    return {"argmax_cycles": ac, "argmax_difflight": ad,
            "argmax_offset_px": float(math.hypot(ac[0] - ad[0], ac[1] - ad[1])),
            "rms_rel_diff": float(np.sqrt(np.mean(rel**2))),
            "scale_cycles_over_difflight": float(np.median(cyc.mean(-1)[lit]
                                                           / dif.mean(-1)[lit]))}


def make_target(python: str, t: Target, out_dir: str, res: int, samples: int) -> dict:
    import difflight as dl

    light = {"type": "spot", "position": list(t.position), "direction": list(t.direction),
             "spot_size_deg": t.spot_size_deg, "spot_blend": t.spot_blend, "power": t.power}
    img, info = render_cycles(python, _spec(t.quads, light, res, samples, t.max_bounces))
    dl.write_image(os.path.join(out_dir, f"{t.name}.exr"), img.astype(np.float32))
    eq = d3d9_equivalent(t)
    eq["image_space"] = image_space_equivalent(t.quads, t.position, t.direction,
                                               smoothstep_profile(t), eq, res)
    guess = {"type": "spot", "position": list(t.position), "direction": list(t.direction)}
    guess |= {k: ROUGH[k] for k in ("diffuse", "theta_deg", "phi_deg", "falloff",
                                    "attenuation")}
    comment = (f"difflight FIRST GUESS for the Blender Cycles target {t.name}.exr (written by "
               f"experiments/make_blender_targets.py).\n{t.description}.\nTrue light: Blender "
               f"spot, size {t.spot_size_deg:g} (D3D9 phi), blend {t.spot_blend:g} (nominal "
               f"theta {eq['nominal_theta_deg']:g}, least-squares D3D9 theta "
               f"{eq['theta_deg']:g}, falloff {eq['falloff']:g}), {t.power:g} W.\nThe light "
               f"below is the rough first guess a user would write.\n"
               f"  fit-light-params {t.name}.exr --scene {t.name}.toml")
    with open(os.path.join(out_dir, f"{t.name}.toml"), "w") as fh:
        fh.write(scene_toml(t.quads, [guess], res, comment))
    dl.load_scene(os.path.join(out_dir, f"{t.name}.toml"))  # must load
    doc = {"name": t.name, "description": t.description, "image": f"{t.name}.exr",
           "scene": f"{t.name}.toml", "renderer": "blender-cycles",
           "blender_version": info["blender_version"], "resolution": [res, res],
           "samples": samples, "max_bounces": t.max_bounces, "pixel_filter": "box",
           "render_seconds": info["render_seconds"], "max_value": float(img.max()),
           "light": light | {"radiant_intensity_w_sr": t.power / (4 * math.pi)},
           "d3d9_equivalent": eq, "first_guess": guess}
    with open(os.path.join(out_dir, f"{t.name}.json"), "w") as fh:
        json.dump(doc, fh, indent=2)
        fh.write("\n")
    print(f"{t.name}: {res}x{res}, {samples} spp, bounces {t.max_bounces}: "
          f"{info['render_seconds']:.1f} s; phi {t.spot_size_deg:g}, theta "
          f"{eq['theta_deg']:g} (nominal {eq['nominal_theta_deg']:g}), falloff {eq['falloff']:g}"
          f"; best D3D9 in the image: {eq['image_space']}")
    return doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blender-python", default=sys.executable,
                    help="a Python with bpy installed (default: this one)")
    ap.add_argument("--out-dir", default=DEFAULT_OUT)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--only", nargs="+", choices=sorted(TARGETS), default=None)
    args = ap.parse_args(argv)
    probe = subprocess.run([args.blender_python, "-c", "import bpy"], capture_output=True)
    if probe.returncode != 0:
        print(f"make_blender_targets: {args.blender_python} cannot import bpy "
              "(pip install bpy, or pass --blender-python)", file=sys.stderr)
        return 2
    os.makedirs(args.out_dir, exist_ok=True)
    t0 = time.perf_counter()
    for name in args.only or list(TARGETS):
        make_target(args.blender_python, TARGETS[name], args.out_dir, args.res, args.samples)
    chk = geometry_check(args.blender_python)
    print(f"geometry check (point light off-centre, 64x64): brightest pixel cycles "
          f"{chk['argmax_cycles']} difflight {chk['argmax_difflight']}; normalised rms rel diff "
          f"{100 * chk['rms_rel_diff']:.2f}%; scale cycles/difflight "
          f"{chk['scale_cycles_over_difflight']:.5f} (1/pi = {1 / math.pi:.5f})")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
