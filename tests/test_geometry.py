"""Geometry stage: meshes in, splats out (METHOD.md section 2)."""
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from taichi_splat import geometry as g
from taichi_splat.errors import InputError


def l_prism(size=1.0, depth=0.6):
    """A watertight L-shaped prism: truly non-convex (a reflex edge)."""
    s = size
    poly = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float) * s
    tris = [(3, 4, 5), (3, 5, 0), (3, 0, 1), (3, 1, 2)]  # fan from the reflex corner
    n = len(poly)
    verts = np.concatenate([np.c_[poly, np.zeros(n)], np.c_[poly, np.full(n, depth * s)]])
    faces = [(c, b, a) for a, b, c in tris] + [(a + n, b + n, c + n) for a, b, c in tris]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, j + n), (i, j + n, i + n)]
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    assert mesh.is_watertight and mesh.is_volume
    return mesh


@pytest.fixture(scope="module")
def sphere_splats():
    mesh, _ = g.load_mesh("sphere")
    return mesh, g.sample_splats(mesh, count=8000, seed=3)


# --------------------------------------------------------------------------- coverage
@pytest.mark.parametrize("shape", ["sphere", "torus", "l_prism", "blob"])
def test_coverage_reaches_target_on_independent_sample(shape):
    mesh = l_prism() if shape == "l_prism" else g.load_mesh(shape)[0]
    if shape == "l_prism":
        assert not mesh.convex_hull.volume == pytest.approx(mesh.volume)  # non-convex
    splats = g.sample_splats(mesh, count=6000, seed=1)
    assert splats.coverage >= 0.999
    independent = g.coverage_fraction(splats, mesh, n_samples=200_000, seed=777)
    assert independent >= 0.999, (shape, independent)
    # Radii stay moderate: not bought by inflating every splat.
    assert np.median(splats.radii) < 1.4 * splats.spacing


def test_cell_radii_cover_a_plane_lattice():
    # Hexagonal lattice, spacing 1: the Voronoi cell circumradius is 1/sqrt(3).
    i, j = np.meshgrid(np.arange(-6, 7), np.arange(-6, 7))
    pts = np.c_[(i + 0.5 * j).ravel(), (np.sqrt(3) / 2 * j).ravel(), np.zeros(i.size)]
    centre = np.argmin(np.linalg.norm(pts, axis=1))
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    t1, t2 = np.tile([1.0, 0, 0], (len(pts), 1)), np.tile([0, 1.0, 0], (len(pts), 1))
    _, idx = cKDTree(pts).query(pts, k=11)
    r = g.cell_radii(pts, nrm, t1, t2, idx[:, 1:], np.full(len(pts), 1.0), slack=1.0)
    assert r[centre] == pytest.approx(1 / np.sqrt(3), rel=1e-9)
    # A border splat's cell is open: it gets 0 (keeps its start radius).
    corner = np.argmax(np.linalg.norm(pts, axis=1))
    assert r[corner] == 0.0


# --------------------------------------------------------------------------- sampling
def test_blue_noise_spacing(sphere_splats):
    mesh, s = sphere_splats
    dist, _ = cKDTree(s.positions).query(s.positions, k=2)
    nn = dist[:, 1]
    assert nn.min() >= s.spacing * (1 - 1e-5)  # float32 positions
    assert 1.0 * s.spacing < nn.mean() < 1.5 * s.spacing
    # Even: no clumps, no big gaps.
    assert np.percentile(nn, 99) < 1.8 * s.spacing


@pytest.mark.parametrize("shape,count", [("sphere", 3000), ("torus", 5000), ("blob", 12000)])
def test_count_targeting(shape, count):
    mesh, _ = g.load_mesh(shape)
    s = g.sample_splats(mesh, count=count, seed=0)
    assert abs(len(s) - count) <= 0.05 * count


def test_spacing_controls_density():
    mesh, _ = g.load_mesh("sphere")
    coarse = g.sample_splats(mesh, spacing=0.1)
    fine = g.sample_splats(mesh, spacing=0.05)
    assert len(fine) / len(coarse) == pytest.approx(4.0, rel=0.1)
    assert coarse.spacing == 0.1


def test_normals_unit_and_outward_on_sphere(sphere_splats):
    _, s = sphere_splats
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
    radial = s.positions / np.linalg.norm(s.positions, axis=1, keepdims=True)
    assert np.einsum("nd,nd->n", s.normals, radial).min() > 0.999
    assert np.allclose(np.linalg.norm(s.positions, axis=1), 1.0, atol=2e-3)


def test_tangent_frames_orthonormal_right_handed(sphere_splats):
    _, s = sphere_splats
    n, u, v = (x.astype(np.float64) for x in (s.normals, s.tangent_u, s.tangent_v))
    for a in (u, v):
        assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    for a, b in ((n, u), (n, v), (u, v)):
        assert np.abs(np.einsum("nd,nd->n", a, b)).max() < 1e-5
    assert np.allclose(np.cross(n, u), v, atol=1e-5)


def test_determinism_for_fixed_seed():
    mesh, _ = g.load_mesh("torus")
    a = g.sample_splats(mesh, count=2000, seed=5)
    b = g.sample_splats(mesh, count=2000, seed=5)
    c = g.sample_splats(mesh, count=2000, seed=6)
    for name in ("positions", "normals", "tangent_u", "tangent_v", "radii"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.coverage == b.coverage
    assert len(c) != len(a) or not np.array_equal(a.positions, c.positions)


def test_bad_arguments():
    mesh, _ = g.load_mesh("sphere")
    with pytest.raises(InputError, match="exactly one"):
        g.sample_splats(mesh)
    with pytest.raises(InputError, match="count"):
        g.sample_splats(mesh, count=3)
    with pytest.raises(InputError, match="spacing"):
        g.sample_splats(mesh, spacing=-1.0)
    with pytest.raises(InputError, match="limit"):
        g.sample_splats(mesh, spacing=1e-5)
    with pytest.raises(InputError, match="coverage"):
        g.sample_splats(mesh, count=100, coverage=1.5)
    with pytest.raises(InputError, match="unknown shape"):
        g.make_shape("teapot")


# --------------------------------------------------------------------------- meshes
def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_bad_meshes_name_file_and_problem(tmp_path):
    cases = {
        _write(tmp_path, "empty.obj", ""): "empty",
        _write(tmp_path, "nofaces.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"): "no faces",
        _write(tmp_path, "nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"): "non-finite",
        _write(tmp_path, "inf.obj", "v 0 0 0\nv 1 0 0\nv inf 1 0\nf 1 2 3\n"): "non-finite",
        _write(tmp_path, "line.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n"): "degenerate",
        _write(tmp_path, "point.obj", "v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n"): "degenerate",
        _write(tmp_path, "mesh.xyz", "0 0 0\n"): "unsupported mesh format",
        _write(tmp_path, "garbage.ply", "this is not a ply file\n"): "cannot read",
        str(tmp_path / "missing.obj"): "no such mesh file",
    }
    for path, problem in cases.items():
        with pytest.raises(InputError) as err:
            g.load_mesh(path)
        msg = str(err.value)
        assert path in msg and problem in msg, msg


def test_open_mesh_accepted_with_warning(tmp_path):
    mesh = trimesh.creation.icosphere(3)
    keep = mesh.face_normals[:, 2] < 0.5  # cut a cap off
    path = str(tmp_path / "bowl.ply")
    trimesh.Trimesh(mesh.vertices, mesh.faces[keep]).export(path)
    with pytest.warns(UserWarning, match="not watertight"):
        loaded, label = g.load_mesh(path)
    assert label == path
    s = g.sample_splats(loaded, count=1500)
    assert g.coverage_fraction(s, loaded, seed=4) >= 0.999


@pytest.mark.parametrize("ext", ["obj", "stl", "ply", "off", "glb"])
def test_all_mesh_formats_load(tmp_path, ext):
    src = trimesh.creation.torus(major_radius=2.0, minor_radius=0.5, major_sections=32, minor_sections=16)
    path = str(tmp_path / f"torus.{ext}")
    src.export(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # watertight in every format (STL welded)
        mesh, label = g.load_mesh(path)
    assert label == path
    assert len(mesh.faces) == len(src.faces)
    assert mesh.area == pytest.approx(src.area, rel=1e-5)  # units kept
    assert np.allclose(mesh.bounds, src.bounds, atol=1e-5)
    assert mesh.is_watertight


def test_procedural_shapes_and_describe():
    for name in g.SHAPES:
        mesh, label = g.load_mesh(name, size=2.0)
        assert label == f"shape:{name}" and mesh.is_watertight
        info = g.describe_mesh(mesh)
        assert info["faces"] > 0 and info["watertight"]
        assert max(np.abs(info["bounds_max"])) <= 2.0 * 1.6
    with pytest.raises(InputError, match="size"):
        g.load_mesh("sphere", size=0.0)


# --------------------------------------------------------------------------- PLY and fields
def _plain_ply_header(path):
    with open(path, "rb") as fh:
        lines = []
        while True:
            line = fh.readline().decode("ascii").strip()
            lines.append(line)
            if line == "end_header":
                return lines, fh.read()


def test_ply_round_trip_lossless(tmp_path, sphere_splats):
    _, s = sphere_splats
    s = g.Splats(**{**s.__dict__, "cluster_ids": np.arange(len(s)) % 7})
    s.colors = np.round(np.random.default_rng(0).random((len(s), 3)) * 255).astype(np.float32) / 255
    path = tmp_path / "s.ply"
    obj = np.arange(len(s), dtype=np.int32) % 3
    g.write_splats_ply(path, s, extra={"object": obj})
    back, extra = g.read_splats_ply(path)
    for name in ("positions", "normals", "tangent_u", "tangent_v", "radii", "colors", "cluster_ids"):
        assert np.array_equal(getattr(back, name), getattr(s, name)), name
    assert np.array_equal(extra["object"], obj)
    assert back.spacing == s.spacing and back.coverage == s.coverage
    assert not list(tmp_path.glob(".*partial"))
    # Readable by trimesh as a point cloud...
    cloud = trimesh.load(path)
    assert np.array_equal(np.asarray(cloud.vertices, np.float32), s.positions)
    # ...and by a plain header parse: binary little endian, 18 properties, N records.
    header, body = _plain_ply_header(path)
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert f"element vertex {len(s)}" in header
    props = [h.split() for h in header if h.startswith("property ")]
    sizes = {"float": 4, "uchar": 1, "int": 4}
    assert len(body) == len(s) * sum(sizes[p[1]] for p in props)
    names = [p[2] for p in props]
    dt = np.dtype([(p[2], {"float": "<f4", "uchar": "u1", "int": "<i4"}[p[1]]) for p in props])
    rec = np.frombuffer(body, dt)
    assert np.array_equal(rec["radius"], s.radii) and names[:3] == ["x", "y", "z"]


def test_read_bad_ply(tmp_path):
    p = tmp_path / "bad.ply"
    p.write_bytes(b"nonsense")
    with pytest.raises(InputError, match="bad.ply"):
        g.read_splats_ply(p)
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(tmp_path / "pts.ply")
    with pytest.raises(InputError, match="lacks vertex properties"):
        g.read_splats_ply(tmp_path / "pts.ply")


def test_taichi_field_round_trip(sphere_splats):
    _, s = sphere_splats
    s = g.Splats(**{**s.__dict__, "cluster_ids": np.arange(len(s)) % 11})
    fields = s.to_fields()
    assert len(fields) == len(s)
    assert fields.positions.shape == (len(s),) and fields.positions.n == 3
    back = fields.to_splats()
    for name in ("positions", "normals", "tangent_u", "tangent_v", "radii", "colors", "cluster_ids"):
        assert np.array_equal(getattr(back, name), getattr(s, name)), name
    assert back.spacing == s.spacing
    bare = g.Splats.from_arrays(s.positions, s.normals, s.radii)
    back = g.SplatFields.from_splats(bare).to_splats()
    assert back.colors is None and back.cluster_ids is None
    with pytest.raises(InputError):
        fields.load(bare.transformed(np.eye(4)).__class__(
            bare.positions[:5], bare.normals[:5], bare.tangent_u[:5], bare.tangent_v[:5], bare.radii[:5]))


def test_transformed_keeps_frames(sphere_splats):
    _, s = sphere_splats
    m = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])
    m[:3, :3] *= 2.0
    m[:3, 3] = [1, 2, 3]
    t = s.transformed(m)
    assert np.allclose(t.radii, 2 * s.radii, rtol=1e-6)
    assert np.allclose(np.linalg.norm(t.normals, axis=1), 1, atol=1e-5)
    assert t.spacing == pytest.approx(2 * s.spacing)


def test_stl_checks_tell_unreadable_from_empty(tmp_path):
    import trimesh
    ascii_stl = tmp_path / "a.stl"
    ascii_stl.write_text(trimesh.exchange.stl.export_stl_ascii(trimesh.creation.box()))
    binary_stl = tmp_path / "b.stl"
    trimesh.creation.icosphere(subdivisions=1).export(binary_stl)
    for good in (ascii_stl, binary_stl):
        assert g.stl_problem(good) is None
        assert len(g.load_mesh(good)[0].faces) > 0
    empty = tmp_path / "empty.stl"
    empty.write_text("solid nothing\nendsolid nothing\n")
    with pytest.raises(InputError, match="mesh is empty"):
        g.load_mesh(empty)
    text = tmp_path / "text.stl"
    text.write_text("just some words\n" * 10)
    with pytest.raises(InputError, match=r"text\.stl: not a readable STL file: as binary STL its header says"):
        g.load_mesh(text)
    obj = tmp_path / "words.obj"
    obj.write_text("just some words\n")
    with pytest.raises(InputError, match=r"mesh is empty \(no faces\): the file holds no triangles or is not a readable OBJ file"):
        g.load_mesh(obj)
