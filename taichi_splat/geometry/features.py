"""Feature detection: crease and border edges of a mesh (sharper than CREASE_ANGLE), the lines the sampler
keeps splats from overhanging.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from .splats import _normalise


# Crease rule (METHOD.md 2.2): an edge is a crease when the normals of its two faces
# differ by more than this; vertex normals are averaged over smooth fans only.
CREASE_ANGLE = 60.0  # degrees


@dataclasses.dataclass
class MeshFeatures:
    """Per mesh: the normal at every face corner (the angle-weighted mean of the face
    normals of the corner's smooth fan: the faces around the vertex reached without
    crossing a crease, a border or a non-manifold edge), and the feature half-edges
    (the face edges that are not shared smoothly with a neighbour: creases, borders,
    non-manifold edges), each with its face, end points and the unit direction in
    the face's plane pointing into the face."""
    corner_normals: np.ndarray  # (F, 3, 3)
    edge_face: np.ndarray       # (E,) int
    edge_a: np.ndarray          # (E, 3)
    edge_b: np.ndarray          # (E, 3)
    edge_inward: np.ndarray     # (E, 3)
    crease_angle: float = CREASE_ANGLE

    @property
    def n_features(self) -> int:
        return len(self.edge_face)


def face_adjacency(mesh: trimesh.Trimesh):
    """(merged, pairs, edges, angles): the mesh with coincident vertices merged (seams a
    file split are not edges; faces keep their order), the pairs of faces sharing an
    edge, that edge's two vertices, and the angle between the pair's normals (pi where
    undefined)."""
    merged = mesh.copy()
    merged.merge_vertices(merge_tex=True, merge_norm=True)
    if len(merged.faces) != len(mesh.faces):
        merged = mesh
    pairs = np.asarray(merged.face_adjacency, np.int64).reshape(-1, 2)
    edges = np.asarray(merged.face_adjacency_edges, np.int64).reshape(-1, 2)
    angles = np.nan_to_num(np.asarray(merged.face_adjacency_angles, np.float64), nan=np.pi)
    return merged, pairs, edges, angles


def face_corner(faces: np.ndarray, f: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Local corner (0..2) of vertex v in face f (paired arrays)."""
    return np.argmax(faces[f] == v[:, None], axis=1)


def edge_slot(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Local index k of the face edge between corners ca and cb: edge k joins corners k and k + 1."""
    return np.where((ca + 1) % 3 == cb, ca, cb)


def mesh_features(mesh: trimesh.Trimesh, crease_angle: float = CREASE_ANGLE) -> MeshFeatures:
    """Creases from the edge dihedral angles, smooth-fan corner normals, feature half-edges.

    Coincident vertices are merged first (seams a file split are not creases); faces
    keep their order. Faces of zero area never make a crease (their normal is undefined)."""
    merged, pairs, edges, angles = face_adjacency(mesh)
    faces = np.asarray(merged.faces)
    n_faces = len(faces)
    face_n = np.asarray(mesh.face_normals, np.float64)
    area = np.asarray(mesh.area_faces, np.float64)
    degenerate = ~(area > 1e-14 * max(float(area.max()), 1e-300)) | ~(np.linalg.norm(face_n, axis=1) > 0.5)
    smooth = (angles <= np.radians(crease_angle)) | degenerate[pairs[:, 0]] | degenerate[pairs[:, 1]]
    pairs, edges = pairs[smooth], edges[smooth]
    local = [(pairs[:, s], face_corner(faces, pairs[:, s], edges[:, 0]), face_corner(faces, pairs[:, s], edges[:, 1]))
             for s in (0, 1)]
    # Corners joined across smooth edges form the fans.
    rows = np.concatenate([3 * local[0][0] + local[0][1], 3 * local[0][0] + local[0][2]])
    cols = np.concatenate([3 * local[1][0] + local[1][1], 3 * local[1][0] + local[1][2]])
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(3 * n_faces, 3 * n_faces))
    n_fans, fan = connected_components(graph, directed=False)
    weight = np.nan_to_num(np.asarray(merged.face_angles, np.float64)).reshape(-1)
    contrib = np.repeat(face_n, 3, axis=0) * weight[:, None]
    sums = np.stack([np.bincount(fan, contrib[:, d], minlength=n_fans) for d in range(3)], axis=1)
    corner_n = sums[fan]
    norm = np.linalg.norm(corner_n, axis=1, keepdims=True)
    fallback = np.repeat(face_n, 3, axis=0)
    corner_n = np.where(norm > 1e-12, corner_n / np.maximum(norm, 1e-300), fallback).reshape(n_faces, 3, 3)
    # Feature half-edges: face edge k joins corners k and k + 1.
    smooth_edge = np.zeros(3 * n_faces, bool)
    for f, ca, cb in local:
        smooth_edge[3 * f + edge_slot(ca, cb)] = True
    feature = np.flatnonzero(~smooth_edge & ~np.repeat(degenerate, 3))
    f, k = feature // 3, feature % 3
    verts = np.asarray(mesh.vertices, np.float64)
    a, b, c = verts[mesh.faces[f, k]], verts[mesh.faces[f, (k + 1) % 3]], verts[mesh.faces[f, (k + 2) % 3]]
    keep = np.linalg.norm(b - a, axis=1) > 0
    f, a, b, c = f[keep], a[keep], b[keep], c[keep]
    inward = _normalise(np.cross(face_n[f], b - a))
    inward *= np.where(np.einsum("nd,nd->n", inward, c - a) < 0, -1.0, 1.0)[:, None]
    return MeshFeatures(corner_n, f, a, b, inward, float(crease_angle))
