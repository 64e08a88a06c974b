"""Built-in meshes (``quad``, ``box``), ``merge_meshes`` and ``load_mesh``."""

from __future__ import annotations

import numpy as np
import pytest

import difflight as dl


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def face_normals(mesh: dl.Mesh) -> np.ndarray:
    """Unnormalised (e1 x e2) of every face, following the stored winding."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


# Several orientations, including non-axis-aligned normals and non-unit, non-orthogonal up.
QUADS = [
    dict(center=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0)),
    dict(center=(0.0, 0.0, 0.0), normal=(0.0, -1.0, 0.0), up=(0.0, 0.0, 1.0)),
    dict(center=(1.0, -2.0, 3.0), normal=(1.0, 1.0, 0.0), up=(0.0, 0.0, 5.0)),
    dict(center=(0.5, 0.5, -1.0), normal=(1.0, 2.0, 3.0), up=(0.3, 1.0, -0.2)),
]


@pytest.mark.parametrize("subdivisions", [1, 3, 8])
def test_quad_counts(subdivisions):
    mesh = dl.quad(subdivisions=subdivisions)
    s = subdivisions
    assert mesh.num_vertices == (s + 1) ** 2
    assert mesh.num_faces == 2 * s * s
    assert mesh.normals.shape == (mesh.num_vertices, 3)
    f = np.asarray(mesh.faces)
    assert f.min() == 0 and f.max() == mesh.num_vertices - 1
    # Every face is a proper triangle (three distinct vertices, non-zero area).
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    assert np.all(np.linalg.norm(face_normals(mesh), axis=1) > 0)
    # The grid's cells tile the rectangle: total area = width * height.
    assert 0.5 * np.linalg.norm(face_normals(mesh), axis=1).sum() == pytest.approx(1.0, rel=1e-5)


@pytest.mark.parametrize("kw", QUADS)
def test_quad_normals_and_winding(kw):
    mesh = dl.quad(size=(2.0, 1.0), subdivisions=4, **kw)
    n = unit(kw["normal"])
    np.testing.assert_allclose(mesh.normals, np.broadcast_to(n, (25, 3)), atol=1e-6)
    # Counter-clockwise seen from the side the normal points to.
    fn = face_normals(mesh)
    cos = fn @ n / np.linalg.norm(fn, axis=1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-5)
    # Planar: every vertex lies in the plane through the centre.
    v = np.asarray(mesh.vertices, dtype=np.float64)
    np.testing.assert_allclose((v - kw["center"]) @ n, 0.0, atol=1e-5)


@pytest.mark.parametrize("kw", QUADS)
def test_quad_size_and_centre(kw):
    width, height = 3.0, 1.5
    mesh = dl.quad(size=(width, height), subdivisions=2, **kw)
    n = unit(kw["normal"])
    up = np.asarray(kw["up"], dtype=np.float64)
    up = unit(up - (up @ n) * n)
    right = np.cross(up, n)  # the viewer's right, standing on the normal side
    v = np.asarray(mesh.vertices, dtype=np.float64) - kw["center"]
    along_right, along_up = v @ right, v @ up
    np.testing.assert_allclose([along_right.min(), along_right.max()],
                               [-width / 2, width / 2], atol=1e-5)
    np.testing.assert_allclose([along_up.min(), along_up.max()], [-height / 2, height / 2],
                               atol=1e-5)
    np.testing.assert_allclose(v.mean(axis=0), 0.0, atol=1e-5)


def test_quad_axis_aligned_bounding_box():
    mesh = dl.quad(center=(1.0, 2.0, 3.0), normal=(0.0, -1.0, 0.0), up=(0.0, 0.0, 1.0),
                   size=(4.0, 2.0), subdivisions=3)
    v = np.asarray(mesh.vertices)
    np.testing.assert_allclose(v.min(0), [-1.0, 2.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(v.max(0), [3.0, 2.0, 4.0], atol=1e-6)
    # Camera at -y looking +y with z up sees +x to its right: the first size is along +x.
    v0 = np.asarray(dl.quad(normal=(0.0, -1.0, 0.0), up=(0.0, 0.0, 1.0), size=(4.0, 2.0))
                    .vertices)
    assert np.ptp(v0[:, 0]) == pytest.approx(4.0) and np.ptp(v0[:, 2]) == pytest.approx(2.0)


def test_quad_material_is_per_vertex():
    mat = dl.Material(diffuse=(0.1, 0.2, 0.3), specular=(0.5, 0.5, 0.5), power=10.0)
    mesh = dl.quad(subdivisions=2, material=mat)
    assert mesh.material.diffuse.shape == (9, 3)
    assert mesh.material.power.shape == (9,)
    np.testing.assert_allclose(mesh.material.diffuse, np.full((9, 3), [0.1, 0.2, 0.3]),
                               rtol=1e-6)
    np.testing.assert_array_equal(mesh.material.power, 10.0)
    white = dl.quad()
    np.testing.assert_array_equal(white.material.diffuse, 1.0)
    np.testing.assert_array_equal(white.material.ambient, 0.0)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(normal=(0.0, 0.0, 0.0)), "zero length"),
        (dict(normal=(0.0, 0.0, 1.0), up=(0.0, 0.0, 2.0)), "parallel"),
        (dict(normal=(0.0, 0.0, 1.0), up=(0.0, 0.0, 0.0)), "parallel"),
        (dict(size=(1.0, 0.0)), "size"),
        (dict(size=(-1.0, 1.0)), "size"),
        (dict(size=(1.0, 1.0, 1.0)), "size"),
        (dict(size=(1.0, np.inf)), "size"),
        (dict(subdivisions=0), "subdivisions"),
        (dict(subdivisions=-2), "subdivisions"),
        (dict(subdivisions=2.5), "subdivisions"),
        (dict(normal=(0.0, np.nan, 1.0)), "normal"),
    ],
)
def test_quad_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        dl.quad(**kw)


# ------------------------------------------------------------------------------------------
# box
# ------------------------------------------------------------------------------------------

AXES = [tuple(s * e) for e in np.eye(3) for s in (1.0, -1.0)]


@pytest.mark.parametrize("subdivisions", [1, 3])
@pytest.mark.parametrize("inward", [False, True])
def test_box_sides_normals_and_winding(subdivisions, inward):
    center, size = np.array([1.0, -2.0, 0.5]), np.array([2.0, 1.0, 3.0])
    mesh = dl.box(center=center, size=size, subdivisions=subdivisions, inward=inward)
    s = subdivisions
    assert mesh.num_vertices == 6 * (s + 1) ** 2
    assert mesh.num_faces == 6 * 2 * s * s
    v = np.asarray(mesh.vertices, dtype=np.float64)
    nrm = np.asarray(mesh.normals, dtype=np.float64)
    sign = -1.0 if inward else 1.0
    # Six sides: each of the six axis directions is the normal of exactly (s+1)^2 vertices.
    found = {tuple(np.round(sign * x, 6)) for x in nrm}
    assert found == set(AXES)
    for axis in AXES:
        assert np.sum(np.all(np.isclose(nrm, sign * np.array(axis)), axis=1)) == (s + 1) ** 2
    # Each vertex lies on the side its (outward) normal names.
    out = sign * nrm
    k = np.argmax(np.abs(out), axis=1)
    rel = v - center
    np.testing.assert_allclose(rel[np.arange(len(v)), k] * out[np.arange(len(v)), k],
                               size[k] / 2, atol=1e-5)
    # Bounding box.
    np.testing.assert_allclose(v.min(0), center - size / 2, atol=1e-5)
    np.testing.assert_allclose(v.max(0), center + size / 2, atol=1e-5)
    # Outward (inward) normals: normal . (vertex - centre) > 0 (< 0).
    assert np.all(sign * np.sum(rel * nrm, axis=1) > 0)
    # Winding: e1 x e2 along the vertex normal of each face.
    f = np.asarray(mesh.faces)
    fn = face_normals(mesh)
    cos = np.sum(fn * nrm[f[:, 0]], axis=1) / np.linalg.norm(fn, axis=1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-5)
    # Total surface area.
    area = 0.5 * np.linalg.norm(fn, axis=1).sum()
    assert area == pytest.approx(2 * (2 * 1 + 1 * 3 + 2 * 3), rel=1e-5)


def test_box_inward_flips():
    out, inw = dl.box(subdivisions=2), dl.box(subdivisions=2, inward=True)
    np.testing.assert_array_equal(inw.vertices, out.vertices)
    np.testing.assert_array_equal(inw.normals, -out.normals)
    np.testing.assert_array_equal(np.asarray(inw.faces), np.asarray(out.faces)[:, ::-1])


@pytest.mark.parametrize("size", [(1.0, 1.0), (1.0, 0.0, 1.0), (1.0, -1.0, 1.0),
                                  (1.0, np.nan, 1.0)])
def test_box_bad_size(size):
    with pytest.raises(ValueError, match="size"):
        dl.box(size=size)


@pytest.mark.parametrize("subdivisions", [0, 2.5])
def test_box_bad_subdivisions_named(subdivisions):
    with pytest.raises(ValueError, match="subdivisions"):
        dl.box(subdivisions=subdivisions)


def test_box_subdivisions_zero_is_still_an_error():
    with pytest.raises(ValueError):
        dl.box(subdivisions=0)


# ------------------------------------------------------------------------------------------
# merge_meshes and load_mesh
# ------------------------------------------------------------------------------------------


def test_merge_offsets_faces_and_keeps_materials():
    a = dl.quad(subdivisions=1, material=dl.Material(diffuse=(1.0, 0.0, 0.0)))
    b = dl.quad(center=(0.0, 0.0, 1.0), subdivisions=2,
                material=dl.Material(diffuse=(0.0, 1.0, 0.0), power=5.0))
    c = dl.box()
    merged = dl.merge_meshes([a, b, c])
    assert merged.num_vertices == a.num_vertices + b.num_vertices + c.num_vertices
    assert merged.num_faces == a.num_faces + b.num_faces + c.num_faces
    fa, fb = a.num_faces, a.num_faces + b.num_faces
    faces = np.asarray(merged.faces)
    np.testing.assert_array_equal(faces[:fa], a.faces)
    np.testing.assert_array_equal(faces[fa:fb], np.asarray(b.faces) + a.num_vertices)
    np.testing.assert_array_equal(faces[fb:],
                                  np.asarray(c.faces) + a.num_vertices + b.num_vertices)
    # The merged faces address the same positions as the originals.
    v = np.asarray(merged.vertices)
    np.testing.assert_array_equal(v[faces[fa:fb]], np.asarray(b.vertices)[np.asarray(b.faces)])
    np.testing.assert_array_equal(merged.normals[4:13], b.normals)
    dif = np.asarray(merged.material.diffuse)
    np.testing.assert_array_equal(dif[:4], np.full((4, 3), [1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(dif[4:13], np.full((9, 3), [0.0, 1.0, 0.0]))
    np.testing.assert_array_equal(dif[13:], 1.0)
    pw = np.asarray(merged.material.power)
    np.testing.assert_array_equal(pw, [0.0] * 4 + [5.0] * 9 + [0.0] * c.num_vertices)


def test_merge_single_and_empty():
    a = dl.quad()
    assert dl.merge_meshes([a]) is a
    with pytest.raises(ValueError, match="at least one mesh"):
        dl.merge_meshes([])


def test_load_mesh_obj(tmp_path):
    path = tmp_path / "two.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    mesh = dl.load_mesh(path, material=dl.Material(diffuse=(0.2, 0.4, 0.6)))
    assert (mesh.num_vertices, mesh.num_faces) == (4, 2)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(mesh.normals, np.broadcast_to([0.0, 0.0, 1.0], (4, 3)),
                               atol=1e-6)
    np.testing.assert_allclose(mesh.material.diffuse, np.full((4, 3), [0.2, 0.4, 0.6]),
                               rtol=1e-6)


def test_load_mesh_errors(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        dl.load_mesh(tmp_path / "missing.obj")
    points = tmp_path / "points.obj"
    points.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="no faces"):
        dl.load_mesh(points)


def test_edge_partners_numpy_and_jax_agree_and_pair_up():
    """Mesh.partners (numpy, at build time) equals the rasterizer's in-jit edge_partners,
    pairs are symmetric, and the counts are those of the shapes: a closed box has no open
    edge, a quad's border edges are open."""
    import jax

    for mesh, open_edges in ((dl.box((0, 0, 0), (1, 2, 3), 3), 0),
                             (dl.quad((0, 0, 0), (0, -1, 0), (0, 0, 1), (3, 3), 5), 4 * 5)):
        p = np.asarray(mesh.partners)
        np.testing.assert_array_equal(p, np.asarray(jax.jit(dl.edge_partners)(
            mesh.vertices, mesh.faces)))
        flat = p.reshape(-1)
        paired = np.flatnonzero(flat >= 0)
        np.testing.assert_array_equal(flat[flat[paired]], paired)  # symmetric
        assert np.sum(flat < 0) == open_edges
