"""The plain stage's normal equations in vertex space: the solve's inner loop (see
:mod:`difflight._solve_loop`) when every target renders through a Gouraud
:class:`~difflight._shading.VertexMap`.

With fixed geometry and camera a target's image is linear in the per-vertex colours ``c``
(the background is one more "vertex" whose colour is the background times the exposure):
``img = A c`` with ``A`` (pixels x (V + 1)) the map's references folded with the sensor's
optics. For the plain residuals ``r = D (A c - t)`` (``D`` the 0/1 mask of fitted channels)
and ``c``'s Jacobian ``Jc`` (V + 1 points, cheap), the Gauss-Newton quantities are

    J^T J = Jc^T M Jc  with  M = A^T D A  (sparse, V x V, built once on the host),
    J^T r = Jc^T A^T r,

so no (pixels x parameters) Jacobian is ever formed: an iteration costs one forward image,
one pass of its residuals back to the vertices, and products of size ``nnz(M) x p``.
``J^T r`` and the loss come from the pixel residuals themselves (not from ``c^T M c - 2 b^T
c``, which would cancel to the float floor near the optimum). The residuals pass back to
the vertices binned by (tile, vertex), so the stop rule's tile scores ``g_t`` come out of the
same pass: exact without optics; with blur or the pixel-area stencil a reference is counted
in the tile of the sub-pixel image it comes from, a few pixels at the tiles' seams apart.

optimistix's solvers take residuals, so :func:`compressed` hands them ``p + 1`` numbers with
exactly the same loss, gradient and Gauss-Newton matrix (``H^(1/2)``, ``H^(+1/2) g`` and the
rest of the norm): every step, trust-region ratio and predicted reduction is the one the
full residuals give. The censored stage's residuals are not linear in ``c``; it runs on the
pixel residuals (:mod:`difflight._problem`).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int

from ._arrays import device_array
from ._renderer import apply_vertex_map
from ._sensor import _integral_taps, _kernel, optics
from ._targets import scene_extra

__all__ = ["ENTRIES_PER_PIXEL", "Gram", "build", "compressed", "for_targets", "problem_terms",
           "terms", "values"]

# The normal equations cost about nnz(M) p^2 a step against the pixel Jacobian's ~pixels p^2
# plus its gathers: 3x faster at 256^2 with 64 x 64 cells (0.15 entries of M's upper
# triangle per pixel), 1.6x at about 1, slower at 4 (2-core CPU, session 16). Above this many
# entries per pixel the solve uses the pixel Jacobian.
ENTRIES_PER_PIXEL = 2.0


class Gram(eqx.Module):
    """What the vertex-space normal equations of one target's scene need (shared by every
    target of that scene and tile side): the pattern of ``M = A^T A``'s upper triangle
    (``rows`` <= ``cols``; vertex index V is the background; see :func:`_upper`) and each
    pixel reference's (tile, vertex) bin (``bins`` (H, W, U) for the map's references,
    ``bg_bins`` (H, W) for the background), with each bin's vertex and tile. ``tiles``: the
    target's number of tiles."""

    rows: Int[Array, " E"]
    cols: Int[Array, " E"]
    bins: Int[Array, "H W U"]
    bg_bins: Int[Array, "H W"]
    bin_vertex: Int[Array, " B"]
    bin_tile: Int[Array, " B"]
    tiles: int = eqx.field(static=True)


class Host:
    """The host side of a :class:`Gram`: the sparse ``A`` and the pattern's keys, to make
    the values of ``M`` for any mask (:func:`values`)."""

    def __init__(self, a: sp.csr_matrix, keys: np.ndarray, full: np.ndarray):
        self.a, self.at, self.keys, self.full = a, a.T.tocsr(), keys, full


def _band(n: int, taps: list[float]) -> sp.csr_matrix:
    """The 1-D filter of symmetric ``taps`` over ``n`` samples, edge-extended, as a matrix
    (as :func:`difflight._sensor._stencil` applies it)."""
    k = len(taps)
    i = np.repeat(np.arange(n), k)
    j = np.clip(i + np.tile(np.arange(k), n) - k // 2, 0, n - 1)
    return sp.csr_matrix((np.tile(np.asarray(taps, np.float64), n), (i, j)), shape=(n, n))


def optics_matrix(h: int, w: int, raster) -> sp.csr_matrix | None:
    """The sensor's optics (:func:`difflight._sensor.optics`: the pixel-area stencil, then
    the blur) as a sparse (H W x H W) matrix over row-major pixels; None for none."""
    out = None
    stages = []
    if raster.pixel_area:
        stages.append(_integral_taps(raster.samples)[0])
    if raster.psf_sigma_px:
        stages.append(_kernel(float(raster.psf_sigma_px)))
    for taps in stages:
        m = sp.kron(_band(h, taps), _band(w, taps), format="csr")
        out = m if out is None else (m @ out).tocsr()
    return out


def _upper(m: sp.spmatrix) -> tuple[np.ndarray, np.ndarray]:
    """A symmetric sparse matrix's upper triangle as sorted keys ``row * n + col`` and
    values, the diagonal halved: ``X = sum vals J_row^T J_col`` then gives ``J^T M J = X +
    X^T`` from half the entries."""
    m = m.tocoo()
    up = m.row <= m.col
    row, col = m.row[up].astype(np.int64), m.col[up]
    data = np.where(row == col, 0.5, 1.0) * m.data[up]
    keys = row * m.shape[1] + col
    order = np.argsort(keys)
    return keys[order], data[order]


def build(vmap, n_vertices: int, raster, tile: int) -> tuple[Gram, Host]:
    """The :class:`Gram` of a scene's VertexMap (its ``raster`` settings give the optics)
    with tiles of ``tile`` pixels, and its :class:`Host` side."""
    h, w, u = vmap.vertex.shape
    n_pix, n_col = h * w, n_vertices + 1
    vert = np.concatenate([np.asarray(vmap.vertex).reshape(n_pix, u),
                           np.full((n_pix, 1), n_vertices)], 1).astype(np.int64)
    coef = np.concatenate([np.asarray(vmap.coef, np.float64).reshape(n_pix, u),
                           np.asarray(vmap.background, np.float64).reshape(n_pix, 1)], 1)
    a = sp.csr_matrix((coef.reshape(-1).copy(), vert.reshape(-1).copy(),
                       np.arange(0, n_pix * (u + 1) + 1, u + 1)), shape=(n_pix, n_col))
    a.sum_duplicates()
    o = optics_matrix(h, w, raster)
    if o is not None:
        a = (o @ a).tocsr()
    a.eliminate_zeros()
    keys, full = _upper(a.T.tocsr() @ a)
    tx = -(-w // tile)
    tile_of = ((np.arange(h)[:, None] // tile) * tx + np.arange(w)[None, :] // tile).reshape(-1)
    bin_keys, bins = np.unique(tile_of[:, None] * n_col + vert, return_inverse=True)
    bins = bins.reshape(n_pix, u + 1).astype(np.int32)
    gram = Gram(rows=device_array((keys // n_col).astype(np.int32)),
                cols=device_array((keys % n_col).astype(np.int32)),
                bins=device_array(bins[:, :u].reshape(h, w, u)),
                bg_bins=device_array(bins[:, u].reshape(h, w)),
                bin_vertex=device_array((bin_keys % n_col).astype(np.int32)),
                bin_tile=device_array((bin_keys // n_col).astype(np.int32)),
                tiles=int(-(-h // tile) * tx))
    return gram, Host(a, keys, full)


def for_targets(targets, maps, stop_tile: int) -> list[tuple[Gram, Host]] | None:
    """Each target's :func:`build` (kept with its scene's fragments) for its VertexMap in
    ``maps`` and tiles of ``stop_tile`` pixels (0: one tile), or None where ``M`` would
    have more than :data:`ENTRIES_PER_PIXEL` entries per pixel (a mesh about as fine as the
    image)."""
    out = []
    for t, vm in zip(targets, maps):
        h, w = t.image.shape[:2]
        tile = stop_tile or max(h, w)
        out.append(scene_extra(t.scene, f"vertex_gram_{tile}", functools.partial(
            build, vm, t.scene.mesh.vertices.shape[0], t.scene.raster, tile)))
    entries = sum(g.rows.shape[0] for g, _ in out)
    pixels = sum(t.image.shape[0] * t.image.shape[1] for t in targets)
    return out if entries <= ENTRIES_PER_PIXEL * pixels else None


def problem_terms(problem, vertex_jac):
    """A problem's ``(loss, J^T r, J^T J, tile scores)`` (see
    :meth:`difflight._problem._Problem.normal_terms`) from its per-vertex colours and their
    Jacobian ``vertex_jac`` (``((dq per scene, d gain), (q per scene, gain))``), summed over
    its targets; the scores one row, ``J^T r``, without a stop tile."""
    (dqs, dgain), (qs, gain) = vertex_jac
    zscale = problem.keep / problem.scale
    out = []
    for sc, vm, gram, vals, q, dq, t, m in zip(problem.scenes, problem.fragments,
                                              problem.grams, problem.gram_vals, qs, dqs,
                                              problem.targets, problem.masks):
        bg = jnp.asarray(sc.background, q.dtype)
        c = jnp.concatenate([q, (gain * bg)[None]])
        dc = jnp.concatenate([dq, (bg[:, None] * dgain)[None]]) * zscale
        out.append(terms(sc, vm, gram, vals, c, dc, t, m))
    loss, g, h, scores = zip(*out)
    g = sum(g)
    return sum(loss), g, sum(h), jnp.concatenate(scores) if problem.stop_tile else g[None]


def values(host: Host, mask: np.ndarray) -> np.ndarray:
    """(E, 3) float64: ``M = A^T D A`` of each channel on the pattern (its upper triangle,
    the diagonal halved), ``D`` the (H, W, 3) 0/1 ``mask`` of fitted channels (a channel
    whose mask is all ones reuses ``A^T A``)."""
    d = np.asarray(mask, np.float64).reshape(-1, 3)
    out = np.empty((host.keys.size, 3))
    done: dict[bytes, np.ndarray] = {}
    for ch in range(3):
        key = d[:, ch].tobytes()
        if key not in done:
            if np.all(d[:, ch] == 1.0):
                done[key] = host.full
            else:
                scaled = host.a.copy()
                scaled.data = scaled.data * np.repeat(d[:, ch], np.diff(scaled.indptr))
                keys, data = _upper(host.at @ scaled)
                vals = np.zeros(host.keys.size)
                vals[np.searchsorted(host.keys, keys)] = data
                done[key] = vals
        out[:, ch] = done[key]
    return out


def terms(scene, vmap, gram: Gram, vals: Float[Array, "E 3"], c: Float[Array, "V1 3"],
          dc: Float[Array, "V1 3 p"], target, mask):
    """One target's ``(loss, g, H, scores)``: half the plain residuals' sum of squares,
    ``J^T r``, ``J^T J`` and the per-tile scores (tiles, p), for vertex colours ``c`` with
    the background last (V + 1, 3) and their Jacobian ``dc`` in the solver's coordinates."""
    v = c.shape[0] - 1
    img = apply_vertex_map(scene, vmap, c[:v], c[v])
    r = (img - target) * mask
    loss = 0.5 * jnp.sum(r * r)
    raster = scene.raster
    if raster.pixel_area or raster.psf_sigma_px:
        def sense(x):
            return optics(x, raster.samples, raster.psf_sigma_px, raster.pixel_area)

        r = jax.linear_transpose(sense, r)(r)[0]
    refs = (vmap.coef[..., None] * r[:, :, None, :]).reshape(-1, 3)
    back = (vmap.background[..., None] * r).reshape(-1, 3)
    ids = jnp.concatenate([gram.bins.reshape(-1), gram.bg_bins.reshape(-1)])
    per_bin = jax.ops.segment_sum(jnp.concatenate([refs, back]), ids,
                                  num_segments=gram.bin_vertex.shape[0])  # (B, 3)
    s = jnp.einsum("bc,bcp->bp", per_bin, dc[gram.bin_vertex])
    scores = jax.ops.segment_sum(s, gram.bin_tile, num_segments=gram.tiles)
    half = jnp.einsum("ec,ecp,ecq->pq", vals, dc[gram.rows], dc[gram.cols])
    return loss, scores.sum(0), half + half.T, scores


def compressed(loss, g, h):
    """``(r, J)``: ``p + 1`` residuals and their (p + 1, p) Jacobian with ``0.5 |r|^2 =
    loss``, ``J^T r = g`` and ``J^T J = h``: ``J = [h^(1/2); 0]``, ``r = [h^(+1/2) g; e]``
    with ``e`` the rest of the norm (the symmetric square root, so the rows change smoothly
    with the point; directions below the float floor of ``h`` dropped). Where rounding makes
    ``|h^(+1/2) g|^2`` exceed ``2 loss`` (a noise-free fit at its optimum) the first part is
    scaled down to it, keeping the loss and shortening the step."""
    lam, q = jnp.linalg.eigh(h)
    floor = g.shape[0] * jnp.finfo(h.dtype).eps * jnp.maximum(jnp.max(lam), 0.0)
    keep = lam > floor
    root = jnp.sqrt(jnp.where(keep, lam, 0.0))
    inv = jnp.where(keep, 1.0 / jnp.where(keep, root, 1.0), 0.0)
    jac = (q * root) @ q.T
    first = q @ (inv * (q.T @ g))
    total = 2.0 * loss
    norm2 = jnp.sum(first * first)
    tiny = jnp.finfo(h.dtype).tiny
    shrink = jnp.where(norm2 > total, jnp.sqrt(total / jnp.maximum(norm2, tiny)), 1.0)
    first = first * shrink
    rest = jnp.sqrt(jnp.maximum(total - norm2 * shrink * shrink, 0.0))
    return (jnp.concatenate([first, rest[None]]),
            jnp.concatenate([jac, jnp.zeros((1, g.shape[0]), h.dtype)]))
