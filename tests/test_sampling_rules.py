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
