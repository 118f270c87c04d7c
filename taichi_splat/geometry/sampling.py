"""Sampling: blue-noise splat centres on a mesh at a controlled spacing (parallel dart throwing), rows along
its features, radii from the Voronoi-like cells, then coverage (METHOD.md section 2).
"""
from __future__ import annotations

import warnings

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import InputError
from .splats import MAX_SPLATS, Splats, tangent_frames
from .meshes import TOUCH_GAP, face_components, join_touching_parts
from .features import mesh_features
from .fit import MAX_RADIUS, OVERHANG, _Fit, _ROW_OFFSET, _SAG_FACTOR, _SplatSet, _dart_throw, _surface_normals
from . import coverage as _coverage  # _coverage._cover looked up at call time (tests replace it)


def poisson_disk_sample(mesh: trimesh.Trimesh, spacing: float, seed: int = 0,
                        oversample: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Blue-noise points on the surface with no two closer than `spacing`.

    Dart throwing in a random order over `oversample` candidates per spacing^2 of
    area (see _dart_throw); returned in spatial (Morton) order, with their faces.
    """
    points, faces, priority = _poisson_candidates(mesh, spacing, seed, oversample)
    chosen = _dart_throw(points, priority, spacing)
    # Spatial (Morton) order: neighbours on the surface are neighbours in memory,
    # which keeps the solver's per-cluster gathers in cache. Deterministic.
    chosen = chosen[morton_order(points[chosen])]
    return points[chosen], faces[chosen]


def _poisson_candidates(mesh: trimesh.Trimesh, spacing: float, seed: int, oversample: float = 6.0):
    area = float(mesh.area)
    n_candidates = int(oversample * area / (spacing * spacing)) + 16
    if n_candidates > 40 * MAX_SPLATS:
        raise InputError(f"spacing {spacing:g} is too fine for a surface of area {area:g} "
                         f"(about {int(0.7 * area / spacing**2)} splats; limit {MAX_SPLATS})")
    points, faces = trimesh.sample.sample_surface(mesh, n_candidates, seed=seed)
    priority = np.random.default_rng(seed + 1).permutation(n_candidates)
    return points, faces, priority


def morton_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """Indices sorting points along a Z-order curve over their bounding box (stable)."""
    lo, hi = points.min(0), points.max(0)
    cells = ((points - lo) / np.maximum(hi - lo, 1e-30) * ((1 << bits) - 1)).astype(np.uint64)
    code = np.zeros(len(points), np.uint64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((cells[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


_CELL_NEIGHBOURS = 10


def cell_radii(points: np.ndarray, normals: np.ndarray, t1: np.ndarray, t2: np.ndarray,
               neighbours: np.ndarray, start: np.ndarray, normal_cos: float = 0.3,
               slack: float = 1.0, chunk: int = 8192) -> np.ndarray:
    """Per splat, the farthest vertex of its Voronoi cell among its `neighbours`
    in its tangent plane (times `slack`): a disk of that radius covers the cell.

    Only neighbours facing the same way bound the cell. A cell that the
    neighbours leave (nearly) unbounded, e.g. at an open border or a sharp
    crease, gets 0 here and keeps its `start` radius; the sampled coverage
    loop then grows it. Missing a true cell neighbour only enlarges the cell,
    so the bound errs on the covering side.
    """
    n, m = neighbours.shape
    out = np.zeros(n)
    if m < 3:
        return out
    jj, kk = np.triu_indices(m + 4, 1)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        off = points[neighbours[lo:hi]] - points[lo:hi, None, :]            # (c, m, 3)
        a = np.stack([np.einsum("cmd,cd->cm", off, t1[lo:hi]),
                      np.einsum("cmd,cd->cm", off, t2[lo:hi])], axis=-1)      # (c, m, 2)
        facing = np.einsum("cmd,cd->cm", normals[neighbours[lo:hi]], normals[lo:hi]) > normal_cos
        box = 3.0 * start[lo:hi, None, None] * np.array([[[2, 0], [-2, 0], [0, 2], [0, -2]]])
        a = np.concatenate([np.where(facing[..., None], a, 0.0), box], axis=1)  # (c, m + 4, 2)
        b = 0.5 * np.einsum("cmd,cmd->cm", a, a)                               # x . a <= b
        active = np.concatenate([facing, np.ones((hi - lo, 4), bool)], axis=1)
        aj, ak, bj, bk = a[:, jj], a[:, kk], b[:, jj], b[:, kk]
        det = aj[..., 0] * ak[..., 1] - aj[..., 1] * ak[..., 0]
        ok = active[:, jj] & active[:, kk] & (np.abs(det) > 1e-12 * b[:, jj] * b[:, kk] + 1e-300)
        safe = np.where(ok, det, 1.0)
        vx = (bj * ak[..., 1] - bk * aj[..., 1]) / safe
        vy = (aj[..., 0] * bk - ak[..., 0] * bj) / safe
        slackb = 1e-9 * b.max(axis=1, keepdims=True) + 1e-30
        viol = (vx[..., None] * a[:, None, :, 0] + vy[..., None] * a[:, None, :, 1]
                - b[:, None, :] > slackb[:, None, :]) & active[:, None, :]
        ok &= ~viol.any(axis=2)
        r = np.sqrt(np.max(np.where(ok, vx * vx + vy * vy, 0.0), axis=1))
        # Vertices on the helper box mean the cell is not closed by real neighbours.
        out[lo:hi] = np.where(r < 2.9 * start[lo:hi], slack * r, 0.0)
    return out


def spacing_for_count(area: float, count: int) -> float:
    """Spacing at which saturated dart throwing gives about `count` samples."""
    return float(np.sqrt(0.565 * area / count))  # measured for oversample 6 on smooth shapes


_ROW_FALLBACK = (1.0, 0.7, 0.5, 0.35)  # offsets tried, x _ROW_OFFSET x spacing, where the face region is narrow


def _feature_rows(fit: _Fit, spacing: float, tol: float, seed: int = 0):
    """Splat centres in rows along the feature edges (creases, borders), about
    _ROW_OFFSET x spacing inside each face that a feature bounds (closer where the
    face region is narrower: a thin part), evenly spaced along each edge at the
    spacing at which disks reaching `tol` past the feature cover it without gaps
    (a disk at distance e with radius e + tol covers 2 sqrt(2 e tol + tol^2) of it).

    Returns the centres and their faces."""
    e0 = _ROW_OFFSET * spacing
    chord = lambda e: 2.0 * np.sqrt(2.0 * e * tol + tol * tol)  # noqa: E731
    a, b, inward = fit.features.edge_a, fit.features.edge_b, fit.features.edge_inward
    length = np.linalg.norm(b - a, axis=1)

    def place(edges, offset):  # evenly spaced row points along `edges` at `offset` (per edge)
        n = np.maximum(1, np.ceil(length[edges] / (0.8 * chord(offset)))).astype(np.int64)
        edge = np.repeat(edges, n)
        j = np.arange(len(edge)) - np.repeat(np.cumsum(n) - n, n)
        on_edge = a[edge] + ((j + 0.5) / np.repeat(n, n))[:, None] * (b - a)[edge]
        pts, faces = np.full((len(edge), 3), np.nan), np.zeros(len(edge), np.int64)
        used = np.zeros(len(edge))
        todo = np.arange(len(edge))
        for f in _ROW_FALLBACK:
            e = f * np.repeat(offset, n)[todo]
            if len(todo) == 0 or e.max() < 0.3 * e0:
                break
            want = on_edge[todo] + e[:, None] * inward[edge[todo]]
            q, qf = fit.closest(want)
            ok = np.linalg.norm(q - want, axis=1) <= 0.2 * e
            ok[ok] = fit.feature_distance(q[ok], upper=0.85 * e0) >= 0.85 * e[ok]
            pts[todo[ok]], faces[todo[ok]], used[todo[ok]] = q[ok], qf[ok], e[ok]
            todo = todo[~ok]
        return edge, pts, faces, used

    edges = np.arange(len(a))
    edge, pts, faces, used = place(edges, np.full(len(a), e0))
    # Edges along a narrow face region (most of their row had to come closer): place
    # again, as densely as the closest one needs. Elsewhere a closer point is a corner's
    # (too short a stretch to matter): it is dropped, and the coverage loop fills in.
    found = np.isfinite(pts[:, 0])
    close = found & (used < e0)
    n_close = np.bincount(edge, close, minlength=len(a))
    n_all = np.bincount(edge, minlength=len(a))
    redo = np.flatnonzero(n_close > 0.5 * n_all)
    if len(redo):
        closest_used = np.full(len(a), e0)
        np.minimum.at(closest_used, edge[close], used[close])
        keep = ~np.isin(edge, redo)
        e2, p2, f2, u2 = place(redo, closest_used[redo])
        edge, pts, faces, used = np.r_[edge[keep], e2], np.r_[pts[keep], p2], np.r_[faces[keep], f2], np.r_[used[keep], u2]
        found = np.isfinite(pts[:, 0])
        close = found & ~np.isin(edge, redo) & (used < e0)
    found &= ~close
    pts, faces = pts[found], faces[found]
    if len(pts) == 0:
        return pts, faces
    # Rows of different edges may meet (corners, short edges): drop near duplicates.
    chosen = np.sort(_dart_throw(pts, np.random.default_rng(seed).permutation(len(pts)), 0.3 * chord(0.35 * e0)))
    return pts[chosen], faces[chosen]


def sample_splats(mesh: trimesh.Trimesh, *, spacing: float | None = None, count: int | None = None,
                  coverage: float = 0.999, seed: int = 0, knn: int = 6, kappa: float = 0.55,
                  overhang: float = OVERHANG, color=(0.85, 0.45, 0.40), label: str = "mesh") -> Splats:
    """Splats on `mesh` at a target spacing or count, sized to cover it hole-free
    without standing off it (METHOD.md section 2).

    Centres: rows along the creases and borders (mesh_features), then blue noise
    (dart throwing at `spacing`) on the rest. Normals: smooth across smooth edges,
    the face's own at creases (mesh_features). Radii: a start from the neighbour
    distances and the local Voronoi cells, bounded by MAX_RADIUS x spacing and by
    what keeps each disk near the surface: `overhang` x spacing past a feature edge,
    twice that off a curved surface (_Fit.radii). Coverage is then verified on
    random surface points: a splat that can reach an uncovered point within its
    bound grows to it; where none can, new splats fill in (_insert_splats).

    `count` sets the spacing so that the centres number about `count` (within
    about 2 %); the splats added to close holes come on top: none on smooth shapes
    whose curvature the spacing resolves, more where a bound holds many radii below
    the spacing (thin parts, tight curves, crease-ridden coarse meshes: +40 % on
    the shared bunny at 1200, whose ears are about one spacing thick; +1-2 % on
    shapes with creases at 8000). A larger `overhang` trades outline fidelity for
    fewer splats.
    """
    if (spacing is None) == (count is None):
        raise InputError(f"{label}: give exactly one of spacing and count")
    area = float(mesh.area)
    if count is not None:
        if not (isinstance(count, (int, np.integer)) and 8 <= count <= MAX_SPLATS):
            raise InputError(f"{label}: count must be an integer in [8, {MAX_SPLATS}], got {count!r}")
        spacing = spacing_for_count(area, count)
    if not (np.isfinite(spacing) and spacing > 0):
        raise InputError(f"{label}: spacing must be a positive finite number, got {spacing!r}")
    if 0.70 * area / spacing**2 > MAX_SPLATS:
        raise InputError(f"{label}: spacing {spacing:g} gives about {int(0.7 * area / spacing**2)} splats "
                         f"on area {area:g}, above the limit of {MAX_SPLATS}")
    if not (0.0 < coverage <= 1.0):
        raise InputError(f"{label}: coverage must be in (0, 1], got {coverage!r}")
    if not (np.isfinite(overhang) and overhang > 0):
        raise InputError(f"{label}: overhang must be a positive number, got {overhang!r}")
    features = mesh_features(mesh)
    fit = _Fit(mesh, features, spacing, seed + 7)
    points, faces = _centres(mesh, fit, spacing, overhang * spacing, seed)
    if count is not None and len(points) > 0 and abs(len(points) / count - 1) > 0.02:
        # One correction: saturation density varies a little with curvature and creases.
        spacing *= float(np.sqrt(len(points) / count))
        fit.spacing = spacing
        points, faces = _centres(mesh, fit, spacing, overhang * spacing, seed)
    if len(points) < 4:
        raise InputError(f"{label}: spacing {spacing:g} is too coarse: only {len(points)} splats fit")
    normals = _surface_normals(mesh, points, faces, features)
    t1, t2 = tangent_frames(fit.disk_normals(faces, normals))
    k = min(knn, len(points) - 1)
    m = min(max(k, _CELL_NEIGHBOURS), len(points) - 1)
    dist, idx = cKDTree(points).query(points, k=m + 1, workers=-1)
    radii = kappa * dist[:, k]
    # Start no smaller than each splat's local Voronoi cell needs (a planar
    # covering bound), so that the sampled coverage loop below has little left to do.
    radii = np.maximum(radii, cell_radii(points, normals, t1, t2, idx[:, 1:], radii))
    bounds = dict(spacing=spacing, tol=overhang * spacing, sag=_SAG_FACTOR * overhang * spacing)
    limit = fit.radii(points, faces, MAX_RADIUS * spacing, bounds["tol"], bounds["sag"])
    state = _SplatSet(points, faces, normals, t1, t2, np.minimum(radii, limit), limit, *fit.clips(points, faces))
    # Growth overshoots a little (within the bounds): fewer rounds.
    measured = _coverage._cover(state, mesh, target=coverage, seed=seed, growth=1.3, insert=dict(fit=fit, **bounds))
    order = morton_order(state.positions)
    face_part = face_components(mesh)
    mesh_parts = int(face_part.max()) + 1 if len(face_part) else 1
    parts = face_part[state.faces[order]]
    if mesh_parts > 1:  # parts that touch or overlap are one piece (scans, modelled meshes)
        parts = join_touching_parts(parts, state.positions[order], state.normals[order], state.radii[order],
                                    mesh, face_part, TOUCH_GAP * spacing)
    _, parts = np.unique(parts, return_inverse=True)  # pieces that got splats, numbered 0..C-1
    n_parts = int(parts.max()) + 1
    splats = Splats(state.positions[order], state.normals[order], state.t1[order], state.t2[order],
                    state.radii[order], colors=np.tile(np.asarray(color, np.float32), (len(order), 1)),
                    spacing=spacing, coverage=measured, components=parts if n_parts > 1 else None,
                    clip_normals=state.clip_normals[order], clip_offsets=state.clip_offsets[order])
    if n_parts > 1:
        joined = f" (touching parts joined: {mesh_parts} parts by face connectivity)" if n_parts < mesh_parts else ""
        warnings.warn(f"{label}: the mesh has {n_parts} separate parts{joined}; their splats never share a "
                      "cluster, so each part is a separate piece when simulated", stacklevel=2)
    elif mesh_parts > 1:
        warnings.warn(f"{label}: the mesh's {mesh_parts} parts by face connectivity all touch: one piece",
                      stacklevel=2)
    if splats.coverage < coverage:
        warnings.warn(f"{label}: the splats cover {splats.coverage:.2%} of the surface, below the target "
                      f"{coverage:.2%} (thin parts or a rough mesh; more splats, a finer spacing or a lower "
                      "coverage target may help)", stacklevel=2)
    return splats


def _centres(mesh, fit: _Fit, spacing: float, tol: float, seed: int):
    """Feature rows, then dart throwing at `spacing` on the rest of the surface: no
    candidate nearer than `spacing` to a row centre, nor in the band along the
    features that the rows cover."""
    cand, cand_faces, priority = _poisson_candidates(mesh, spacing, seed)
    rows, row_faces = np.zeros((0, 3)), np.zeros(0, np.int64)
    alive = None
    if fit.features.n_features:
        rows, row_faces = _feature_rows(fit, spacing, tol, seed)
        band = 0.9 * _ROW_OFFSET * spacing
        alive = fit.feature_distance(cand, upper=band) >= band
        if len(rows):
            near, _ = cKDTree(rows).query(cand, distance_upper_bound=spacing, workers=-1)
            alive &= ~np.isfinite(near)
    chosen = _dart_throw(cand, priority, spacing, alive)
    return np.concatenate([rows, cand[chosen]]), np.concatenate([row_faces, cand_faces[chosen]])
