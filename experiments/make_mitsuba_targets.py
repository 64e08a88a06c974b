"""Physically based fitting targets rendered by Mitsuba 3 (``scalar_rgb``, ``path`` integrator).

Each target is a diffuse scene lit by one Mitsuba ``spot`` emitter (``TARGETS``), or by two
separate ones (``TWO_LIGHT_TARGETS``: ``two_spots_wall``, a model-selection target whose scene
file still holds ONE guessed spot). For every target NAME the script writes, into
``--out-dir`` (default ``data/mitsuba``):

* ``NAME.exr``: the Mitsuba render, linear RGB float32 radiance (via ``difflight.write_image``);
* ``NAME.toml``: a difflight scene with the SAME camera, geometry (quads, 64 subdivisions) and
  diffuse reflectances, and a deliberately rough FIRST GUESS spot light at the true position and
  direction (fit it with ``fit-light-params NAME.exr --scene NAME.toml``);
* ``NAME.json``: the true Mitsuba parameters, the D3D9 parameters they correspond to, render
  settings, timing and noise.

Units and the Mitsuba -> D3D9 mapping. Mitsuba's ``intensity`` is radiant intensity
(W/sr in RGB mode, i.e. radiance units times m^2), and a diffuse surface of albedo ``rho`` at
distance ``d`` and incidence cosine ``cos`` gets radiance ``rho / pi * I * cos / d^2`` (times the
spot profile). difflight's D3D9 colour is ``diffuse * Ld * cos * spot / (a0 + a1 d + a2 d^2)``,
so the exact equivalent is ``Ld = I / pi`` with attenuation ``(0, 0, 1)`` (any common scale of
``Ld`` and the attenuation is equivalent). Mitsuba's ``cutoff_angle`` and ``beam_width`` are
HALF angles in degrees and its profile is linear in the ANGLE between them: 1 inside
``beam_width``, ``(cutoff - a) / (cutoff - beam_width)`` in between, 0 beyond ``cutoff``. D3D9's
``theta``/``phi`` are FULL angles and its ramp is a power of a ratio of COSINES, so the closest
D3D9 light has ``phi = 2 * cutoff_angle``, ``theta = 2 * beam_width`` and a falloff somewhat
above 1 (the least-squares value over the penumbra is stored as ``d3d9_equivalent.falloff``).

Usage::

    python experiments/make_mitsuba_targets.py                      # full: data/mitsuba
    python experiments/make_mitsuba_targets.py --quick --out-dir /tmp/x   # 32x32, 4 spp, 1 target

Mitsuba 3 is a target generator, not a difflight dependency: ``pip install mitsuba``.
Every run also prints a geometry check: a point light off-centre rendered by both renderers
(brightest pixel and normalised images must agree; see ``geometry_check``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

DEFAULT_OUT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                            "data", "mitsuba"))

CAMERA = {"eye": (0.0, -3.0, 0.0), "target": (0.0, 0.0, 0.0), "up": (0.0, 0.0, 1.0),
          "fov_deg": 39.6, "fov_axis": "x"}
SUBDIVISIONS = 64


@dataclass(frozen=True)
class Quad:
    """A diffuse rectangle, in difflight's ``quad`` convention (``size`` = (width along
    ``up x normal``, height along ``up``))."""

    name: str
    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    up: tuple[float, float, float]
    size: tuple[float, float]
    reflectance: float


@dataclass(frozen=True)
class Light:
    """A Mitsuba emitter: ``spot`` (half angles in degrees) or ``point``; intensity in W/sr."""

    type: str
    position: tuple[float, float, float]
    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)
    cutoff_angle: float = 25.0
    beam_width: float = 12.5
    intensity: float = 1.0


@dataclass(frozen=True)
class Target:
    name: str
    description: str
    quads: tuple[Quad, ...]
    light: Light
    max_depth: int
    # First-guess theta_deg, phi_deg (full angles); optionally position / direction (default:
    # the true ``light``'s).
    guess: dict = field(default_factory=dict)
    extra_lights: tuple[Light, ...] = ()  # further true emitters (not in the guess)

    @property
    def lights(self) -> tuple[Light, ...]:
        return (self.light,) + self.extra_lights


def _rot_z(v, deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return (round(c * v[0] - s * v[1], 12), round(s * v[0] + c * v[1], 12), v[2])


WALL = Quad("wall", (0.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (3.0, 3.0), 0.7)
# The floor meets the wall's bottom edge and reaches 2.5 units toward the camera (not all the way
# to the camera plane y = -3, so that no face touches difflight's near plane). It is below the
# camera's field of view (the lowest ray hits the wall at z = -1.08): it is never seen directly
# and only adds wall -> floor -> wall interreflection.
FLOOR = Quad("floor", (0.0, -1.25, -1.5), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (3.0, 2.5), 0.5)
OBLIQUE_WALL = Quad("wall", (0.0, 0.0, 0.0), _rot_z(WALL.normal, 50.0), (0.0, 0.0, 1.0),
                    (3.0, 3.0), 0.7)

TARGETS = {
    "spot_wall": Target(
        "spot_wall", "3x3 wall (albedo 0.7) facing the camera, spot 1.2 in front, direct only",
        (WALL,), Light("spot", (0.0, -1.2, 0.0), (0.0, 1.0, 0.0), 25.0, 12.5, 1.0), 2,
        {"theta_deg": 20.0, "phi_deg": 60.0}),
    "spot_wall_floor": Target(
        "spot_wall_floor", "spot_wall plus a floor (albedo 0.5) at z=-1.5 toward the camera, "
        "spot tilted down, interreflection (max_depth 4)",
        (WALL, FLOOR), Light("spot", (0.0, -1.2, 0.0), (0.0, 1.0, -0.15), 25.0, 12.5, 1.0), 4,
        {"theta_deg": 20.0, "phi_deg": 60.0}),
    "spot_oblique": Target(
        "spot_oblique", "the wall rotated 50 deg about z (normal not facing the camera), spot "
        "with cutoff 30 / beam_width 10, direct only",
        (OBLIQUE_WALL,), Light("spot", (0.0, -1.2, 0.0), (0.0, 1.0, 0.0), 30.0, 10.0, 1.0), 2,
        {"theta_deg": 30.0, "phi_deg": 45.0}),
}

# Two separate spots on the spot_wall setup, for model selection (one light vs two). Kept out of
# TARGETS: the benchmarks that iterate over TARGETS (bench_realistic, goodness_check) take its
# ``light`` as THE true light. A sits where spot_wall's light is, aimed left of and above the
# centre; B 0.4 to the right, narrower and half as intense, aimed right of and below the
# centre. The lit discs (inside the cutoffs) do not overlap, about 9 px apart at 128x128, and
# both lie inside the frame (``light_layout`` in the JSON).
TWO_LIGHT_TARGETS = {
    "two_spots_wall": Target(
        "two_spots_wall", "spot_wall's wall lit by two separate spots: A at spot_wall's place "
        "aimed left of and above the centre, B 0.4 to the right, narrower (cutoff 15 / "
        "beam_width 10) and half as intense, aimed right of and below the centre; direct only",
        (WALL,), Light("spot", (0.0, -1.2, 0.0), (-0.3, 1.2, 0.15), 25.0, 12.5, 1.0), 2,
        {"theta_deg": 20.0, "phi_deg": 60.0, "direction": (0.0, 1.0, 0.0)},
        (Light("spot", (0.4, -1.2, 0.0), (0.2, 1.2, -0.3), 15.0, 10.0, 0.5),)),
}
ALL_TARGETS = {**TARGETS, **TWO_LIGHT_TARGETS}

GUESS = {"falloff": 1.0, "attenuation": [0.5, 0.1, 0.5], "diffuse": [1.0, 1.0, 1.0]}

# Geometry check: a point light off-centre (right of and above the wall's centre).
CHECK_LIGHT = Light("point", (0.6, -1.0, 0.3), intensity=1.0)


# ----------------------------------------------------------------------------------------
# Mitsuba
# ----------------------------------------------------------------------------------------


def _mitsuba():
    """Mitsuba's ``scalar_rgb`` variant, imported without Dr.Jit's LLVM backend where this is
    the first import: the scalar variant needs no JIT, and with Dr.Jit's libLLVM loaded beside
    XLA's, XLA's CPU compiler segfaulted on a later compilation in the same process."""
    if "drjit" not in sys.modules and not os.environ.get("DIFFLIGHT_MITSUBA_CHILD"):
        saved = os.environ.get("DRJIT_LIBLLVM_PATH")
        os.environ["DRJIT_LIBLLVM_PATH"] = os.devnull  # not a library: LLVM backend off
        try:
            import mitsuba as mi
        finally:
            if saved is None:
                del os.environ["DRJIT_LIBLLVM_PATH"]
            else:
                os.environ["DRJIT_LIBLLVM_PATH"] = saved
    import mitsuba as mi

    if mi.variant() != "scalar_rgb":
        mi.set_variant("scalar_rgb")
    return mi


def quad_frame(q: Quad) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, normal) unit vectors exactly as ``difflight.quad`` builds them."""
    n = np.asarray(q.normal, float)
    n /= np.linalg.norm(n)
    up = np.asarray(q.up, float)
    up = up - np.dot(up, n) * n
    up /= np.linalg.norm(up)
    return np.cross(up, n), up, n


def quad_to_world(q: Quad) -> np.ndarray:
    """4x4 matrix taking Mitsuba's ``rectangle`` ([-1, 1]^2 in z = 0, normal +z) onto ``q``.
    Columns right*w/2, up*h/2, normal, centre: right x up = normal, so the determinant is
    positive and the rectangle's front (the one-sided diffuse BSDF's lit side) faces ``normal``."""
    right, up, n = quad_frame(q)
    m = np.eye(4)
    m[:3, 0] = right * q.size[0] / 2
    m[:3, 1] = up * q.size[1] / 2
    m[:3, 2] = n
    m[:3, 3] = q.center
    return m


def _emitter(mi, light: Light) -> dict:
    rgb = {"type": "rgb", "value": [light.intensity] * 3}
    if light.type == "point":
        return {"type": "point", "position": list(light.position), "intensity": rgb}
    pos = np.asarray(light.position, float)
    d = np.asarray(light.direction, float)
    d /= np.linalg.norm(d)
    helper = (0.0, 0.0, 1.0) if abs(d[2]) < 0.9 else (1.0, 0.0, 0.0)  # roll is irrelevant
    return {"type": "spot", "cutoff_angle": light.cutoff_angle, "beam_width": light.beam_width,
            "intensity": rgb,
            "to_world": mi.ScalarTransform4f().look_at(origin=pos.tolist(),
                                                       target=(pos + d).tolist(), up=helper)}


def sensor_dict(mi, res: int, spp: int, sampler: str) -> dict:
    """Mitsuba's perspective sensor for CAMERA: box filter, RGB film of res x res."""
    return {
        "type": "perspective", "fov": CAMERA["fov_deg"], "fov_axis": CAMERA["fov_axis"],
        "near_clip": 0.01, "far_clip": 100.0,
        "to_world": mi.ScalarTransform4f().look_at(origin=list(CAMERA["eye"]),
                                                   target=list(CAMERA["target"]),
                                                   up=list(CAMERA["up"])),
        "sampler": {"type": sampler, "sample_count": spp},
        "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
    }


def _as_lights(light) -> tuple[Light, ...]:
    return (light,) if isinstance(light, Light) else tuple(light)


def mitsuba_scene_dict(quads, light, res: int, spp: int, max_depth: int) -> dict:
    """The Mitsuba scene: perspective sensor matching ``difflight.Camera.look_at`` (Mitsuba's
    ``look_at`` + ``fov_axis='x'`` gives the same image orientation: x right, row 0 at the top;
    checked by ``geometry_check``), box pixel filter, one rectangle per quad; ``light`` is one
    ``Light`` or a sequence of them (emitters ``light``, ``light_1``, ...)."""
    mi = _mitsuba()
    lights = _as_lights(light)
    side = math.isqrt(spp)
    sampler = "stratified" if side * side == spp else "independent"
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth},
        "sensor": sensor_dict(mi, res, spp, sampler),
        "light": _emitter(mi, lights[0]),
    }
    for i, extra in enumerate(lights[1:], 1):
        scene[f"light_{i}"] = _emitter(mi, extra)
    for i, q in enumerate(quads):
        scene[f"quad_{i}_{q.name}"] = {
            "type": "rectangle", "to_world": mi.ScalarTransform4f(quad_to_world(q)),
            "bsdf": {"type": "diffuse",
                     "reflectance": {"type": "rgb", "value": [q.reflectance] * 3}}}
    return scene


def render_mitsuba(quads, light, res: int, spp: int, max_depth: int,
                   passes: int = 1) -> tuple[np.ndarray, float, float | None]:
    """Render with ``passes`` independent seeds of ``spp // passes`` samples each and average.

    Returns (image (res, res, 3) float32, render seconds (mi.render calls only), noise: the
    estimated standard deviation of the averaged image's pixels, from the spread of the passes
    (None with one pass))."""
    mi = _mitsuba()
    per = spp // passes
    scene = mi.load_dict(mitsuba_scene_dict(quads, light, res, per, max_depth))
    images, seconds = [], 0.0
    for seed in range(passes):
        t0 = time.perf_counter()
        img = mi.render(scene, seed=seed, spp=per)
        seconds += time.perf_counter() - t0
        images.append(np.asarray(img, dtype=np.float64)[..., :3])
    stack = np.stack(images)
    noise = None
    if passes > 1:
        noise = float(np.sqrt(np.mean(stack.var(axis=0, ddof=1)) / passes))
    return stack.mean(axis=0).astype(np.float32), seconds, noise


# ----------------------------------------------------------------------------------------
# difflight scene files
# ----------------------------------------------------------------------------------------


def _toml_value(x) -> str:
    if isinstance(x, str):
        return json.dumps(x)
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in x) + "]"
    if isinstance(x, int):
        return str(x)
    return repr(float(round(float(x), 12)))


def _table(header: str, items: dict) -> str:
    return header + "\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in items.items())


def scene_toml(quads, light_tables: list[dict], res: int, comment: str,
               shading: str = "pixel") -> str:
    """A difflight TOML scene with the module's camera, ``quads`` and ``light_tables``."""
    cam = {"eye": list(CAMERA["eye"]), "target": list(CAMERA["target"]),
           "up": list(CAMERA["up"]), "fov_deg": CAMERA["fov_deg"],
           "fov_axis": CAMERA["fov_axis"], "width": res, "height": res}
    parts = ["".join(f"# {line}\n".replace("# \n", "#\n") for line in comment.splitlines()),
             _table("[camera]", cam), _table("[ambient]", {"colour": [0.0, 0.0, 0.0]})]
    names = []
    for q in quads:
        if q.name not in names:
            names.append(q.name)
            parts.append(_table("[[materials]]", {"name": q.name,
                                                  "diffuse": [q.reflectance] * 3}))
    for q in quads:
        parts.append(_table("[[meshes]]", {
            "kind": "quad", "center": list(q.center), "normal": list(q.normal),
            "up": list(q.up), "size": list(q.size), "subdivisions": SUBDIVISIONS,
            "material": q.name}))
    for lt in light_tables:
        parts.append(_table("[[lights]]", lt))
    parts.append(_table("[render]", {"model": "d3d9", "shading": shading}))
    return "\n".join(parts)


def guess_light_table(t: Target) -> dict:
    return {"type": "spot", "position": list(t.guess.get("position", t.light.position)),
            "direction": list(t.guess.get("direction", t.light.direction)),
            "diffuse": GUESS["diffuse"],
            "theta_deg": t.guess["theta_deg"], "phi_deg": t.guess["phi_deg"],
            "falloff": GUESS["falloff"], "attenuation": GUESS["attenuation"]}


def best_falloff(beam_deg: float, cutoff_deg: float) -> tuple[float, float]:
    """D3D9 falloff F whose ramp ((cos a - cos c)/(cos b - cos c))^F best matches Mitsuba's
    linear-in-angle ramp (c - a)/(c - b) on (b, c) (least squares, uniform in angle); returns
    (F, max abs ramp difference)."""
    b, c = math.radians(beam_deg), math.radians(cutoff_deg)
    a = np.linspace(b, c, 4001)[1:-1]
    lin = (c - a) / (c - b)
    tc = (np.cos(a) - math.cos(c)) / (math.cos(b) - math.cos(c))
    fs = np.linspace(0.5, 3.0, 2501)
    err = [np.sum((tc**f - lin) ** 2) for f in fs]
    f = float(fs[int(np.argmin(err))])
    return round(f, 3), float(np.max(np.abs(tc**f - lin)))


def d3d9_equivalent(light: Light) -> dict:
    falloff, ramp_err = best_falloff(light.beam_width, light.cutoff_angle)
    return {"diffuse": [light.intensity / math.pi] * 3, "attenuation": [0.0, 0.0, 1.0],
            "theta_deg": 2 * light.beam_width, "phi_deg": 2 * light.cutoff_angle,
            "falloff": falloff, "falloff_ramp_max_error": round(ramp_err, 4),
            "note": "diffuse = intensity/pi with attenuation (0,0,1) is exact for the "
                    "distance and cosine terms; theta/phi = 2*beam_width/2*cutoff_angle; the "
                    "ramp shapes differ (Mitsuba linear in angle, D3D9 power of cosines), "
                    "falloff is the least-squares match over the penumbra"}


def _difflight_render(toml_path: str) -> np.ndarray:
    import difflight as dl

    scene = dl.load_scene(toml_path)
    return np.asarray(dl.render(scene, shading="pixel", saturate=False), dtype=np.float64)


# ----------------------------------------------------------------------------------------
# Geometry check
# ----------------------------------------------------------------------------------------


def _peak(img: np.ndarray) -> tuple[tuple[int, int], tuple[float, float]]:
    """(argmax (row, col), centroid (row, col) of the pixels above 95% of the max)."""
    lum = img.mean(axis=-1)
    arg = np.unravel_index(int(np.argmax(lum)), lum.shape)
    w = np.where(lum >= 0.95 * lum.max(), lum, 0.0)
    rows, cols = np.indices(lum.shape)
    cen = (float((w * rows).sum() / w.sum()), float((w * cols).sum() / w.sum()))
    return (int(arg[0]), int(arg[1])), cen


def geometry_check(wall: str = "front", res: int = 64, spp: int = 16,
                   workdir: str | None = None) -> dict:
    """Mitsuba vs difflight on a diffuse wall lit by an off-centre POINT light.

    Both images are normalised by their own max (Mitsuba radiance = albedo/pi * I cos/d^2,
    difflight colour = diffuse * Ld * cos/d^2 with attenuation (0,0,1): a constant ratio, 1/pi
    here since Ld = I). Returns the brightest-pixel positions and offset, the intensity
    centroids, the maximum and RMS relative difference where lit (both images > 2% of max,
    pixels next to a silhouette edge excluded), the fraction of pixels whose lit/unlit state
    differs, and the absolute scale ratio mitsuba / difflight (expected 1/pi)."""
    quads = {"front": (WALL,), "oblique": (OBLIQUE_WALL,)}[wall]
    mit, _, _ = render_mitsuba(quads, CHECK_LIGHT, res, spp, max_depth=2)
    mit = mit.astype(np.float64)
    light = {"type": "point", "position": list(CHECK_LIGHT.position),
             "diffuse": [CHECK_LIGHT.intensity] * 3, "attenuation": [0.0, 0.0, 1.0]}
    own_dir = workdir is None
    workdir = tempfile.mkdtemp(prefix="mitsuba_check_") if own_dir else workdir
    path = os.path.join(workdir, f"geometry_check_{wall}.toml")
    with open(path, "w") as fh:
        fh.write(scene_toml(quads, [light], res, f"geometry check ({wall} wall, point light)"))
    dif = _difflight_render(path)
    if own_dir:
        os.remove(path)
        os.rmdir(workdir)
    m_n, d_n = mit / mit.max(), dif / dif.max()
    lit_m, lit_d = m_n.mean(-1) > 0.02, d_n.mean(-1) > 0.02
    lit = lit_m & lit_d
    core = lit.copy()  # drop pixels with an unlit 4-neighbour (silhouette / edge pixels)
    core[1:] &= lit[:-1]
    core[:-1] &= lit[1:]
    core[:, 1:] &= lit[:, :-1]
    core[:, :-1] &= lit[:, 1:]
    rel = np.abs(m_n - d_n)[core] / d_n[core]
    (am, cm), (ad, cd) = _peak(mit), _peak(dif)
    return {
        "wall": wall, "res": res, "spp": spp,
        "argmax_mitsuba": am, "argmax_difflight": ad,
        "argmax_offset_px": float(math.hypot(am[0] - ad[0], am[1] - ad[1])),
        "centroid_mitsuba": [round(c, 3) for c in cm],
        "centroid_difflight": [round(c, 3) for c in cd],
        "centroid_offset_px": float(math.hypot(cm[0] - cd[0], cm[1] - cd[1])),
        "max_rel_diff": float(rel.max()), "rms_rel_diff": float(np.sqrt(np.mean(rel**2))),
        "lit_mismatch_fraction": float(np.mean(lit_m != lit_d)),
        "scale_mitsuba_over_difflight": float(np.median(mit.mean(-1)[core]
                                                        / dif.mean(-1)[core])),
        "lit_pixels_compared": int(core.sum()),
    }


def _print_check(r: dict) -> None:
    print(f"geometry check ({r['wall']} wall, point light at {list(CHECK_LIGHT.position)}, "
          f"{r['res']}x{r['res']}, {r['spp']} spp): brightest pixel (row, col) mitsuba "
          f"{r['argmax_mitsuba']} difflight {r['argmax_difflight']} (offset "
          f"{r['argmax_offset_px']:.2f} px; centroids {r['centroid_offset_px']:.3f} px apart); "
          f"normalised images: max rel diff {100 * r['max_rel_diff']:.2f}%, rms "
          f"{100 * r['rms_rel_diff']:.2f}% over {r['lit_pixels_compared']} px; lit-mask "
          f"mismatch {100 * r['lit_mismatch_fraction']:.2f}%; scale mitsuba/difflight "
          f"{r['scale_mitsuba_over_difflight']:.5f} (1/pi = {1 / math.pi:.5f})")


# ----------------------------------------------------------------------------------------
# Targets
# ----------------------------------------------------------------------------------------


def _light_info(lt: Light) -> dict:
    return {
        "type": "spot", "position": list(lt.position), "direction": list(lt.direction),
        "direction_unit": (np.asarray(lt.direction) / np.linalg.norm(lt.direction)).tolist(),
        "cutoff_angle_deg": lt.cutoff_angle, "beam_width_deg": lt.beam_width,
        "cutoff_angle_full_deg": 2 * lt.cutoff_angle,
        "beam_width_full_deg": 2 * lt.beam_width,
        "intensity": lt.intensity,
        "intensity_units": "radiant intensity, W/sr (RGB [I, I, I]); surface radiance = "
                           "albedo/pi * I * cos / d^2 * profile",
        "profile": "1 for angle <= beam_width, (cutoff - angle)/(cutoff - beam_width) "
                   "linear in angle up to cutoff_angle, 0 beyond (half angles)"}


def _light_text(lt: Light) -> str:
    return (f"cutoff_angle {lt.cutoff_angle:g}, beam_width {lt.beam_width:g} deg (half angles; "
            f"D3D9 full phi ~ {2 * lt.cutoff_angle:g}, theta ~ {2 * lt.beam_width:g}),\n"
            f"intensity {lt.intensity:g} W/sr (D3D9: diffuse {lt.intensity / math.pi:.4f} "
            f"with attenuation [0, 0, 1])")


def light_layout(quads, lights, res: int) -> dict:
    """Where each light's cone (inside ``cutoff_angle``) meets the first quad's plane, per pixel
    of the res x res camera image (pixel-centre rays, exact geometry, no rendering): pixels
    per light, pixels inside two cones, the smallest pixel distance between two lights' discs,
    each disc's bounding rows/cols and whether it reaches the image border."""
    q = quads[0]
    eye, tgt = np.asarray(CAMERA["eye"], float), np.asarray(CAMERA["target"], float)
    fwd = (tgt - eye) / np.linalg.norm(tgt - eye)
    right = np.cross(fwd, CAMERA["up"])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = math.tan(math.radians(CAMERA["fov_deg"]) / 2)
    u = ((np.arange(res) + 0.5) / res * 2 - 1) * half
    cols, rows = np.meshgrid(u, -u)
    rays = fwd + cols[..., None] * right + rows[..., None] * up
    n = np.asarray(q.normal, float)
    s = np.dot(np.asarray(q.center, float) - eye, n) / (rays @ n)
    pts = eye + s[..., None] * rays
    masks = []
    for lt in lights:
        d = np.asarray(lt.direction, float) / np.linalg.norm(lt.direction)
        v = pts - np.asarray(lt.position, float)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        masks.append(np.degrees(np.arccos(np.clip(v @ d, -1.0, 1.0))) < lt.cutoff_angle)
    out = {"method": "pixel-centre camera rays onto the wall plane; a pixel is in a light's "
                     "disc where its angle from the spot axis is below cutoff_angle",
           "lights": []}
    for m in masks:
        idx = np.argwhere(m)
        out["lights"].append({
            "pixels": int(m.sum()),
            "rows": [int(idx[:, 0].min()), int(idx[:, 0].max())] if len(idx) else None,
            "cols": [int(idx[:, 1].min()), int(idx[:, 1].max())] if len(idx) else None,
            "touches_border": bool(m[0].any() or m[-1].any() or m[:, 0].any()
                                   or m[:, -1].any())})
    both = np.zeros((res, res), int)
    for m in masks:
        both += m
    out["pixels_in_two_or_more_discs"] = int((both >= 2).sum())
    gaps = []
    for i in range(len(masks)):
        for j in range(i + 1, len(masks)):
            a, b = np.argwhere(masks[i]), np.argwhere(masks[j])
            gaps.append(float(np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min()))
    out["min_gap_px"] = round(min(gaps), 3) if gaps else None
    return out


def make_target(t: Target, out_dir: str, res: int, spp: int, passes: int) -> dict:
    import difflight as dl

    mi = _mitsuba()
    lights = t.lights
    img, seconds, noise = render_mitsuba(t.quads, lights, res, spp, t.max_depth, passes)
    exr = os.path.join(out_dir, f"{t.name}.exr")
    dl.write_image(exr, img)
    lt = t.light
    head = (f"difflight FIRST GUESS for the Mitsuba 3 target {t.name}.exr "
            f"(written by experiments/make_mitsuba_targets.py).\n"
            f"{t.description}.\n")
    if len(lights) == 1:
        comment = (head + f"True light (Mitsuba spot, see {t.name}.json): {_light_text(lt)}. "
                   f"The light below is deliberately off.\n"
                   f"  fit-light-params {t.name}.exr --scene {t.name}.toml\n")
    else:
        comment = head + f"True lights ({len(lights)} Mitsuba spots, see {t.name}.json):\n"
        for k, x in enumerate(lights):
            comment += (f"{chr(65 + k)}: at {list(x.position)} toward {list(x.direction)}, "
                        f"{_light_text(x)}.\n")
        g = guess_light_table(t)
        comment += (f"The guess below is ONE spot (at {g['position']}, toward "
                    f"{g['direction']}: the wall centre), deliberately off, as from a user who\n"
                    f"believes there is one light; model selection should find two:\n"
                    f"  fit-light-params {t.name}.exr --scene {t.name}.toml --model all\n")
    comment += "Angles are in degrees in this file; colours are linear RGB."
    toml_path = os.path.join(out_dir, f"{t.name}.toml")
    with open(toml_path, "w") as fh:
        fh.write(scene_toml(t.quads, [guess_light_table(t)], res, comment))
    dl.load_scene(toml_path)  # must load

    # How far the D3D9 model is from this target at its closest parameters (not a fit); with
    # several lights, all their equivalents rendered together.
    eqs = [d3d9_equivalent(x) for x in lights]
    eq_tables = [{"type": "spot", "position": list(x.position), "direction": list(x.direction),
                  "diffuse": eq["diffuse"], "theta_deg": eq["theta_deg"],
                  "phi_deg": eq["phi_deg"], "falloff": eq["falloff"],
                  "attenuation": eq["attenuation"]} for x, eq in zip(lights, eqs)]
    with tempfile.TemporaryDirectory() as tmp:
        p = os.path.join(tmp, "eq.toml")
        with open(p, "w") as fh:
            fh.write(scene_toml(t.quads, eq_tables, res, "d3d9 equivalent"))
        eq_img = _difflight_render(p)
    peak = float(img.max())
    rms = float(np.sqrt(np.mean((eq_img - img) ** 2)))
    diffs = {"rms_diff_vs_target_over_max": round(rms / peak, 5),
             "max_abs_diff_vs_target_over_max":
                 round(float(np.abs(eq_img - img).max()) / peak, 5)}
    if len(lights) == 1:
        eq = eqs[0]
        eq.update(diffs)
        light_keys = {"light": _light_info(lt)}
    else:
        eq = {"lights": eqs, **diffs,
              "note": "each light's D3D9 equivalent as for one light; the differences are "
                      "for all of them rendered together"}
        light_keys = {"n_lights": len(lights),
                      "lights": [{"label": chr(65 + k), **_light_info(x)}
                                 for k, x in enumerate(lights)],
                      "light_layout": light_layout(t.quads, lights, res)}

    info = {
        "name": t.name, "description": t.description,
        "image": f"{t.name}.exr", "scene": f"{t.name}.toml",
        "renderer": "mitsuba", "mitsuba_version": mi.__version__, "variant": "scalar_rgb",
        "integrator": {"type": "path", "max_depth": t.max_depth},
        "resolution": [res, res], "spp": spp, "passes": passes,
        "sampler": "stratified" if math.isqrt(spp // passes) ** 2 == spp // passes
                   else "independent",
        "pixel_filter": "box", "render_seconds": round(seconds, 3),
        "noise_std": noise, "max_value": peak, "mean_value": float(img.mean()),
        "camera": {k: (list(v) if isinstance(v, tuple) else v) for k, v in CAMERA.items()},
        "quads": [{"name": q.name, "center": list(q.center), "normal": list(q.normal),
                   "up": list(q.up), "size": list(q.size), "reflectance": q.reflectance}
                  for q in t.quads],
        **light_keys,
        "d3d9_equivalent": eq,
        "first_guess": guess_light_table(t),
    }
    if len(lights) > 1:
        info["first_guess_note"] = ("ONE spot at light A's position aimed at the wall centre "
                                    "(a user who believes there is one light)")
    if t.max_depth > 2:  # share of the light that bounced more than once
        direct, s2, _ = render_mitsuba(t.quads, lights, res, spp, 2, passes)
        seconds += s2
        lit = direct.mean(-1) > 0.02 * direct.max()
        frac = (img - direct).mean(-1)[lit] / np.maximum(img.mean(-1)[lit], 1e-12)
        info["indirect_fraction"] = {"mean_where_lit": round(float(frac.mean()), 5),
                                     "max_where_lit": round(float(frac.max()), 5),
                                     "direct_only_render_seconds": round(s2, 3)}
    with open(os.path.join(out_dir, f"{t.name}.json"), "w") as fh:
        json.dump(info, fh, indent=2)
        fh.write("\n")
    noise_txt = f", noise std {noise:.2e} ({noise / peak:.2e} of max)" if noise else ""
    print(f"{t.name}: {res}x{res}, {spp} spp, max_depth {t.max_depth}: rendered in "
          f"{info['render_seconds']:.2f} s{noise_txt}; max {peak:.4f}; d3d9-equivalent rms "
          f"diff {100 * diffs['rms_diff_vs_target_over_max']:.2f}% of max -> {exr}")
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="tiny run (32x32, 4 spp, spot_wall only) into --out-dir (default: a "
                         "new temporary folder)")
    ap.add_argument("--out-dir", default=None, help=f"output folder (default {DEFAULT_OUT})")
    ap.add_argument("--res", type=int, default=None, help="image size (default 128; quick 32)")
    ap.add_argument("--spp", type=int, default=None,
                    help="samples per pixel (default 512 = 2 seeds x 256; quick 4)")
    ap.add_argument("--only", nargs="+", choices=sorted(ALL_TARGETS), default=None)
    ap.add_argument("--no-check", action="store_true", help="skip the geometry check")
    args = ap.parse_args(argv)

    try:
        mi = _mitsuba()
    except ImportError:
        print("make_mitsuba_targets: needs Mitsuba 3 (pip install mitsuba)", file=sys.stderr)
        return 2
    res = args.res or (32 if args.quick else 128)
    spp = args.spp or (4 if args.quick else 512)
    passes = 2 if spp >= 2 and spp % 2 == 0 else 1
    names = args.only or (["spot_wall"] if args.quick else list(ALL_TARGETS))
    out_dir = args.out_dir or (tempfile.mkdtemp(prefix="mitsuba_targets_") if args.quick
                               else DEFAULT_OUT)
    os.makedirs(out_dir, exist_ok=True)
    print(f"Mitsuba {mi.__version__} ({mi.variant()}), {os.cpu_count()} CPU cores, "
          f"out dir {os.path.abspath(out_dir)}")
    t0 = time.perf_counter()
    for name in names:
        make_target(ALL_TARGETS[name], out_dir, res, spp, passes)
    if not args.no_check:
        walls = ("front",) if args.quick else ("front", "oblique")
        for wall in walls:
            _print_check(geometry_check(wall, res=max(res, 64), spp=16 if args.quick else 64))
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
