"""Shading stage: turn fragments into per-slot colours (Gouraud or per-pixel lighting).

``shading="vertex"`` (Gouraud, as the paper and D3D9's fixed function): light the mesh
vertices with :func:`~difflight.shade_vertices`, then interpolate the vertex colours with the
fragments' perspective-correct barycentrics. ``shading="pixel"``: interpolate world position
and normal (renormalised) at every fragment and light each one; the material is the face's
(meshes share no vertices, so a face has one material).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._lighting import shade_vertices
from ._lights import Material
from ._meshes import Mesh
from ._rasterizer import Fragments

__all__ = ["interpolate", "shade_fragments", "SHADINGS", "VertexMap", "vertex_map"]

Shading = Literal["vertex", "pixel"]
SHADINGS: tuple[str, ...] = ("vertex", "pixel")


def interpolate(fragments: Fragments, faces: Array, attributes: Float[Array, "V C"]
                ) -> Float[Array, "H W K C"]:
    """Barycentric interpolation of per-vertex ``attributes`` at every fragment slot."""
    face_verts = faces[jnp.maximum(fragments.pix_to_face, 0)]  # (H, W, K, 3)
    return jnp.einsum("hwkv,hwkvc->hwkc", fragments.bary, attributes[face_verts])


def shade_fragments(fragments: Fragments, mesh: Mesh, lights, *, model: str = "d3d9",
                    shading: Shading = "vertex", global_ambient=(0.0, 0.0, 0.0),
                    eye=None, saturate: bool = True, specular: bool = False,
                    check_domain: bool = True) -> Float[Array, "H W K 3"]:
    """Colour of every fragment slot, (H, W, K, 3) linear RGB (empty slots are arbitrary and
    carry zero weight). ``check_domain``: see :func:`~difflight.shade_vertices`."""
    kw = dict(model=model, global_ambient=global_ambient, eye=eye, saturate=saturate,
              specular=specular, check_domain=check_domain)
    if shading == "vertex":
        colours = shade_vertices(mesh.vertices, mesh.normals, mesh.material, lights, **kw)
        return interpolate(fragments, mesh.faces, colours)
    if shading == "pixel":
        pos = interpolate(fragments, mesh.faces, mesh.vertices)
        nrm = interpolate(fragments, mesh.faces, mesh.normals)
        lead = pos.shape[:-1]
        first = mesh.faces[jnp.maximum(fragments.pix_to_face, 0), 0].reshape(-1)
        mat = jax.tree_util.tree_map(lambda x: x[first], mesh.material)
        mat = Material(diffuse=mat.diffuse, ambient=mat.ambient, emissive=mat.emissive,
                       specular=mat.specular, power=mat.power)
        out = shade_vertices(pos.reshape(-1, 3), nrm.reshape(-1, 3), mat, lights, **kw)
        return out.reshape(lead + (3,))
    raise ValueError(f"unknown shading {shading!r}; expected 'vertex' or 'pixel'")


class VertexMap(eqx.Module):
    """Gouraud rendering of fixed geometry as a sparse linear map from vertex colours.

    ``image[h, w] = sum_u coef[h, w, u] * colours[vertex[h, w, u]] + background[h, w] * bg``:
    the fragments' SoftRas weights times barycentrics, with the up to ``3 K`` vertex references
    of a pixel merged into its U distinct vertices (adjacent faces share vertices, so U is
    about 2.5x smaller than 3 K). Exact, and the cheapest form of a render with fixed
    geometry and camera (:func:`vertex_map`).
    """

    vertex: Int[Array, "H W U"]
    coef: Float[Array, "H W U"]
    background: Float[Array, "H W"]

    def apply(self, colours: Float[Array, "V C"]) -> Float[Array, "H W C"]:
        """Map per-vertex values (any number of channels) to pixels (without background)."""
        # A sum of U gathers, not one einsum over a gathered (H, W, U, C) block: XLA on the
        # CPU fuses the einsum's gather with whatever computed ``colours`` and recomputes it
        # per pixel reference (60 ms instead of 0.9 ms for the fitter's Jacobian at 256^2).
        out = self.coef[..., 0, None] * colours[self.vertex[..., 0]]
        for k in range(1, self.coef.shape[-1]):
            out = out + self.coef[..., k, None] * colours[self.vertex[..., k]]
        return out


def vertex_map(fragments: Fragments, faces: Int[Array, "F 3"]) -> VertexMap:
    """Build the :class:`VertexMap` of fixed fragments (eager, numpy)."""
    h, w, k = fragments.pix_to_face.shape
    face = np.asarray(fragments.pix_to_face).reshape(h * w, k)
    verts = np.asarray(faces)[np.maximum(face, 0)].reshape(h * w, 3 * k)
    coef = (np.asarray(fragments.weights)[..., None] * np.asarray(fragments.bary)).reshape(
        h * w, 3 * k)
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
    ids, merged = out_ids, out_coef
    return VertexMap(vertex=jnp.asarray(ids.reshape(h, w, u)),
                     coef=jnp.asarray(merged.reshape(h, w, u), fragments.weights.dtype),
                     background=fragments.background)
