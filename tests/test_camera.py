"""Pinhole camera: ``Camera.look_at``, ``project``, ``pixel_rays`` and their conventions."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

# Pixel-coordinate tolerance: float32 (JAX's default) rounding of coordinates up to ~100 px.
PX = 1e-3

# (eye, target, up): z-up, y-up, a tilted (non-orthogonal, non-unit) up, an oblique view.
VIEWS = [
    ((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((1.0, 2.0, 3.0), (-0.5, 0.3, 0.2), (0.3, 0.2, 2.0)),
    ((4.0, -1.0, 2.0), (0.0, 1.0, -1.0), (-1.0, 0.5, 0.7)),
]
SIZES = [(64, 48), (31, 57)]


def frame(eye, target, up):
    """(forward, right, true up) unit vectors, computed independently of the library."""
    f = np.subtract(target, eye).astype(np.float64)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    return f, r, np.cross(r, f)


def project(cam: dl.Camera, points) -> tuple[np.ndarray, np.ndarray]:
    uv, depth = cam.project(jnp.asarray(points, dtype=cam.eye.dtype))
    return np.asarray(uv, dtype=np.float64), np.asarray(depth, dtype=np.float64)


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("size", SIZES)
def test_target_projects_to_centre(view, size):
    w, h = size
    cam = dl.Camera.look_at(*view, fov_deg=50.0, width=w, height=h)
    uv, depth = project(cam, view[1])
    np.testing.assert_allclose(uv, [w / 2, h / 2], atol=PX)
    assert depth == pytest.approx(np.linalg.norm(np.subtract(view[1], view[0])), rel=1e-6)


@pytest.mark.parametrize("view", VIEWS)
def test_right_and_up_directions(view):
    w, h = 64, 48
    cam = dl.Camera.look_at(*view, fov_deg=50.0, width=w, height=h)
    _, right, up = frame(*view)
    target = np.asarray(view[1])
    (u_r, v_r), _ = project(cam, target + 0.1 * right)
    assert u_r > w / 2 + 1 and v_r == pytest.approx(h / 2, abs=PX)
    (u_l, _), _ = project(cam, target - 0.1 * right)
    assert u_l < w / 2 - 1
    (u_u, v_u), _ = project(cam, target + 0.1 * up)
    assert v_u < h / 2 - 1 and u_u == pytest.approx(w / 2, abs=PX)  # row 0 at the top
    # Also for the raw (non-orthogonalised) up vector: anything with a positive component
    # along up is above the centre row.
    (_, v_raw), _ = project(cam, target + 0.1 * np.asarray(view[2]) / np.linalg.norm(view[2]))
    assert v_raw < h / 2


def test_rotation_is_right_handed_orthonormal():
    for view in VIEWS:
        cam = dl.Camera.look_at(*view)
        rot = np.asarray(cam.rotation, dtype=np.float64)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)
        f, r, u = frame(*view)
        np.testing.assert_allclose(rot, np.stack([r, u, -f]), atol=1e-6)


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("fov", [20.0, 39.6, 90.0, 120.0])
def test_fov_x_edges(view, fov):
    w, h = 64, 48
    cam = dl.Camera.look_at(*view, fov_deg=fov, fov_axis="x", width=w, height=h)
    f, right, up = frame(*view)
    eye, d = np.asarray(view[0]), 2.0
    half = math.tan(math.radians(fov) / 2)
    (u, v), depth = project(cam, eye + d * f + d * half * right)
    assert u == pytest.approx(w, abs=PX) and v == pytest.approx(h / 2, abs=PX)
    assert depth == pytest.approx(d, rel=1e-6)
    (u, v), _ = project(cam, eye + d * f - d * half * right)
    assert u == pytest.approx(0.0, abs=PX) and v == pytest.approx(h / 2, abs=PX)
    # The vertical extent follows from square pixels: v = 0 at tan = half * h / w.
    (u, v), _ = project(cam, eye + d * f + d * half * (h / w) * up)
    assert v == pytest.approx(0.0, abs=PX) and u == pytest.approx(w / 2, abs=PX)


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("fov", [20.0, 60.0, 150.0])
def test_fov_y_edges(view, fov):
    w, h = 64, 48
    cam = dl.Camera.look_at(*view, fov_deg=fov, fov_axis="y", width=w, height=h)
    f, right, up = frame(*view)
    eye, d = np.asarray(view[0]), 1.5
    half = math.tan(math.radians(fov) / 2)
    (u, v), _ = project(cam, eye + d * f + d * half * up)
    assert v == pytest.approx(0.0, abs=PX) and u == pytest.approx(w / 2, abs=PX)
    (u, v), _ = project(cam, eye + d * f - d * half * up)
    assert v == pytest.approx(h, abs=PX) and u == pytest.approx(w / 2, abs=PX)
    (u, v), _ = project(cam, eye + d * f + d * half * (w / h) * right)
    assert u == pytest.approx(w, abs=PX)


@pytest.mark.parametrize("view", VIEWS)
def test_depth_is_distance_along_view_axis(view):
    cam = dl.Camera.look_at(*view, fov_deg=60.0, width=32, height=32)
    f, right, up = frame(*view)
    eye = np.asarray(view[0])
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 20.0, size=20)
    a, b = rng.uniform(-1.0, 1.0, size=(2, 20))
    pts = eye + d[:, None] * f + (a * d)[:, None] * right + (b * d)[:, None] * up
    _, depth = project(cam, pts)
    np.testing.assert_allclose(depth, d, rtol=1e-5)
    # Behind the camera: negative depth.
    _, behind = project(cam, eye - 2.0 * f + 0.3 * right)
    assert behind == pytest.approx(-2.0, rel=1e-5)


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("fov_axis", ["x", "y"])
def test_pixel_rays_through_pixel_centres(view, size, fov_axis):
    w, h = size
    cam = dl.Camera.look_at(*view, fov_deg=55.0, fov_axis=fov_axis, width=w, height=h)
    rays = np.asarray(cam.pixel_rays(), dtype=np.float64)
    assert rays.shape == (h, w, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    f, _, _ = frame(*view)
    assert np.all(rays @ f > 0)  # all in front
    eye = np.asarray(view[0])
    for i, j in [(0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1), (h // 2, w // 2), (7, 3)]:
        for t in (0.5, 3.0):
            (u, v), depth = project(cam, eye + t * rays[i, j])
            assert u == pytest.approx(j + 0.5, abs=PX) and v == pytest.approx(i + 0.5, abs=PX)
            assert depth == pytest.approx(t * (rays[i, j] @ f), rel=1e-5)


def test_near_far_and_size_stored():
    cam = dl.Camera.look_at((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), width=40, height=30, near=0.5,
                            far=10.0)
    assert (cam.width, cam.height, cam.near, cam.far) == (40, 30, 0.5, 10.0)
    assert float(cam.focal) == pytest.approx(20 / math.tan(math.radians(39.6) / 2), rel=1e-6)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)), "parallel"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), up=(0.0, -2.0, 0.0)), "parallel"),
        (dict(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 0.0)), "coincide"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 0.0)), "parallel"),
        (dict(eye=(1.0, 2.0, 3.0), target=(1.0, 2.0, 3.0)), "coincide"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), fov_deg=0.0), "fov"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), fov_deg=180.0), "fov"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), fov_deg=-10.0), "fov"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), fov_deg=float("nan")), "fov"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), fov_axis="z"), "fov_axis"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), width=0), "width"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), height=2.5), "height"),
        (dict(eye=(0.0, -3.0), target=(0.0, 0.0, 0.0)), "eye"),
        (dict(eye=(0.0, -3.0, np.inf), target=(0.0, 0.0, 0.0)), "eye"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), near=1.0, far=0.5), "near"),
        (dict(eye=(0.0, -3.0, 0.0), target=(0.0, 0.0, 0.0), near=0.0), "near"),
    ],
)
def test_look_at_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        dl.Camera.look_at(**kw)
