"""Rasterizer planning and binning: settings, the output type, tiles, capacities, memory.

The first stages of the rasterizer pipeline (see :mod:`difflight._rasterizer` for the
whole):

1. Project the vertices with the camera and cull faces (:func:`_face_screen`).
2. Bin faces into ``tile_size`` x ``tile_size`` pixel tiles: every face lists the tiles its
   screen bounding box, grown by the SoftRas cut-off radius, touches; the (tile, face) pairs
   are sorted by tile and, within a tile, by nearest depth (:func:`_pairs`).

and what is decided before a rasterization runs: the static :class:`RasterSettings`, the bin
capacities :func:`plan_raster` sizes from the geometry (eager), and :func:`check_memory`,
which refuses work that would not fit the device's free memory before it is allocated. The
output type :class:`Fragments` is defined here too, so that shading and blending need not
import the rasterization kernel.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._arrays import device_array
from ._camera import Camera
from ._export import exportable

__all__ = ["RasterSettings", "Fragments", "plan_raster", "RasterOverflowWarning",
           "check_memory", "raster_work"]

# D_j below this is treated as zero coverage: d^2 > ln(1/1e-4 - 1) sigma (reference section 5).
_COVERAGE_EPS = 1e-4
_CUTOFF = math.log(1.0 / _COVERAGE_EPS - 1.0)


class RasterOverflowWarning(UserWarning):
    """Some (tile, face) pairs did not fit the bin capacity and were not rasterized."""


class RasterSettings(eqx.Module):
    """Static rasterizer settings (changing one recompiles).

    ``sigma``: SoftRas edge blur in squared NDC units. ``gamma``: depth-aggregation temperature.
    ``eps``: background's normalised inverse depth. ``hard``: plain z-buffered rasterization
    (one face per pixel, no blur; gradients flow to colours but not to vertex positions).
    ``faces_per_pixel``: K. ``tile_size``: bin size in pixels. ``max_faces_per_tile`` and
    ``max_tile_pairs``: bin capacities; ``None`` lets :func:`plan_raster` size them from the
    actual geometry (needs concrete, not traced, vertex positions).

    ``samples``: N x N stratified sub-pixel positions per pixel; the fragments then hold
    (H N, W N) sub-pixels, which the renderer averages (:mod:`difflight._sensor`).
    ``psf_sigma_px``: Gaussian optical blur of the resolved image, in pixels (0: none).
    ``pixel_area``: correct the sub-pixel average to the pixel's area integral to second order
    (a 3-tap stencil, :func:`difflight._sensor.area`); for photos, the cheap alternative to
    more ``samples``.
    """

    sigma: float = eqx.field(static=True, default=1e-5)
    gamma: float = eqx.field(static=True, default=1e-4)
    eps: float = eqx.field(static=True, default=1e-3)
    hard: bool = eqx.field(static=True, default=False)
    faces_per_pixel: int = eqx.field(static=True, default=8)
    tile_size: int = eqx.field(static=True, default=8)
    max_faces_per_tile: int | None = eqx.field(static=True, default=None)
    max_tile_pairs: int | None = eqx.field(static=True, default=None)
    samples: int = eqx.field(static=True, default=1)
    psf_sigma_px: float = eqx.field(static=True, default=0.0)
    pixel_area: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if not self.hard and not (self.sigma > 0 and self.gamma > 0):
            raise ValueError("RasterSettings needs sigma > 0 and gamma > 0 in soft mode")
        if self.faces_per_pixel < 1 or self.tile_size < 1:
            raise ValueError("RasterSettings needs faces_per_pixel >= 1 and tile_size >= 1")
        if int(self.samples) != self.samples or not 1 <= self.samples <= 16:
            raise ValueError(f"RasterSettings samples must be an integer in [1, 16] (N x N "
                             f"sub-pixels per pixel), got {self.samples}")
        if not (math.isfinite(self.psf_sigma_px) and 0 <= self.psf_sigma_px <= 64):
            raise ValueError(f"RasterSettings psf_sigma_px must be in [0, 64] pixels, got "
                             f"{self.psf_sigma_px}")
        if not isinstance(self.pixel_area, bool):
            raise ValueError(f"RasterSettings pixel_area must be true or false, got "
                             f"{self.pixel_area!r}")

    @property
    def radius_ndc(self) -> float:
        """Distance beyond which a face's coverage is negligible (0 in hard mode)."""
        return 0.0 if self.hard else math.sqrt(_CUTOFF * self.sigma)


class Fragments(eqx.Module):
    """What each pixel sees: for each of K slots, a face and where on it.

    ``pix_to_face`` (H, W, K) int32 face index, -1 for an empty slot; ``bary`` (H, W, K, 3)
    perspective-correct barycentrics (clipped to the triangle for pixels outside it);
    ``weights`` (H, W, K) SoftRas aggregation weights (0 for empty slots); ``background``
    (H, W) the background's weight (``weights.sum(-1) + background == 1``); ``zbuf`` (H, W, K)
    view depth; ``dists`` (H, W, K) signed squared distance to the face's boundary edges in
    NDC units (> 0 inside; ``_rasterizer._FAR`` scaled for a face with no boundary edge);
    ``overflow`` () number of (tile, face) pairs dropped by the bin capacity. With
    ``RasterSettings.samples`` N > 1, H and W count sub-pixels (N times the camera's).
    """

    pix_to_face: Int[Array, "H W K"]
    bary: Float[Array, "H W K 3"]
    weights: Float[Array, "H W K"]
    background: Float[Array, "H W"]
    zbuf: Float[Array, "H W K"]
    dists: Float[Array, "H W K"]
    overflow: Int[Array, ""]

    def compact(self, threshold: float = 0.0) -> Fragments:
        """Drop slots whose weight is <= ``threshold`` everywhere beyond the busiest pixel.

        Slots are reordered by weight and K is cut to the largest number of slots above the
        threshold at any pixel; the dropped weight (at most ``K * threshold`` per pixel) is
        moved to nothing, so ``threshold=0`` is exact. Eager only (K depends on the data).
        """
        keep = max(int(_busiest(self.weights, threshold)), 1)
        return _by_weight(self, keep)


# Two compiled programs, not ~15 eagerly dispatched ones (each compiles in a fresh process).
@eqx.filter_jit
def _busiest(weights, threshold: float):
    return jnp.max(jnp.sum(weights > threshold, axis=-1))


@functools.partial(jax.jit, static_argnums=1)
def _by_weight(fr: Fragments, keep: int) -> Fragments:
    order = jnp.argsort(-fr.weights, axis=-1)
    take = lambda x: jnp.take_along_axis(x, order, axis=-1)[..., :keep]  # noqa: E731
    bary = jnp.take_along_axis(fr.bary, order[..., None], axis=-2)[..., :keep, :]
    return Fragments(pix_to_face=take(fr.pix_to_face), bary=bary, weights=take(fr.weights),
                     background=fr.background, zbuf=take(fr.zbuf), dists=take(fr.dists),
                     overflow=fr.overflow)


# ----------------------------------------------------------------------------------------
# Projection and binning (pipeline steps 1 and 2)
# ----------------------------------------------------------------------------------------

def _cross2(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _face_screen(verts: Array, faces: Array, camera: Camera):
    """Screen triangles (F, 3, 2), their vertex depths (F, 3) and which faces are rasterized
    (not culled by ``near`` or ``far``, not degenerate on screen): step 1."""
    uv, depth = camera.project(verts)
    tri = uv[faces]  # (F, 3, 2)
    tri_depth = depth[faces]  # (F, 3)
    area = _cross2(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    alive = (jnp.all(tri_depth > camera.near, -1) & jnp.any(tri_depth < camera.far, -1)
             & (jnp.abs(area) > 1e-12))
    return tri, tri_depth, alive


def _tile_ranges(tri, alive, camera: Camera, settings: RasterSettings):
    """Per face: inclusive tile ranges (tx0, tx1, ty0, ty1) and the number of tiles touched."""
    T = settings.tile_size
    ndc_scale = 2.0 / min(camera.width, camera.height)
    r = settings.radius_ndc / ndc_scale + 1e-3  # pixels
    lo = jnp.min(tri, axis=1) - r
    hi = jnp.max(tri, axis=1) + r
    # Pixel columns j whose centre j + 0.5 lies in [lo, hi].
    j0 = jnp.maximum(jnp.ceil(lo[:, 0] - 0.5), 0).astype(jnp.int32)
    j1 = jnp.minimum(jnp.floor(hi[:, 0] - 0.5), camera.width - 1).astype(jnp.int32)
    i0 = jnp.maximum(jnp.ceil(lo[:, 1] - 0.5), 0).astype(jnp.int32)
    i1 = jnp.minimum(jnp.floor(hi[:, 1] - 0.5), camera.height - 1).astype(jnp.int32)
    visible = alive & (j0 <= j1) & (i0 <= i1)
    tx0, tx1, ty0, ty1 = j0 // T, j1 // T, i0 // T, i1 // T
    count = jnp.where(visible, (tx1 - tx0 + 1) * (ty1 - ty0 + 1), 0)
    return tx0, tx1, ty0, count


def _grid_tiles(camera: Camera, settings: RasterSettings) -> tuple[int, int]:
    T = settings.tile_size
    return -(-camera.width // T), -(-camera.height // T)


def _pairs(tri, tri_depth, alive, camera, settings, max_pairs: int):
    """(tile, face) pairs sorted by tile then depth, padded to ``max_pairs``: step 2."""
    nx, ny = _grid_tiles(camera, settings)
    n_tiles = nx * ny
    tx0, tx1, ty0, count = _tile_ranges(tri, alive, camera, settings)
    ends = jnp.cumsum(count)
    total = ends[-1]
    starts = ends - count
    k = jnp.arange(max_pairs, dtype=jnp.int32)
    face = jnp.clip(jnp.searchsorted(ends, k, side="right"), 0, tri.shape[0] - 1).astype(
        jnp.int32)
    off = k - starts[face]
    width = tx1[face] - tx0[face] + 1
    tile = (ty0[face] + off // width) * nx + tx0[face] + off % width
    valid = k < total
    tile = jnp.where(valid, tile, n_tiles)
    near = jnp.min(tri_depth, -1)[face]
    tile_s, _, face_s = jax.lax.sort((tile, near, face), num_keys=2)
    return tile_s, face_s, total, n_tiles


@exportable
def _pair_total(verts, faces, camera, settings):
    tri, _, alive = _face_screen(verts, faces, camera)
    return jnp.sum(_tile_ranges(tri, alive, camera, settings)[3])


@exportable
def _bin_stats(verts, faces, camera, settings, max_pairs: int):
    tri, tri_depth, alive = _face_screen(verts, faces, camera)
    _, _, _, count = _tile_ranges(tri, alive, camera, settings)
    total = jnp.sum(count)
    tile_s, _, _, n_tiles = _pairs(tri, tri_depth, alive, camera, settings, max_pairs)
    per_tile = jnp.bincount(tile_s, length=n_tiles + 1)[:n_tiles]
    return total, jnp.max(per_tile)


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)


def plan_raster(verts, faces, camera: Camera, settings: RasterSettings | None = None
                ) -> RasterSettings:
    """Fill in ``max_tile_pairs`` and ``max_faces_per_tile`` from the geometry (eager).

    Sizes are rounded up (pairs to a power of two, per-tile capacity to a multiple of 8) so that
    small geometry changes reuse the compiled code.
    """
    settings = RasterSettings() if settings is None else settings
    if settings.max_faces_per_tile is not None and settings.max_tile_pairs is not None:
        return settings
    if isinstance(verts, jax.core.Tracer):
        raise ValueError(
            "rasterize: inside jit the bin capacities must be static; call plan_raster(...) "
            "outside jit and pass its RasterSettings (max_faces_per_tile, max_tile_pairs)")
    verts = device_array(verts)
    faces = device_array(faces, np.int32)
    camera = camera.subsampled(settings.samples)
    total = int(_pair_total(verts, faces, camera, settings))
    max_pairs = settings.max_tile_pairs or 1 << max(int(total - 1).bit_length(), 4)
    _, per_tile = _bin_stats(verts, faces, camera, settings, max_pairs)
    per_tile = settings.max_faces_per_tile or _round_up(int(per_tile), 8)
    return dataclasses.replace(settings, max_faces_per_tile=per_tile, max_tile_pairs=max_pairs)


# ----------------------------------------------------------------------------------------
# Memory
# ----------------------------------------------------------------------------------------

# From this many (sub-)pixels on, an eager rasterize first asks XLA how much memory the
# compiled rasterizer needs and refuses a request that does not fit (one extra compile).
_CHECK_PIXELS = 2048 * 2048


def _available_bytes() -> tuple[int | None, str]:
    """Free memory of this process's first device: the accelerator's own, or the machine's
    (``local_devices``: under ``jax.distributed``, ``devices()[0]`` is process 0's)."""
    device = jax.local_devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0), str(device.device_kind)
    try:
        with open("/proc/meminfo") as f:
            kb = next(int(x.split()[1]) for x in f if x.startswith("MemAvailable"))
        return kb * 1024, "this machine (CPU)"
    except (OSError, StopIteration, ValueError):
        return None, "this machine"


_FITS_IN_MEMORY: set = set()  # keys of work already found to fit (checked once per process)


def check_memory(lower, what: str, key=None) -> None:
    """Refuse, before allocating, work that needs more memory than is free: ``lower()``
    returns the ``jax.jit(...).lower(...)`` of the work, whose compiled memory analysis
    (temporaries and outputs) is held against the device's free memory; ``what`` describes
    the work for the message. ``key`` (hashable: the work's shapes and settings) skips the
    check, and its compile, for work of that key that fitted before."""
    if key is not None and key in _FITS_IN_MEMORY:
        return
    try:
        m = lower().compile().memory_analysis()
    except Exception:  # noqa: BLE001 - backends without the analysis: nothing to check
        return
    if m is None:
        return
    need = int(m.temp_size_in_bytes) + int(m.output_size_in_bytes)
    have, where = _available_bytes()
    if have is not None and need > have:
        raise ValueError(f"{what} needs {need / 2**30:.1f} GiB but {have / 2**30:.1f} GiB is "
                         f"free on {where}; use a smaller camera, fewer samples or fewer "
                         "faces")
    if key is not None:
        _FITS_IN_MEMORY.add(key)


def raster_work(camera: Camera, settings: RasterSettings, faces: int) -> str:
    """'W x H pixels (N x N samples each) with F faces' for messages."""
    n = settings.samples
    return (f"{camera.width}x{camera.height} pixels ({n}x{n} samples each) with {faces} "
            "faces")

