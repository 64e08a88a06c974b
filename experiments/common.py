"""Pieces shared by the experiment scripts: folders, the machine line, the scenes (a wall in
front of one camera, spot lights given in degrees), photo-like targets, the CLI command,
timing, table rows and markdown.

Scripts run as ``python experiments/NAME.py`` import this module as ``common`` (a script's
folder is on ``sys.path``); the tests import it through pytest's ``pythonpath`` setting.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import platform
import shutil
import statistics
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
DATA = os.path.join(HERE, "..", "data")

# (black, white) censoring levels of an 8-bit sRGB image, linear: code 0 means "below half a
# code step", code 255 "at least 1".
EIGHT_BIT = (float(dl.srgb_to_linear(np.asarray(0.5 / 255))), 1.0)


def photo(image: np.ndarray, rng: np.random.Generator, noise: float = 0.01) -> np.ndarray:
    """As a photo arrives: + Gaussian noise (sigma = noise x peak), clip, sRGB 8-bit, decode."""
    noisy = image + rng.normal(0.0, noise * float(image.max()), image.shape)
    codes = np.round(dl.linear_to_srgb(np.clip(noisy, 0.0, 1.0)) * 255.0) / 255.0
    return dl.srgb_to_linear(codes).astype(np.float32)


def machine() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
            f"({jax.default_backend()})")


def write_text(out_dir: str, name: str, text: str) -> str:
    """Write ``text`` to ``out_dir/name`` (the folder made if missing); the path."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, name)
    with open(path, "w") as f:
        f.write(text)
    return path


# ------------------------------------------------------------------------------------------
# Scenes
# ------------------------------------------------------------------------------------------

def wall_scene(res: int, subdiv: int, lights: Sequence, *, tilt_deg: float = 0.0,
               size: float = 3.0, fov_deg: float = 39.6, albedo: float = 0.7,
               shading: str = "vertex") -> dl.Scene:
    """A ``size`` x ``size`` wall of ``subdiv`` x ``subdiv`` cells (grey ``albedo``) at the
    origin, facing the camera 3 units away at -y (up +z, ``fov_deg`` across x, ``res`` x
    ``res`` pixels) and turned ``tilt_deg`` about z; no ambient light, black background."""
    t = math.radians(tilt_deg)
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), fov_deg, "x", res, res)
    mesh = dl.quad((0, 0, 0), (math.sin(t), -math.cos(t), 0.0), (0, 0, 1), (size, size), subdiv,
                   dl.Material(diffuse=(albedo,) * 3))
    return dl.plan_scene(dl.Scene(camera=cam, mesh=mesh, lights=tuple(lights),
                                  global_ambient=jnp.zeros(3), background=jnp.zeros(3),
                                  shading=shading))


def spot(theta_deg: float, phi_deg: float, *, falloff: float = 1.0,
         attenuation=(1.0, 0.0, 0.0), position=(0.0, -1.2, 0.0), direction=(0.0, 1.0, 0.0),
         diffuse=1.0) -> dl.SpotLight:
    """A spot light from full cone angles in degrees (``diffuse`` a grey level or RGB)."""
    if np.ndim(diffuse) == 0:
        diffuse = (float(diffuse),) * 3
    return dl.SpotLight(position, direction, diffuse=diffuse, theta=math.radians(theta_deg),
                        phi=math.radians(phi_deg), falloff=falloff, attenuation=attenuation)


def with_lights(scene: dl.Scene, lights: Sequence) -> dl.Scene:
    """``scene`` with other lights (e.g. the first guess of a fit that takes its guess from
    the scene, as :func:`difflight.select_model` does)."""
    return dataclasses.replace(scene, lights=tuple(lights))


def bench_scene(res: int, subdiv: int) -> dl.Scene:
    """The benchmark scene: a 3x3 wall facing the camera, ``subdiv`` x ``subdiv`` cells, one
    spot (theta 25, phi 50, falloff 1, attenuation (0.2, 0, 1)) at (0.05, -1.2, 0.02)."""
    return wall_scene(res, subdiv, [spot(25, 50, falloff=1.0, attenuation=(0.2, 0.0, 1.0),
                                         position=(0.05, -1.2, 0.02))])


def spot_params(light: dl.SpotLight):
    """The spot's differentiable parameters, as one tuple (see :func:`with_params`)."""
    return (light.position, light.direction, light.theta, light.phi, light.falloff,
            light.attenuation)


def with_params(light: dl.SpotLight, p) -> dl.SpotLight:
    pos, dirn, theta, phi, falloff, att = p
    return dl.SpotLight(pos, dirn, light.diffuse, light.ambient, theta, phi, falloff, att)


def demo_scenes(folder: str, res: int, *, subdiv: int | None = None, theta: float = 18.0,
                phi: float = 58.0, diffuse: float | None = None) -> tuple[str, str]:
    """``data/demo_scene.toml`` at ``res`` x ``res`` (and ``subdiv`` cells) written to
    ``folder`` as ``true.toml``, and as ``guess.toml`` with the spot's first guess changed
    (theta, phi, and diffuse where given); their paths."""
    with open(os.path.join(DATA, "demo_scene.toml")) as f:
        demo = f.read()
    demo = demo.replace("width = 256", f"width = {res}").replace("height = 256",
                                                                 f"height = {res}")
    if subdiv is not None:
        demo = demo.replace("subdivisions = 64", f"subdivisions = {subdiv}")
    guess = (demo.replace("theta_deg = 25.0", f"theta_deg = {theta}")
             .replace("phi_deg = 50.0", f"phi_deg = {phi}"))
    if diffuse is not None:
        guess = guess.replace("diffuse = [1.0, 1.0, 1.0]",
                              f"diffuse = [{diffuse}, {diffuse}, {diffuse}]")
    paths = os.path.join(folder, "true.toml"), os.path.join(folder, "guess.toml")
    for path, text in zip(paths, (demo, guess)):
        with open(path, "w") as f:
            f.write(text)
    return paths


def naive_raster():
    """``tests/naive_raster.py``, the dense reference rasterizer of the tests, loaded from its
    file (the tests folder is no package, and a script's ``sys.path`` holds only its own
    folder)."""
    mod = sys.modules.get("naive_raster")
    if mod is None:
        path = os.path.join(HERE, "..", "tests", "naive_raster.py")
        spec = importlib.util.spec_from_file_location("naive_raster", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["naive_raster"] = mod
        spec.loader.exec_module(mod)
    return mod


# ------------------------------------------------------------------------------------------
# The command line, timing
# ------------------------------------------------------------------------------------------

def cli(*args: str) -> list[str]:
    """The command running difflight's CLI with ``args``: the ``difflight`` console script of
    this Python's environment, else the one on PATH, else ``python -m difflight._cli``
    (difflight importable but not installed, e.g. through ``PYTHONPATH``)."""
    exe = os.path.join(os.path.dirname(sys.executable), "difflight")
    if not os.path.exists(exe):
        exe = shutil.which("difflight")
        if exe is None:
            return [sys.executable, "-m", "difflight._cli", *args]
    return [exe, *args]


def median_ms(fn, *args, repeats: int) -> float:
    """Median milliseconds of ``fn(*args)`` over ``repeats`` calls after one untimed call
    (compilation, warm-up)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


# ------------------------------------------------------------------------------------------
# Rows and tables
# ------------------------------------------------------------------------------------------

def fit_row(result: dl.FitResult, light: int = 0) -> dict:
    """``result.row(light)`` (status, iterations, times, the light in degrees with standard
    deviations, rank, image errors) plus the light's ``attenuation`` as a list, what the image
    left ``undetermined`` and the reported ``std`` of that light."""
    row = result.row(light)
    row["attenuation"] = [row[k] for k in ("att0", "att1", "att2") if k in row]
    row["undetermined"] = list(result.identifiability.undetermined)
    row["std"] = result.std[light] if result.std else {}
    return row


def param_name(name: str) -> str:
    """A reported parameter name without its light and index: ``light0.attenuation[1]`` ->
    ``attenuation``."""
    return name.split(".")[-1].split("[")[0]


def md_row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def md_table(header: Sequence[str], rows=()) -> list[str]:
    """A markdown table's lines: the header, its rule and one line per row of cells."""
    return [md_row(header), "|" + "---|" * len(header)] + [md_row(r) for r in rows]
