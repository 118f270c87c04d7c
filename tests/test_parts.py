"""Disconnected parts of a mesh (a triangle soup, several shells in one file) are
separate pieces from the start: their splats never share a cluster."""
import numpy as np
import pytest
import trimesh

from taichi_splat import geometry, scene
from taichi_splat.clustering import cluster_splats


def _soup(path, n=100, seed=1):
    rng = np.random.default_rng(seed)
    v = (rng.uniform(-1, 1, (n, 1, 3)) + rng.normal(0, 0.08, (n, 3, 3))).reshape(-1, 3)
    trimesh.Trimesh(v, np.arange(3 * n).reshape(n, 3), process=False).export(path)
    return path


def _memberships_cross_parts(clustering, parts):
    cluster_of = np.repeat(np.arange(clustering.k), np.diff(clustering.offsets))
    part_of_cluster = np.full(clustering.k, -1)
    part_of_cluster[clustering.assignment] = parts
    return np.any(part_of_cluster[cluster_of] != parts[clustering.members])


def test_triangle_soup_parts_are_kept_apart(tmp_path):
    path = _soup(tmp_path / "soup.stl")
    mesh, label = geometry.load_mesh(path)
    assert len(np.unique(geometry.face_components(mesh))) == 100
    with pytest.warns(UserWarning, match=r"soup\.stl: the mesh has \d+ separate parts"):
        splats = geometry.sample_splats(mesh, count=3000, label=label)
    parts = splats.components
    assert parts is not None and len(np.unique(parts)) >= 95  # (a tiny triangle may get no splat)
    cl = cluster_splats(splats.positions, 37, components=parts)  # fewer clusters asked for than parts
    assert cl.k >= len(np.unique(parts))
    assert not _memberships_cross_parts(cl, parts)
    assert np.bincount(cl.assignment, minlength=cl.k).min() > 0
    # Without parts the same K-means lets clusters and memberships span triangles.
    plain = cluster_splats(splats.positions, 37)
    assert _memberships_cross_parts(plain, parts)


def test_one_part_is_unchanged():
    mesh, label = geometry.load_mesh("torus", size=0.5)
    splats = geometry.sample_splats(mesh, count=800, label=label)
    assert splats.components is None  # one part: clustering exactly as before
    a = cluster_splats(splats.positions, 10)
    b = cluster_splats(splats.positions, 10, components=np.zeros(len(splats), np.int32))
    assert np.array_equal(a.members, b.members) and np.array_equal(a.assignment, b.assignment)


def test_two_shells_in_one_mesh_fall_as_two_pieces(tmp_path):
    """Two spheres in one file, one low and one high: the low one lands and stops,
    the high one keeps falling (one body would hold them together)."""
    low = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    high = low.copy()
    low.apply_translation([-0.22, 0.0, 0.0])
    high.apply_translation([0.22, 0.3, 0.0])  # 0.13 apart: one clustering would join them
    trimesh.util.concatenate([low, high]).export(tmp_path / "two.obj")
    (tmp_path / "two.toml").write_text("""
[scene]
substeps = 2
[render]
fps = 30
[[objects]]
mesh = "two.obj"
recentre = false
position = [0.0, 0.22, 0.0]
count = 600
clusters = 8
""")
    cfg = scene.load_scene_dict(tmp_path / "two.toml")
    with pytest.warns(UserWarning, match="2 separate parts"):
        built = scene.build(cfg)
    sim = built.sim
    assert sim.n_pieces == 2
    x0 = sim.positions()
    is_high = x0[:, 0] > 0
    sim.step(9)  # 0.3 s: free fall would move 0.44 m; the low sphere lands within 0.02 m
    x = sim.positions()
    drop_low = x0[~is_high, 1].min() - x[~is_high, 1].min()
    drop_high = x0[is_high, 1].min() - x[is_high, 1].min()
    assert sim.n_pieces == 2
    assert drop_low < 0.05 and drop_high > 0.25, (drop_low, drop_high)


def test_parts_that_touch_are_one_piece_and_parts_with_a_gap_are_not(tmp_path):
    """A body with small parts lying on it or crossing its surface (what scans and
    modelled meshes carry: issue #23) is one piece; a patch floating two spacings
    off the surface and a second sphere stay separate pieces."""
    body = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    bits = []
    for f in (100, 300, 500, 700, 900, 1100):  # apart: no two share a vertex
        tri = body.vertices[body.faces[f]]
        bits.append(trimesh.Trimesh(tri * 1.002, [[0, 1, 2]], process=False))  # on the surface
    crossing = body.vertices[body.faces[7]] * np.array([[0.95], [1.05], [1.001]])
    bits.append(trimesh.Trimesh(crossing, [[0, 1, 2]], process=False))  # through the surface
    far = body.copy()
    far.apply_translation([1.0, 0.0, 0.0])
    top = body.vertices[body.faces[11]]
    floating = trimesh.Trimesh(top * 1.25, [[0, 1, 2]], process=False)  # 0.075 off: several spacings
    mesh = trimesh.util.concatenate([body, *bits, far, floating])
    path = tmp_path / "bits.obj"
    mesh.export(path)
    loaded, label = geometry.load_mesh(path)
    assert len(np.unique(geometry.face_components(loaded))) == 10
    with pytest.warns(UserWarning, match=r"3 separate parts \(touching parts joined: 10 parts"):
        splats = geometry.sample_splats(loaded, count=4000, label=label)
    assert splats.spacing < 0.02  # the floating patch is > 3 spacings away
    pieces = splats.components
    body_piece = pieces[np.argmin(np.linalg.norm(splats.positions - body.vertices[0], axis=1))]
    on_body = np.linalg.norm(splats.positions, axis=1) < 0.33
    assert (pieces[on_body] == body_piece).all()  # the bits went with the body
    assert len(np.unique(pieces)) == 3
