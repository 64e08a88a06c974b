"""The composer: rasterize -> shade -> blend. Holds no formulas of its own.

Two ways to render:

* ``render(scene)`` rasterizes on every call, so the image is differentiable with respect to
  vertex positions and camera (through SoftRas coverage) as well as lights and materials.
* ``frags = rasterize_scene(scene)`` once, then ``render(scene, lights, fragments=frags)``:
  with geometry and camera fixed (fitting light parameters) one render is per-vertex (or
  per-pixel) lighting plus a gather. ``rasterize_scene`` drops fragment slots whose weight is
  exactly zero everywhere, so this path is exact, not an approximation.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._blending import blend
from ._lighting import MODELS, shade_vertices
from ._lights import as_light_list
from ._rasterizer import Fragments, RasterSettings, plan_raster, rasterize
from ._scene import Scene
from ._shading import SHADINGS, VertexMap, shade_fragments

__all__ = ["render", "rasterize_scene", "plan_scene"]


def plan_scene(scene: Scene, settings: RasterSettings | None = None) -> Scene:
    """Return ``scene`` with bin capacities sized for its geometry (eager; see plan_raster)."""
    settings = scene.raster if settings is None else settings
    planned = plan_raster(scene.mesh.vertices, scene.mesh.faces, scene.camera, settings)
    return dataclasses.replace(scene, raster=planned)


def rasterize_scene(scene: Scene, *, compact: bool = True) -> Fragments:
    """Fragments of ``scene`` for reuse across renders with new lights (eager)."""
    frags = rasterize(scene.mesh.vertices, scene.mesh.faces, scene.camera, scene.raster,
                      partners=scene.mesh.partners)
    return frags.compact(0.0) if compact else frags


@eqx.filter_jit
def _render(scene: Scene, lights, fragments: Fragments | None, model: str, shading: str,
            saturate: bool, specular: bool, check_domain: bool) -> Array:
    if isinstance(fragments, VertexMap):
        mesh = scene.mesh
        colours = shade_vertices(mesh.vertices, mesh.normals, mesh.material, lights,
                                 model=model, global_ambient=scene.global_ambient,
                                 eye=scene.camera.eye, saturate=saturate, specular=specular,
                                 check_domain=check_domain)
        bg = jnp.asarray(scene.background, colours.dtype)
        return fragments.apply(colours) + fragments.background[..., None] * bg
    if fragments is None:
        fragments = rasterize(scene.mesh.vertices, scene.mesh.faces, scene.camera, scene.raster,
                              partners=scene.mesh.partners)
    colours = shade_fragments(fragments, scene.mesh, lights, model=model, shading=shading,
                              global_ambient=scene.global_ambient, eye=scene.camera.eye,
                              saturate=saturate, specular=specular,
                              check_domain=check_domain)
    return blend(fragments, colours, scene.background)


def render(scene: Scene, lights=None, *, model: str | None = None, shading: str | None = None,
           fragments: Fragments | VertexMap | None = None, saturate: bool | None = None,
           specular: bool | None = None, check_domain: bool = True
           ) -> Float[Array, "H W 3"]:
    """Render ``scene`` to an (H, W, 3) linear-radiance image (row 0 at the top).

    Arguments:
        scene: a :class:`Scene` (for example from :func:`load_scene`).
        lights: a light or sequence of lights replacing ``scene.lights``; ``None`` keeps them.
        model: lighting model, default ``scene.model``; ``shading``: ``"vertex"`` or
            ``"pixel"``, default ``scene.shading``; ``saturate``, ``specular``: default from the
            scene.
        fragments: precomputed :func:`rasterize_scene` output (geometry and camera fixed),
            or its :func:`vertex_map` (vertex shading only, fastest); ``None`` rasterizes
            inside the call (differentiable in vertex positions).

    ``jit`` compiled; new light *values* reuse the compiled code.
    """
    model = scene.model if model is None else model
    shading = scene.shading if shading is None else shading
    if model not in MODELS:
        raise ValueError(f"unknown lighting model {model!r}; expected one of {', '.join(MODELS)}")
    if shading not in SHADINGS:
        raise ValueError(f"unknown shading {shading!r}; expected 'vertex' or 'pixel'")
    lights = tuple(as_light_list(scene.lights if lights is None else lights))
    if not lights:
        raise ValueError("render: no lights (the scene has none and none were given)")
    if isinstance(fragments, VertexMap) and shading != "vertex":
        raise ValueError("render: a VertexMap serves vertex shading only; pass the Fragments "
                         "for shading='pixel'")
    if fragments is None and scene.raster.max_faces_per_tile is None:
        if isinstance(scene.mesh.vertices, jax.core.Tracer):
            raise ValueError("render: call difflight.plan_scene(scene) outside jit/grad first "
                             "so the rasterizer's bin capacities are static")
        scene = plan_scene(scene)
    saturate = scene.saturate if saturate is None else saturate
    specular = scene.specular if specular is None else specular
    return _render(scene, lights, fragments, model, shading, bool(saturate), bool(specular),
                   bool(check_domain))
