"""Scenes: camera, geometry with materials, lights and render settings; their planning.

A :class:`Scene` holds everything a render needs; :func:`plan_scene` sizes its rasterizer
bin capacities from its geometry. Scene files (TOML) are read by :mod:`difflight._scene_file`.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
from jaxtyping import Array, Float

from ._camera import Camera
from ._lights import Light
from ._meshes import Mesh
from ._raster_plan import RasterSettings, plan_raster

__all__ = ["Scene", "plan_scene"]


class Scene(eqx.Module):
    """Everything :func:`~difflight.render` needs.

    ``mesh`` is all the scene's meshes merged (per-vertex materials); ``lights`` a tuple of
    lights; ``global_ambient`` and ``background`` (3,) linear RGB; ``model``, ``shading``,
    ``saturate``, ``specular`` and ``raster`` are the default render settings;
    ``normalize_normals`` and ``local_viewer`` the D3D9 render states of those names
    (see :func:`~difflight.shade_vertices`; difflight's default normalises, D3D9's does not);
    ``source`` the scene file it came from, if any, and ``files`` every file it was read
    from (the scene file and its mesh files), so that no output overwrites one.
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
    normalize_normals: bool = eqx.field(static=True, default=True)
    local_viewer: bool = eqx.field(static=True, default=True)
    raster: RasterSettings = eqx.field(static=True, default_factory=RasterSettings)
    source: str | None = eqx.field(static=True, default=None)
    files: tuple[str, ...] = eqx.field(static=True, default=())

    def content(self) -> Scene:
        """The scene without where it came from (``source``, ``files``): what renders and
        compiled programs depend on. Two files of the same content give equal ``content()``
        structures, so they share compiled programs."""
        if self.source is None and not self.files:
            return self
        return dataclasses.replace(self, source=None, files=())


def plan_scene(scene: Scene, settings: RasterSettings | None = None) -> Scene:
    """Return ``scene`` with bin capacities sized for its geometry (eager; see plan_raster)."""
    settings = scene.raster if settings is None else settings
    planned = plan_raster(scene.mesh.vertices, scene.mesh.faces, scene.camera, settings)
    return dataclasses.replace(scene, raster=planned)
