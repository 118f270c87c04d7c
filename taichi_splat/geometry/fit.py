"""Fit helpers under sampling and coverage: surface normals at points, dart throwing, the radius fit
(`_Fit`: distance to features, largest radius within the sag tolerance) and the growing splat set.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .splats import _normalise
from .clips import CLIP_MARGIN, bending_edges, face_edge_clips, no_clips
from .features import MeshFeatures, mesh_features


def _surface_normals(mesh: trimesh.Trimesh, points: np.ndarray, faces: np.ndarray,
                     features: MeshFeatures | None = None) -> np.ndarray:
    """Smooth normals: the corner normals of each point's face (mesh_features),
    interpolated barycentrically. They equal the face normal where all three
    corners lie on creases (a box), and are smooth across every smooth edge."""
    if features is None:
        features = mesh_features(mesh)
    face_n = np.asarray(mesh.face_normals, np.float64)[faces]
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[faces], points)
    bary = np.nan_to_num(bary, nan=1.0 / 3.0)
    n = np.einsum("nc,ncd->nd", bary, features.corner_normals[faces])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.maximum(norm, 1e-300)
    # Guard: a fan normal far from the face's own (a sharp cone's apex) is no smoothing.
    bad = (norm[:, 0] < 1e-9) | (np.einsum("nd,nd->n", n, face_n) < 0.5)
    return np.where(bad[:, None], face_n, n)


def _dart_throw(points: np.ndarray, priority: np.ndarray, spacing, alive: np.ndarray | None = None) -> np.ndarray:
    """Indices of the points that sequential dart throwing in `priority` order
    (highest first) accepts, no two closer than `spacing` (a scalar, or one value
    per point: two points conflict when closer than the mean of theirs). Computed
    in parallel rounds (Luby's maximal independent set with fixed priorities gives
    exactly the sequential result): a candidate is accepted when it outranks every
    live candidate it conflicts with; those conflicting with accepted ones die.
    Points not `alive` take no part."""
    n = len(points)
    state = np.zeros(n, np.int8)  # 0 live, 1 accepted, -1 dead
    if alive is not None:
        state[~alive] = -1
    live = np.flatnonzero(state == 0)
    sep = np.broadcast_to(np.asarray(spacing, np.float64), (n,))
    pairs = cKDTree(points[live]).query_pairs(float(sep[live].max()) if len(live) else 0.0, output_type="ndarray")
    a, b = live[pairs[:, 0]], live[pairs[:, 1]]
    if np.ndim(spacing):
        close = np.einsum("nd,nd->n", points[a] - points[b], points[a] - points[b]) < (0.5 * (sep[a] + sep[b])) ** 2
        a, b = a[close], b[close]
    while (state == 0).any():
        beaten = np.zeros(n, bool)
        a_wins = priority[a] > priority[b]
        beaten[b[a_wins]] = True
        beaten[a[~a_wins]] = True
        state[(state == 0) & ~beaten] = 1
        # Winners are never neighbours of each other, so their live neighbours die.
        state[b[state[a] == 1]] = -1
        state[a[state[b] == 1]] = -1
        keep = (state[a] == 0) & (state[b] == 0)
        a, b = a[keep], b[keep]
    return np.flatnonzero(state == 1)


# Radii are bounded so that no disk stands off the surface by much (METHOD.md 2.3):
# past a feature edge (crease, border) a disk may reach OVERHANG x spacing, and on a
# curved surface its rim may rise _SAG_FACTOR times that off it (the sag r^2 kappa / 2
# of a tangent disk; it shows on the outline only where the rim points outward,
# while the rows along a feature reach past it all along). No radius exceeds
# MAX_RADIUS x spacing, and no bound goes below MIN_RADIUS x spacing. Holes this
# leaves are filled with more splats, not bigger ones.
MAX_RADIUS = 1.5

OVERHANG = 0.1              # x spacing: past a feature edge

_SAG_FACTOR = 2.0           # off a curved surface: this x OVERHANG (see _Fit.radii)

MIN_RADIUS = 0.25           # no bound below this, x spacing

_ROW_OFFSET = 0.5           # feature rows: distance from the feature edge, x spacing


def _closest_barycentric(p, a, ab, ac):
    """Barycentric (v, w) of the closest point a + v ab + w ac of each triangle to
    each point (paired; (3, M) component arrays; Ericson, Real-Time Collision
    Detection 5.1.5). Triangles must not be degenerate."""
    ap = p - a
    d1 = ab[0] * ap[0] + ab[1] * ap[1] + ab[2] * ap[2]
    d2 = ac[0] * ap[0] + ac[1] * ap[1] + ac[2] * ap[2]
    aa = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]
    cc = ac[0] * ac[0] + ac[1] * ac[1] + ac[2] * ac[2]
    ac_ab = ab[0] * ac[0] + ab[1] * ac[1] + ab[2] * ac[2]
    d3, d4 = d1 - aa, d2 - ac_ab
    d5, d6 = d1 - ac_ab, d2 - cc
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = va + vb + vc
        v, w = vb / s, vc / s                              # inside the face
        e, f = d4 - d3, d5 - d6
        m = (va <= 0) & (e >= 0) & (f >= 0)                # edge bc
        t = np.clip(e / (e + f), 0, 1)
        v, w = np.where(m, 1 - t, v), np.where(m, t, w)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)              # edge ac
        t = np.clip(d2 / (d2 - d6), 0, 1)
        v, w = np.where(m, 0.0, v), np.where(m, t, w)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)              # edge ab
        t = np.clip(d1 / (d1 - d3), 0, 1)
        v, w = np.where(m, t, v), np.where(m, 0.0, w)
    m = (d6 >= 0) & (d5 <= d6)                             # vertex c
    v, w = np.where(m, 0.0, v), np.where(m, 1.0, w)
    m = (d3 >= 0) & (d4 <= d3)                             # vertex b
    v, w = np.where(m, 1.0, v), np.where(m, 0.0, w)
    m = (d1 <= 0) & (d2 <= 0)                              # vertex a
    v, w = np.where(m, 0.0, v), np.where(m, 0.0, w)
    bad = ~(np.isfinite(v) & np.isfinite(w))
    return np.where(bad, 0.0, v), np.where(bad, 0.0, w)


class _Fit:
    """What the radius bounds need of a mesh: its feature edges (cut into pieces
    for nearest-piece queries), the curvature of its smooth normal field, and
    closest-point queries (exact to the faces of the nearest reference points:
    every face's centroid and an area-weighted sample)."""

    def __init__(self, mesh: trimesh.Trimesh, features: MeshFeatures, spacing: float, seed: int,
                 n_samples: int = 20_000):
        self.features, self.spacing = features, spacing
        self.segments = _Segments(features.edge_a, features.edge_b, piece=spacing)
        tri = np.asarray(mesh.triangles, np.float64)
        area = np.asarray(mesh.area_faces, np.float64)
        good = np.flatnonzero(area > 1e-14 * max(float(area.max()), 1e-300))
        self.a = np.ascontiguousarray(tri[:, 0].T)
        self.ab = np.ascontiguousarray((tri[:, 1] - tri[:, 0]).T)
        self.ac = np.ascontiguousarray((tri[:, 2] - tri[:, 0]).T)
        pts, fid = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)
        self.ref_face = np.concatenate([good, fid])
        self.ref_tree = cKDTree(np.concatenate([tri[good].mean(axis=1), pts]))
        # Curvature of the normal field each face interpolates: the largest change of
        # corner normal per length between its corners (0 on a flat or faceted face).
        cn = features.corner_normals
        kappa = np.zeros(len(tri))
        for i, j in ((0, 1), (1, 2), (2, 0)):
            dn = np.linalg.norm(cn[:, i] - cn[:, j], axis=1)
            dp = np.linalg.norm(tri[:, i] - tri[:, j], axis=1)
            kappa = np.maximum(kappa, np.where(dp > 0, dn / np.maximum(dp, 1e-300), 0.0))
        self.face_kappa = kappa
        perimeter = sum(np.linalg.norm(tri[:, i] - tri[:, j], axis=1) for i, j in ((0, 1), (1, 2), (2, 0)))
        self.face_inradius = 2.0 * area / np.maximum(perimeter, 1e-300)
        self.face_normals = np.asarray(mesh.face_normals, np.float64)
        self.vertex_kappa = np.zeros(len(mesh.vertices))
        np.maximum.at(self.vertex_kappa, np.asarray(mesh.faces).reshape(-1), np.repeat(kappa, 3))
        self.vertices = np.asarray(mesh.vertices, np.float64)
        self.mesh, self.bends = mesh, bending_edges(mesh)

    def clips(self, points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clip lines (geometry/clips.py) of disks centred at `points` on `faces`: those
        that lie in their face's plane stop at its nearest bending edges."""
        return face_edge_clips(self.mesh, points, faces, self.plane_weight(faces) >= 1.0, MAX_RADIUS * self.spacing,
                               CLIP_MARGIN * self.spacing, self.bends)

    def feature_distance(self, x: np.ndarray, upper: float = np.inf) -> np.ndarray:
        """Distance to the nearest feature edge (inf where above `upper`)."""
        return self.segments.distance(x, upper)

    def away_from_features(self, points: np.ndarray, faces: np.ndarray, offset: float, mesh):
        """Points moved on the surface to `offset` from the nearest feature edge,
        perpendicular to it, where they are closer (others unchanged), with their faces."""
        dist, foot, along = self.segments.nearest(points, upper=offset)
        move = np.flatnonzero(np.isfinite(dist) & (dist < offset))
        out, out_faces = points.copy(), faces.copy()
        if len(move) == 0:
            return out, out_faces
        face_n = np.asarray(mesh.face_normals, np.float64)[faces[move]]
        inward = _normalise(np.cross(face_n, along[move]))
        centre = np.asarray(mesh.triangles_center, np.float64)[faces[move]]
        side = np.einsum("nd,nd->n", points[move] - foot[move], inward)
        side = np.where(np.abs(side) > 1e-9 * offset, side,
                        np.einsum("nd,nd->n", centre - foot[move], inward))
        inward *= np.where(side < 0, -1.0, 1.0)[:, None]
        q, qf = self.closest(foot[move] + offset * inward)
        out[move], out_faces[move] = q, qf
        return out, out_faces

    def radii(self, points: np.ndarray, faces: np.ndarray, r_max: float, tol: float, sag: float) -> np.ndarray:
        """Per splat (centre on face `faces`), about the largest radius up to r_max
        that stands off the surface by at most `tol` past a feature and `sag` on a
        curved surface: the distance to the nearest feature edge plus tol, and
        sqrt(2 sag / kappa) for the largest normal-field curvature kappa of its face
        and of the mesh vertices the disk reaches (all of them, however fine the mesh)."""
        r = np.full(len(points), float(r_max))
        if len(points) == 0:
            return r
        if self.features.n_features:
            r = np.minimum(r, self.feature_distance(points, upper=r_max) + tol)
        own = self.face_kappa[faces]
        # Curved vertices that can bound a disk at all (their sag bound is below r_max),
        # with every splat within r_max of them.
        curved = np.flatnonzero(self.vertex_kappa > 2.0 * sag / r_max**2)
        pairs = None
        if len(curved):
            near = cKDTree(points).sparse_distance_matrix(
                cKDTree(self.vertices[curved]), r_max, output_type="ndarray")
            pairs = near["i"], self.vertex_kappa[curved][near["j"]], near["v"]

        def sag_bound(reach):  # the sag bound of a disk reaching `reach` (per splat)
            kappa = own.copy()
            if pairs is not None:
                i, vk, dist = pairs
                sel = dist <= reach[i]
                np.maximum.at(kappa, i[sel], vk[sel])
            with np.errstate(divide="ignore"):
                return np.sqrt(2.0 * sag / kappa)

        # The bound falls as the reach grows: the bound for reach r_max is safe, and
        # so is the bound for that smaller reach wherever it is no larger than its own.
        safe = np.minimum(r, sag_bound(r))
        wider = np.minimum(r, sag_bound(safe))
        ok = wider <= sag_bound(wider)
        r = np.where(ok, np.maximum(safe, wider), safe)
        # A floor: where features crowd (corners, a crease-ridden coarse part) a few
        # disks that overhang a little beat a swarm of tiny ones.
        return np.maximum(r, min(MIN_RADIUS * self.spacing, r_max))

    def closest(self, x: np.ndarray, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Closest points on the mesh and their faces."""
        k = min(k, self.ref_tree.n)
        _, idx = self.ref_tree.query(x, k=k, workers=-1)
        cand = self.ref_face[idx.reshape(len(x), k)]
        f = cand.reshape(-1)
        p = np.repeat(x, k, axis=0).T
        a, ab, ac = self.a[:, f], self.ab[:, f], self.ac[:, f]
        v, w = _closest_barycentric(p, a, ab, ac)
        q = a + v * ab + w * ac
        d2 = ((q - p) ** 2).sum(axis=0).reshape(len(x), k)
        sel = np.arange(len(x)) * k + np.argmin(d2, axis=1)
        return q[:, sel].T, f[sel]

    def disk_normals(self, faces: np.ndarray, smooth: np.ndarray) -> np.ndarray:
        """The planes of disks on `faces` whose shading normals are `smooth`. A disk on a
        face that is large against the spacing lies in the face's own plane: the smooth
        normal, leaning up to half the angle to the next face on a coarse mesh, would
        tilt it off the face, which leaves slivers for oblique rays and loses the
        outline where the face still faces the camera but the smooth normal does not.
        On faces small against the spacing the smooth normal is the better plane (the
        disk spans several faces); between, a blend (FACET_PLANE)."""
        w = self.plane_weight(faces)[:, None]
        return _normalise((1.0 - w) * smooth + w * self.face_normals[faces])

    def plane_weight(self, faces: np.ndarray) -> np.ndarray:
        """How far disks on `faces` take the face's plane (0: the smooth normal's, 1: the face's)."""
        lo, hi = FACET_PLANE
        return np.clip((self.face_inradius[faces] / self.spacing - lo) / (hi - lo), 0.0, 1.0)


class _Segments:
    """Distances to a union of segments, exact to the k nearest pieces (the segments
    cut into pieces no longer than `piece`, so that the nearest piece is among the
    pieces with the nearest midpoints)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, piece: float, k: int = 6):
        if len(a):  # a crease is listed once per face: keep one copy
            diff = a - b
            a_first = diff[np.arange(len(a)), np.argmax(diff != 0, axis=1)] < 0  # a before b, lexicographically
            lo, hi = np.where(a_first[:, None], a, b), np.where(a_first[:, None], b, a)
            _, first = np.unique(np.c_[lo, hi], axis=0, return_index=True)
            a, b = a[np.sort(first)], b[np.sort(first)]
        n_cut = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / piece)).astype(np.int64)
        seg = np.repeat(np.arange(len(a)), n_cut)
        j = np.arange(len(seg)) - np.repeat(np.cumsum(n_cut) - n_cut, n_cut)
        self.pa = a[seg] + (j / n_cut[seg])[:, None] * (b - a)[seg]
        self.pb = a[seg] + ((j + 1) / n_cut[seg])[:, None] * (b - a)[seg]
        self.piece, self.k = piece, min(k, len(seg))
        self.tree = cKDTree(0.5 * (self.pa + self.pb)) if len(seg) else None

    def distance(self, x: np.ndarray, upper: float = np.inf) -> np.ndarray:
        """Distance of each point to the segments; inf where it is above `upper`."""
        return self.nearest(x, upper)[0]

    def nearest(self, x: np.ndarray, upper: float = np.inf):
        """Distance of each point to the segments (inf where above `upper`), the
        nearest point on them and the unit direction of that segment."""
        dist = np.full(len(x), np.inf)
        foot, along = np.zeros((len(x), 3)), np.zeros((len(x), 3))
        if self.tree is None or len(x) == 0:
            return dist, foot, along
        _, idx = self.tree.query(x, k=self.k, distance_upper_bound=upper + 0.5 * self.piece, workers=-1)
        idx = idx.reshape(len(x), self.k)
        near = np.flatnonzero(idx[:, 0] < self.tree.n)
        idx = idx[near]
        idx = np.where(idx < self.tree.n, idx, idx[:, :1])  # missing neighbours: repeat the nearest
        pa, d = self.pa[idx], self.pb[idx] - self.pa[idx]
        xn = x[near]
        t = np.clip(np.einsum("nkd,nkd->nk", xn[:, None, :] - pa, d)
                    / np.maximum(np.einsum("nkd,nkd->nk", d, d), 1e-300), 0.0, 1.0)
        q = pa + t[..., None] * d
        off = q - xn[:, None, :]
        r2 = np.einsum("nkd,nkd->nk", off, off)
        best = np.argmin(r2, axis=1)
        rows = np.arange(len(near))
        r = np.sqrt(r2[rows, best])
        inside = r <= upper
        dist[near] = np.where(inside, r, np.inf)
        foot[near], along[near] = q[rows, best], _normalise(d[rows, best])
        return dist, foot, along


# Face inradius, in spacings, from which a disk starts to take its face's plane and at
# which it lies in it (_Fit.disk_normals). From 0.5 the shared bunny at 8000 splats
# (faces about one spacing in) lost silhouette IoU (0.990 -> 0.989: face planes overhang
# its outline); an 80-face icosphere's faces are 2.8 spacings in at 2000.
FACET_PLANE = (1.0, 2.0)


@dataclasses.dataclass
class _SplatSet:
    """Growing host arrays of splats while they are sized (float64)."""
    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    t1: np.ndarray
    t2: np.ndarray
    radii: np.ndarray
    limit: np.ndarray   # largest radius each may grow to
    clip_normals: np.ndarray | None = None  # (N, CLIP_LINES, 3) and (N, CLIP_LINES): each disk's clip lines (clips.py)
    clip_offsets: np.ndarray | None = None

    def __post_init__(self):
        if self.clip_normals is None:
            self.clip_normals, self.clip_offsets = no_clips(len(self.positions))

    @property
    def plane_normals(self) -> np.ndarray:
        """The disks' planes (normals: the shading normals; see _Fit.disk_normals)."""
        return _normalise(np.cross(self.t1, self.t2))

    def append(self, **arrays) -> None:
        for name, value in arrays.items():
            setattr(self, name, np.concatenate([getattr(self, name), value]))
