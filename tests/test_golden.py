"""Tiny golden images: every model, both shading modes, soft and hard rasterization.

The stored images were rendered by this code when its values had been checked against the
float64 references (test_lighting.py, test_rasterizer.py); these tests catch any later change
of output. Regenerate with ``python tests/make_golden.py`` only for an intended change.
"""

import math
import os

import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

CASES = {
    "d3d9_vertex_soft": ("d3d9", "vertex", False),
    "paper_vertex_soft": ("paper", "vertex", False),
    "opengl_pixel_soft": ("opengl", "pixel", False),
    "gltf_pixel_hard": ("gltf", "pixel", True),
    "d3d9_pixel_hard": ("d3d9", "pixel", True),
}


def golden_image(name: str) -> np.ndarray:
    model, shading, hard = CASES[name]
    cam = dl.Camera.look_at((0.3, -2.5, 0.4), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 50.0, "x",
                            20, 16)
    wall = dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 8,
                   dl.Material(diffuse=(0.7, 0.6, 0.5), ambient=(0.2, 0.2, 0.2)))
    cube = dl.box((0.3, -0.4, -0.3), (0.4, 0.4, 0.4), 1, dl.Material(diffuse=(0.2, 0.5, 0.9)))
    lights = (dl.SpotLight((0.1, -1.3, 0.2), (-0.05, 1.0, -0.1), diffuse=(1.0, 0.9, 0.8),
                           ambient=(0.05, 0.05, 0.05), theta=math.radians(25),
                           phi=math.radians(55), falloff=1.4, attenuation=(0.3, 0.1, 0.6)),
              dl.DirectionalLight((0.3, 1.0, -0.5), diffuse=(0.1, 0.1, 0.15)))
    scene = dl.Scene(camera=cam, mesh=dl.merge_meshes([wall, cube]), lights=lights,
                     global_ambient=jnp.array([0.02, 0.02, 0.02]),
                     background=jnp.array([0.0, 0.1, 0.0]),
                     raster=dl.RasterSettings(sigma=1e-4, hard=hard))
    return np.asarray(dl.render(scene, model=model, shading=shading), np.float64)


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden(name):
    stored = np.load(os.path.join(os.path.dirname(__file__), "data", f"golden_{name}.npy"))
    # float32 storage; float32 or float64 rendering: agreement to ~1e-6, allow 1e-5.
    np.testing.assert_allclose(golden_image(name), stored, atol=1e-5)
    assert stored.std() > 0.02  # the golden image shows something
