"""Clustering stage: K-means and overlapping CSR memberships (METHOD.md section 3)."""
import numpy as np
import pytest
from sklearn.cluster import KMeans

from taichi_splat import clustering as c
from taichi_splat import geometry as g
from taichi_splat.errors import InputError

K = 100


@pytest.fixture(scope="module")
def blob_points():
    mesh, _ = g.load_mesh("blob")
    return g.sample_splats(mesh, count=20000, seed=0).positions


@pytest.fixture(scope="module")
def ours(blob_points):
    return c.kmeans(blob_points, K, seed=0)


def test_inertia_close_to_sklearn(blob_points, ours):
    _, assign, inertia, _ = ours
    single = KMeans(K, n_init=1, random_state=0).fit(blob_points).inertia_
    best = KMeans(K, n_init=3, random_state=0).fit(blob_points).inertia_
    assert inertia <= 1.03 * single
    assert inertia <= 1.04 * best
    # The reported inertia is that of the returned centres and assignment.
    centres = ours[0].astype(np.float64)
    direct = np.sum((blob_points - centres[assign]) ** 2)
    assert inertia == pytest.approx(direct, rel=1e-9)


def test_lloyd_fixed_point(blob_points, ours):
    centres, assign, _, iterations = ours
    counts = np.bincount(assign, minlength=K)
    assert counts.min() > 0  # every cluster non-empty
    means = np.stack([np.bincount(assign, blob_points[:, d].astype(np.float64), K) for d in range(3)], 1)
    assert np.allclose(centres, means / counts[:, None], atol=1e-6)
    if iterations < 100:  # converged: every point at its nearest centre
        d2 = ((blob_points[:, None, :] - centres[None]) ** 2).sum(-1)
        best = d2.min(axis=1)
        assert np.all(d2[np.arange(len(assign)), assign] <= best * (1 + 1e-5) + 1e-12)


def test_deterministic_for_fixed_seed(blob_points, ours):
    again = c.kmeans(blob_points, K, seed=0)
    assert np.array_equal(again[1], ours[1])
    assert np.array_equal(again[0], ours[0])
    assert again[2] == ours[2]


def test_other_seed_different_but_as_good(blob_points, ours):
    other = c.kmeans(blob_points, K, seed=1)
    assert not np.array_equal(other[1], ours[1])
    assert other[2] == pytest.approx(ours[2], rel=0.03)
    assert np.bincount(other[1], minlength=K).min() > 0


def test_empty_clusters_reseeded_with_duplicates():
    rng = np.random.default_rng(0)
    pts = np.concatenate([np.zeros((900, 3)), rng.normal(size=(100, 3))])
    for k in (50, 101):  # 101 = every distinct position
        centres, assign, inertia, _ = c.kmeans(pts, k, seed=0)
        assert np.bincount(assign, minlength=k).min() > 0
        assert len(np.unique(centres, axis=0)) == k
    assert inertia == 0.0
    with pytest.raises(InputError, match="distinct"):
        c.kmeans(pts, 120, seed=0)


def test_k_equals_n_and_small_cases():
    pts = np.random.default_rng(1).normal(size=(300, 3))
    centres, assign, inertia, _ = c.kmeans(pts, 300, seed=0)
    assert sorted(assign.tolist()) == list(range(300)) and inertia == 0.0
    _, assign, _, _ = c.kmeans(pts, 1)
    assert np.all(assign == 0)
    for bad in (0, 301, 2.5, True):
        with pytest.raises(InputError, match="K must be"):
            c.kmeans(pts, bad)


def test_reseed_at_iteration_cap_leaves_valid_state():
    rng = np.random.default_rng(2)
    pts = np.concatenate([np.zeros((500, 3)), rng.normal(size=(40, 3))])
    for cap in (1, 2):
        centres, assign, inertia, iterations = c.kmeans(pts, 30, seed=0, max_iterations=cap)
        assert iterations <= cap and assign.min() >= 0
        assert np.bincount(assign, minlength=30).min() > 0
        assert np.isfinite(inertia)


@pytest.mark.parametrize("overlap,max_m", [(0.0, 6), (0.5, 6), (2.0, 6), (2.0, 3), (5.0, 1)])
def test_csr_memberships(blob_points, overlap, max_m):
    pts = blob_points[:5000]
    cl = c.cluster_splats(pts, 50, overlap=overlap, seed=0, max_memberships=max_m)
    n = len(pts)
    assert cl.offsets[0] == 0 and cl.offsets[-1] == len(cl.members)
    assert np.all(np.diff(cl.offsets) >= 1)  # monotone, every cluster non-empty
    per = cl.memberships_per_splat(n)
    assert per.min() >= 1 and per.max() <= max_m
    for k in range(cl.k):
        mem = cl.members[cl.offsets[k]:cl.offsets[k + 1]]
        assert np.all(np.diff(mem) > 0)  # sorted, no duplicates
        assert set(np.flatnonzero(cl.assignment == k)) <= set(mem.tolist())  # own splats present
    if max_m == 1:
        assert len(cl.members) == n
    if overlap == 0.0:  # only float32 near-ties join a second cluster
        assert len(cl.members) <= 1.002 * n
    summary = cl.summary(per_cluster=True)
    assert summary["clusters"] == 50 and summary["memberships"] == len(cl.members)
    assert summary["sizes"] == cl.sizes.tolist() and sum(summary["own_sizes"]) == n
    assert summary["size_min"] == min(summary["sizes"]) and summary["empty_clusters"] == 0


def test_overlap_increases_memberships(blob_points):
    pts = blob_points[:5000]
    centres, assign, _, _ = c.kmeans(pts, 50, seed=0)
    totals = [len(c.overlapping_memberships(pts.astype(np.float64), centres.astype(np.float64), assign,
                                            overlap=o, max_memberships=8)[1]) for o in (0.0, 0.3, 1.0, 3.0)]
    assert totals[0] <= 1.002 * len(pts)
    assert all(a < b for a, b in zip(totals, totals[1:]))
    with pytest.raises(InputError, match="overlap"):
        c.overlapping_memberships(pts, centres, assign, overlap=-1.0)
    with pytest.raises(InputError, match="max_memberships"):
        c.overlapping_memberships(pts, centres, assign, max_memberships=0)


def test_membership_cap_counts_own_cluster():
    # Own cluster deliberately not among the nearest centres (a stale assignment).
    pts = np.zeros((1, 3))
    centres = np.array([[1.0, 0, 0], [1.1, 0, 0], [1.2, 0, 0], [5.0, 0, 0]])
    offsets, members = c.overlapping_memberships(pts, centres, np.array([3]), overlap=0.0,
                                                 max_memberships=2)
    assert len(members) == 2 and np.diff(offsets).tolist() == [1, 0, 0, 1]


def test_clusters_for_area():
    assert c.clusters_for_area(10.0, 5.0, 1000) == 50
    assert c.clusters_for_area(10.0, 500.0, 1000) == 250
    assert c.clusters_for_area(0.001, 1.0, 1000) == 1


def test_default_is_one_cluster_per_80_splats():
    """A scene object without `clusters` gets round(splats / 80) clusters (the README's
    `splats_per_cluster` default, 80); `splats_per_cluster` and `clusters` override it.
    No simulation is built: sampling and K-means only."""
    from taichi_splat import scene
    objects = [{"shape": "sphere", "count": 800},
               {"shape": "sphere", "count": 800, "splats_per_cluster": 40},
               {"shape": "sphere", "count": 800, "clusters": 7}]
    bodies = scene.build_bodies(scene.parse_scene({"objects": objects}))
    n = [len(b.splats) for b in bodies]
    assert [b.clustering.k for b in bodies] == [round(n[0] / 80), round(n[1] / 40), 7], n
    assert bodies[0].clustering.k == 10  # 799 splats
