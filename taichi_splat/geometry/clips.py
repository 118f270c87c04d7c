"""Clip lines: a disk that lies in its face's plane (a coarse mesh: _Fit.disk_normals) stops at the
nearest edge where the surface bends, instead of reaching past it in the face's plane (issue #23).

Past such an edge the face's plane leaves the surface, so the part of a disk beyond it stands off
the mesh: on the outline it is a ring of pixels outside the silhouette (an 80-face icosphere at
2000 splats: silhouette IoU 0.977). The next face's own disks cover the other side up to the same
edge, and the coverage loop (geometry/coverage.py) tests the clipped disks, so cutting the disk
there leaves no gap.

A clip is the half-plane (x - c) . m <= d of the disk's plane: m the edge's outward normal in the
face's plane, d its distance from the centre plus CLIP_MARGIN. A disk has up to CLIP_LINES of them
(its face's nearest bending edges within reach: near a corner, two). The renderer keeps the
points c + s u + t v (u, v the radius-scaled axes) with s a + t b <= e for each, where
(a, b, e) = (t1 . m, t2 . m, d / r) (Splats.disk_clips): those coordinates deform with the disk,
so the clip follows the simulation.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .features import edge_slot, face_adjacency, face_corner
from .splats import _normalise

# Edges whose faces bend by less than this clip nothing (a quad's diagonal, a flat patch).
CLIP_ANGLE = 2.0      # degrees
# Past its edge a clipped disk still reaches this x spacing: float rounding must not open a
# crack between the two faces' disks, and this is far below a pixel at any sensible size.
CLIP_MARGIN = 0.02
# Clip lines per disk: a disk near a corner of its face reaches past two of its edges (an 80-face
# icosphere at 2000 splats: 15 % of the disks); the third edge is a spacing or more away.
CLIP_LINES = 2
NO_CLIP = (0.0, 0.0, 2.0)  # a clip line (a, b, e) in disk coordinates outside every unit disk


def no_clips(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(m, d) of n disks that are not clipped, (n, CLIP_LINES, 3) and (n, CLIP_LINES): m = 0, d = inf."""
    return np.zeros((n, CLIP_LINES, 3)), np.full((n, CLIP_LINES), np.inf)


def bending_edges(mesh: trimesh.Trimesh, angle: float = CLIP_ANGLE) -> np.ndarray:
    """(F, 3) bool: face edge k (corners k, k + 1) is a border, non-manifold, or
    bends by more than `angle` degrees to the neighbouring face (vertices merged)."""
    merged, pairs, edges, angles = face_adjacency(mesh)
    faces = np.asarray(merged.faces)
    flat = angles <= np.radians(angle)
    bends = np.ones((len(faces), 3), bool)  # borders and non-manifold edges have no smooth pair
    for side in (0, 1):
        f = pairs[flat, side]
        bends[f, edge_slot(face_corner(faces, f, edges[flat, 0]), face_corner(faces, f, edges[flat, 1]))] = False
    return bends


def face_edge_clips(mesh: trimesh.Trimesh, points: np.ndarray, faces: np.ndarray, in_face_plane: np.ndarray,
                    reach: float, margin: float, bends: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per splat (centre `points` on `faces`): the clips (m, d) at the CLIP_LINES nearest
    bending edges of its face (bending_edges; nearest first), for the disks
    `in_face_plane`, each edge within `reach` of the centre; the rest are no clip
    (m = 0, d = inf). d includes `margin`."""
    m, d = no_clips(len(points))
    sel = np.flatnonzero(in_face_plane)
    if len(sel) == 0:
        return m, d
    if bends is None:
        bends = bending_edges(mesh)
    tri = np.asarray(mesh.triangles, np.float64)[faces[sel]]            # (S, 3, 3)
    normal = np.asarray(mesh.face_normals, np.float64)[faces[sel]]
    p = np.asarray(points, np.float64)[sel]
    dist, out = np.full((len(sel), 3), np.inf), np.zeros((len(sel), 3, 3))
    for k in range(3):
        a, b, c = tri[:, k], tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]
        o = _normalise(np.cross(b - a, normal))
        o *= np.where(np.einsum("nd,nd->n", c - a, o) > 0, -1.0, 1.0)[:, None]  # away from the third corner
        use = bends[faces[sel], k] & (np.linalg.norm(b - a, axis=1) > 0)
        dist[:, k] = np.where(use, np.einsum("nd,nd->n", a - p, o), np.inf)
        out[:, k] = o
    order = np.argsort(dist, axis=1, kind="stable")[:, :CLIP_LINES]
    near_d = np.take_along_axis(dist, order, axis=1)
    near_m = np.take_along_axis(out, order[..., None], axis=1)
    clipped = near_d < reach
    rows, line = np.nonzero(clipped)
    m[sel[rows], line] = near_m[rows, line]
    d[sel[rows], line] = np.maximum(near_d[rows, line], 0.0) + margin
    return m, d


def clip_keeps(offsets: np.ndarray, m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Whether points at `offsets` (..., 3) from their disks' centres lie on the kept
    side of all the disks' clips (m (..., L, 3), d (..., L), broadcast against offsets'
    leading axes)."""
    return np.all(np.einsum("...d,...ld->...l", offsets, m) <= d, axis=-1)


def world_clips(axis_u: np.ndarray, axis_v: np.ndarray, disk_clips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The clips (m, d) in world terms of disks with axes u, v (radius-scaled, perhaps
    deformed) and clips (a, b, e) in their own coordinates (Splats.disk_clips): with the
    dual basis (du, dv) of (u, v), s = du . x and t = dv . x, so s a + t b <= e is
    x . (a du + b dv) <= e. Unclipped disks (a = b = 0) get m = 0, d = inf."""
    u, v = np.asarray(axis_u, np.float64), np.asarray(axis_v, np.float64)
    a, b, e = (np.asarray(disk_clips, np.float64)[..., k] for k in range(3))   # (N, L)
    uu, vv, uv = (np.einsum("nd,nd->n", x, y) for x, y in ((u, u), (v, v), (u, v)))
    det = np.maximum(uu * vv - uv * uv, 1e-300)
    du = (vv[:, None] * u - uv[:, None] * v) / det[:, None]
    dv = (uu[:, None] * v - uv[:, None] * u) / det[:, None]
    raw = a[..., None] * du[:, None] + b[..., None] * dv[:, None]             # (N, L, 3)
    norm = np.linalg.norm(raw, axis=-1)
    m, d = no_clips(len(u))
    clipped = norm > 0
    m[clipped] = raw[clipped] / norm[clipped][:, None]
    d[clipped] = e[clipped] / norm[clipped]
    return m, d
