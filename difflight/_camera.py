"""Pinhole camera: world -> camera -> pixel coordinates.

Frames: the world is right-handed with any up vector. Camera space is right-handed with x to
the right, y up and the camera looking down -z (OpenGL convention). Pixel coordinates are
(u, v) = (column, row) in pixels with pixel centres at +0.5 and row 0 at the *top* of the image,
as photos and other renderers store them; images are (H, W, 3) arrays indexed [row, column].
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._arrays import device_array

__all__ = ["Camera"]


class Camera(eqx.Module):
    """A pinhole camera with square pixels.

    Fields: ``eye`` (3,) world position; ``rotation`` (3, 3) whose rows are the camera's
    right, up and backward axes in world space (world -> camera); ``focal`` focal length in
    pixels; ``width``, ``height`` image size in pixels; ``near``, ``far`` the depth range (world
    units) used to cull faces and normalise SoftRas depth.
    """

    eye: Float[Array, "3"]
    rotation: Float[Array, "3 3"]
    focal: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    near: float = eqx.field(static=True, default=0.01)
    far: float = eqx.field(static=True, default=100.0)

    def __check_init__(self):
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (0 < self.near < self.far):
            raise ValueError(f"camera needs 0 < near < far, got near={self.near}, far={self.far}")

    def subsampled(self, samples: int) -> Camera:
        """The same view with ``samples`` x ``samples`` pixels per pixel: the sub-pixel
        centres ``j + (s + 0.5) / samples`` of this camera's pixel ``j`` become pixel
        centres (a stratified grid)."""
        if samples == 1:
            return self
        return Camera(eye=self.eye, rotation=self.rotation, focal=self.focal * samples,
                      width=self.width * samples, height=self.height * samples,
                      near=self.near, far=self.far)

    @classmethod
    def look_at(
        cls,
        eye: Float[ArrayLike, "3"],
        target: Float[ArrayLike, "3"],
        up: Float[ArrayLike, "3"] = (0.0, 0.0, 1.0),
        fov_deg: float = 39.6,
        fov_axis: Literal["x", "y"] = "x",
        width: int = 256,
        height: int = 256,
        near: float = 0.01,
        far: float = 100.0,
    ) -> Camera:
        """A camera at ``eye`` looking at ``target``; ``fov_deg`` is the full field of view
        along ``fov_axis`` (``"x"``: horizontal, ``"y"``: vertical), in degrees."""
        eye_np = np.asarray(eye, dtype=np.float64)
        target_np = np.asarray(target, dtype=np.float64)
        up_np = np.asarray(up, dtype=np.float64)
        for name, v in (("eye", eye_np), ("target", target_np), ("up", up_np)):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"camera {name} must be 3 finite numbers, got {v.tolist()}")
        if not (0.0 < float(fov_deg) < 180.0):
            raise ValueError(f"camera fov_deg must be in (0, 180), got {fov_deg}")
        if fov_axis not in ("x", "y"):
            raise ValueError(f"camera fov_axis must be 'x' or 'y', got {fov_axis!r}")
        if int(width) != width or int(height) != height or width < 1 or height < 1:
            raise ValueError(f"camera width and height must be positive integers, got "
                             f"{width}x{height}")
        forward = target_np - eye_np
        if np.linalg.norm(forward) < 1e-12:
            raise ValueError("camera eye and target coincide")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up_np)
        if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up_np), 1e-300):
            raise ValueError("camera up vector is parallel to the viewing direction (or zero)")
        right /= np.linalg.norm(right)
        true_up = np.cross(right, forward)
        rotation = np.stack([right, true_up, -forward])
        half = math.tan(math.radians(float(fov_deg)) / 2)
        extent = width if fov_axis == "x" else height
        focal = (extent / 2) / half
        dtype = jnp.result_type(float)
        return cls(eye=device_array(eye_np, dtype), rotation=device_array(rotation, dtype),
                   focal=device_array(focal, dtype), width=int(width), height=int(height),
                   near=float(near), far=float(far))

    def to_camera(self, points: Float[Array, "*N 3"]) -> Float[Array, "*N 3"]:
        """World -> camera space (x right, y up, looking down -z)."""
        return (points - self.eye) @ self.rotation.T

    def project(self, points: Float[Array, "*N 3"]) -> tuple[Array, Array]:
        """World points -> ((..., 2) pixel coordinates (u, v), (...) view depth).

        Depth is the distance along the viewing axis (positive in front of the camera).
        Points at or behind the eye get a large finite pixel coordinate; cull them by depth.
        """
        pc = self.to_camera(points)
        depth = -pc[..., 2]
        safe = jnp.where(depth > 1e-9, depth, 1e-9)
        u = self.width / 2 + self.focal * pc[..., 0] / safe
        v = self.height / 2 - self.focal * pc[..., 1] / safe
        return jnp.stack([u, v], axis=-1), depth

    def pixel_rays(self) -> Float[Array, "H W 3"]:
        """Unit world-space ray directions through the pixel centres."""
        j = jnp.arange(self.width) + 0.5
        i = jnp.arange(self.height) + 0.5
        x = (j[None, :] - self.width / 2) / self.focal
        y = -(i[:, None] - self.height / 2) / self.focal
        x, y = jnp.broadcast_arrays(x, y)
        d = jnp.stack([x, y, -jnp.ones_like(x)], axis=-1) @ self.rotation
        return d / jnp.linalg.norm(d, axis=-1, keepdims=True)
