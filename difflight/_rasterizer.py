"""Tiled soft rasterizer (SoftRas coverage, PyTorch3D-style binning) producing ``Fragments``.

This module is the per-pixel stage, steps 3 and 4 below (candidate search, coverage and
aggregation), and :func:`rasterize`, which runs the whole pipeline. Steps 1 and 2
(projection, binning), the settings, the output type, the bin-capacity planning and the
memory check are :mod:`difflight._raster_plan`.

Pipeline (all ``jit``-compiled, static shapes):

1. Project the vertices with the camera (differentiable).
2. Bin faces into ``tile_size`` x ``tile_size`` pixel tiles: every face lists the tiles its
   screen bounding box, grown by the SoftRas cut-off radius, touches; the (tile, face) pairs are
   sorted by tile and, within a tile, by nearest depth, and each tile keeps at most
   ``max_faces_per_tile`` of them. Pairs that do not fit are *counted* in
   ``Fragments.overflow`` (never dropped silently). Cost: O(F + pairs log pairs).
3. For every pixel, among its tile's candidates keep the ``faces_per_pixel`` nearest (in depth)
   faces whose coverage is not negligible. Cost: O(pixels x max_faces_per_tile).
   Faces of one surface do not blend across the edges they share (:func:`edge_boundary`):
   a shared edge is a hard cut, one line that both faces evaluate from the same numbers, so
   each pixel near it belongs to exactly one of them and is shaded exactly. Soft coverage
   comes from the *boundary* edges alone (open edges, silhouettes, edges next to culled
   faces), where geometry gradients matter. Plain SoftRas blends neighbouring faces along
   every interior edge with barycentrics clipped to each face, which was up to 20% off the
   exact shading along a sharp cone edge.
4. For the kept faces recompute, differentiably in the vertex positions: perspective-correct
   barycentrics, signed squared distance to the face's boundary edges in NDC units and depth;
   then the SoftRas aggregation weights (reference section 5; Liu et al. 2019):
   ``D_j = sigmoid(delta_j d_j^2 / sigma)``,
   ``w_j = D_j exp(z_j / gamma) / (sum_k D_k exp(z_k / gamma) + exp(eps / gamma))`` with
   ``z = (far - depth) / (far - near)``, and the background weight from ``eps``.

Steps 2 and 3 only choose *which* faces a pixel sees; they are discrete and carry no gradient.
Step 4 is what carries gradients to vertex positions. With fixed geometry and camera the
:class:`Fragments` are computed once and reused (see :mod:`difflight._renderer`).

Units: pixel coordinates as in :mod:`difflight._camera`; distances for SoftRas in NDC units
where the *shorter* image side spans 2 (PyTorch3D's convention), so ``sigma`` is in squared
NDC units. Faces with a vertex nearer than ``camera.near`` or entirely beyond ``camera.far`` are
culled. Both sides of a triangle are rasterized (no back-face culling).
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._camera import Camera
from ._export import exportable
from ._meshes import edge_partners
from ._raster_plan import (
    _CHECK_PIXELS,
    _CUTOFF,
    Fragments,
    RasterOverflowWarning,
    RasterSettings,
    _cross2,
    _face_screen,
    _grid_tiles,
    _pairs,
    check_memory,
    plan_raster,
    raster_work,
)

__all__ = ["rasterize"]

# Squared pixel distance standing for "no boundary edge near": sigmoid(_FAR / sigma) is 1 with
# zero gradient, and _FAR * ndc_scale^2 / sigma stays finite in float32.
_FAR = 1e20


# ----------------------------------------------------------------------------------------
# Geometry of one pixel against one face (shared by candidate selection and final pass).
# ----------------------------------------------------------------------------------------

def _segment_dist2(p: Array, a: Array, b: Array) -> Array:
    ab = b - a
    t = jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-30)
    t = jnp.clip(t, 0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return jnp.sum(d * d, -1)


def pixel_face_geometry(p: Array, tri: Array, tri_depth: Array, ndc_scale: float,
                        boundary: Array | None = None):
    """Pixel ``p`` (..., 2) against screen triangles ``tri`` (..., 3, 2) with vertex depths
    (..., 3). Returns (perspective-correct barycentrics (..., 3), signed squared distance in
    NDC units (...), depth at the pixel (...), inside (...) bool).

    ``boundary`` (..., 3) bool, per edge in the order (v0 v1), (v1 v2), (v2 v0): the edges
    that count for the distance (silhouette and open edges, see :func:`edge_boundary`); the
    distance to a surface without such edges is ``_FAR`` (full coverage). ``None``: all."""
    v0, v1, v2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    area = _cross2(v1 - v0, v2 - v0)
    safe_area = jnp.where(jnp.abs(area) > 1e-12, area, 1.0)
    b0 = _cross2(v1 - p, v2 - p) / safe_area
    b1 = _cross2(v2 - p, v0 - p) / safe_area
    b2 = _cross2(v0 - p, v1 - p) / safe_area
    bary = jnp.stack([b0, b1, b2], -1)
    inside = jnp.all(bary >= 0, -1) & (jnp.abs(area) > 1e-12)
    # Clip to the triangle for pixels outside it (PyTorch3D's clip_barycentric_coords), then
    # correct for perspective: b_i / z_i normalised.
    clipped = jnp.clip(bary, 0.0, 1.0)
    clipped = clipped / jnp.maximum(jnp.sum(clipped, -1, keepdims=True), 1e-12)
    bw = clipped / tri_depth
    inv_depth = jnp.sum(bw, -1)
    persp = bw / inv_depth[..., None]
    depth = 1.0 / inv_depth
    seg = [_segment_dist2(p, v0, v1), _segment_dist2(p, v1, v2), _segment_dist2(p, v2, v0)]
    inside_boundary = inside
    if boundary is not None:
        seg = [jnp.where(boundary[..., e], seg[e], _FAR) for e in range(3)]
        # The sign comes from the boundary edges alone: which side of an interior edge a
        # pixel belongs to is the candidate test's decision (a pixel on a shared edge may
        # round to outside both faces here).
        inside_boundary = (jnp.all(~boundary | (bary[..., (2, 0, 1)] >= 0), -1)
                           & (jnp.abs(area) > 1e-12))
    d2 = jnp.minimum(jnp.minimum(seg[0], seg[1]), seg[2]) * ndc_scale**2
    dist = jnp.where(inside_boundary, d2, -d2)
    return persp, dist, depth, inside


def _face_table(tri: Array, tri_depth: Array, boundary: Array) -> Array:
    """Per-face constants of the candidate test, (F, 30): for the barycentrics the three edge
    functions ``b_i(p) = A_i x + B_i y + C_i`` (divided by the signed area), the inverse vertex
    depths, per edge (canonically directed) its start, direction and inverse squared length,
    and per edge 0 for a boundary edge, +1 or -1 for an interior one (the side of the edge's
    line the face lies on). Computed once per face, so the per-(pixel, face) test needs
    multiply-adds and one division."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    area = _cross2(v1 - v0, v2 - v0)
    inv_area = 1.0 / jnp.where(jnp.abs(area) > 1e-12, area, 1.0)
    rows = []
    for a, b in ((v1, v2), (v2, v0), (v0, v1)):  # b_0 from edge v1 v2, and so on
        rows += [(a[:, 1] - b[:, 1]) * inv_area, (b[:, 0] - a[:, 0]) * inv_area,
                 (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) * inv_area]
    rows += [1.0 / tri_depth[:, 0], 1.0 / tri_depth[:, 1], 1.0 / tri_depth[:, 2]]
    sides = []
    for a, b, c in ((v0, v1, v2), (v1, v2, v0), (v2, v0, v1)):
        # Each edge in a canonical direction (lexicographic by screen position), so that the
        # two faces of a shared edge compute its line function from the same numbers and
        # round it the same way: a pixel on the edge then belongs to exactly one of them.
        swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
        a, b = jnp.where(swap[:, None], b, a), jnp.where(swap[:, None], a, b)
        ab = b - a
        rows += [a[:, 0], a[:, 1], ab[:, 0], ab[:, 1],
                 1.0 / jnp.maximum(jnp.sum(ab * ab, -1), 1e-30)]
        sides.append(jnp.where(_cross2(ab, c - a) > 0, 1.0, -1.0))  # the face's own side
    rows += [jnp.where(boundary[:, e], 0.0, sides[e]).astype(tri.dtype) for e in range(3)]
    degenerate = jnp.abs(area) <= 1e-12
    table = jnp.stack(rows, -1)
    # A degenerate face is never inside (b_0 = -1 everywhere) and far from every pixel.
    return jnp.where(degenerate[:, None], jnp.asarray(
        [0.0, 0.0, -1.0] + [0.0] * 9 + [1e15, 1e15, 0.0, 0.0, 1.0] * 3 + [0.0] * 3,
        tri.dtype), table)


def _candidate_test(p: Array, t: Array, ndc_scale: float, max_d2: float):
    """Pixel ``p`` (..., 2) against face tables ``t`` (..., 30): (inverse depth at the pixel,
    from the clipped perspective-correct barycentrics as in :func:`pixel_face_geometry`;
    coverage not negligible; inside). Same decisions as :func:`pixel_face_geometry`, which
    then recomputes the kept faces differentiably: a face covers the pixels on its side of
    each interior edge (a hard cut) that lie inside it or near one of its boundary edges."""
    x, y = p[..., 0], p[..., 1]
    b = [t[..., 3 * i] * x + t[..., 3 * i + 1] * y + t[..., 3 * i + 2] for i in range(3)]
    inside = (b[0] >= 0) & (b[1] >= 0) & (b[2] >= 0)
    c = [jnp.clip(bi, 0.0, 1.0) for bi in b]
    s = jnp.maximum(c[0] + c[1] + c[2], 1e-12)
    inv_depth = (c[0] * t[..., 9] + c[1] * t[..., 10] + c[2] * t[..., 11]) / s
    d2, own_side, inside_boundary = None, None, None
    for e in range(3):
        ax, ay, abx, aby, inv_len2 = (t[..., 12 + 5 * e + k] for k in range(5))
        px, py = x - ax, y - ay
        u = jnp.clip((px * abx + py * aby) * inv_len2, 0.0, 1.0)
        dx, dy = px - u * abx, py - u * aby
        kind = t[..., 27 + e]  # 0: boundary; +-1: interior, the face's side of the line
        de = jnp.where(kind == 0, dx * dx + dy * dy, _FAR)
        d2 = de if d2 is None else jnp.minimum(d2, de)
        line = abx * py - aby * px  # the same numbers for both faces of a shared edge
        side = (kind == 0) | jnp.where(kind > 0, line >= 0, line < 0)  # ties: the + face
        own_side = side if own_side is None else own_side & side
        within = (kind != 0) | (b[(e + 2) % 3] >= 0)  # edge e is opposite vertex e + 2
        inside_boundary = within if inside_boundary is None else inside_boundary & within
    # Inside means inside the boundary edges: across an interior edge the line decides (a
    # pixel on a shared edge may round to outside both faces' barycentric test).
    covered = own_side & (inside_boundary | (d2 * ndc_scale**2 < max_d2))
    return inv_depth, covered, inside


# ----------------------------------------------------------------------------------------
# Surfaces: which edges are shared (no blending across them) and which are boundaries
# ----------------------------------------------------------------------------------------

def edge_boundary(tri: Array, alive: Array, partners: Array) -> Array:
    """(F, 3) bool: edge ``e`` of a face is a boundary, where soft coverage applies, unless
    its partner face is rasterized and lies on the other side of the edge on screen (the
    surface continues across it). Open edges, silhouettes (the partner folds back behind
    the edge: a contour) and edges next to culled faces are boundaries."""
    f, e = partners // 3, partners % 3
    has = partners >= 0
    f, e = jnp.maximum(f, 0), jnp.maximum(e, 0)
    a, b = tri, jnp.roll(tri, -1, axis=1)  # (F, 3, 2) edge e from a[e] to b[e]
    own = jnp.roll(tri, -2, axis=1)  # the vertex opposite edge e: v_e+2
    other = tri[f, (e + 2) % 3]  # the partner face's vertex opposite the shared edge
    side_own = _cross2(b - a, own - a)
    side_other = _cross2(b - a, other - a)
    return ~(has & alive[f] & (side_own * side_other < 0))


# ----------------------------------------------------------------------------------------
# Rasterization
# ----------------------------------------------------------------------------------------

def _pixel_centres(camera: Camera, settings: RasterSettings, dtype) -> Array:
    """(ny, nx, T, T, 2) pixel centres grouped by tile (image padded to whole tiles)."""
    T = settings.tile_size
    nx, ny = _grid_tiles(camera, settings)
    j = jnp.arange(nx * T, dtype=dtype) + 0.5
    i = jnp.arange(ny * T, dtype=dtype) + 0.5
    jj, ii = jnp.meshgrid(j, i, indexing="xy")
    p = jnp.stack([jj, ii], -1).reshape(ny, T, nx, T, 2).transpose(0, 2, 1, 3, 4)
    return p


def _aggregate(dist, depth, valid, camera: Camera, settings: RasterSettings):
    """SoftRas weights (..., K) and background weight (...) -- reference section 5."""
    if settings.hard:
        # Slot 0 holds the nearest covering face (candidates are depth-sorted).
        first = jnp.arange(valid.shape[-1]) == 0
        w = jnp.where(first & valid, 1.0, 0.0).astype(depth.dtype)
        bg = 1.0 - jnp.sum(w, -1)
        return w, bg
    z = (camera.far - depth) / (camera.far - camera.near)
    z = jnp.where(valid, z, -jnp.inf)
    z_max = jax.lax.stop_gradient(jnp.maximum(jnp.max(z, -1), settings.eps))
    cov = jax.nn.sigmoid(dist / settings.sigma)
    e = jnp.where(valid, cov * jnp.exp((jnp.where(valid, z, 0.0) - z_max[..., None])
                                       / settings.gamma), 0.0)
    e_bg = jnp.exp((settings.eps - z_max) / settings.gamma)
    denom = jnp.sum(e, -1) + e_bg
    return e / denom[..., None], e_bg / denom


def _rasterize_impl(verts, faces, camera: Camera, settings: RasterSettings, partners=None
                    ) -> Fragments:
    T, K, C = settings.tile_size, settings.faces_per_pixel, settings.max_faces_per_tile
    nx, ny = _grid_tiles(camera, settings)
    ndc_scale = 2.0 / min(camera.width, camera.height)
    dtype = verts.dtype
    tri, tri_depth, alive = _face_screen(verts, faces, camera)

    # --- steps 2-3: discrete choice of candidate faces (no gradient) ---
    tri_ng, depth_ng = jax.lax.stop_gradient(tri), jax.lax.stop_gradient(tri_depth)
    tile_s, face_s, total, n_tiles = _pairs(tri_ng, depth_ng, alive, camera, settings,
                                            settings.max_tile_pairs)
    tile_ids = jnp.arange(n_tiles, dtype=tile_s.dtype)
    t_start = jnp.searchsorted(tile_s, tile_ids, side="left")
    t_end = jnp.searchsorted(tile_s, tile_ids, side="right")
    slot = t_start[:, None] + jnp.arange(C)
    cand_ok = slot < t_end[:, None]
    cand = jnp.where(cand_ok, face_s[jnp.clip(slot, 0, face_s.shape[0] - 1)], -1)
    overflow = (jnp.sum(jnp.maximum(t_end - t_start - C, 0))
                + jnp.maximum(total - settings.max_tile_pairs, 0)).astype(jnp.int32)
    cand = cand.reshape(ny, nx, 1, 1, C)
    cand_ok = cand_ok.reshape(ny, nx, 1, 1, C)
    pix = _pixel_centres(camera, settings, dtype)  # (ny, nx, T, T, 2)
    safe_cand = jnp.maximum(cand, 0)
    partners = edge_partners(verts, faces) if partners is None else partners
    boundary = edge_boundary(tri_ng, alive, partners)
    table = _face_table(tri_ng, depth_ng, boundary)[safe_cand]  # (ny, nx, 1, 1, C, 30)
    # Hard mode: radius 0, so a face covers the pixels inside it, shared edges split exactly.
    inv_depth, covered, _ = _candidate_test(pix[..., None, :], table, ndc_scale,
                                            0.0 if settings.hard else _CUTOFF * settings.sigma)
    ok = cand_ok & covered
    ok = ok & (inv_depth < 1.0 / camera.near) & (inv_depth > 1.0 / camera.far)
    # Nearest first: the largest inverse depth (monotone in depth, no division per pair).
    k_eff = min(K, C)
    neg, idx = jax.lax.top_k(jnp.where(ok, inv_depth, -jnp.inf), k_eff)
    chosen_ok = jnp.isfinite(neg)
    chosen = jnp.where(chosen_ok, jnp.take_along_axis(
        jnp.broadcast_to(safe_cand, ok.shape), idx, -1), -1)

    # --- step 4: differentiable geometry and aggregation for the kept faces ---
    safe = jnp.maximum(chosen, 0)
    bary, dist, depth, _ = pixel_face_geometry(pix[..., None, :], tri[safe], tri_depth[safe],
                                               ndc_scale, boundary[safe])
    w, bg = _aggregate(dist, depth, chosen_ok, camera, settings)

    def to_image(x):  # (ny, nx, T, T, ...) -> (H, W, ...)
        x = jnp.moveaxis(x, 2, 1).reshape((ny * T, nx * T) + x.shape[4:])
        return x[: camera.height, : camera.width]

    if k_eff < K:  # pad to the requested K so that shapes do not depend on capacity
        pad = K - k_eff

        def padk(x, value):
            cfg = [(0, 0)] * x.ndim
            cfg[4] = (0, pad)
            return jnp.pad(x, cfg, constant_values=value)

        chosen, w = padk(chosen, -1), padk(w, 0.0)
        depth, dist = padk(depth, jnp.inf), padk(dist, -jnp.inf)
        bary = padk(bary, 0.0)
    bary = jnp.where((chosen >= 0)[..., None], bary, 0.0)
    return Fragments(pix_to_face=to_image(chosen).astype(jnp.int32), bary=to_image(bary),
                     weights=to_image(w), background=to_image(bg),
                     zbuf=to_image(jnp.where(chosen >= 0, depth, jnp.inf)),
                     dists=to_image(jnp.where(chosen >= 0, dist, -jnp.inf)), overflow=overflow)


@exportable
def _rasterize_fields(verts, faces, camera: Camera, settings: RasterSettings, partners=None
                      ) -> tuple:
    """:func:`_rasterize_impl`'s Fragments as a tuple of its fields (what an exported program
    can return)."""
    frags = _rasterize_impl(verts, faces, camera, settings, partners)
    return tuple(getattr(frags, f.name) for f in dataclasses.fields(Fragments))


def _rasterize(verts, faces, camera: Camera, settings: RasterSettings, partners=None
               ) -> Fragments:
    """:func:`_rasterize_impl`, compiled (and kept on disk where exports are on)."""
    fields = _rasterize_fields(verts, faces, camera, settings, partners)
    return Fragments(**{f.name: x for f, x in zip(dataclasses.fields(Fragments), fields)})


def _check_memory(verts, faces, camera: Camera, settings: RasterSettings, partners) -> None:
    run = jax.jit(lambda v, f, p: _rasterize_impl(v, f, camera, settings, p))
    base = Camera(eye=camera.eye, rotation=camera.rotation, focal=camera.focal,
                  width=camera.width // settings.samples,
                  height=camera.height // settings.samples, near=camera.near, far=camera.far)
    check_memory(lambda: run.lower(verts, faces, partners),
                 "rasterizing " + raster_work(base, settings, faces.shape[0]),
                 key=("rasterize", camera.width, camera.height, settings, verts.shape,
                      faces.shape, str(verts.dtype)))


def rasterize(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"], camera: Camera,
              settings: RasterSettings | None = None, *,
              partners: Int[Array, "F 3"] | None = None) -> Fragments:
    """Rasterize a triangle mesh; see the module docstring.

    Arguments:
        verts: (V, 3) world-space vertex positions (float32 or float64).
        faces: (F, 3) int vertex indices.
        camera: the :class:`Camera`.
        settings: :class:`RasterSettings`; capacities left ``None`` are planned from the
            geometry (outside jit only).
        partners: the mesh's :func:`~difflight.edge_partners` (``Mesh.partners``): which
            faces share an edge, so that shading never blends across it. ``None`` welds
            ``verts`` by position in every call; pass the mesh's own when differentiating
            with respect to vertex positions, so that the surface's topology stays fixed
            (moving one of two coincident vertices would otherwise tear the surface there).

    Returns:
        :class:`Fragments` for an (H, W) = (camera.height, camera.width) image, or for its
        (H N, W N) sub-pixels with ``settings.samples`` = N > 1. Outside jit a
        :class:`RasterOverflowWarning` is issued when the bin capacity dropped faces.
    """
    verts = jnp.asarray(verts)
    if not jnp.issubdtype(verts.dtype, jnp.floating):
        verts = verts.astype(jnp.result_type(float))
    faces = jnp.asarray(faces, jnp.int32)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"rasterize: verts must have shape (V, 3), got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"rasterize: faces must have shape (F, 3) with F >= 1, got "
                         f"{faces.shape}")
    settings = plan_raster(verts, faces, camera, settings)
    camera = camera.subsampled(settings.samples)
    if partners is not None:
        partners = jnp.asarray(partners, jnp.int32)
        if partners.shape != faces.shape:
            raise ValueError(f"rasterize: partners must have the shape of faces {faces.shape}, "
                             f"got {partners.shape}")
    concrete = not isinstance(verts, jax.core.Tracer)
    if concrete and camera.width * camera.height >= _CHECK_PIXELS:
        _check_memory(verts, faces, camera, settings, partners)
    frags = _rasterize(verts, faces, camera, settings, partners)
    if not isinstance(frags.overflow, jax.core.Tracer):
        n = int(frags.overflow)
        if n > 0:
            warnings.warn(
                f"rasterize: {n} (tile, face) pairs exceeded the bin capacity "
                f"(max_faces_per_tile={settings.max_faces_per_tile}, max_tile_pairs="
                f"{settings.max_tile_pairs}) and were not rasterized; raise the capacities or "
                "let plan_raster size them", RasterOverflowWarning, stacklevel=2)
    return frags

