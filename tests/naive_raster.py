"""Naive dense SoftRas reference: every face at every pixel, float64, no binning, no top-K.

Written independently of difflight/_rasterizer.py (its own barycentric and distance code) to
check the tiled rasterizer's values and gradients. Memory is O(pixels x faces): only for
small scenes (and for the benchmark's peer column).

The one shared convention is SoftRas's coverage cut-off: a face whose D_j < 1e-4
(d^2 > ln(1/1e-4 - 1) sigma outside the triangle) contributes nothing. Without it a face far
outside a pixel but much nearer the camera would still dominate through exp(z/gamma).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

CUTOFF = math.log(1.0 / 1e-4 - 1.0)


def _edge_dist2(p, a, b):
    # p (P, 1, 2); a, b (1, F, 2)
    ab = b - a
    ap = p - a
    t = jnp.clip((ap * ab).sum(-1) / jnp.maximum((ab * ab).sum(-1), 1e-30), 0.0, 1.0)
    q = a + t[..., None] * ab
    return ((p - q) ** 2).sum(-1)


def naive_fragments(verts, faces, camera, *, sigma=1e-5, gamma=1e-4, eps=1e-3, hard=False):
    """Dense (H, W, F) barycentrics and SoftRas weights; returns (bary (H,W,F,3),
    weights (H,W,F), background (H,W))."""
    H, W = camera.height, camera.width
    pc = (verts - camera.eye) @ camera.rotation.T
    depth_v = -pc[:, 2]
    u = W / 2 + camera.focal * pc[:, 0] / depth_v
    v = H / 2 - camera.focal * pc[:, 1] / depth_v
    uv = jnp.stack([u, v], -1)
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
    d2 = jnp.minimum(jnp.minimum(_edge_dist2(p, a, b), _edge_dist2(p, b, c)),
                     _edge_dist2(p, c, a)) * s * s
    alive = jnp.all(tz > camera.near, -1)[None] & (depth > camera.near) & (depth < camera.far)
    if hard:
        ok = inside & alive
        key = jnp.where(ok, depth, jnp.inf)
        best = jnp.argmin(key, -1)
        w = (jnp.arange(faces.shape[0])[None] == best[:, None]) & jnp.any(ok, -1)[:, None]
        w = w.astype(verts.dtype)
        bg = 1.0 - w.sum(-1)
    else:
        signed = jnp.where(inside, d2, -d2)
        ok = alive & (signed > -CUTOFF * sigma)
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
