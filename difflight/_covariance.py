"""Uncertainty (part of the diagnose stage, :mod:`difflight._diagnostics`): a covariance of
the fitted parameters that holds when the residuals are not independent pixel noise.

The Gauss-Newton covariance ``s^2 (J^T J)^+`` counts every pixel as independent evidence.
A photo's residuals are not: JPEG blocks, demosaicing, denoising and above all the parts of
the image the light model does not explain are coherent over many pixels, and on such
targets the truth lay 9-29 reported sd from the fit (issue 15). The robust covariance here
is the cluster-robust sandwich over square image tiles:

    A = J^T J,    g_t = sum over the rows of tile t of J_row r_row,
    C = T / (T - k) A^+ (sum_t g_t g_t^T) A^+

(``T`` tiles that hold fitted pixels, ``k`` identifiable directions; Liang and Zeger 1986,
Cameron and Miller 2015). Residuals correlated within a tile, or of varying size, or
systematic (model mismatch) enter through the scatter of the tiles' scores, which the
Gauss-Newton formula replaces by ``s^2 A``. A tile is ``tile_px`` pixels square: by default
one sixteenth of the image's side (16 pixels at 256^2) and at least 8 (a JPEG block),
halved (to no less than 4) while fewer than 10 k tiles hold fitted pixels; with fewer still,
the Gauss-Newton covariance is reported and the result says so. The reported sd of each
parameter is the larger of the two (the sandwich with few tiles is itself noisy, and can
fall below the noise floor that the pixels certainly have); correlations are the
sandwich's.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["GAUSS_NEWTON", "ROBUST", "auto_tile", "combine", "sandwich", "tile_count", "tile_ids",
           "tile_sums", "with_shift"]

ROBUST = "robust"
GAUSS_NEWTON = "gauss-newton"
METHODS = (ROBUST, GAUSS_NEWTON)
_MIN_TILE = 8  # pixels: a JPEG block
_TILES_PER_SIDE = 16
_TILES_PER_DIRECTION = 10  # the sandwich needs many more tiles than identifiable directions


def auto_tile(shape: tuple[int, int]) -> int:
    """The default tile side for an (H, W) image: side / 16, at least 8 pixels."""
    return max(_MIN_TILE, round(math.sqrt(shape[0] * shape[1]) / _TILES_PER_SIDE))


def tile_sums(rows, shapes, tile: int):
    """In a traced program: the sums of ``rows`` (one per residual row, in
    :func:`tile_ids`' order; any trailing axes) over each tile, (:func:`tile_count`, ...),
    by reshaping each target's (H, W, 3) rows into whole tiles (no scatter); ``tile`` 0:
    one tile for all."""
    import jax.numpy as jnp

    if not tile:
        return rows.sum(0)[None]
    out, start = [], 0
    for h, w in shapes:
        block = rows[start: start + h * w * 3].reshape((h, w, 3) + rows.shape[1:])
        start += h * w * 3
        ty, tx = -(-h // tile), -(-w // tile)
        pad = [(0, ty * tile - h), (0, tx * tile - w)] + [(0, 0)] * (block.ndim - 2)
        block = jnp.pad(block, pad).reshape((ty, tile, tx, tile, 3) + rows.shape[1:])
        out.append(block.sum((1, 3, 4)).reshape((ty * tx,) + rows.shape[1:]))
    return jnp.concatenate(out)


def tile_ids(shapes, tile: int, xp=np):
    """The tile of every residual row before masking: each target's (H, W, 3) rows in order
    (one per channel, as :meth:`difflight._problem._Problem.residuals` orders them); tiles
    are numbered apart across targets (:func:`tile_count` of them). ``xp``: numpy, or
    ``jax.numpy`` to build them inside a traced program."""
    per_target, offset = [], 0
    for h, w in shapes:
        ty, tx = -(-h // tile), -(-w // tile)
        ids = ((xp.arange(h)[:, None] // tile) * tx + xp.arange(w)[None, :] // tile)
        per_target.append(xp.repeat(ids.reshape(-1), 3) + offset)
        offset += ty * tx
    return xp.concatenate(per_target)


def tile_count(shapes, tile: int) -> int:
    """How many tile numbers :func:`tile_ids` uses for ``shapes``."""
    return sum(-(-h // tile) * -(-w // tile) for h, w in shapes)


def _occupied(tiles: np.ndarray) -> tuple[np.ndarray, int]:
    """Each row's tile renumbered over the tiles that hold rows, and their number."""
    tiles = np.asarray(tiles, np.int64)
    if not tiles.size:
        return tiles, 0
    live = np.bincount(tiles) > 0  # O(n), where np.unique sorts (0.9 against 6.4 ms at 256^2)
    return (np.cumsum(live) - 1)[tiles], int(live.sum())


def sandwich(J: np.ndarray, residual: np.ndarray, tiles: np.ndarray,
             pinv: np.ndarray, rank: int) -> tuple[np.ndarray, int]:
    """The tile sandwich ``T / (T - k) P (sum_t g_t g_t^T) P`` with ``P = pinv`` (q, q), the
    bread ``(J^T J)^+``, in the coordinates of ``J`` (n, q); ``tiles`` (n,) each row's tile.
    Returns the covariance and the number of tiles ``T`` that hold rows."""
    return _sandwich(J, residual, *_occupied(tiles), pinv, rank)


def _sandwich(J, residual, index: np.ndarray, count: int, pinv: np.ndarray, rank: int):
    from scipy.sparse import csc_matrix

    # g_t = sum over tile t's rows of r J: a (tiles x rows) matrix of the residuals, one per
    # column, times J (2.3 ms at 256^2 with 6 parameters; a bincount per column took 11 ms)
    J = np.asarray(J, np.float64)
    rows = np.asarray(residual, np.float64)
    scores = csc_matrix((rows, index, np.arange(rows.size + 1)), shape=(count, rows.size)) @ J
    meat = scores.T @ scores * (count / max(count - rank, 1))
    return pinv @ meat @ pinv, count


def enough_tiles(count: int, rank: int) -> bool:
    """Whether ``count`` tiles can carry a sandwich for ``rank`` directions."""
    return count >= _TILES_PER_DIRECTION * max(rank, 1)


def combine(cov_gn: np.ndarray, cov_sandwich: np.ndarray) -> np.ndarray:
    """The reported covariance: the sandwich's correlations, each sd the larger of the two
    estimates'."""
    sd_gn = np.sqrt(np.maximum(np.diag(cov_gn), 0.0))
    sd_s = np.sqrt(np.maximum(np.diag(cov_sandwich), 0.0))
    sd = np.maximum(sd_gn, sd_s)
    scale = np.where(sd_s > 0, sd / np.where(sd_s > 0, sd_s, 1.0), 0.0)
    out = cov_sandwich * np.outer(scale, scale)
    # a direction the sandwich gives no spread (no tile moves it): the Gauss-Newton variance
    lone = sd_s <= 0
    out[lone, :] = 0.0
    out[:, lone] = 0.0
    out[lone, lone] = sd_gn[lone] ** 2
    return out


def with_shift(cov: np.ndarray, description: dict, shift: np.ndarray, names
               ) -> tuple[np.ndarray, dict]:
    """``cov`` plus the outer product of a systematic parameter ``shift`` (q,): what the
    image cannot settle about the model of a pixel (its centre, or its area integral), one
    more error component in every sd and correlation; ``description`` gains the shift per
    parameter name as ``pixel_integral_shift``."""
    shift = np.asarray(shift, np.float64)
    return cov + np.outer(shift, shift), {
        **description, "pixel_integral_shift": {k: float(x) for k, x in zip(names, shift)}}


def tile_candidates(shapes, keep: np.ndarray, tile: int | None):
    """``(tile_px, row tiles)`` to try in order: ``tile`` alone when given, else the default
    side halved down to 4 pixels."""
    shapes = [tuple(s[:2]) for s in shapes]
    if tile is not None:
        sides = [int(tile)]
    else:
        sides = [auto_tile(shapes[0])]
        while sides[-1] // 2 >= 4:
            sides.append(sides[-1] // 2)
    return [(s, tile_ids(shapes, s)[keep]) for s in sides]


def estimate(J: np.ndarray, residual: np.ndarray, bread: np.ndarray, cov_gn: np.ndarray,
             rank: int, candidates, method: str = ROBUST) -> tuple[np.ndarray, dict]:
    """The reported covariance and a description of it (``method``, and for the sandwich
    ``tile_px`` and ``tiles``). ``bread`` is ``(J^T J)^+`` restricted to the identifiable
    directions, ``cov_gn`` the Gauss-Newton covariance, ``candidates`` as
    :func:`tile_candidates` gives them."""
    if method == GAUSS_NEWTON:
        return cov_gn, {"method": GAUSS_NEWTON}
    count = 0
    for side, tiles in candidates:
        index, count = _occupied(tiles)
        if enough_tiles(count, rank):
            cov_s, count = _sandwich(J, residual, index, count, bread, rank)
            return combine(cov_gn, cov_s), {"method": "tile sandwich", "tile_px": side,
                                             "tiles": count}
    return cov_gn, {"method": GAUSS_NEWTON,
                    "why": f"only {count} image tiles hold fitted pixels; the tile sandwich "
                           f"needs {_TILES_PER_DIRECTION} per identifiable direction"}
