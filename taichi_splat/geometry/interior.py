"""Interior samples of closed meshes for physical materials: a jittered grid inside the mesh (winding-number
test along grid columns) and the elastic cluster count.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .splats import Splats


DEPTH_PROBES = 4000

ELASTIC_CLUSTER_DEPTHS = 1.4   # an elastic cluster's size, in depths (Splats.depth) of the volume

MIN_INTERIOR_PER_CLUSTER = 40

MIN_SAMPLES_PER_CLUSTER = 8


def elastic_cluster_count(n_samples: int, depth: float, volume: float, fallback: int) -> int:
    """K of a solid's elastic clusters (elastic.py): blobs ELASTIC_CLUSTER_DEPTHS x
    `depth` across (how deep the volume reaches under the surface), so that a cluster
    spans a fixed part of the object's thickness at any splat count and cluster
    setting. A shell (no depth) keeps `fallback`, the surface clusters' count."""
    k = fallback if not (depth > 0 and volume > 0) else int(round(volume / (ELASTIC_CLUSTER_DEPTHS * depth) ** 3))
    return int(np.clip(k, 1, max(1, n_samples // MIN_SAMPLES_PER_CLUSTER)))


def with_interior(splats: Splats, mesh: trimesh.Trimesh, per_splat: float, seed: int = 0) -> Splats:
    """`splats` with interior samples, about `per_splat` per splat, and the enclosed
    volume (a closed mesh; an open one is returned as a shell)."""
    if per_splat <= 0 or not mesh.is_watertight or not mesh.volume > 0:
        return splats
    # Depth: the 90th percentile of the distance to the surface over a fixed fill of
    # DEPTH_PROBES points, so that it does not move with the splat count.
    probes = interior_samples(mesh, splats.positions, DEPTH_PROBES, seed + 1)
    surface = trimesh.sample.sample_surface_even(mesh, 20 * DEPTH_PROBES, seed=seed)[0]
    depth = float(np.quantile(cKDTree(surface).query(probes, k=1)[0], 0.9)) if len(probes) else 0.0
    # At least MIN_INTERIOR_PER_CLUSTER samples per elastic cluster (elastic.py): with
    # fewer, its stiffness falls (a 1.2 m beam sagged 1.34x the formula with 19
    # samples per cluster, 1.15x with 37, 1.02x with 150).
    clusters = elastic_cluster_count(len(splats), depth, float(mesh.volume), 1)
    count = int(round(max(per_splat * len(splats), MIN_INTERIOR_PER_CLUSTER * clusters)))
    inner = interior_samples(mesh, splats.positions, count, seed)
    return dataclasses.replace(splats, interior=inner, volume=float(mesh.volume), depth=depth,
                               interior_spacing=float((mesh.volume / max(count, 1)) ** (1.0 / 3.0)))


def interior_samples(mesh: trimesh.Trimesh, surface: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """About `count` points filling the volume a closed mesh encloses (a jittered
    grid, seeded), none nearer the surface samples than half the grid step: they
    give a solid its body (elastic.py), the surface splats its skin. Empty for an
    open mesh or count 0."""
    volume = float(mesh.volume) if mesh.is_watertight else 0.0
    if count <= 0 or not volume > 0:
        return np.zeros((0, 3), np.float32)
    step = (volume / count) ** (1.0 / 3.0)
    lo, hi = mesh.bounds
    rng = np.random.default_rng(seed + 1013)
    # Columns along x on a (y, z) lattice, each shifted by its own jitter, and points
    # jittered along their column: no planes of symmetry, and the inside test stays
    # one ray per column (inside_along_x).
    ys, zs = (np.arange(a + 0.5 * step, b, step) for a, b in zip(lo[1:], hi[1:]))
    columns = np.stack(np.meshgrid(ys, zs, indexing="ij"), -1).reshape(-1, 2)
    columns = columns + rng.uniform(-0.25, 0.25, columns.shape) * step
    xs = np.arange(lo[0] + 0.5 * step, hi[0], step)
    column = np.repeat(np.arange(len(columns)), len(xs))
    x = np.tile(xs, len(columns)) + rng.uniform(-0.25, 0.25, len(column)) * step
    grid = np.column_stack([x, columns[column]])
    near, _ = cKDTree(surface).query(grid, k=1, workers=-1)
    keep = near > 0.5 * step
    grid, column = grid[keep], column[keep]
    if len(grid) == 0:
        return np.zeros((0, 3), np.float32)
    inside = inside_along_x(mesh, columns, column, grid[:, 0])
    return grid[inside].astype(np.float32)


def inside_along_x(mesh: trimesh.Trimesh, columns: np.ndarray, column: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Whether points (x, columns[column]) lie inside a closed mesh: the winding number
    along the ray from each point to +x, the signed crossings of its column's line
    with the triangles (+1 leaving through a face whose normal points to +x). Nonzero
    means inside, so touching or overlapping closed parts fill as their union (where
    ray parity, trimesh's contains, empties the overlap). Vectorised: the work is the
    triangles' (y, z) footprints in columns, not points x triangles (trimesh's ray
    test without embree took 39 s for 5000 points on a 20k-face sphere)."""
    tri = np.asarray(mesh.triangles, np.float64)
    if len(columns) == 0 or len(tri) == 0:
        return np.zeros(len(x), bool)
    yz = tri[:, :, 1:]
    # Candidate (triangle, column) pairs: columns whose point lies in the triangle's
    # (y, z) box, found by sorting the columns along y and scanning each box's range.
    order = np.argsort(columns[:, 0], kind="stable")
    cy = columns[order, 0]
    lo_i = np.searchsorted(cy, yz[:, :, 0].min(1), "left")
    hi_i = np.searchsorted(cy, yz[:, :, 0].max(1), "right")
    counts = hi_i - lo_i
    tri_of = np.repeat(np.arange(len(tri)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    col_of = order[np.repeat(lo_i, counts) + offsets]
    p = columns[col_of]
    zlo, zhi = yz[tri_of, :, 1].min(1), yz[tri_of, :, 1].max(1)
    box = (p[:, 1] >= zlo) & (p[:, 1] <= zhi)
    tri_of, col_of, p = tri_of[box], col_of[box], p[box]
    # 2-D barycentric test in (y, z); half-open on shared edges by the sign convention.
    a, b, c = yz[tri_of, 0], yz[tri_of, 1], yz[tri_of, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 0
    safe = np.where(ok, det, 1.0)
    u = ((p[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1])) / safe
    v = ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (p[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / safe
    hit = ok & (u >= 0) & (v >= 0) & (u + v < 1)
    tri_of, col_of, u, v, det = tri_of[hit], col_of[hit], u[hit], v[hit], det[hit]
    t = tri[tri_of, :, 0]
    cross_x = (1.0 - u - v) * t[:, 0] + u * t[:, 1] + v * t[:, 2]
    sign = np.sign(det)  # the sign of the face normal's x component (counter-clockwise in y, z)
    # Sum of the signs of the crossings beyond each point, column by column: sort the
    # crossings by (column, x) and count from each column's end.
    every_x = np.concatenate([x, cross_x])
    base, span = float(every_x.min()), float(np.ptp(every_x)) + 1.0  # keys of a column within [c, c + 0.5]
    key_cross = col_of + (cross_x - base) / span * 0.5
    key_point = column + (x - base) / span * 0.5
    srt = np.argsort(key_cross, kind="stable")
    key_cross, sign = key_cross[srt], sign[srt]
    before = np.concatenate([[0.0], np.cumsum(sign)])
    at_point = np.searchsorted(key_cross, key_point, "right")
    column_end = np.searchsorted(key_cross, column + 0.75, "right")
    winding = before[column_end] - before[at_point]
    return np.abs(winding) > 0.5
