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


vec3_array = ti.types.ndarray(dtype=ti.math.vec3, ndim=1)
i32_array = ti.types.ndarray(dtype=ti.i32, ndim=1)
f32_array = ti.types.ndarray(dtype=ti.f32, ndim=1)
i32_grid = ti.types.ndarray(dtype=ti.i32, ndim=2)


class KMeansArrays:
    """The device arrays of one K-means problem of N points and K centres. Taichi
    ndarrays, not fields: the kernels below take them as arguments, so they are
    compiled once per process (and found in the offline cache by the next one),
    whatever N and K, instead of once per simulation built."""

    def __init__(self, points: np.ndarray, k: int):
        runtime.ensure_init()
        n = len(points)
        self.points = ti.ndarray(ti.math.vec3, n)
        self.centres = ti.ndarray(ti.math.vec3, k)
        self.assign = ti.ndarray(ti.i32, n)
        self.dist2 = ti.ndarray(ti.f32, n)
        self.neighbours = ti.ndarray(ti.i32, (k, min(NEIGHBOUR_LIST, max(k - 1, 1))))  # L per centre
        self.prune_radius = ti.ndarray(ti.f32, k)
        self.changed = ti.ndarray(ti.i32, 1)
        self.points.from_numpy(points.astype(np.float32))
        _reset_points(self.assign, self.dist2)

    def update_min_dist(self, centre) -> float:
        return _update_min_dist(self.points, self.dist2, centre)

    def build_neighbour_lists(self) -> None:
        _build_neighbour_lists(self.centres, self.neighbours, self.prune_radius)

    def assign_points(self, full: bool) -> int:
        """Assign every point; returns how many assignments changed."""
        _assign_points(self.points, self.centres, self.neighbours, self.prune_radius, self.assign, self.dist2,
                       self.changed, 1 if full else 0)
        return int(self.changed.to_numpy()[0])


@ti.kernel
def _reset_points(assign: i32_array, dist2: f32_array):
    """No assignment yet, no centre chosen."""
    for i in range(assign.shape[0]):
        assign[i] = -1
        dist2[i] = 3.0e38


@ti.kernel
def _update_min_dist(points: vec3_array, dist2: f32_array, centre: ti.types.vector(3, ti.f32)) -> ti.f64:
    """k-means++: distance of every point to its nearest chosen centre; returns the sum."""
    total = ti.f64(0.0)
    for i in range(points.shape[0]):
        d = (points[i] - centre).norm_sqr()
        if d < dist2[i]:
            dist2[i] = d
        total += ti.f64(dist2[i])
    return total


@ti.kernel
def _build_neighbour_lists(centres: vec3_array, neighbours: i32_grid, prune_radius: f32_array):
    """For each centre, its L nearest centres (L: the lists' length) and half the distance to the next one."""
    k, lists = centres.shape[0], neighbours.shape[1]
    for a in range(k):
        best_d = ti.Vector([3.0e38] * NEIGHBOUR_LIST, ti.f32)
        best_i = ti.Vector([-1] * NEIGHBOUR_LIST, ti.i32)
        outside = ti.f32(3.0e38)  # nearest distance not kept in the list
        for b in range(k):
            if b != a:
                d = (centres[a] - centres[b]).norm_sqr()
                if d < best_d[lists - 1]:
                    outside = ti.min(outside, best_d[lists - 1])
                    j = lists - 1
                    while j > 0 and best_d[j - 1] > d:
                        best_d[j] = best_d[j - 1]
                        best_i[j] = best_i[j - 1]
                        j -= 1
                    best_d[j] = d
                    best_i[j] = b
                else:
                    outside = ti.min(outside, d)
        for j in range(lists):
            neighbours[a, j] = best_i[j]
        prune_radius[a] = 0.5 * ti.sqrt(outside)


@ti.kernel
def _assign_points(points: vec3_array, centres: vec3_array, neighbours: i32_grid, prune_radius: f32_array,
                   assign: i32_array, dist2: f32_array, changed: i32_array, full: ti.i32):
    """Nearest centre of every point; counts how many assignments changed.

    `full` skips the pruning (needed when centres jumped, e.g. after re-seeding)."""
    changed[0] = 0
    k, lists = centres.shape[0], neighbours.shape[1]
    for i in range(points.shape[0]):
        x = points[i]
        old = assign[i]
        best = -1
        best_d = ti.f32(3.0e38)
        searched = False
        if old >= 0 and full == 0:
            d_old = (x - centres[old]).norm_sqr()
            if ti.sqrt(d_old) <= prune_radius[old]:
                best, best_d = old, d_old
                for j in range(lists):
                    c = neighbours[old, j]
                    if c >= 0:
                        d = (x - centres[c]).norm_sqr()
                        if d < best_d or (d == best_d and c < best):
                            best, best_d = c, d
                searched = True
        if not searched:
            for c in range(k):
                d = (x - centres[c]).norm_sqr()
                if d < best_d:
                    best, best_d = c, d
        dist2[i] = best_d
        if best != old:
            changed[0] += 1
        assign[i] = best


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

    @property
    def own_sizes(self) -> np.ndarray:
        """Splats whose own cluster each cluster is (without overlap)."""
        return np.bincount(self.assignment, minlength=self.k)

    def summary(self, per_cluster: bool = False) -> dict:
        """Counts and cluster sizes (with overlap; `own_*` without). `per_cluster`
        adds the full per-cluster lists `sizes` and `own_sizes`."""
        sizes, own = self.sizes, self.own_sizes
        out = {"clusters": self.k, "memberships": int(len(self.members)), "iterations": self.iterations,
               "inertia": self.inertia, "size_min": int(sizes.min()), "size_mean": float(sizes.mean()),
               "size_median": float(np.median(sizes)), "size_max": int(sizes.max()),
               "own_size_min": int(own.min()), "own_size_max": int(own.max()),
               "empty_clusters": int(np.sum(own == 0))}
        if per_cluster:
            out["sizes"] = sizes.tolist()
            out["own_sizes"] = own.tolist()
        return out


def kmeans(points: np.ndarray, k: int, *, seed: int = 0, max_iterations: int = 100) -> tuple[np.ndarray, np.ndarray, float, int]:
    """K-means++ then Lloyd in Taichi. Returns centres, assignment, inertia, iterations.

    Bit-identical for a fixed seed: the assignment runs in Taichi (exact, per
    point), while centroid sums, counts and the inertia are order-independent
    host reductions. Every cluster is non-empty whenever the points hold at
    least K distinct positions (an emptied cluster is re-seeded at the point
    farthest from its centre, distinct from every centre).
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    n = len(points)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise InputError(f"clusters: points must be a finite (N, 3) array, got shape {points.shape}")
    if not (isinstance(k, (int, np.integer)) and not isinstance(k, bool) and 1 <= k <= n):
        raise InputError(f"clusters: K must be an integer in [1, {n}] (the splat count), got {k!r}")
    if not (isinstance(max_iterations, (int, np.integer)) and max_iterations >= 1):
        raise InputError(f"clusters: max_iterations must be an integer >= 1, got {max_iterations!r}")
    k = int(k)
    kern = KMeansArrays(points, k)
    p64 = points.astype(np.float64)
    centres = np.empty((k, 3), np.float32)
    rng = np.random.default_rng(seed)
    centres[0] = points[rng.integers(n)]
    for c in range(1, k):
        kern.update_min_dist(centres[c - 1])
        d2 = kern.dist2.to_numpy().astype(np.float64)
        cum = np.cumsum(d2)
        if not cum[-1] > 0:  # fewer distinct points than K: any point will do
            centres[c] = points[rng.integers(n)]
            continue
        pick = np.searchsorted(cum, rng.random() * cum[-1], side="right")
        centres[c] = points[min(pick, n - 1)]

    def step(full: bool):
        kern.centres.from_numpy(centres)
        if not full:
            kern.build_neighbour_lists()
        changed = kern.assign_points(full)
        assign = kern.assign.to_numpy()
        counts = np.bincount(assign, minlength=k)
        return assign, counts, changed

    iterations = 0
    assign = None
    for iterations in range(1, max_iterations + 1):
        assign, counts, changed = step(full=iterations == 1)
        reseeded = False
        for _ in range(8):  # re-seed emptied clusters, then reassign every point
            empty = np.flatnonzero(counts == 0)
            if len(empty) == 0 or not _reseed_empty(centres, p64, assign, empty, kern.dist2.to_numpy()):
                break
            reseeded = True
            assign, counts, _ = step(full=True)
        full_ones = counts > 0
        for d in range(3):
            sums = np.bincount(assign, weights=p64[:, d], minlength=k)
            centres[full_ones, d] = (sums[full_ones] / counts[full_ones]).astype(np.float32)
        if changed == 0 and not reseeded:
            break
    empty = int(np.sum(np.bincount(assign, minlength=k) == 0))
    if empty:
        distinct = len(np.unique(points, axis=0))
        raise InputError(f"clusters: K={k} leaves {empty} clusters empty; the splats have only "
                         f"{distinct} distinct positions")
    inertia = float(np.sum((p64 - centres[assign].astype(np.float64)) ** 2))
    return centres.copy(), assign.astype(np.int32), inertia, iterations


def _reseed_empty(centres: np.ndarray, points: np.ndarray, assign: np.ndarray, empty: np.ndarray,
                  dist2: np.ndarray) -> bool:
    """Move each empty centre onto the point farthest from its own centre, taking
    distinct positions that no centre occupies. Returns False when none is left."""
    order = np.argsort(-dist2, kind="stable")
    order = order[dist2[order] > 0]  # a point on its centre would duplicate that centre
    taken = {tuple(c) for c in centres.astype(np.float32).tolist()}
    chosen = []
    for i in order:
        key = tuple(points[i].astype(np.float32).tolist())
        if key not in taken:
            taken.add(key)
            chosen.append(i)
            if len(chosen) == len(empty):
                break
    if not chosen:
        return False
    centres[empty[:len(chosen)]] = points[chosen].astype(np.float32)
    return True


def overlapping_memberships(points: np.ndarray, centres: np.ndarray, assignment: np.ndarray,
                            overlap: float = 2.0, max_memberships: int = 6,
                            components: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """CSR (offsets, members) of clusters: a splat joins its own cluster and every
    cluster whose centre lies within (1 + overlap) * d_own of it (at most
    `max_memberships`, nearest first). With `components` (a part id per splat,
    every cluster within one part), a splat joins clusters of its own part only."""
    if not (np.isfinite(overlap) and overlap >= 0):
        raise InputError(f"clusters.overlap must be a finite number >= 0, got {overlap!r}")
    if not (isinstance(max_memberships, (int, np.integer)) and max_memberships >= 1):
        raise InputError(f"clusters.max_memberships must be an integer >= 1, got {max_memberships!r}")
    k = len(centres)
    m = min(int(max_memberships), k)
    dist, idx = cKDTree(centres).query(points, k=m, workers=-1)
    dist, idx = dist.reshape(len(points), m), idx.reshape(len(points), m)
    d_own = np.linalg.norm(points - centres[assignment], axis=1)
    join = (dist <= (1.0 + overlap) * d_own[:, None] + 1e-12) & (idx != assignment[:, None])
    if components is not None:
        cluster_part = np.zeros(k, np.int64)
        cluster_part[assignment] = components
        join &= cluster_part[idx] == np.asarray(components)[:, None]
    # The own cluster counts towards the cap even when it is not among the m nearest.
    join &= np.cumsum(join, axis=1) <= m - 1
    splat_ids = np.concatenate([np.arange(len(points)), np.nonzero(join)[0]])
    cluster_ids = np.concatenate([assignment, idx[join]])
    order = np.lexsort((splat_ids, cluster_ids))
    members = splat_ids[order].astype(np.int32)
    offsets = np.zeros(k + 1, np.int64)
    np.cumsum(np.bincount(cluster_ids, minlength=k), out=offsets[1:])
    return offsets, members


def cluster_splats(points: np.ndarray, k: int, *, overlap: float = 2.0, seed: int = 0,
                   max_iterations: int = 100, max_memberships: int = 6,
                   components: np.ndarray | None = None) -> Clustering:
    """K-means clusters with overlapping memberships. `components` (a part id per
    splat, e.g. the connected parts of a mesh) keeps parts apart: a cluster that
    K-means spreads over several parts is split into one per part (so K may grow,
    to at least the number of parts), and memberships never cross parts, so every
    part is a separate piece."""
    centres, assignment, inertia, iterations = kmeans(points, k, seed=seed, max_iterations=max_iterations)
    p64 = np.asarray(points, np.float64)
    if components is not None and len(np.unique(components)) > 1:
        components = np.asarray(components, np.int64)
        # One cluster per (K-means cluster, part) pair that holds splats, in that order.
        pairs, assignment = np.unique(np.stack([assignment, components], 1), axis=0, return_inverse=True)
        assignment = assignment.reshape(-1).astype(np.int32)
        count = np.bincount(assignment, minlength=len(pairs))
        centres = (np.stack([np.bincount(assignment, p64[:, d], len(pairs)) for d in range(3)], 1)
                   / count[:, None]).astype(np.float32)
        inertia = float(np.sum((p64 - centres[assignment].astype(np.float64)) ** 2))
    else:
        components = None
    offsets, members = overlapping_memberships(p64, centres.astype(np.float64), assignment, overlap,
                                               max_memberships, components)
    return Clustering(centres, assignment, offsets, members, inertia, iterations)


def clusters_for_area(area: float, clusters_per_area: float, n_splats: int) -> int:
    """K from a density of clusters per unit area (at least 1, at most N/4)."""
    return int(np.clip(round(area * clusters_per_area), 1, max(1, n_splats // 4)))
