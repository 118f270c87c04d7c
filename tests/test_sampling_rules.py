"""Sampling rules the docs state (docs/how-it-works.md, 1): parallel dart throwing accepts exactly what
sequential dart throwing in priority order accepts, with a scalar and with a per-point spacing."""
import numpy as np
import pytest

from taichi_splat.geometry.fit import _dart_throw


def sequential_dart_throw(points, priority, spacing, alive=None):
    """The textbook loop: visit candidates from the highest priority down; accept one when no accepted point
    is closer than the spacing (per point: the mean of the two)."""
    sep = np.broadcast_to(np.asarray(spacing, np.float64), (len(points),))
    accepted = []
    for i in np.argsort(-priority, kind="stable"):
        if alive is not None and not alive[i]:
            continue
        if all(np.linalg.norm(points[i] - points[j]) >= 0.5 * (sep[i] + sep[j]) for j in accepted):
            accepted.append(i)
    return np.sort(np.asarray(accepted, np.int64))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("per_point", [False, True])
def test_parallel_dart_throwing_equals_sequential(seed, per_point):
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 1.0, (600, 3)) * [1.0, 1.0, 0.2]
    priority = rng.permutation(len(points)).astype(np.float64)
    spacing = rng.uniform(0.05, 0.15, len(points)) if per_point else 0.1
    alive = rng.uniform(size=len(points)) > 0.1
    parallel = _dart_throw(points, priority, spacing, alive=alive)
    sequential = sequential_dart_throw(points, priority, spacing, alive=alive)
    assert 50 < len(sequential) < len(points)  # a case where many darts conflict
    np.testing.assert_array_equal(parallel, sequential)


@pytest.mark.parametrize("overlap,max_m", [(0.0, 6), (0.5, 6), (2.0, 6), (2.0, 3), (5.0, 8)])
def test_overlap_rule_against_a_brute_force_count(overlap, max_m):
    """A splat joins its own cluster and every cluster whose centre is within (1 + overlap) times its
    distance to its own centre, nearest first, at most max_memberships in all: checked against every
    (splat, cluster) distance."""
    from taichi_splat.clustering import overlapping_memberships
    rng = np.random.default_rng(3)
    points = rng.normal(size=(1500, 3))
    centres = points[rng.choice(len(points), 40, replace=False)] + rng.normal(scale=0.05, size=(40, 3))
    d = np.linalg.norm(points[:, None, :] - centres[None, :, :], axis=2)  # (N, K), every pair
    assignment = d.argmin(1)
    offsets, members = overlapping_memberships(points, centres, assignment, overlap, max_memberships=max_m)
    got = [set() for _ in points]
    for k in range(len(centres)):
        for i in members[offsets[k]:offsets[k + 1]]:
            got[i].add(k)
    for i in range(len(points)):
        d_own = d[i, assignment[i]]
        near = [k for k in np.argsort(d[i], kind="stable") if k != assignment[i] and d[i, k] <= (1 + overlap) * d_own]
        expected = {int(assignment[i]), *map(int, near[:max_m - 1])}
        assert got[i] == expected, (i, got[i], expected)
    per_splat = np.bincount(members, minlength=len(points))
    assert per_splat.max() <= max_m and (overlap == 0.0) == (per_splat.max() == 1)
