"""Triangle meshes: built-in ``quad`` and ``box`` and OBJ/PLY files through trimesh.

A :class:`Mesh` holds world-space vertex positions (V, 3), per-vertex unit normals (V, 3),
triangles (F, 3) as vertex indices with counter-clockwise winding seen from the side the
normals point to, and a per-vertex :class:`~difflight.Material` (colours (V, 3)). Meshes that
make up a scene are merged into one with :func:`merge_meshes`; since meshes share no vertices,
every face keeps its own material.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._arrays import device_array
from ._lights import Material

__all__ = ["Mesh", "quad", "box", "load_mesh", "merge_meshes", "edge_partners"]


def edge_partners(verts: Array, faces: Array) -> Array:
    """For every face edge ``e`` = (v_e, v_e+1), (F, 3): the flat index ``3 f' + e'`` of the
    same edge in the one other face that has it, or -1 (an open edge, or an edge of three or
    more faces). Vertices are welded by position first (to 1e-5 of the mesh's extent), so
    meshes with split vertices (flat normals, per-side boxes, OBJ files) still join. Discrete:
    no gradient."""
    v = jax.lax.stop_gradient(verts)
    lo = jnp.min(v, 0)
    tol = 1e-5 * jnp.max(jnp.max(v, 0) - lo) + 1e-30
    q = jnp.round((v - lo) / tol).astype(jnp.int32)
    order = jnp.lexsort((q[:, 2], q[:, 1], q[:, 0]))
    qs = q[order]
    new = jnp.concatenate([jnp.ones(1, bool), jnp.any(qs[1:] != qs[:-1], -1)])
    canon = jnp.zeros(v.shape[0], jnp.int32).at[order].set(
        (jnp.cumsum(new) - 1).astype(jnp.int32))
    a = canon[faces]
    b = jnp.roll(a, -1, axis=1)
    lo_e, hi_e = jnp.minimum(a, b).reshape(-1), jnp.maximum(a, b).reshape(-1)
    idx = jnp.arange(lo_e.shape[0], dtype=jnp.int32)
    lo_s, hi_s, idx_s = jax.lax.sort((lo_e, hi_e, idx), num_keys=2)
    same = (lo_s[1:] == lo_s[:-1]) & (hi_s[1:] == hi_s[:-1]) & (lo_s[1:] != hi_s[1:])
    no = jnp.zeros(1, bool)
    pair = same & ~jnp.concatenate([no, same[:-1]]) & ~jnp.concatenate([same[1:], no])
    partner = jnp.full(lo_e.shape, -1, jnp.int32)
    partner = partner.at[idx_s[:-1]].max(jnp.where(pair, idx_s[1:], -1))
    partner = partner.at[idx_s[1:]].max(jnp.where(pair, idx_s[:-1], -1))
    return partner.reshape(faces.shape)


def _edge_partners(verts, faces) -> Array:
    """:func:`edge_partners` in numpy, for meshes as they are built (no compilation per
    mesh size); the same rule, checked against it in the tests."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces)
    lo = v.min(0)
    tol = 1e-5 * float(np.max(v.max(0) - lo)) + 1e-30
    _, canon = np.unique(np.round((v - lo) / tol).astype(np.int64), axis=0,
                         return_inverse=True)
    a = canon.reshape(-1)[f]
    b = np.roll(a, -1, axis=1)
    lo_e, hi_e = np.minimum(a, b).reshape(-1), np.maximum(a, b).reshape(-1)
    order = np.lexsort((hi_e, lo_e))
    ls, hs = lo_e[order], hi_e[order]
    same = (ls[1:] == ls[:-1]) & (hs[1:] == hs[:-1]) & (ls[1:] != hs[1:])
    no = np.zeros(1, bool)
    pair = np.flatnonzero(same & ~np.concatenate([no, same[:-1]]) & ~np.concatenate([same[1:], no]))
    partner = np.full(lo_e.shape, -1, np.int32)
    partner[order[pair]] = order[pair + 1]
    partner[order[pair + 1]] = order[pair]
    return device_array(partner.reshape(f.shape))


class Mesh(eqx.Module):
    """A triangle mesh with per-vertex normals and materials (see the module docstring).

    ``partners`` (F, 3): :func:`edge_partners` of the mesh as built, the topology that keeps
    shading from blending across shared edges; ``None`` (a mesh assembled by hand) lets the
    rasterizer weld the vertices by position in every call.
    """

    vertices: Float[Array, "V 3"]
    normals: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    material: Material
    partners: Int[Array, "F 3"] | None = None

    def __check_init__(self):
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"mesh vertices must have shape (V, 3), got {v.shape}")
        if self.normals.shape != v.shape:
            raise ValueError(f"mesh normals must have shape {v.shape}, got {self.normals.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"mesh faces must have shape (F, 3) with F >= 1, got {f.shape}")
        if self.partners is not None and self.partners.shape != f.shape:
            raise ValueError(f"mesh partners must have shape {f.shape}, got "
                             f"{self.partners.shape}")

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]


def _per_vertex_material(material: Material, n: int) -> Material:
    def bc(x, shape):  # on the host: broadcasting device arrays compiles once per shape
        return device_array(np.broadcast_to(np.asarray(x), shape), jnp.result_type(float))

    return Material(diffuse=bc(material.diffuse, (n, 3)), ambient=bc(material.ambient, (n, 3)),
                    emissive=bc(material.emissive, (n, 3)),
                    specular=bc(material.specular, (n, 3)), power=bc(material.power, (n,)))


def _make(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray,
          material: Material | None) -> Mesh:
    material = Material() if material is None else material
    dtype = jnp.result_type(float)
    verts, faces = device_array(vertices, dtype), device_array(faces, np.int32)
    return Mesh(vertices=verts, normals=device_array(normals, dtype), faces=faces,
                material=_per_vertex_material(material, len(vertices)),
                partners=_edge_partners(verts, faces))


def _unit(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {np.asarray(v).tolist()}")
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise ValueError(f"{name} has zero length")
    return a / n


# Bytes per vertex of a built mesh, temporaries included: positions, normals and the
# per-vertex material (13 numbers) in float64, the grid's index arrays, and a factor 3 for the
# intermediate copies numpy and JAX make while building it.
_BYTES_PER_VERTEX = 3 * (8 * (3 + 3 + 13) + 2 * 3 * 8)


def _check_size(vertices: int, what: str) -> None:
    """Refuse, before allocating, a mesh that would not fit in this machine's free memory."""
    need = vertices * _BYTES_PER_VERTEX
    try:
        with open("/proc/meminfo") as f:
            have = next(int(x.split()[1]) for x in f if x.startswith("MemAvailable")) * 1024
    except (OSError, StopIteration, ValueError):
        return
    if need > have:
        raise ValueError(f"{what} would make {vertices:.3g} vertices, about "
                         f"{need / 2**30:.3g} GiB, but {have / 2**30:.1f} GiB is free; use "
                         "fewer subdivisions")


def _grid(center, u_axis, v_axis, size_u, size_v, subdivisions):
    """(s+1)^2 vertices and 2 s^2 faces of a planar grid; CCW seen from u x v."""
    s = int(subdivisions)
    _check_size((s + 1) ** 2, f"subdivisions = {s}")
    t = np.linspace(-0.5, 0.5, s + 1)
    uu, vv = np.meshgrid(t * size_u, t * size_v, indexing="xy")
    verts = center + uu.reshape(-1, 1) * u_axis + vv.reshape(-1, 1) * v_axis
    idx = np.arange((s + 1) * (s + 1)).reshape(s + 1, s + 1)  # [row (v), col (u)]
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return verts, faces


def quad(center=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0),
         size=(1.0, 1.0), subdivisions: int = 1, material: Material | None = None) -> Mesh:
    """A flat rectangle facing ``normal``: ``size`` = (width along ``up x normal``, the
    viewer's right when looking at its front, height along ``up``), split into
    ``subdivisions`` x ``subdivisions`` cells of two triangles each."""
    n = _unit(normal, "quad normal")
    up_v = np.asarray(up, dtype=np.float64)
    up_v = up_v - np.dot(up_v, n) * n
    if np.linalg.norm(up_v) < 1e-9:
        raise ValueError("quad up vector is parallel to its normal (or zero)")
    up_v /= np.linalg.norm(up_v)
    right = np.cross(up_v, n)
    size = np.asarray(size, dtype=np.float64)
    if size.shape != (2,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
        raise ValueError(f"quad size must be two positive numbers, got {size.tolist()}")
    if int(subdivisions) != subdivisions or subdivisions < 1:
        raise ValueError(f"quad subdivisions must be a positive integer, got {subdivisions}")
    verts, faces = _grid(np.asarray(center, np.float64), right, up_v, size[0], size[1],
                         subdivisions)
    return _make(verts, np.broadcast_to(n, verts.shape), faces, material)


def box(center=(0.0, 0.0, 0.0), size=(1.0, 1.0, 1.0), subdivisions: int = 1,
        material: Material | None = None, inward: bool = False) -> Mesh:
    """An axis-aligned box with flat faces (4 vertices per cell corner per side, so normals
    are per side). ``inward=True`` flips normals and winding (a room seen from inside)."""
    size = np.asarray(size, dtype=np.float64)
    if size.shape != (3,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
        raise ValueError(f"box size must be three positive numbers, got {size.tolist()}")
    if int(subdivisions) != subdivisions or subdivisions < 1:
        raise ValueError(f"box subdivisions must be a positive integer, got {subdivisions}")
    center = np.asarray(center, dtype=np.float64)
    sides = []
    axes = np.eye(3)
    for k in range(3):
        for sign in (1.0, -1.0):
            n = sign * axes[k]
            u_axis = axes[(k + 1) % 3] * sign
            v_axis = axes[(k + 2) % 3]
            su, sv = size[(k + 1) % 3], size[(k + 2) % 3]
            verts, faces = _grid(center + n * size[k] / 2, u_axis, v_axis, su, sv, subdivisions)
            nrm = np.broadcast_to(n, verts.shape)
            if np.dot(np.cross(u_axis, v_axis), n) < 0:
                faces = faces[:, ::-1]
            if inward:
                nrm, faces = -nrm, faces[:, ::-1]
            sides.append((verts, nrm, faces))
    merged = merge_meshes([_make(v, nn, f, material) for v, nn, f in sides])
    # One surface: the sides join at the box's edges (their vertices are split, not shared).
    return eqx.tree_at(lambda m: m.partners, merged,
                       _edge_partners(merged.vertices, merged.faces))


def load_mesh(path: str | os.PathLike, material: Material | None = None) -> Mesh:
    """Load an OBJ/PLY/STL/... file with trimesh (all geometry merged into one mesh)."""
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on bad files
        raise ValueError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))))
    if faces.ndim != 2 or len(faces) == 0:
        raise ValueError(f"{path}: mesh has no faces")
    verts = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.all(np.isfinite(verts)):
        raise ValueError(f"{path}: mesh has non-finite vertex coordinates")
    normals = np.asarray(loaded.vertex_normals, dtype=np.float64)
    return _make(verts, normals, faces.astype(np.int64), material)


def merge_meshes(meshes: Sequence[Mesh]) -> Mesh:
    """Concatenate meshes (vertex indices of later meshes are offset)."""
    meshes = list(meshes)
    if not meshes:
        raise ValueError("a scene needs at least one mesh")
    if len(meshes) == 1:
        return meshes[0]
    offsets = np.cumsum([0] + [m.num_vertices for m in meshes[:-1]])
    faces = jnp.concatenate([m.faces + int(o) for m, o in zip(meshes, offsets)])
    cat = lambda get: jnp.concatenate([get(m) for m in meshes])  # noqa: E731
    material = Material(diffuse=cat(lambda m: m.material.diffuse),
                        ambient=cat(lambda m: m.material.ambient),
                        emissive=cat(lambda m: m.material.emissive),
                        specular=cat(lambda m: m.material.specular),
                        power=cat(lambda m: m.material.power))
    # Separate meshes are separate surfaces: partners stay within each mesh.
    partners = None
    if all(m.partners is not None for m in meshes):
        face_offsets = np.cumsum([0] + [m.num_faces for m in meshes[:-1]])
        partners = jnp.concatenate([jnp.where(m.partners >= 0, m.partners + 3 * int(o), -1)
                                    for m, o in zip(meshes, face_offsets)])
    return Mesh(vertices=cat(lambda m: m.vertices), normals=cat(lambda m: m.normals),
                faces=faces, material=material, partners=partners)
