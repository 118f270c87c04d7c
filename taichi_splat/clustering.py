"""Clustering stage: K-means over splat rest positions in Taichi (METHOD.md section 3).

Lloyd's algorithm with k-means++ seeding. The assignment step is exact but
pruned: each centre keeps its L nearest centres and the half-distance to the
first centre not in that list; a point within that half-distance of its current
centre can only be nearest to a listed centre (triangle inequality), so only
those are searched. Other points search all K centres.
"""

import dataclasses

import numpy as np
import taichi as ti
from scipy.spatial import cKDTree

from . import runtime
from .errors import InputError

NEIGHBOUR_LIST = 24  # L: centres searched for a point that stays near its centre


@ti.data_oriented
class KMeansKernels:
    """Taichi fields and kernels for one K-means problem of N points and K centres."""

    def __init__(self, points: np.ndarray, k: int):
        runtime.ensure_init()
        self.n, self.k = len(points), k
        self.lists = min(NEIGHBOUR_LIST, max(k - 1, 1))
        self.points = ti.Vector.field(3, ti.f32, self.n)
        self.centres = ti.Vector.field(3, ti.f32, k)
        self.assign = ti.field(ti.i32, self.n)
        self.dist2 = ti.field(ti.f32, self.n)
        self.sums = ti.Vector.field(3, ti.f64, k)
        self.counts = ti.field(ti.i32, k)
        self.neighbours = ti.field(ti.i32, (k, self.lists))
        self.prune_radius = ti.field(ti.f32, k)
        self.changed = ti.field(ti.i32, ())
        self.points.from_numpy(points.astype(np.float32))
        self.assign.fill(-1)

    @ti.kernel
    def update_min_dist(self, centre: ti.types.vector(3, ti.f32)) -> ti.f64:
        """k-means++: distance of every point to its nearest chosen centre; returns the sum."""
        total = ti.f64(0.0)
        for i in self.points:
            d = (self.points[i] - centre).norm_sqr()
            if d < self.dist2[i]:
                self.dist2[i] = d
            total += ti.f64(self.dist2[i])
        return total

    @ti.kernel
    def build_neighbour_lists(self):
        """For each centre, its L nearest centres and half the distance to the next one."""
        for a in range(self.k):
            best_d = ti.Vector([3.0e38] * NEIGHBOUR_LIST, ti.f32)
            best_i = ti.Vector([-1] * NEIGHBOUR_LIST, ti.i32)
            outside = ti.f32(3.0e38)  # nearest distance not kept in the list
            for b in range(self.k):
                if b != a:
                    d = (self.centres[a] - self.centres[b]).norm_sqr()
                    if d < best_d[self.lists - 1]:
                        outside = ti.min(outside, best_d[self.lists - 1])
                        j = self.lists - 1
                        while j > 0 and best_d[j - 1] > d:
                            best_d[j] = best_d[j - 1]
                            best_i[j] = best_i[j - 1]
                            j -= 1
                        best_d[j] = d
                        best_i[j] = b
                    else:
                        outside = ti.min(outside, d)
            for j in range(self.lists):
                self.neighbours[a, j] = best_i[j]
            self.prune_radius[a] = 0.5 * ti.sqrt(outside)

    @ti.kernel
    def assign_points(self):
        """Nearest centre of every point; counts how many assignments changed."""
        for i in self.points:
            x = self.points[i]
            old = self.assign[i]
            best = -1
            best_d = ti.f32(3.0e38)
            searched = False
            if old >= 0:
                d_old = (x - self.centres[old]).norm_sqr()
                if ti.sqrt(d_old) <= self.prune_radius[old]:
                    best, best_d = old, d_old
                    for j in range(self.lists):
                        c = self.neighbours[old, j]
                        if c >= 0:
                            d = (x - self.centres[c]).norm_sqr()
                            if d < best_d or (d == best_d and c < best):
                                best, best_d = c, d
                    searched = True
            if not searched:
                for c in range(self.k):
                    d = (x - self.centres[c]).norm_sqr()
                    if d < best_d:
                        best, best_d = c, d
            self.dist2[i] = best_d
            if best != old:
                self.changed[None] += 1
            self.assign[i] = best

    @ti.kernel
    def accumulate_centroids(self):
        for c in range(self.k):
            self.sums[c] = ti.Vector([0.0, 0.0, 0.0], ti.f64)
            self.counts[c] = 0
        for i in self.points:
            c = self.assign[i]
            self.sums[c] += ti.cast(self.points[i], ti.f64)
            self.counts[c] += 1

    @ti.kernel
    def move_centres(self):
        for c in range(self.k):
            if self.counts[c] > 0:
                self.centres[c] = ti.cast(self.sums[c] / self.counts[c], ti.f32)

    @ti.kernel
    def inertia(self) -> ti.f64:
        total = ti.f64(0.0)
        for i in self.points:
            total += ti.f64((self.points[i] - self.centres[self.assign[i]]).norm_sqr())
        return total


@dataclasses.dataclass
class Clustering:
    """K-means result plus overlapping memberships in CSR form (cluster -> splats)."""
    centres: np.ndarray        # (K, 3)
    assignment: np.ndarray     # (N,) own cluster of each splat
    offsets: np.ndarray        # (K + 1,) CSR offsets into members
    members: np.ndarray        # (M,) splat indices, grouped by cluster
    inertia: float
    iterations: int

    @property
    def k(self) -> int:
        return len(self.centres)

    @property
    def sizes(self) -> np.ndarray:
        return np.diff(self.offsets)

    def memberships_per_splat(self, n: int) -> np.ndarray:
        return np.bincount(self.members, minlength=n)

    def summary(self) -> dict:
        sizes = self.sizes
        return {"clusters": self.k, "memberships": int(len(self.members)), "iterations": self.iterations,
                "inertia": self.inertia, "size_min": int(sizes.min()), "size_mean": float(sizes.mean()),
                "size_max": int(sizes.max())}


def kmeans(points: np.ndarray, k: int, *, seed: int = 0, max_iterations: int = 100) -> tuple[np.ndarray, np.ndarray, float, int]:
    """K-means++ then Lloyd in Taichi. Returns centres, assignment, inertia, iterations."""
    points = np.asarray(points, dtype=np.float32)
    n = len(points)
    if not (isinstance(k, (int, np.integer)) and 1 <= k <= n):
        raise InputError(f"clusters: K must be an integer in [1, {n}] (the splat count), got {k!r}")
    kern = KMeansKernels(points, int(k))
    centres = np.empty((k, 3), np.float32)
    rng = np.random.default_rng(seed)
    centres[0] = points[rng.integers(n)]
    kern.dist2.fill(3.0e38)
    for c in range(1, k):
        total = kern.update_min_dist(centres[c - 1])
        d2 = kern.dist2.to_numpy().astype(np.float64)
        if total <= 0:  # fewer distinct points than K: any point will do
            centres[c] = points[rng.integers(n)]
            continue
        pick = np.searchsorted(np.cumsum(d2), rng.random() * d2.sum())
        centres[c] = points[min(pick, n - 1)]
    kern.centres.from_numpy(centres)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        kern.build_neighbour_lists()
        kern.changed[None] = 0
        kern.assign_points()
        kern.accumulate_centroids()
        counts = kern.counts.to_numpy()
        if (counts == 0).any():
            _reseed_empty(kern, counts)
            continue
        kern.move_centres()
        if kern.changed[None] == 0:
            break
    return kern.centres.to_numpy(), kern.assign.to_numpy(), float(kern.inertia()), iterations


def _reseed_empty(kern: KMeansKernels, counts: np.ndarray) -> None:
    """Move each empty centre onto the point farthest from its own centre."""
    kern.move_centres()
    centres = kern.centres.to_numpy()
    dist2 = kern.dist2.to_numpy()
    for c, far in zip(np.flatnonzero(counts == 0), np.argsort(dist2)[::-1]):
        centres[c] = kern.points[int(far)].to_numpy()
    kern.centres.from_numpy(centres)
    kern.assign.fill(-1)  # the pruning lists are stale for every point now


def overlapping_memberships(points: np.ndarray, centres: np.ndarray, assignment: np.ndarray,
                            overlap: float = 2.0, max_memberships: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """CSR (offsets, members) of clusters: a splat joins its own cluster and every
    cluster whose centre lies within (1 + overlap) * d_own of it (at most
    `max_memberships`, nearest first)."""
    if not (np.isfinite(overlap) and overlap >= 0):
        raise InputError(f"clusters.overlap must be a finite number >= 0, got {overlap!r}")
    k = len(centres)
    m = min(max_memberships, k)
    dist, idx = cKDTree(centres).query(points, k=m, workers=-1)
    dist, idx = dist.reshape(len(points), m), idx.reshape(len(points), m)
    d_own = np.linalg.norm(points - centres[assignment], axis=1)
    join = (dist <= (1.0 + overlap) * d_own[:, None] + 1e-12) & (idx != assignment[:, None])
    splat_ids = np.concatenate([np.arange(len(points)), np.nonzero(join)[0]])
    cluster_ids = np.concatenate([assignment, idx[join]])
    order = np.lexsort((splat_ids, cluster_ids))
    members = splat_ids[order].astype(np.int32)
    offsets = np.zeros(k + 1, np.int64)
    np.cumsum(np.bincount(cluster_ids, minlength=k), out=offsets[1:])
    return offsets, members


def cluster_splats(points: np.ndarray, k: int, *, overlap: float = 2.0, seed: int = 0,
                   max_iterations: int = 100, max_memberships: int = 6) -> Clustering:
    centres, assignment, inertia, iterations = kmeans(points, k, seed=seed, max_iterations=max_iterations)
    offsets, members = overlapping_memberships(np.asarray(points, np.float64), centres.astype(np.float64),
                                               assignment, overlap, max_memberships)
    return Clustering(centres, assignment, offsets, members, inertia, iterations)


def clusters_for_area(area: float, clusters_per_area: float, n_splats: int) -> int:
    """K from a density of clusters per unit area (at least 1, at most N/4)."""
    return int(np.clip(round(area * clusters_per_area), 1, max(1, n_splats // 4)))
