"""Scenes: camera, geometry with materials, lights and render settings; TOML scene files."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float

from ._camera import Camera
from ._lights import Light
from ._meshes import Mesh
from ._rasterizer import RasterSettings

__all__ = ["Scene", "load_scene"]


class Scene(eqx.Module):
    """Everything :func:`~difflight.render` needs.

    ``mesh`` is all the scene's meshes merged (per-vertex materials); ``lights`` a tuple of
    lights; ``global_ambient`` and ``background`` (3,) linear RGB; ``model``, ``shading``,
    ``saturate``, ``specular`` and ``raster`` are the default render settings; ``source`` the
    scene file it came from, if any.
    """

    camera: Camera
    mesh: Mesh
    lights: tuple[Light, ...]
    global_ambient: Float[Array, "3"]
    background: Float[Array, "3"]
    model: str = eqx.field(static=True, default="d3d9")
    shading: str = eqx.field(static=True, default="vertex")
    saturate: bool = eqx.field(static=True, default=True)
    specular: bool = eqx.field(static=True, default=False)
    raster: RasterSettings = eqx.field(static=True, default_factory=RasterSettings)
    source: str | None = eqx.field(static=True, default=None)


def load_scene(path) -> Scene:  # replaced by the TOML loader
    raise NotImplementedError
