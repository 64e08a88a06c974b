"""Shading stage: turn fragments into per-slot colours (Gouraud or per-pixel lighting).

``shading="vertex"`` (Gouraud, as the paper and D3D9's fixed function): light the mesh
vertices with :func:`~difflight.shade_vertices`, then interpolate the vertex colours with the
fragments' perspective-correct barycentrics. ``shading="pixel"``: interpolate world position
and normal (renormalised) at every fragment and light each one; the material is the face's
(meshes share no vertices, so a face has one material).
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float, Int

from ._arrays import device_array
from ._lighting import shade_vertices
from ._lights import Material
from ._meshes import Mesh
from ._raster_plan import Fragments

__all__ = ["interpolate", "shade_fragments", "SHADINGS", "SlotMap", "slot_map", "VertexMap",
           "vertex_map"]

Shading = Literal["vertex", "pixel"]
SHADINGS: tuple[str, ...] = ("vertex", "pixel")


def slot_faces(pix_to_face: Int[Array, "H W K"], num_faces: int) -> Int[Array, "H W K"]:
    """Face index of every slot, with the empty slots (-1, zero weight and barycentrics)
    spread over all faces instead of all pointing at face 0: the reverse-mode scatter of a
    gather through them then adds its zeros to many vertices, not thousands of atomic adds
    into face 0's three (GPU contention; most slots are empty)."""
    spread = (jnp.arange(pix_to_face.size, dtype=pix_to_face.dtype) % num_faces).reshape(
        pix_to_face.shape)
    return jnp.where(pix_to_face >= 0, pix_to_face, spread)


def interpolate(fragments: Fragments, faces: Array, attributes: Float[Array, "V C"]
                ) -> Float[Array, "H W K C"]:
    """Barycentric interpolation of per-vertex ``attributes`` at every fragment slot."""
    face_verts = faces[slot_faces(fragments.pix_to_face, faces.shape[0])]  # (H, W, K, 3)
    return jnp.einsum("hwkv,hwkvc->hwkc", fragments.bary, attributes[face_verts])


def shade_fragments(fragments: Fragments, mesh: Mesh, lights, *, shading: Shading = "vertex",
                    **kw) -> Float[Array, "H W K 3"]:
    """Colour of every fragment slot, (H, W, K, 3) linear RGB (empty slots are arbitrary and
    carry zero weight). ``kw``: the keyword arguments of :func:`~difflight.shade_vertices`
    (model, global_ambient, eye, saturate, specular, render states, ...)."""
    if shading == "vertex":
        colours = shade_vertices(mesh.vertices, mesh.normals, mesh.material, lights, **kw)
        return interpolate(fragments, mesh.faces, colours)
    if shading == "pixel":
        pos = interpolate(fragments, mesh.faces, mesh.vertices)
        nrm = interpolate(fragments, mesh.faces, mesh.normals)
        lead = pos.shape[:-1]
        first = mesh.faces[slot_faces(fragments.pix_to_face, mesh.num_faces), 0].reshape(-1)
        mat = jax.tree_util.tree_map(lambda x: x[first], mesh.material)
        mat = Material(diffuse=mat.diffuse, ambient=mat.ambient, emissive=mat.emissive,
                       specular=mat.specular, power=mat.power)
        out = shade_vertices(pos.reshape(-1, 3), nrm.reshape(-1, 3), mat, lights, **kw)
        return out.reshape(lead + (3,))
    raise ValueError(f"unknown shading {shading!r}; expected 'vertex' or 'pixel'")


def _gather(vertex, coef, colours):
    """``sum_u coef[..., u] * colours[vertex[..., u]]``: the map applied by gathering.

    A sum of U gathers, not one einsum over a gathered (H, W, U, C) block: XLA on the CPU
    fuses the einsum's gather with whatever computed ``colours`` and recomputes it per pixel
    reference (60 ms instead of 0.9 ms for the fitter's Jacobian at 256^2)."""
    out = coef[..., 0, None] * colours[vertex[..., 0]]
    for k in range(1, coef.shape[-1]):
        out = out + coef[..., k, None] * colours[vertex[..., k]]
    return out


def _push(t_vertex, t_pixel, t_coef, colours, pixels: int):
    """The same map written from the vertex side (rows of one vertex's pixel references,
    see :func:`vertex_map`): each row's value pushed into its pixels. Its transpose, which
    reverse mode derives, gathers per row and scatters one sum per row into the vertices:
    a few rows per vertex collide instead of every pixel reference of a vertex (GPU atomic
    contention when few vertices cover many pixels)."""
    vals = t_coef[..., None] * colours[t_vertex][:, None, :]  # (R, L, C)
    out = jnp.zeros((pixels, colours.shape[-1]), colours.dtype)
    return out.at[t_pixel.reshape(-1)].add(vals.reshape(-1, colours.shape[-1]), mode="drop")


@jax.custom_jvp
def _apply_transposed(colours, vertex, coef, t_vertex, t_pixel, t_coef):
    return _gather(vertex, coef, colours)


@functools.partial(_apply_transposed.defjvp, symbolic_zeros=True)
def _apply_transposed_jvp(primals, tangents):
    colours, vertex, coef, t_vertex, t_pixel, t_coef = primals
    d_colours, _, d_coef, _, _, _ = tangents
    out = _gather(vertex, coef, colours)
    d_out = jnp.zeros_like(out)
    if not isinstance(d_colours, SymbolicZero):  # linear in the colours: the pushed form
        h, w = vertex.shape[:2]
        d_out = d_out + _push(t_vertex, t_pixel, t_coef, d_colours, h * w).reshape(out.shape)
    if not isinstance(d_coef, SymbolicZero):  # elementwise in coef: its transpose is cheap
        d_out = d_out + _gather(vertex, d_coef, colours)
    return out, d_out


class VertexMap(eqx.Module):
    """Gouraud rendering of fixed geometry as a sparse linear map from vertex colours.

    ``image[h, w] = sum_u coef[h, w, u] * colours[vertex[h, w, u]] + background[h, w] * bg``:
    the fragments' SoftRas weights times barycentrics, with the up to ``3 K`` vertex references
    of a pixel merged into its U distinct vertices (adjacent faces share vertices, so U is
    about 2.5x smaller than 3 K). Exact, and the cheapest form of a render with fixed
    geometry and camera (:func:`vertex_map`). With ``samples`` = N > 1 each pixel's row
    holds the references of its N x N sub-pixels, each weighted 1 / N^2 (the sensor's
    average folded into the map).

    With ``transpose`` (:func:`vertex_map`'s default on accelerators) it also holds the
    same references grouped by vertex, in rows of ``L`` (``t_vertex`` (R,), ``t_pixel``
    (R, L) flat pixel index or H W for padding, ``t_coef`` (R, L)). The forward pass is the
    same gather either way; reverse-mode derivatives with respect to the colours then gather
    per vertex row instead of scattering every pixel reference into its vertex.
    """

    vertex: Int[Array, "H W U"]
    coef: Float[Array, "H W U"]
    background: Float[Array, "H W"]
    t_vertex: Int[Array, " R"] | None = None
    t_pixel: Int[Array, "R L"] | None = None
    t_coef: Float[Array, "R L"] | None = None
    samples: int = eqx.field(static=True, default=1)

    def apply(self, colours: Float[Array, "V C"]) -> Float[Array, "H W C"]:
        """Map per-vertex values (any number of channels) to pixels (without background)."""
        if self.t_vertex is None:
            return _gather(self.vertex, self.coef, colours)
        return _apply_transposed(colours, self.vertex, self.coef, self.t_vertex,
                                 self.t_pixel, self.t_coef)


def _row_length(refs: int, vertices: int) -> int:
    """References per vertex row: about the mean per referenced vertex (a power of two,
    8 to 64), so padding stays under about half and few rows share a vertex."""
    mean = refs / max(vertices, 1)
    return int(min(64, max(8, 2 ** round(math.log2(max(mean, 1.0))))))


def vertex_map(fragments: Fragments, faces: Int[Array, "F 3"], *,
               transpose: bool | None = None, samples: int = 1) -> VertexMap:
    """Build the :class:`VertexMap` of fixed fragments (eager, numpy).

    ``samples``: the ``RasterSettings.samples`` the fragments were made with; each N x N
    block of sub-pixels becomes one pixel (their average).

    ``transpose``: also group the references by vertex, so that reverse-mode gradients with
    respect to the lights (``jax.grad`` of a loss of the image) gather per vertex row
    instead of scattering every pixel reference into its vertex. Default: on accelerators
    only, where the scatter's atomic adds collide (on the CPU the plain scatter was faster,
    measured in ``experiments/bench.py``). The fitter differentiates in forward mode and
    builds the map without.
    """
    if transpose is None:
        transpose = jax.default_backend() != "cpu"
    n = int(samples)
    hn, wn, k0 = fragments.pix_to_face.shape
    if hn % n or wn % n:
        raise ValueError(f"vertex_map: {wn}x{hn} sub-pixels do not split into {n}x{n} blocks")
    h, w = hn // n, wn // n

    def blocks(x):  # (H N, W N, K, ...) -> (H W, N N K, ...): a pixel's sub-pixel slots
        x = np.asarray(x).reshape((h, n, w, n) + x.shape[2:])
        x = np.moveaxis(x, 2, 1)  # (h, w, n, n, K, ...)
        return x.reshape((h * w, n * n * k0) + x.shape[5:])

    face = blocks(fragments.pix_to_face)
    k = face.shape[1]
    verts = np.asarray(faces)[np.maximum(face, 0)].reshape(h * w, 3 * k)
    coef = (blocks(fragments.weights)[..., None] * blocks(fragments.bary)).reshape(
        h * w, 3 * k) / (n * n)
    coef = np.where(np.repeat(face >= 0, 3, axis=1), coef, 0.0)
    order = np.argsort(verts, axis=1, kind="stable")
    verts = np.take_along_axis(verts, order, 1)
    coef = np.take_along_axis(coef, order, 1)
    first = np.ones_like(verts, bool)
    first[:, 1:] = verts[:, 1:] != verts[:, :-1]
    # Slot of each reference's vertex in the row's list of distinct vertices, then the sum of
    # the references of each (one bincount over the flat slots; float64 accumulation).
    slot = (np.arange(h * w)[:, None] * (3 * k) + np.cumsum(first, 1) - 1).ravel()
    merged = np.bincount(slot, weights=coef.ravel().astype(np.float64),
                         minlength=h * w * 3 * k).reshape(h * w, 3 * k)
    ids = np.zeros(h * w * 3 * k, np.int32)
    ids[slot] = verts.ravel()
    ids = ids.reshape(h * w, 3 * k)
    nonzero = merged != 0
    u = max(int(nonzero.sum(1).max()), 1)
    r, c = np.nonzero(nonzero)  # row-major: each row's nonzero entries in vertex order
    col = (np.cumsum(nonzero, 1) - 1)[r, c]
    out_ids = np.zeros((h * w, u), np.int32)
    out_coef = np.zeros((h * w, u), np.float64)
    out_ids[r, col] = ids[r, c]
    out_coef[r, col] = merged[r, c]
    dtype = fragments.weights.dtype
    extra = {}
    if transpose:
        extra = _transposed(r, ids[r, c], merged[r, c], h * w, dtype)
    background = np.asarray(fragments.background).reshape(h, n, w, n).mean(axis=(1, 3))
    return VertexMap(vertex=device_array(out_ids.reshape(h, w, u)),
                     coef=device_array(out_coef.reshape(h, w, u), dtype),
                     background=device_array(background, dtype), samples=n, **extra)


def _transposed(pixel: np.ndarray, vert: np.ndarray, coef: np.ndarray, pixels: int,
                dtype) -> dict:
    """The references (pixel, vertex, coef) grouped by vertex in padded rows of L."""
    order = np.argsort(vert, kind="stable")
    pixel, vert, coef = pixel[order], vert[order], coef[order]
    counts = np.bincount(vert)
    used = np.flatnonzero(counts)
    length = _row_length(vert.size, used.size)
    rows_per = -(-counts // length)  # ceil
    row_start = np.concatenate([[0], np.cumsum(rows_per)[:-1]])
    ref_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(vert.size) - ref_start[vert]  # rank of each reference within its vertex
    row = row_start[vert] + pos // length
    n_rows = max(int(rows_per.sum()), 1)
    t_pixel = np.full((n_rows, length), pixels, np.int32)  # padding: out of range, dropped
    t_coef = np.zeros((n_rows, length), np.float64)
    t_pixel[row, pos % length] = pixel
    t_coef[row, pos % length] = coef
    t_vertex = np.zeros(n_rows, np.int32)
    t_vertex[row] = vert
    return {"t_vertex": jnp.asarray(t_vertex), "t_pixel": jnp.asarray(t_pixel),
            "t_coef": jnp.asarray(t_coef, dtype)}


class SlotMap(eqx.Module):
    """Per-pixel shading of fixed geometry at only the fragment slots that carry weight.

    A Fragments' K slots per pixel hold mostly zero weight (K is the busiest pixel's count;
    on a 256^2 wall with 8192 faces K = 2 while 83% of the pixels have one live slot and
    the rest none), and ``shade_fragments`` lights every slot. Here the S live slots are
    listed once (``slots``: Fragments of shape (S, 1, 1), lit by ``shade_fragments``) and
    each (sub-)pixel gathers its up to U of them: ``image[h, w] = sum_u coef[h, w, u] *
    colour[index[h, w, u]] + background[h, w] * bg``, with index S (colour 0) for padding.
    Exact: the dropped slots have weight 0 (:func:`slot_map`). Pixel shading only; with
    ``samples`` N > 1 the image is at sub-pixel resolution, as the Fragments' blend is.
    """

    slots: Fragments
    index: Int[Array, "H W U"]
    coef: Float[Array, "H W U"]
    background: Float[Array, "H W"]

    def apply(self, colours: Float[Array, "S C"], bg: Float[Array, " C"]
              ) -> Float[Array, "H W C"]:
        padded = jnp.concatenate([colours, jnp.zeros((1, colours.shape[-1]), colours.dtype)])
        return _gather(self.index, self.coef, padded) + self.background[..., None] * bg


def slot_map(fragments: Fragments) -> SlotMap:
    """The :class:`SlotMap` of ``fragments`` (host side, once per fixed geometry)."""
    w = np.asarray(fragments.weights)
    live = w > 0
    h, wd, _ = w.shape
    count = live.sum(-1)
    u = max(int(count.max()), 1)
    s = int(live.sum())
    pix, slot = np.nonzero(live.reshape(h * wd, -1))  # row-major: each pixel's slots in order
    col = (np.cumsum(live.reshape(h * wd, -1), 1) - 1)[pix, slot]
    index = np.full((h * wd, u), s, np.int32)
    coef = np.zeros((h * wd, u), w.dtype)
    index[pix, col] = np.arange(s, dtype=np.int32)
    coef[pix, col] = w.reshape(h * wd, -1)[pix, slot]
    flat = live.reshape(-1)

    def take(x, tail=()):
        return device_array(np.asarray(x).reshape((-1,) + tail)[flat].reshape((s, 1, 1) + tail))

    slots = Fragments(pix_to_face=take(fragments.pix_to_face), bary=take(fragments.bary, (3,)),
                      weights=take(fragments.weights), background=device_array(np.zeros((s, 1),
                                                                                        w.dtype)),
                      zbuf=take(fragments.zbuf), dists=take(fragments.dists),
                      overflow=fragments.overflow)
    return SlotMap(slots=slots, index=device_array(index.reshape(h, wd, u)),
                   coef=device_array(coef.reshape(h, wd, u)),
                   background=device_array(np.asarray(fragments.background)))
