"""Naive dense SoftRas reference: every face at every pixel, float64, no binning, no top-K.

Written independently of difflight/_rasterizer.py (its own barycentric and distance code) to
check the tiled rasterizer's values and gradients. Memory is O(pixels x faces): only for
small scenes (and for the benchmark's peer column).

The one shared convention is SoftRas's coverage cut-off: a face whose D_j < 1e-4
(d^2 > ln(1/1e-4 - 1) sigma outside the triangle) contributes nothing. Without it a face far
outside a pixel but much nearer the camera would still dominate through exp(z/gamma).

Faces of one surface do not blend across their shared edges: an edge that one other face
shares (vertices matched by position), with that face rasterized and on the other side of the
edge on screen, is a hard cut (a face covers only its own side of it) and does not count for
the SoftRas distance. Soft coverage comes from the other edges only (silhouettes, open edges).
Here the edges are matched with a Python dict over rounded vertex positions.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

CUTOFF = math.log(1.0 / 1e-4 - 1.0)


def _edge_dist2(p, a, b):
    # p (P, 1, 2); a, b (1, F, 2)
    ab = b - a
    ap = p - a
    t = jnp.clip((ap * ab).sum(-1) / jnp.maximum((ab * ab).sum(-1), 1e-30), 0.0, 1.0)
    q = a + t[..., None] * ab
    return ((p - q) ** 2).sum(-1)


def _screen(verts, camera):
    pc = (verts - camera.eye) @ camera.rotation.T
    depth_v = -pc[:, 2]
    u = camera.width / 2 + camera.focal * pc[:, 0] / depth_v
    v = camera.height / 2 - camera.focal * pc[:, 1] / depth_v
    return jnp.stack([u, v], -1), depth_v


def _face_alive(tri, tz, camera):
    area = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
            - (tri[:, 1, 1] - tri[:, 0, 1]) * (tri[:, 2, 0] - tri[:, 0, 0]))
    return (jnp.all(tz > camera.near, -1) & jnp.any(tz < camera.far, -1)
            & (jnp.abs(area) > 1e-12))


def interior_edges(verts, faces, camera):
    """(F, 3) bool numpy, from concrete vertex positions: edge k of face f (from vertex k to
    vertex k+1) joins f to exactly one other face that is alive and lies on the other side of
    the edge's line on screen."""
    verts, faces = np.asarray(verts), np.asarray(faces)
    uv, depth = _screen(jnp.asarray(verts), camera)
    alive = np.asarray(_face_alive(uv[faces], depth[faces], camera))
    uv = np.asarray(uv)
    tol = 1e-5 * np.ptp(verts, axis=0).max()
    key = [tuple(k) for k in np.round((verts - verts.min(0)) / tol).astype(np.int64)]
    owners = {}
    for f, tri in enumerate(faces):
        for k in range(3):
            a, b = key[tri[k]], key[tri[(k + 1) % 3]]
            if a != b:
                owners.setdefault(frozenset((a, b)), []).append((f, k))
    interior = np.zeros(faces.shape, bool)

    def side(f, k, point):
        a, b = uv[faces[f, k]], uv[faces[f, (k + 1) % 3]]
        return (b[0] - a[0]) * (point[1] - a[1]) - (b[1] - a[1]) * (point[0] - a[0])

    for pair in owners.values():
        if len(pair) != 2:
            continue
        (f, k), (g, m) = pair
        opposite_f, opposite_g = uv[faces[f, (k + 2) % 3]], uv[faces[g, (m + 2) % 3]]
        across = side(f, k, opposite_f) * side(f, k, opposite_g) < 0
        interior[f, k] = across and alive[g]
        interior[g, m] = across and alive[f]
    return interior


def naive_fragments(verts, faces, camera, *, sigma=1e-5, gamma=1e-4, eps=1e-3, hard=False,
                    interior=None):
    """Dense (H, W, F) barycentrics and SoftRas weights; returns (bary (H,W,F,3),
    weights (H,W,F), background (H,W)). ``interior``: :func:`interior_edges`, computed here
    when ``None`` (then ``verts`` must be concrete, not traced)."""
    H, W = camera.height, camera.width
    if interior is None:
        interior = interior_edges(verts, faces, camera)
    uv, depth_v = _screen(verts, camera)
    tri = uv[faces]  # (F, 3, 2)
    tz = depth_v[faces]  # (F, 3)
    jj, ii = jnp.meshgrid(jnp.arange(W) + 0.5, jnp.arange(H) + 0.5, indexing="xy")
    p = jnp.stack([jj, ii], -1).reshape(-1, 1, 2)  # (P, 1, 2)
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]

    def cross(x, y):
        return x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]

    area = cross(b - a, c - a)  # (1, F)
    l0 = cross(b - p, c - p) / area
    l1 = cross(c - p, a - p) / area
    l2 = 1.0 - l0 - l1
    lam = jnp.stack([l0, l1, l2], -1)  # (P, F, 3)
    inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    lam_c = jnp.clip(lam, 0.0, 1.0)
    lam_c = lam_c / lam_c.sum(-1, keepdims=True)
    q = lam_c / tz[None]
    zinv = q.sum(-1)
    bary = q / zinv[..., None]
    depth = 1.0 / zinv
    s = 2.0 / min(W, H)
    face_alive = _face_alive(tri, tz, camera)
    interior = jnp.asarray(interior)  # (F, 3)
    # Edge k runs from vertex k to k+1; its barycentric is that of the opposite vertex k+2.
    lam_edge = jnp.stack([l2, l0, l1], -1)  # (P, F, 3) by edge
    own_side = jnp.all(~interior[None] | (lam_edge >= 0), -1)
    far = 1e20
    d2 = jnp.minimum(jnp.minimum(jnp.where(interior[None, :, 0], far, _edge_dist2(p, a, b)),
                                 jnp.where(interior[None, :, 1], far, _edge_dist2(p, b, c))),
                     jnp.where(interior[None, :, 2], far, _edge_dist2(p, c, a))) * s * s
    alive = face_alive[None] & (depth > camera.near) & (depth < camera.far)
    if hard:
        ok = inside & alive
        key = jnp.where(ok, depth, jnp.inf)
        best = jnp.argmin(key, -1)
        w = (jnp.arange(faces.shape[0])[None] == best[:, None]) & jnp.any(ok, -1)[:, None]
        w = w.astype(verts.dtype)
        bg = 1.0 - w.sum(-1)
    else:
        signed = jnp.where(inside, d2, -d2)
        ok = alive & own_side & (signed > -CUTOFF * sigma)
        D = jax.nn.sigmoid(signed / sigma)
        z = (camera.far - depth) / (camera.far - camera.near)
        zm = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.where(ok, z, -jnp.inf), -1), eps))
        e = jnp.where(ok, D * jnp.exp((z - zm[:, None]) / gamma), 0.0)
        ebg = jnp.exp((eps - zm) / gamma)
        den = e.sum(-1) + ebg
        w = e / den[:, None]
        bg = ebg / den
    F = faces.shape[0]
    return bary.reshape(H, W, F, 3), w.reshape(H, W, F), bg.reshape(H, W)


def naive_render_colours(verts, faces, camera, vertex_colours, background, **kw):
    """Gouraud image from per-vertex colours with the dense reference."""
    bary, w, bg = naive_fragments(verts, faces, camera, **kw)
    fc = vertex_colours[faces]  # (F, 3, 3)
    col = jnp.einsum("hwfv,fvc->hwfc", bary, fc)
    return jnp.einsum("hwf,hwfc->hwc", w, col) + bg[..., None] * jnp.asarray(background)
