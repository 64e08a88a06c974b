"""Shading stage: turn fragments into per-slot colours (Gouraud or per-pixel lighting).

``shading="vertex"`` (Gouraud, as the paper and D3D9's fixed function): light the mesh
vertices with :func:`~difflight.shade_vertices`, then interpolate the vertex colours with the
fragments' perspective-correct barycentrics. ``shading="pixel"``: interpolate world position
and normal (renormalised) at every fragment and light each one; the material is the face's
(meshes share no vertices, so a face has one material).
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._lighting import shade_vertices
from ._lights import Material
from ._meshes import Mesh
from ._rasterizer import Fragments

__all__ = ["interpolate", "shade_fragments", "SHADINGS"]

Shading = Literal["vertex", "pixel"]
SHADINGS: tuple[str, ...] = ("vertex", "pixel")


def interpolate(fragments: Fragments, faces: Array, attributes: Float[Array, "V C"]
                ) -> Float[Array, "H W K C"]:
    """Barycentric interpolation of per-vertex ``attributes`` at every fragment slot."""
    face_verts = faces[jnp.maximum(fragments.pix_to_face, 0)]  # (H, W, K, 3)
    return jnp.einsum("hwkv,hwkvc->hwkc", fragments.bary, attributes[face_verts])


def shade_fragments(fragments: Fragments, mesh: Mesh, lights, *, model: str = "d3d9",
                    shading: Shading = "vertex", global_ambient=(0.0, 0.0, 0.0),
                    eye=None, saturate: bool = True, specular: bool = False
                    ) -> Float[Array, "H W K 3"]:
    """Colour of every fragment slot, (H, W, K, 3) linear RGB (empty slots are arbitrary and
    carry zero weight)."""
    kw = dict(model=model, global_ambient=global_ambient, eye=eye, saturate=saturate,
              specular=specular)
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
