"""Geometry stage: meshes in, splats out (METHOD.md section 2)."""
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from taichi_splat import geometry as g
from taichi_splat.errors import InputError

MESHES = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"
needs_meshes = pytest.mark.skipif(not (MESHES / "sofa_liver2.obj").exists(), reason="../shared/meshes not present")
SHARED = {"liver": MESHES / "sofa_liver2.obj", "bunny": MESHES / "sofa_Bunny.stl"}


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


# --------------------------------------------------------------------------- outline fidelity (issue #12)
from taichi_splat.bench.sampling import box_overhang  # noqa: E402  (the benchmark reports the same figure)


def thin_plate(thickness=0.05):
    return trimesh.creation.box(extents=(2.0, 2.0, thickness))


def face_normal_fraction(mesh, splats, tol_deg=0.01):
    """Fraction of splats whose normal is the face normal of their triangle."""
    _, _, tri = trimesh.proximity.closest_point(mesh, splats.positions.astype(float))
    cos = np.einsum("nd,nd->n", splats.normals.astype(float), mesh.face_normals[tri])
    return float(np.mean(cos > np.cos(np.radians(tol_deg))))


@pytest.fixture(scope="module")
def creased_splats():
    out = {}
    for name, mesh in (("box", g.make_shape("box")), ("plate", thin_plate()), ("torus", g.make_shape("torus"))):
        out[name] = mesh, g.sample_splats(mesh, count=3000, seed=1)
    return out


@pytest.mark.parametrize("name", ["box", "plate", "torus"])
def test_no_oversized_splats_on_creases_and_thin_parts(creased_splats, name):
    mesh, s = creased_splats[name]
    r = s.radii
    assert r.max() <= g.MAX_RADIUS * s.spacing * (1 + 1e-6)
    assert r.max() <= 2.0 * np.median(r), (name, r.max() / np.median(r))
    # More splats rather than bigger ones, but not many more.
    assert 0.95 * 3000 <= len(s) <= 1.2 * 3000, len(s)
    assert s.coverage >= 0.999
    assert g.coverage_fraction(s, mesh, seed=31) >= 0.999


@pytest.mark.parametrize("name", ["box", "plate"])
def test_disks_stop_at_the_edges(creased_splats, name):
    """Past a box's or a thin plate's edges a disk reaches at most OVERHANG x spacing
    (a few at corners up to the radius floor)."""
    mesh, s = creased_splats[name]
    over = box_overhang(s, mesh.bounds[1])
    assert np.percentile(over, 99) <= g.OVERHANG + 1e-4
    assert over.max() <= g.MIN_RADIUS + 1e-4


def test_disks_stop_at_a_thin_smooth_rim():
    """A lens (a sphere squashed to a tenth): its rim is smooth on the mesh (no crease)
    but far tighter than the spacing; disks near it must not reach past the outline."""
    lens = trimesh.creation.icosphere(subdivisions=4)
    lens.apply_scale((1.0, 1.0, 0.1))
    s = g.sample_splats(lens, count=1500, seed=0)
    c, n, r = s.positions.astype(float), s.normals.astype(float), s.radii.astype(float)
    rho = np.linalg.norm(c[:, :2], axis=1)
    radial = np.c_[c[:, :2] / rho[:, None], np.zeros(len(c))]
    in_plane = radial - np.einsum("nd,nd->n", radial, n)[:, None] * n
    reach = (rho + r * np.linalg.norm(in_plane[:, :2], axis=1) - 1.0) / s.spacing  # past the equator
    assert reach.max() <= 0.3, reach.max()   # (before issue #12: 1.3)
    assert s.coverage >= 0.999


@needs_meshes
@pytest.mark.parametrize("name", ["liver", "bunny"])
@pytest.mark.parametrize("count", [1200, 8000])
def test_shared_meshes_radius_ratio_and_coverage(name, count):
    mesh, _ = g.load_mesh(SHARED[name])
    s = g.sample_splats(mesh, count=count, seed=0)
    assert s.radii.max() <= 2.5 * np.median(s.radii)
    assert s.coverage >= 0.999
    # The count: exceeded where thin parts and curvature need smaller disks (the
    # bunny's ears at 1200), within 5 % at 8000.
    assert count * 0.97 <= len(s) <= count * (1.5 if count < 8000 else 1.05), len(s)


def test_smooth_normals_on_smooth_meshes_face_normals_at_creases(creased_splats):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    assert face_normal_fraction(sphere, g.sample_splats(sphere, count=2000, seed=0)) < 0.01
    box, s = creased_splats["box"]
    assert face_normal_fraction(box, s) == 1.0
    # Corner normals: vertex normals on a smooth mesh, face normals on a box.
    f = g.mesh_features(sphere)
    assert f.n_features == 0 and np.allclose(f.corner_normals, sphere.vertex_normals[sphere.faces], atol=1e-9)
    f = g.mesh_features(box)
    assert f.n_features == 24 and np.allclose(f.corner_normals, box.face_normals[:, None, :], atol=1e-12)


def test_crease_rule_splits_fans_only_across_creases():
    """A cylinder: smooth around its side (adjacent faces 11.25 degrees apart, more
    than a 30-degree-per-corner rule on a coarse mesh tolerates), creased at the caps."""
    cyl = trimesh.creation.cylinder(radius=1.0, height=2.0, sections=12)  # 30 degrees between side faces
    f = g.mesh_features(cyl)
    side = np.abs(cyl.face_normals[:, 2]) < 0.5
    cn = f.corner_normals[side]
    assert np.allclose(cn[..., 2], 0.0, atol=1e-9)          # side corners: no cap contribution
    assert not np.allclose(cn, cyl.face_normals[side][:, None, :])  # but smooth around the side
    s = g.sample_splats(cyl, count=1500, seed=0)
    on_side = np.abs(s.normals[:, 2]) < 0.5
    assert face_normal_fraction(cyl, g.Splats.from_arrays(s.positions[on_side], s.normals[on_side],
                                                          s.radii[on_side])) < 0.05
    assert np.allclose(np.abs(s.normals[~on_side, 2]), 1.0, atol=1e-5)  # caps: face normals


@needs_meshes
def test_shared_liver_gets_smooth_normals():
    mesh, _ = g.load_mesh(SHARED["liver"])
    assert face_normal_fraction(mesh, g.sample_splats(mesh, count=4000, seed=0)) < 0.01


def test_determinism_with_features_and_insertion():
    mesh = thin_plate()
    a = g.sample_splats(mesh, count=1500, seed=2)
    b = g.sample_splats(mesh, count=1500, seed=2)
    for name in ("positions", "normals", "tangent_u", "tangent_v", "radii"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.coverage == b.coverage


def test_raster_silhouette_is_the_ray_cast():
    """The benchmark's fast reference silhouette gives render.mesh_silhouette's pixels."""
    from taichi_splat.bench.sampling import raster_silhouette
    from taichi_splat.render import Camera, mesh_silhouette
    for mesh in (l_prism(), g.make_shape("torus", subdivisions=2)):
        cam = Camera.framing(*mesh.bounds, direction=(0.3, 0.5, 1.0), aspect=64 / 48)
        assert np.array_equal(raster_silhouette(mesh.vertices, mesh.faces, cam, 64, 48),
                              mesh_silhouette(mesh.vertices, mesh.faces, cam, 64, 48))


@needs_meshes
@pytest.mark.parametrize("name", ["liver", "bunny"])
def test_silhouette_iou_at_8000_on_shared_meshes(name):
    """Splats drawn as the pipeline draws them at rest (axes = tangent frame x radius,
    the linear normal fields: curved splats) against the mesh's silhouette
    (bench.sampling: 320x240, three directions). Measured: liver 0.9966 / 0.9981 /
    0.9979, bunny 0.9928 / 0.9905 / 0.9941 (its ears are about a spacing thick); drawn
    as flat disks, which reach past a curved outline by their sag, the bunny's lowest
    was 0.9875 (0.9881 before the pinhole rule filled notch feet, some of them in
    that overhang)."""
    from taichi_splat import runtime
    from taichi_splat.bench import sampling
    runtime.ensure_init()
    mesh, _ = g.load_mesh(SHARED[name])
    s = g.sample_splats(mesh, count=8000, seed=0)
    scores = sampling.splat_ious(s, sampling.silhouettes(name, mesh), curved=True)
    assert np.mean(scores) >= 0.992 and min(scores) >= 0.99, scores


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
    rot = m[:3, :3] / 2.0
    assert np.allclose(t.positions, s.positions @ m[:3, :3].T + m[:3, 3], atol=1e-5)
    assert np.allclose(t.normals, s.normals @ rot.T, atol=1e-5)    # turned, not only unit
    assert np.allclose(t.tangent_u, s.tangent_u @ rot.T, atol=1e-5)
    assert np.allclose(t.tangent_v, s.tangent_v @ rot.T, atol=1e-5)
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


def test_inside_test_matches_trimesh_and_fills_overlapping_parts():
    """g.inside_along_x (the interior samples' inside test) against trimesh's
    ray parity on a sphere; on two overlapping boxes it fills the union, where parity
    leaves the overlap empty."""
    rng = np.random.default_rng(3)
    sphere = g.make_shape("sphere", 0.3)
    columns = rng.uniform(-0.35, 0.35, (200, 2))
    column = rng.integers(0, 200, 2000)
    x = rng.uniform(-0.35, 0.35, 2000)
    points = np.column_stack([x, columns[column]])
    inside = g.inside_along_x(sphere, columns, column, x)
    assert (inside == sphere.contains(points)).all() and 0.2 < inside.mean() < 0.8
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b.apply_translation((0.5, 0.0, 0.0))
    both = trimesh.util.concatenate([a, b])
    columns = np.array([[0.1, 0.2]])
    x = np.array([-0.7, -0.25, 0.25, 0.75, 1.2])
    inside = g.inside_along_x(both, columns, np.zeros(5, int), x)
    assert inside.tolist() == [False, True, True, True, False]


def test_mesh_face_count_limit_is_named(tmp_path, monkeypatch):
    """A mesh above MAX_MESH_FACES is refused on load with its file, count and the limit."""
    path = tmp_path / "big.obj"
    trimesh.creation.icosphere(subdivisions=3).export(path)  # 1280 faces
    assert len(g.load_mesh(path)[0].faces) == 1280
    monkeypatch.setattr(g.meshes, "MAX_MESH_FACES", 1000)  # where load_mesh looks it up
    with pytest.raises(InputError, match=r"big\.obj: mesh has 1280 faces, above the limit of 1000"):
        g.load_mesh(path)


def test_disks_in_their_faces_planes_stop_at_bending_edges_and_still_cover(tmp_path):
    """On an 80-face icosphere (faces about three spacings across at 2000 splats) the
    disks lie in their faces' planes and each stops at its face's nearest edges, up to
    two (geometry/clips.py). The coverage loop sizes the clipped disks, so the surface
    stays covered (a loop that sized them unclipped leaves 0.990, and holes in the
    renders: tests/test_fidelity.py). A flat quad's diagonal clips nothing; its
    borders do."""
    from taichi_splat.geometry import clips
    from taichi_splat.geometry.coverage import coverage_fraction

    square = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    assert clips.bending_edges(square).tolist() == [[True, True, False], [False, True, True]]

    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    splats = g.sample_splats(mesh, count=2000, seed=0)
    lines = np.isfinite(splats.clip_offsets)          # (N, 2): which clip lines each disk has
    assert lines[:, 0].mean() > 0.5 and lines[:, 1].mean() > 0.05, lines.mean(0)
    assert not (lines[:, 1] & ~lines[:, 0]).any()     # the nearest edge first
    assert coverage_fraction(splats, mesh) >= 0.999
    # each clip is a face edge: its normal lies in the disk's plane, its line within a
    # margin of one of the disk's face edges, the first the nearest (every edge of this
    # mesh bends)
    m, d = splats.clip_normals.astype(np.float64), splats.clip_offsets.astype(np.float64)
    plane = np.repeat(splats.plane_normals[:, None], 2, 1)
    assert np.abs(np.einsum("nld,nld->nl", m, plane)[lines]).max() < 1e-4
    _, _, face = trimesh.proximity.closest_point(mesh, splats.positions.astype(np.float64))
    tri = mesh.triangles[face]
    edge_dist = []
    for k in range(3):
        a, b = tri[:, k], tri[:, (k + 1) % 3]
        line = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
        off = splats.positions - a
        edge_dist.append(np.linalg.norm(off - np.einsum("nd,nd->n", off, line)[:, None] * line, axis=1))
    nearest = np.sort(np.stack(edge_dist, 1), axis=1)[:, :2]
    margin = clips.CLIP_MARGIN * splats.spacing
    assert np.allclose((d - margin)[lines], nearest[lines], atol=1e-3 * splats.spacing)
    # the renderer's form: (t1 . m, t2 . m, d / r), a unit line normal in the disk's axes
    ab = splats.disk_clips()
    r = splats.radii.astype(np.float64)
    assert np.allclose(np.hypot(ab[..., 0], ab[..., 1])[lines], 1.0, atol=1e-4)
    assert np.allclose(ab[..., 2][lines], np.minimum(d / r[:, None], 2.0)[lines], rtol=1e-5)
    assert np.array_equal(ab[~lines], np.tile(np.float32([0, 0, 2]), (int((~lines).sum()), 1)))
    # a rotated and scaled copy keeps its clips in place
    turn = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3]) @ np.diag([2.0, 2.0, 2.0, 1.0])
    moved = splats.transformed(turn)
    assert np.allclose(moved.clip_normals, splats.clip_normals @ turn[:3, :3].T / 2.0, atol=1e-5)
    assert np.allclose(moved.clip_offsets[lines], 2.0 * d[lines], rtol=1e-5)
    assert np.allclose(moved.disk_clips(), ab, atol=1e-5)
    # in world terms again (clips.world_clips, as the state export writes them), also for
    # deformed axes: the world half-planes hold exactly the points s u + t v with s a + t b <= e
    wm, wd = clips.world_clips(splats.tangent_u * r[:, None], splats.tangent_v * r[:, None], ab)
    assert np.allclose(wm[lines], m[lines], atol=1e-5) and np.isinf(wd[~lines]).all()
    assert np.allclose(wd[lines], np.minimum(d, 2.0 * r[:, None])[lines], rtol=1e-5)
    shear = np.array([[1.3, 0.4, 0.0], [-0.2, 0.8, 0.3], [0.1, 0.0, 1.1]])
    u, v = (splats.tangent_u * r[:, None]) @ shear.T, (splats.tangent_v * r[:, None]) @ shear.T
    wm, wd = clips.world_clips(u, v, ab)
    st = np.random.default_rng(1).uniform(-1, 1, (len(u), 2))
    x = st[:, :1] * u + st[:, 1:] * v
    kept = np.all(st[:, None, 0] * ab[..., 0] + st[:, None, 1] * ab[..., 1] <= ab[..., 2], axis=1)
    assert np.array_equal(clips.clip_keeps(x, wm, wd), kept)
    # and a splat PLY keeps them
    g.write_splats_ply(tmp_path / "clipped.ply", splats)
    back, _ = g.read_splats_ply(tmp_path / "clipped.ply")
    assert np.array_equal(back.clip_normals, splats.clip_normals) and np.array_equal(back.clip_offsets, splats.clip_offsets)
