"""TOML scene files: :func:`load_scene` reads one into a planned :class:`~difflight.Scene`.

Every problem is a :class:`SceneError` with a one-line message naming the file, the table
and the key. The light parameters' domain rules are those of :mod:`difflight._lights`
(:data:`~difflight._lights.RULES`), said with the file's key names and units (degrees).
"""

from __future__ import annotations

import difflib
import json
import math
import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import jax.numpy as jnp

from ._arrays import device_array
from ._camera import Camera
from ._lighting import MODELS
from ._lights import DirectionalLight, Light, Material, PointLight, SpotLight, first_broken
from ._meshes import Mesh, box, load_mesh, merge_meshes, quad
from ._raster_plan import RasterSettings
from ._scene import Scene, plan_scene
from ._shading import SHADINGS

__all__ = ["SceneError", "load_scene"]

T = TypeVar("T")


class SceneError(ValueError):
    """A scene file could not be loaded; the message is one line naming the file and key."""


# A value kind: "vec3", "vec2" (lists of finite numbers), "number" (finite int or float, not
# bool), "range" (a number, inf allowed: its domain is the light's rule), "posint", "bool",
# "str", or a tuple of the allowed strings.
Kind = str | tuple[str, ...]

_SECTIONS = ("camera", "ambient", "materials", "meshes", "lights", "render")
_CAMERA: dict[str, Kind] = {"eye": "vec3", "target": "vec3", "up": "vec3", "fov_deg": "number",
                            "fov_axis": ("x", "y"), "width": "posint", "height": "posint",
                            "near": "number", "far": "number"}
_MATERIAL: dict[str, Kind] = {"name": "str", "diffuse": "vec3", "ambient": "vec3",
                              "emissive": "vec3", "specular": "vec3", "power": "number"}
_MESH_KINDS = ("quad", "box", "file")
_MESHES: dict[str, dict[str, Kind]] = {
    "quad": {"kind": _MESH_KINDS, "center": "vec3", "normal": "vec3", "up": "vec3",
             "size": "vec2", "subdivisions": "posint", "material": "str"},
    "box": {"kind": _MESH_KINDS, "center": "vec3", "size": "vec3", "subdivisions": "posint",
            "inward": "bool", "material": "str"},
    "file": {"kind": _MESH_KINDS, "path": "str", "material": "str"},
}
_LIGHT_TYPES = ("directional", "point", "spot")
_COLOURS: dict[str, Kind] = {"diffuse": "vec3", "ambient": "vec3", "specular": "vec3"}
_POINT: dict[str, Kind] = {"type": _LIGHT_TYPES, "position": "vec3", **_COLOURS,
                           "attenuation": "vec3", "range": "range"}
_LIGHTS: dict[str, dict[str, Kind]] = {
    "directional": {"type": _LIGHT_TYPES, "direction": "vec3", **_COLOURS},
    "point": _POINT,
    "spot": {**_POINT, "direction": "vec3", "theta_deg": "number", "phi_deg": "number",
             "falloff": "number"},
}
_REQUIRED_LIGHT = {"directional": ("direction",), "point": ("position",),
                   "spot": ("position", "direction")}
_RENDER: dict[str, Kind] = {"model": MODELS, "shading": SHADINGS, "background": "vec3",
                            "saturate": "bool", "specular": "bool", "sigma": "number",
                            "gamma": "number", "eps": "number", "hard": "bool",
                            "faces_per_pixel": "posint", "tile_size": "posint",
                            "samples": "posint", "psf_sigma_px": "number", "pixel_area": "bool",
                            "normalize_normals": "bool", "local_viewer": "bool"}
_RASTER_KEYS = ("sigma", "gamma", "eps", "hard", "faces_per_pixel", "tile_size", "samples",
                "psf_sigma_px", "pixel_area")


def _show(value: Any) -> str:
    """A value as TOML-ish text for error messages (strings quoted, bools lower case)."""
    return json.dumps(value, default=str)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


class _Table:
    """One TOML table of the scene file, with error messages that name file and section."""

    def __init__(self, file: str, where: str, data: Any):
        self.file, self.where = file, where
        if not isinstance(data, dict):
            raise self.error(f"must be a table, got {_show(data)}")
        self.data: dict[str, Any] = data

    def error(self, message: str) -> SceneError:
        return SceneError(f"{self.file}: {self.where} {message}")

    def read(self, spec: dict[str, Kind], required: tuple[str, ...] = ()) -> dict[str, Any]:
        """The checked values of the keys present (no unknown keys; ``required`` present)."""
        for key in self.data:
            if key not in spec:
                hint = [k for k in spec if k.startswith(key)]
                hint = hint or difflib.get_close_matches(key, spec, n=1, cutoff=0.7)
                tail = f"; did you mean {hint[0]!r}?" if hint else ""
                raise self.error(f"unknown key {key!r} (allowed: {', '.join(spec)}){tail}")
        for key in required:
            if key not in self.data:
                raise self.error(f"missing required key {key!r}")
        return {key: self.value(key, spec[key]) for key in spec if key in self.data}

    def value(self, key: str, kind: Kind) -> Any:
        """``self.data[key]`` checked against ``kind`` (floats for numbers, tuples for lists)."""
        x = self.data[key]
        if isinstance(kind, tuple):
            if not isinstance(x, str) or x not in kind:
                raise self.error(f"{key!r} must be one of {', '.join(kind)}, got {_show(x)}")
            return x
        if kind in ("vec3", "vec2"):
            n = int(kind[-1])
            if not (isinstance(x, list) and len(x) == n and all(map(_is_number, x))):
                raise self.error(f"{key!r} must be a list of {n} numbers, got {_show(x)}")
            if not all(math.isfinite(c) for c in x):
                raise self.error(f"{key!r} must be finite, got {_show(x)}")
            return tuple(float(c) for c in x)
        if kind in ("number", "range"):
            if not _is_number(x):
                raise self.error(f"{key!r} must be a number, got {_show(x)}")
            if kind == "number" and not math.isfinite(x):
                raise self.error(f"{key!r} must be finite, got {_show(x)}")
            return float(x)
        if kind == "posint":
            if not (isinstance(x, int) and not isinstance(x, bool) and x > 0):
                raise self.error(f"{key!r} must be a positive integer, got {_show(x)}")
            return x
        if kind == "bool" and not isinstance(x, bool):
            raise self.error(f"{key!r} must be true or false, got {_show(x)}")
        if kind == "str" and not isinstance(x, str):
            raise self.error(f"{key!r} must be a string, got {_show(x)}")
        return x

    def call(self, make: Callable[..., T], **kwargs: Any) -> T:
        """``make(**kwargs)``, its ValueError re-raised as a SceneError naming this table."""
        try:
            return make(**kwargs)
        except ValueError as e:
            raise self.error(" ".join(str(e).split())) from None


def _camera(t: _Table) -> Camera:
    kw = t.read(_CAMERA, required=("eye", "target", "fov_deg", "width", "height"))
    return t.call(Camera.look_at, **kw)


def _materials(file: str, items: list) -> dict[str, Material]:
    out: dict[str, Material] = {}
    for i, data in enumerate(items):
        t = _Table(file, f"[[materials]][{i}]", data)
        kw = t.read(_MATERIAL, required=("name",))
        name = kw.pop("name")
        if name in out:
            raise t.error(f"material {name!r} is defined twice")
        _check_rules(t, ("power",), kw)
        out[name] = t.call(Material, **kw)
    return out


def _mesh(t: _Table, materials: dict[str, Material], folder: Path) -> Mesh:
    if "kind" not in t.data:
        raise t.error("missing required key 'kind'")
    kind = t.value("kind", _MESH_KINDS)
    kw = t.read(_MESHES[kind], required=("path",) if kind == "file" else ())
    del kw["kind"]
    name = kw.pop("material", None)
    if name is not None and name not in materials:
        defined = ", ".join(materials) or "none"
        raise t.error(f"material {name!r} is not defined (defined: {defined})")
    material = Material() if name is None else materials[name]
    if kind == "quad":
        return t.call(quad, material=material, **kw)
    if kind == "box":
        return t.call(box, material=material, **kw)
    full = folder / kw["path"]
    if not full.is_file():
        raise t.error(f"mesh file {kw['path']!r} not found (looked for {full})")
    return t.call(load_mesh, path=full, material=material)


# The file's names of the fields it spells differently (it writes the cone angles in degrees).
_KEYS = {"theta": "theta_deg", "phi": "phi_deg"}


def _check_rules(t: _Table, params: tuple[str, ...], values: dict[str, Any],
                 shown: dict[str, Any] | None = None) -> None:
    """Raise the first domain rule of ``params`` (:data:`difflight._lights.RULES`) that
    ``values`` (the fields given, in the light's units) break as this table's error, in the
    file's key names and degrees; ``shown``: values as the file wrote them, where they
    differ (the angles)."""
    rule = first_broken(params, values)
    if rule is not None:
        shown = {**values, **(shown or {})}

        def value(field: str) -> str:
            x = shown[field]
            return _show(list(x)) if isinstance(x, tuple) else f"{x:g}"

        raise t.error(rule.say(name=lambda f: _KEYS.get(f, f), value=value, pi="180"))


def _light(t: _Table) -> Light:
    if "type" not in t.data:
        raise t.error("missing required key 'type'")
    kind = t.value("type", _LIGHT_TYPES)
    kw = t.read(_LIGHTS[kind], required=_REQUIRED_LIGHT[kind])
    del kw["type"]
    _check_rules(t, ("direction", "attenuation", "range"), kw)
    if kind == "directional":
        return t.call(DirectionalLight, **kw)
    if kind == "point":
        return t.call(PointLight, **kw)
    degrees = {"theta": kw.pop("theta_deg", 20.0), "phi": kw.pop("phi_deg", 40.0)}  # SpotLight's
    angles = {k: math.radians(v) for k, v in degrees.items()}  # defaults
    _check_rules(t, ("theta", "phi", "falloff"), {**kw, **angles}, degrees)
    return t.call(SpotLight, **angles, **kw)


def _array_of_tables(file: str, doc: dict, name: str) -> list:
    items = doc.get(name, [])
    if not isinstance(items, list):
        raise SceneError(f"{file}: '{name}' must be an array of tables ([[{name}]])")
    return items


def load_scene(path: str | os.PathLike) -> Scene:
    """Load a TOML scene file (format: ``docs/scene-format.md``) into a planned :class:`Scene`.

    Angles are degrees in the file (full cone angles ``theta_deg``, ``phi_deg``; ``fov_deg``)
    and radians in the returned lights. Omitted optional keys take the D3D9 defaults (black
    material ambient/emissive/specular, black light ambient, attenuation (1, 0, 0), infinite
    range); a mesh without ``material`` is white. ``kind = "file"`` mesh paths are relative to
    the scene file's folder. The rasterizer's bin capacities are sized with
    :func:`~difflight.plan_scene`.

    Raises:
        SceneError: (a ``ValueError``) with a one-line message naming the file and the key.
    """
    file = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        # A UTF-8 byte-order mark (Windows editors write one) is not TOML: drop it.
        doc = tomllib.loads(raw.decode("utf-8").removeprefix("\ufeff"))
    except FileNotFoundError:
        raise SceneError(f"{file}: file not found") from None
    except OSError as e:
        raise SceneError(f"{file}: cannot read file ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{file}: TOML syntax error: {' '.join(str(e).split())}") from None
    except UnicodeDecodeError:
        raise SceneError(f"{file}: not UTF-8 text") from None
    for key in doc:
        if key not in _SECTIONS:
            raise SceneError(f"{file}: unknown top-level section or key {key!r} "
                             f"(allowed: {', '.join(_SECTIONS)})")
    if "camera" not in doc:
        raise SceneError(f"{file}: missing required section [camera]")
    camera = _camera(_Table(file, "[camera]", doc["camera"]))
    ambient = _Table(file, "[ambient]", doc.get("ambient", {})).read({"colour": "vec3"})
    render = _Table(file, "[render]", doc.get("render", {}))
    settings = render.read(_RENDER)
    raster = render.call(RasterSettings, **{k: settings.pop(k) for k in _RASTER_KEYS
                                            if k in settings})
    background = settings.pop("background", (0.0, 0.0, 0.0))
    materials = _materials(file, _array_of_tables(file, doc, "materials"))
    folder = Path(path).parent
    tables = _array_of_tables(file, doc, "meshes")
    meshes = [_mesh(_Table(file, f"[[meshes]][{i}]", data), materials, folder)
              for i, data in enumerate(tables)]
    mesh_files = tuple(str(folder / data["path"]) for data in tables
                       if data.get("kind") == "file")
    if not meshes:
        raise SceneError(f"{file}: needs at least one [[meshes]] table")
    lights = tuple(_light(_Table(file, f"[[lights]][{i}]", data))
                   for i, data in enumerate(_array_of_tables(file, doc, "lights")))
    dtype = jnp.result_type(float)
    scene = Scene(camera=camera, mesh=merge_meshes(meshes), lights=lights,
                  global_ambient=device_array(ambient.get("colour", (0.0, 0.0, 0.0)), dtype),
                  background=device_array(background, dtype), raster=raster, source=file,
                  files=(file,) + mesh_files, **settings)
    return plan_scene(scene)
