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
from ._raster_plan import _CHECK_PIXELS, Fragments, check_memory, raster_work
from ._rasterizer import rasterize
from ._scene import Scene, plan_scene
from ._sensor import expose, optics
from ._shading import SHADINGS, SlotMap, VertexMap, shade_fragments

__all__ = ["render", "rasterize_scene", "with_sensor", "lighting_options", "light_vertices",
           "apply_vertex_map"]


def with_sensor(scene: Scene, samples: int | None = None, psf_sigma_px: float | None = None,
                pixel_area: bool | None = None, *, plan: bool = True) -> Scene:
    """``scene`` with other sensor settings (``None`` keeps one). A new ``samples`` resets
    the bin capacities, which depend on it; ``plan`` sizes them again (eager)."""
    raster = scene.raster
    changes = {}
    if samples is not None and int(samples) != raster.samples:
        changes.update(samples=int(samples), max_faces_per_tile=None, max_tile_pairs=None)
    if psf_sigma_px is not None and float(psf_sigma_px) != raster.psf_sigma_px:
        changes.update(psf_sigma_px=float(psf_sigma_px))
    if pixel_area is not None and pixel_area != raster.pixel_area:
        changes.update(pixel_area=pixel_area)
    if not changes:
        return scene
    scene = dataclasses.replace(scene, raster=dataclasses.replace(raster, **changes))
    return plan_scene(scene) if plan and raster.max_faces_per_tile is not None else scene


def rasterize_scene(scene: Scene, *, compact: bool = True) -> Fragments:
    """Fragments of ``scene`` for reuse across renders with new lights (eager)."""
    frags = rasterize(scene.mesh.vertices, scene.mesh.faces, scene.camera, scene.raster,
                      partners=scene.mesh.partners)
    return frags.compact(0.0) if compact else frags


def lighting_options(scene: Scene, model: str, saturate: bool, specular: bool,
                     check_domain: bool) -> dict:
    """The keyword arguments of :func:`shade_vertices` for ``scene``'s camera and states."""
    return dict(model=model, global_ambient=scene.global_ambient, eye=scene.camera.eye,
                view_direction=-scene.camera.rotation[2], saturate=saturate,
                specular=specular, check_domain=check_domain,
                normalize_normals=scene.normalize_normals, local_viewer=scene.local_viewer)


def light_vertices(scene: Scene, lights, **options) -> Array:
    """(V, 3) colours of the mesh vertices (``options``: :func:`lighting_options`)."""
    mesh = scene.mesh
    return shade_vertices(mesh.vertices, mesh.normals, mesh.material, lights, **options)


def apply_vertex_map(scene: Scene, vmap: VertexMap, values: Array, background: Array
                     ) -> Array:
    """Image of per-vertex ``values`` (V, C, ...) through ``vmap`` (sub-pixels resolved),
    plus ``background`` (C, ...) where nothing covers, then the pixel-area correction and
    optical blur: (H, W, C, ...)."""
    flat = vmap.apply(values.reshape(values.shape[0], -1))
    image = flat.reshape(flat.shape[:2] + values.shape[1:])
    weight = vmap.background.reshape(vmap.background.shape + (1,) * (values.ndim - 1))
    raster = scene.raster
    return optics(image + weight * background, raster.samples, raster.psf_sigma_px,
                  raster.pixel_area)


@eqx.filter_jit
def _render(scene: Scene, lights, fragments: Fragments | None, model: str, shading: str,
            saturate: bool, specular: bool, check_domain: bool) -> Array:
    options = lighting_options(scene, model, saturate, specular, check_domain)
    if isinstance(fragments, VertexMap):
        colours = light_vertices(scene, lights, **options)
        return apply_vertex_map(scene, fragments, colours,
                                jnp.asarray(scene.background, colours.dtype))
    if isinstance(fragments, SlotMap):
        colours = shade_fragments(fragments.slots, scene.mesh, lights, shading="pixel",
                                  **options)
        image = fragments.apply(colours.reshape(-1, 3),
                                jnp.asarray(scene.background, colours.dtype))
        return expose(image, scene.raster.samples, scene.raster.psf_sigma_px,
                      scene.raster.pixel_area)
    if fragments is None:
        fragments = rasterize(scene.mesh.vertices, scene.mesh.faces, scene.camera, scene.raster,
                              partners=scene.mesh.partners)
    colours = shade_fragments(fragments, scene.mesh, lights, shading=shading, **options)
    return expose(blend(fragments, colours, scene.background), scene.raster.samples,
                  scene.raster.psf_sigma_px, scene.raster.pixel_area)


def render(scene: Scene, lights=None, *, model: str | None = None, shading: str | None = None,
           fragments: Fragments | VertexMap | SlotMap | None = None, saturate: bool | None = None,
           specular: bool | None = None, check_domain: bool = True,
           samples: int | None = None, psf_sigma_px: float | None = None,
           pixel_area: bool | None = None) -> Float[Array, "H W 3"]:
    """Render ``scene`` to an (H, W, 3) linear-radiance image (row 0 at the top).

    Arguments:
        scene: a :class:`Scene` (for example from :func:`load_scene`).
        lights: a light or sequence of lights replacing ``scene.lights``; ``None`` keeps them.
        model: lighting model, default ``scene.model``; ``shading``: ``"vertex"`` or
            ``"pixel"``, default ``scene.shading``; ``saturate``, ``specular``: default from the
            scene.
        fragments: precomputed :func:`rasterize_scene` output (geometry and camera fixed),
            or its :func:`vertex_map` (vertex shading only, fastest) or ``slot_map`` (pixel
            shading only, the live slots alone); ``None`` rasterizes
            inside the call (differentiable in vertex positions).
        samples: N x N sub-pixel samples per pixel, default ``scene.raster.samples``;
            ``psf_sigma_px``: Gaussian optical blur in pixels, default
            ``scene.raster.psf_sigma_px``; ``pixel_area``: the second-order pixel-area
            correction, default ``scene.raster.pixel_area`` (see :mod:`difflight._sensor`).
            Fragments passed
            in must have been made with the same ``samples``.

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
    if isinstance(fragments, SlotMap) and shading != "pixel":
        raise ValueError("render: a SlotMap serves pixel shading only; pass the Fragments "
                         "or a VertexMap for shading='vertex'")
    scene = with_sensor(scene, samples, psf_sigma_px, pixel_area, plan=False)
    if fragments is not None:
        n, cam = scene.raster.samples, scene.camera
        if isinstance(fragments, VertexMap):
            got = (fragments.samples,) + fragments.background.shape
            want = (n, cam.height, cam.width)
        else:
            got, want = fragments.background.shape, (cam.height * n, cam.width * n)
        if got != want:
            raise ValueError(f"render: the fragments were made for {got} but the camera "
                             f"({cam.width}x{cam.height}) with samples={n} needs {want}; "
                             "rasterize the scene with its own settings")
    if fragments is None and scene.raster.max_faces_per_tile is None:
        if isinstance(scene.mesh.vertices, jax.core.Tracer):
            raise ValueError("render: call difflight.plan_scene(scene) outside jit/grad first "
                             "so the rasterizer's bin capacities are static")
        scene = plan_scene(scene)
    saturate = bool(scene.saturate if saturate is None else saturate)
    specular = bool(scene.specular if specular is None else specular)
    scene = scene.content()
    cam, n = scene.camera, scene.raster.samples
    if (fragments is None and not isinstance(scene.mesh.vertices, jax.core.Tracer)
            and cam.width * cam.height * n * n >= _CHECK_PIXELS):
        check_memory(lambda: jax.jit(lambda sc, lt: _render(
            sc, lt, None, model, shading, saturate, specular, bool(check_domain))).lower(
                scene, lights),
            "rendering " + raster_work(cam, scene.raster, scene.mesh.num_faces),
            key=("render", cam.width, cam.height, scene.raster, scene.mesh.vertices.shape,
                 scene.mesh.num_faces, str(scene.mesh.vertices.dtype), model, shading,
                 saturate, specular))
    return _render(scene, lights, fragments, model, shading, saturate, specular,
                   bool(check_domain))
