"""Geometry stage: meshes in, splats out (METHOD.md section 2).

Host-side setup only (numpy, float64): load or build a triangle mesh, sample
blue-noise splat centres on it, give each a normal and tangent frame, and grow
the radii until the surface is covered hole-free.
"""
from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .errors import InputError

SHAPES = ("sphere", "box", "torus", "capsule", "blob")
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")

# Checked before anything is allocated: past these a request is refused.
MAX_SPLATS = 4_000_000
MAX_MESH_FACES = 5_000_000


# --------------------------------------------------------------------------- meshes
def make_shape(name: str, size: float = 1.0, seed: int = 0, subdivisions: int = 5) -> trimesh.Trimesh:
    """A procedural shape centred at the origin; `size` is its radius/half-extent."""
    if not (np.isfinite(size) and size > 0):
        raise InputError(f"shape {name!r}: size must be a positive finite number, got {size!r}")
    if name == "sphere":
        return trimesh.creation.icosphere(subdivisions=subdivisions, radius=size)
    if name == "box":
        return trimesh.creation.box(extents=(2 * size, 2 * size, 2 * size))
    if name == "torus":
        return trimesh.creation.torus(major_radius=size, minor_radius=0.4 * size,
                                      major_sections=96, minor_sections=48)
    if name == "capsule":
        # trimesh's capsule axis is z; lie it along x so it rests on the ground (y up).
        mesh = trimesh.creation.capsule(height=2 * size, radius=0.5 * size, count=[48, 48])
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        return mesh
    if name == "blob":
        return _organ_blob(size, seed, subdivisions)
    raise InputError(f"shape: unknown shape {name!r}; allowed: {', '.join(SHAPES)}")


def _organ_blob(size: float, seed: int, subdivisions: int) -> trimesh.Trimesh:
    """An organ-like smooth blob: an ellipsoid with seeded low-frequency bumps."""
    rng = np.random.default_rng(seed)
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    unit = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    bump = np.zeros(len(unit))
    for _ in range(6):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        freq = rng.uniform(1.0, 2.5)
        bump += rng.uniform(0.04, 0.09) * np.sin(freq * np.pi * unit @ direction + rng.uniform(0, 2 * np.pi))
    axes = np.array([1.3, 0.7, 0.9]) * size
    mesh.vertices = unit * (1.0 + bump)[:, None] * axes
    return mesh


def load_mesh(source: str | os.PathLike, *, size: float = 1.0, seed: int = 0) -> tuple[trimesh.Trimesh, str]:
    """A mesh from a file trimesh reads, or a procedural shape by name.

    Returns the mesh and a label naming where it came from (for messages).
    Refuses empty, non-finite and degenerate meshes; warns on open ones.
    """
    text = str(source)
    if text in SHAPES:
        mesh = make_shape(text, size=size, seed=seed)
        label = f"shape:{text}"
    else:
        path = Path(text)
        if not path.exists():
            raise InputError(
                f"{text}: no such mesh file, and not a built-in shape ({', '.join(SHAPES)})")
        if path.suffix.lower() not in MESH_SUFFIXES:
            raise InputError(f"{text}: unsupported mesh format {path.suffix!r}; "
                             f"allowed: {', '.join(MESH_SUFFIXES)}")
        if not path.is_file():
            raise InputError(f"{text}: not a regular file")
        if path.stat().st_size == 0:
            raise InputError(f"{text}: mesh file is empty (0 bytes)")
        fmt = path.suffix.lower().lstrip(".").upper()
        if fmt == "STL":
            problem = stl_problem(path)
            if problem:
                raise InputError(f"{text}: not a readable STL file: {problem}")
        try:
            loaded = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many kinds on a broken file
            raise InputError(f"{text}: cannot read mesh: not a readable {fmt} file ({exc})") from None
        if not isinstance(loaded, trimesh.Trimesh):
            raise InputError(f"{text}: file holds no triangle mesh")
        if len(loaded.faces) == 0 and len(loaded.vertices) == 0 and fmt != "STL":  # (an STL that passed
            # the check and has 0 facets is an empty mesh, as is a file with vertices but no faces)
            raise InputError(f"{text}: mesh is empty (no faces): the file holds no triangles or is not a readable "
                             f"{fmt} file")
        mesh = _welded(loaded, stl=path.suffix.lower() == ".stl")
        label = text
    validate_mesh(mesh, label)
    return mesh, label


def stl_problem(path: Path) -> str | None:
    """Why a file is neither binary nor ASCII STL (None when it looks like one).
    Binary STL: an 80-byte header, a uint32 triangle count n, then 50 bytes per
    triangle (size 84 + 50 n); ASCII STL: text starting with 'solid' holding
    'facet' ... 'endsolid'."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
    if size >= 84 and size == 84 + 50 * int(np.frombuffer(head[80:84], "<u4")[0]):
        return None
    start = head.lstrip()[:5].lower()
    if start == b"solid":
        tail = path.read_bytes()[-4096:] if size > 4096 else path.read_bytes()
        if b"endsolid" in tail.lower():
            return None
        return "it starts like ASCII STL ('solid') but has no 'endsolid' line (cut short?)"
    if size >= 84:
        n = int(np.frombuffer(head[80:84], "<u4")[0])
        return (f"as binary STL its header says {n} triangles, which needs {84 + 50 * n} bytes, "
                f"but the file has {size}; and it is not ASCII STL (text starting with 'solid')")
    return f"{size} bytes, too short for binary STL (84 bytes at least), and not ASCII STL (text starting with 'solid')"


def _welded(mesh: trimesh.Trimesh, stl: bool) -> trimesh.Trimesh:
    """Merge coincident vertices where the file split them (STL triangle soup,
    seams): positions, units and faces are untouched, but the mesh becomes
    watertight when it is, and vertex normals smooth across the seams."""
    if len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        return mesh  # validate_mesh reports these
    if not stl and mesh.is_watertight:
        return mesh  # keep the file's own vertex normals
    welded = mesh.copy()
    welded.merge_vertices(merge_tex=True, merge_norm=True)
    return welded if stl or welded.is_watertight else mesh


def validate_mesh(mesh: trimesh.Trimesh, label: str) -> None:
    """Raise InputError naming `label` when the mesh cannot carry splats."""
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{label}: mesh is empty (no faces)")
    if len(mesh.faces) > MAX_MESH_FACES:
        raise InputError(f"{label}: mesh has {len(mesh.faces)} faces, above the limit of {MAX_MESH_FACES}")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{label}: mesh has non-finite vertex coordinates (NaN or inf)")
    if mesh.faces.max() >= len(mesh.vertices) or mesh.faces.min() < 0:
        raise InputError(f"{label}: mesh faces index missing vertices")
    area = float(mesh.area)
    extent = float(np.max(mesh.bounds[1] - mesh.bounds[0]))
    if not np.isfinite(area) or area <= 1e-12 * max(extent, 1e-30) ** 2 or extent <= 0:
        raise InputError(f"{label}: mesh is degenerate (surface area {area:g})")
    if not mesh.is_watertight:
        warnings.warn(f"{label}: mesh is not watertight; it is simulated as an open shell", stacklevel=3)


def describe_mesh(mesh: trimesh.Trimesh) -> dict:
    lo, hi = mesh.bounds
    return {"faces": int(len(mesh.faces)), "area": float(mesh.area),
            "bounds_min": lo.tolist(), "bounds_max": hi.tolist(),
            "watertight": bool(mesh.is_watertight)}


# --------------------------------------------------------------------------- splats
@dataclasses.dataclass
class Splats:
    """Host copy of a set of oriented disks (or ellipses, via scaled tangent axes)."""
    positions: np.ndarray            # (N, 3) float32
    normals: np.ndarray              # (N, 3) unit
    tangent_u: np.ndarray            # (N, 3) unit, first tangent axis t1
    tangent_v: np.ndarray            # (N, 3) unit, t2 = n x t1
    radii: np.ndarray                # (N,)
    colors: np.ndarray | None = None  # (N, 3) in [0, 1]
    cluster_ids: np.ndarray | None = None  # (N,) int32, own cluster
    spacing: float = 0.0             # target spacing d they were sampled at
    coverage: float = float("nan")   # covered fraction measured when sized
    components: np.ndarray | None = None  # (N,) int32, connected part of the mesh (0..C-1); None: one part
    # Interior samples of a closed surface (elastic.py: they give the solid its body; never drawn).
    interior: np.ndarray | None = None    # (M, 3) float32 positions, or None: a shell
    volume: float = 0.0                   # enclosed volume (0: open surface or unknown)
    interior_spacing: float = 0.0         # grid step of the interior samples
    depth: float = 0.0                    # how deep the volume reaches under the surface (with_interior)

    def __post_init__(self):
        n = len(self.positions)
        for name in ("positions", "normals", "tangent_u", "tangent_v"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float32)
            if arr.shape != (n, 3):
                raise InputError(f"splats: {name} must have shape ({n}, 3), got {arr.shape}")
            setattr(self, name, arr)
        self.radii = np.ascontiguousarray(self.radii, dtype=np.float32).reshape(n)
        if self.colors is not None:
            self.colors = np.ascontiguousarray(self.colors, dtype=np.float32).reshape(n, 3)
        if self.cluster_ids is not None:
            self.cluster_ids = np.ascontiguousarray(self.cluster_ids, dtype=np.int32).reshape(n)
        if self.components is not None:
            self.components = np.ascontiguousarray(self.components, dtype=np.int32).reshape(n)
        if self.interior is not None:
            self.interior = np.ascontiguousarray(self.interior, dtype=np.float32).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def nbytes(self) -> int:
        """Bytes of the per-splat arrays (what a Taichi field copy of them costs)."""
        total = sum(getattr(self, k).nbytes for k in ("positions", "normals", "tangent_u", "tangent_v", "radii"))
        total += 0 if self.colors is None else self.colors.nbytes
        total += 0 if self.cluster_ids is None else self.cluster_ids.nbytes
        return int(total)

    @classmethod
    def from_arrays(cls, positions, normals, radii, **kw) -> "Splats":
        """Splats from centres, normals and radii; tangent frames are derived."""
        normals = _normalise(np.asarray(normals, dtype=np.float64))
        t1, t2 = tangent_frames(normals)
        return cls(np.asarray(positions), normals, t1, t2, np.asarray(radii), **kw)

    def to_fields(self) -> "SplatFields":
        """The splats as Taichi fields (see SplatFields)."""
        return SplatFields.from_splats(self)

    def transformed(self, matrix: np.ndarray) -> "Splats":
        """A copy moved by a 4x4 similarity transform (rotation, uniform scale, translation)."""
        m = np.asarray(matrix, dtype=np.float64)
        lin = m[:3, :3]
        scale = float(np.cbrt(abs(np.linalg.det(lin))))
        rot = lin / scale
        return dataclasses.replace(
            self,
            positions=self.positions @ lin.T + m[:3, 3],
            normals=self.normals @ rot.T, tangent_u=self.tangent_u @ rot.T, tangent_v=self.tangent_v @ rot.T,
            radii=self.radii * scale, spacing=self.spacing * scale, volume=self.volume * scale ** 3,
            interior_spacing=self.interior_spacing * scale, depth=self.depth * scale,
            interior=None if self.interior is None else self.interior @ lin.T + m[:3, 3])


class SplatFields:
    """Splats as Taichi fields (float32 vectors; cluster ids int32, -1 when unset).

    `from_splats` / `to_splats` round-trip a Splats exactly (float32 values).
    """

    def __init__(self, n: int):
        import taichi as ti

        from . import runtime
        runtime.ensure_init()
        if not (isinstance(n, (int, np.integer)) and 1 <= n <= MAX_SPLATS):
            raise InputError(f"splats: field count must be in [1, {MAX_SPLATS}], got {n!r}")
        self.n = int(n)
        vec = lambda: ti.Vector.field(3, ti.f32, shape=self.n)  # noqa: E731
        self.positions, self.normals, self.tangent_u, self.tangent_v, self.colors = (vec() for _ in range(5))
        self.radii = ti.field(ti.f32, shape=self.n)
        self.cluster_ids = ti.field(ti.i32, shape=self.n)
        self.has_colors = False
        self.has_clusters = False
        self.spacing = 0.0
        self.coverage = float("nan")

    def __len__(self) -> int:
        return self.n

    @classmethod
    def from_splats(cls, splats: "Splats") -> "SplatFields":
        out = cls(len(splats))
        out.load(splats)
        return out

    def load(self, splats: "Splats") -> None:
        """Copy host splats into these fields (same count)."""
        if len(splats) != self.n:
            raise InputError(f"splats: {len(splats)} splats do not fit fields of {self.n}")
        for name in ("positions", "normals", "tangent_u", "tangent_v", "radii"):
            getattr(self, name).from_numpy(getattr(splats, name))
        self.has_colors = splats.colors is not None
        self.colors.from_numpy(splats.colors if self.has_colors else np.zeros((self.n, 3), np.float32))
        self.has_clusters = splats.cluster_ids is not None
        self.cluster_ids.from_numpy(splats.cluster_ids if self.has_clusters else np.full(self.n, -1, np.int32))
        self.spacing, self.coverage = splats.spacing, splats.coverage

    def to_splats(self) -> "Splats":
        return Splats(self.positions.to_numpy(), self.normals.to_numpy(), self.tangent_u.to_numpy(),
                      self.tangent_v.to_numpy(), self.radii.to_numpy(),
                      colors=self.colors.to_numpy() if self.has_colors else None,
                      cluster_ids=self.cluster_ids.to_numpy() if self.has_clusters else None,
                      spacing=self.spacing, coverage=self.coverage)


def _normalise(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-30)


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal, continuous away from the pole (y) axis."""
    helper = np.where(np.abs(normals[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    t1 = _normalise(np.cross(helper, normals))
    t2 = np.cross(normals, t1)
    return t1, t2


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


def mesh_features(mesh: trimesh.Trimesh, crease_angle: float = CREASE_ANGLE) -> MeshFeatures:
    """Creases from the edge dihedral angles, smooth-fan corner normals, feature half-edges.

    Coincident vertices are merged first (seams a file split are not creases); faces
    keep their order. Faces of zero area never make a crease (their normal is undefined)."""
    merged = mesh.copy()
    merged.merge_vertices(merge_tex=True, merge_norm=True)
    if len(merged.faces) != len(mesh.faces):
        merged = mesh
    faces = np.asarray(merged.faces)
    n_faces = len(faces)
    face_n = np.asarray(mesh.face_normals, np.float64)
    area = np.asarray(mesh.area_faces, np.float64)
    degenerate = ~(area > 1e-14 * max(float(area.max()), 1e-300)) | ~(np.linalg.norm(face_n, axis=1) > 0.5)
    pairs = np.asarray(merged.face_adjacency, np.int64).reshape(-1, 2)
    edges = np.asarray(merged.face_adjacency_edges, np.int64).reshape(-1, 2)
    angles = np.nan_to_num(np.asarray(merged.face_adjacency_angles, np.float64), nan=np.pi)
    smooth = (angles <= np.radians(crease_angle)) | degenerate[pairs[:, 0]] | degenerate[pairs[:, 1]]
    pairs, edges = pairs[smooth], edges[smooth]

    def corner(f, v):  # local corner (0..2) of vertex v in face f
        return np.argmax(faces[f] == v[:, None], axis=1)

    local = [(pairs[:, s], corner(pairs[:, s], edges[:, 0]), corner(pairs[:, s], edges[:, 1])) for s in (0, 1)]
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
        k = np.where((ca + 1) % 3 == cb, ca, cb)
        smooth_edge[3 * f + k] = True
    feature = np.flatnonzero(~smooth_edge & ~np.repeat(degenerate, 3))
    f, k = feature // 3, feature % 3
    verts = np.asarray(mesh.vertices, np.float64)
    a, b, c = verts[mesh.faces[f, k]], verts[mesh.faces[f, (k + 1) % 3]], verts[mesh.faces[f, (k + 2) % 3]]
    keep = np.linalg.norm(b - a, axis=1) > 0
    f, a, b, c = f[keep], a[keep], b[keep], c[keep]
    inward = _normalise(np.cross(face_n[f], b - a))
    inward *= np.where(np.einsum("nd,nd->n", inward, c - a) < 0, -1.0, 1.0)[:, None]
    return MeshFeatures(corner_n, f, a, b, inward, float(crease_angle))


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


def face_components(mesh: trimesh.Trimesh) -> np.ndarray:
    """Connected part of every face (faces sharing an edge, after merging coincident
    vertices, so seams split by the file do not count as cuts)."""
    merged = mesh.copy()
    merged.merge_vertices(merge_tex=True, merge_norm=True)
    return trimesh.graph.connected_component_labels(merged.face_adjacency, node_count=len(merged.faces))


TOUCH_GAP = 0.5  # of the spacing: mesh parts nearer than this to each other are one piece


def join_touching_parts(parts: np.ndarray, positions: np.ndarray, normals: np.ndarray, radii: np.ndarray,
                        mesh: trimesh.Trimesh, face_part: np.ndarray, gap: float) -> np.ndarray:
    """Part labels of the splats with the parts that touch or overlap merged: parts
    P and Q join when a point of P (a splat centre or a vertex of its faces) lies
    within `gap` of a disk of Q (the disk, not its centre: a part parallel to Q at
    a spacing's distance stays apart). Splat disks cover Q hole-free, so a part
    lying on Q's surface, or crossing it, is found however small it is."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    n_parts = int(max(parts.max(), face_part.max())) + 1
    vertex_part = np.full(len(mesh.vertices), -1)
    vertex_part[mesh.faces.reshape(-1)] = np.repeat(face_part, 3)
    used = vertex_part >= 0
    probes = np.concatenate([positions, np.asarray(mesh.vertices, np.float64)[used]])
    probe_part = np.concatenate([parts, vertex_part[used]])
    reach = float(radii.max()) + gap
    pairs = cKDTree(probes).sparse_distance_matrix(cKDTree(positions), reach, output_type="ndarray")
    i, j = pairs["i"], pairs["j"]
    other = probe_part[i] != parts[j]
    i, j = i[other], j[other]
    d = probes[i] - positions[j]
    along = np.einsum("md,md->m", d, normals[j])
    across = np.sqrt(np.maximum(np.einsum("md,md->m", d, d) - along ** 2, 0.0))
    near = along ** 2 + np.maximum(across - radii[j], 0.0) ** 2 <= gap ** 2
    a, b = probe_part[i[near]], parts[j[near]]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n_parts, n_parts))
    _, label = connected_components(graph, directed=False)
    return label[parts].astype(np.int32)


def spacing_for_count(area: float, count: int) -> float:
    """Spacing at which saturated dart throwing gives about `count` samples."""
    return float(np.sqrt(0.565 * area / count))  # measured for oversample 6 on smooth shapes


# --------------------------------------------------------------------------- fitting disks to the mesh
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
        self.vertex_kappa = np.zeros(len(mesh.vertices))
        np.maximum.at(self.vertex_kappa, np.asarray(mesh.faces).reshape(-1), np.repeat(kappa, 3))
        self.vertices = np.asarray(mesh.vertices, np.float64)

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
    t1, t2 = tangent_frames(normals)
    k = min(knn, len(points) - 1)
    m = min(max(k, _CELL_NEIGHBOURS), len(points) - 1)
    dist, idx = cKDTree(points).query(points, k=m + 1, workers=-1)
    radii = kappa * dist[:, k]
    # Start no smaller than each splat's local Voronoi cell needs (a planar
    # covering bound), so that the sampled coverage loop below has little left to do.
    radii = np.maximum(radii, cell_radii(points, normals, t1, t2, idx[:, 1:], radii))
    bounds = dict(spacing=spacing, tol=overhang * spacing, sag=_SAG_FACTOR * overhang * spacing)
    limit = fit.radii(points, faces, MAX_RADIUS * spacing, bounds["tol"], bounds["sag"])
    state = _SplatSet(points, faces, normals, t1, t2, np.minimum(radii, limit), limit)
    # Growth overshoots a little (within the bounds): fewer rounds.
    measured = _cover(state, mesh, target=coverage, seed=seed, growth=1.3, insert=dict(fit=fit, **bounds))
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
                    spacing=spacing, coverage=measured, components=parts if n_parts > 1 else None)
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

    def append(self, **arrays) -> None:
        for name, value in arrays.items():
            setattr(self, name, np.concatenate([getattr(self, name), value]))


# --------------------------------------------------------------------------- coverage
def surface_test_points(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return points, mesh.face_normals[faces]


def _covering(splats, tree: cKDTree, points: np.ndarray, normals: np.ndarray,
              k: int = 8, plane_tol: float = 0.5, normal_cos: float = 0.3, limit: np.ndarray | None = None):
    """Per test point: covered?, and the nearest splat that could cover it with its
    in-plane distance (within `limit`, the largest radius of each splat, if given)."""
    k = min(k, len(splats.positions))
    _, idx = tree.query(points, k=k, workers=-1)
    idx = idx.reshape(len(points), k)
    offset = points[:, None, :] - splats.positions[idx]
    n = splats.normals[idx]
    height = np.einsum("pkd,pkd->pk", offset, n)
    inplane_sq = np.maximum(np.einsum("pkd,pkd->pk", offset, offset) - height**2, 0.0)
    radius = splats.radii[idx]
    facing = np.einsum("pkd,pd->pk", n, normals) > normal_cos
    near_plane = np.abs(height) <= plane_tol * np.maximum(radius, np.sqrt(inplane_sq))
    candidate = facing & near_plane
    covered = np.any(candidate & (inplane_sq <= radius**2), axis=1)
    if limit is not None:
        candidate &= inplane_sq <= limit[idx] ** 2
    # Grow candidate: the compatible splat with the smallest in-plane distance.
    cost = np.where(candidate, inplane_sq, np.inf)
    best = np.argmin(cost, axis=1)
    rows = np.arange(len(points))
    best_idx = idx[rows, best]
    best_dist = np.sqrt(inplane_sq[rows, best])
    has_candidate = np.isfinite(cost[rows, best])
    return covered, best_idx, best_dist, has_candidate


def coverage_fraction(splats: Splats, mesh: trimesh.Trimesh, n_samples: int = 200_000, seed: int = 12345) -> float:
    """Fraction of random surface points lying inside some splat disk (METHOD.md 2.3)."""
    points, normals = surface_test_points(mesh, n_samples, seed)
    covered, *_ = _covering(splats, cKDTree(splats.positions), points, normals)
    return float(covered.mean())


def grow_radii_to_cover(splats: Splats, mesh: trimesh.Trimesh, target: float = 0.999, seed: int = 0,
                        max_rounds: int = 40, growth: float = 1.05) -> float:
    """Grow the radii of splats nearest to uncovered points until `target` is met
    (no radius bound, no splats added: sample_splats does both).

    Each round draws fresh surface points, so coverage is not fitted to one
    sample: a round whose sample already meets the target (with a margin) before
    any growth is an independent measurement of the final radii, and its covered
    fraction is what gets stored and returned. Radii only grow, so a point once
    covered stays covered.
    """
    if len(splats) == 0:
        raise InputError("splats: cannot cover a surface with no splats")
    radii = splats.radii.astype(np.float64)
    state = _SplatSet(splats.positions, np.zeros(len(splats), np.int64), splats.normals, splats.tangent_u,
                      splats.tangent_v, radii, np.full(len(splats), np.inf))
    measured = _cover(state, mesh, target=target, seed=seed, max_rounds=max_rounds, growth=growth)
    splats.radii[:] = state.radii
    splats.coverage = measured
    return measured


def _cover(state: _SplatSet, mesh: trimesh.Trimesh, target: float, seed: int, max_rounds: int = 40,
           growth: float = 1.05, insert: dict | None = None) -> float:
    """The coverage loop of sample_splats and grow_radii_to_cover (see there): per
    round, fresh test points; a splat that can cover an uncovered one within its
    limit grows to it; the rest get new splats (`insert`) or, without, their
    nearest splat grows a little. Returns the covered fraction measured."""
    n_test = int(np.clip(10 * len(state.positions), 50_000, 300_000))
    goal = min(1.0, target + 0.5 * (1 - target))  # a margin, so other samples also meet the target
    measured = float("nan")
    for round_ in range(max_rounds):
        tree = cKDTree(state.positions)
        points, faces = trimesh.sample.sample_surface(mesh, n_test, seed=seed + 1000 + round_)
        covered, best_idx, best_dist, has_candidate = _covering(state, tree, points, mesh.face_normals[faces],
                                                                limit=state.limit)
        measured = float(covered.mean())
        if measured >= goal:
            break
        miss = ~covered & has_candidate
        np.maximum.at(state.radii, best_idx[miss],
                      np.minimum(best_dist[miss] * growth, state.limit[best_idx[miss]]))
        stuck = ~covered & ~has_candidate
        if not stuck.any():
            continue
        if insert is None:  # no compatible splat near: grow the nearest one a little
            _, nearest = tree.query(points[stuck])
            state.radii[np.unique(nearest)] *= growth
            continue
        _insert_splats(state, mesh, points[stuck], faces[stuck], seed + 64 * round_, growth=growth, **insert)
    else:
        # Rounds ran out while still growing: measure the final radii on a fresh sample.
        points, normals = surface_test_points(mesh, n_test, seed + 99_991)
        covered, *_ = _covering(state, cKDTree(state.positions), points, normals)
        measured = float(covered.mean())
    return measured


def _pair_covers(pos, nrm, radius, points, normals, plane_tol: float = 0.5, normal_cos: float = 0.3):
    """Whether each disk covers its paired point, by the test of _covering."""
    off = points - pos
    h = np.einsum("nd,nd->n", off, nrm)
    inplane = np.sqrt(np.maximum(np.einsum("nd,nd->n", off, off) - h * h, 0.0))
    return ((np.einsum("nd,nd->n", nrm, normals) > normal_cos)
            & (np.abs(h) <= plane_tol * np.maximum(radius, inplane)) & (inplane <= radius))


def _insert_splats(state: _SplatSet, mesh, points, faces, seed: int, *, fit: _Fit,
                   spacing: float, tol: float, sag: float, growth: float = 1.05, max_passes: int = 16) -> None:
    """Cover `points` (uncovered, out of every splat's reach) with new splats: at a
    blue-noise subset of them (half the spacing apart), each as large as its bound
    allows up to the spacing (near a feature edge, moved away from it: see below);
    new splats grow to the points they can reach, and the points still left get
    the next pass."""
    normals = np.asarray(mesh.face_normals, np.float64)[faces]
    r_max = MAX_RADIUS * spacing
    for pass_ in range(max_passes):
        if len(points) == 0:
            break
        priority = np.random.default_rng(seed + pass_).permutation(len(points))
        chosen = _dart_throw(points, priority, 0.5 * spacing)
        p, f = points[chosen], faces[chosen]
        n = _surface_normals(mesh, p, f, fit.features)
        limit = fit.radii(p, f, r_max, tol, sag)
        if fit.features.n_features:
            # Near a feature edge a splat at the point itself can only be about tol
            # large: put it a row's distance from the edge instead, where it still
            # covers the point and a long stretch of the edge, if that holds.
            q, qf = fit.away_from_features(p, f, _ROW_OFFSET * spacing, mesh)
            moved = np.flatnonzero(np.any(q != p, axis=1))
            qn = _surface_normals(mesh, q[moved], qf[moved], fit.features)
            ql = fit.radii(q[moved], qf[moved], r_max, tol, sag)
            ok = (_pair_covers(q[moved], qn, np.minimum(0.95 * ql, spacing), p[moved], normals[chosen[moved]])
                  & (ql > limit[moved]))
            sel = moved[ok]
            p, f, n, limit = p.copy(), f.copy(), n.copy(), limit.copy()
            p[sel], f[sel], n[sel], limit[sel] = q[sel], qf[sel], qn[ok], ql[ok]
        t1, t2 = tangent_frames(n)
        new = _SplatSet(p, f, n, t1, t2, np.minimum(limit, spacing), limit)
        covered, best_idx, best_dist, reach = _covering(new, cKDTree(p), points, normals, limit=limit)
        grow = ~covered & reach
        np.maximum.at(new.radii, best_idx[grow], np.minimum(best_dist[grow] * growth, limit[best_idx[grow]]))
        state.append(**dataclasses.asdict(new))
        left = ~covered & ~reach
        left[chosen] = False  # not covered even by its own splat (a degenerate spot): give up on it
        points, faces, normals = points[left], faces[left], normals[left]


# --------------------------------------------------------------------------- PLY
_PLY_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
               ("radius", "<f4"), ("ux", "<f4"), ("uy", "<f4"), ("uz", "<f4"),
               ("vx", "<f4"), ("vy", "<f4"), ("vz", "<f4"),
               ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("cluster", "<i4")]
_PLY_TYPES = {"<f4": "float", "u1": "uchar", "<i4": "int"}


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


def write_splats_ply(path: str | os.PathLike, splats: Splats, extra: dict[str, np.ndarray] | None = None) -> None:
    """Binary PLY, one vertex per splat; written to a temporary name, then renamed.

    `extra` adds int32 vertex properties (e.g. object ids). Tangent axes are stored
    scaled by nothing: u, v are unit vectors, the ellipse semi-axes are radius * |u|.
    """
    extra = extra or {}
    fields = _PLY_FIELDS + [(name, "<i4") for name in extra]
    data = np.zeros(len(splats), np.dtype(fields))
    for i, c in enumerate("xyz"):
        data[c] = splats.positions[:, i]
        data["n" + c] = splats.normals[:, i]
        data["u" + c] = splats.tangent_u[:, i]
        data["v" + c] = splats.tangent_v[:, i]
    data["radius"] = splats.radii
    colors = splats.colors if splats.colors is not None else np.full((len(splats), 3), 0.8, np.float32)
    rgb = np.clip(np.rint(colors * 255), 0, 255).astype(np.uint8)
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    data["cluster"] = splats.cluster_ids if splats.cluster_ids is not None else -1
    for name, arr in extra.items():
        data[name] = arr
    header = ["ply", "format binary_little_endian 1.0",
              f"comment taichi_splat spacing {splats.spacing!r} coverage {splats.coverage!r}",
              f"element vertex {len(splats)}"]
    header += [f"property {_PLY_TYPES[t]} {name}" for name, t in fields]
    header.append("end_header")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    try:  # complete under its final name, or absent (also on Ctrl-C mid-write)
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(data.tobytes())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_splats_ply(path: str | os.PathLike) -> tuple[Splats, dict[str, np.ndarray]]:
    """Splats from a PLY written by write_splats_ply (parsed by trimesh's PLY reader).

    Returns the splats and any extra int properties (e.g. object ids).
    """
    try:
        cloud = trimesh.load(path, process=False)
        raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
    except Exception as exc:
        raise InputError(f"{path}: cannot read splat PLY: {exc}") from None
    names = raw.dtype.names
    missing = [c for c in ("x", "y", "z", "nx", "ny", "nz", "radius") if c not in names]
    if missing:
        raise InputError(f"{path}: splat PLY lacks vertex properties {missing}")
    col = lambda *cs: np.stack([raw[c] for c in cs], axis=1)  # noqa: E731
    normals = col("nx", "ny", "nz")
    if "ux" in names:
        tu, tv = col("ux", "uy", "uz"), col("vx", "vy", "vz")
    else:
        tu, tv = tangent_frames(_normalise(normals.astype(np.float64)))
    colors = col("red", "green", "blue").astype(np.float32) / 255 if "red" in names else None
    spacing, coverage = 0.0, float("nan")
    for line in _ply_comments(path):
        parts = line.split()
        if len(parts) >= 5 and parts[0] == "taichi_splat":
            spacing, coverage = float(parts[2]), float(parts[4])
    splats = Splats(col("x", "y", "z"), normals, tu, tv, raw["radius"], colors=colors,
                    cluster_ids=raw["cluster"] if "cluster" in names else None,
                    spacing=spacing, coverage=coverage)
    known = {n for n, _ in _PLY_FIELDS}
    extra = {n: np.asarray(raw[n]) for n in names if n not in known}
    return splats, extra


def _ply_comments(path) -> list[str]:
    out = []
    with open(path, "rb") as fh:
        for raw_line in fh:
            line = raw_line.decode("ascii", "replace").strip()
            if line == "end_header":
                break
            if line.startswith("comment "):
                out.append(line[len("comment "):])
    return out


NORMAL_NEIGHBOURS = 8  # neighbours a splat's normal gradient is fitted to (render.frames)


def shading_neighbours(positions: np.ndarray, groups: np.ndarray | None = None, k: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """(N, k) int32 indices of each splat's k nearest other splats (-1: none),
    only within its group (object and connected part) when `groups` is given.
    Host-side, at rest, once: the normal gradients are refitted to them
    every drawn frame."""
    x = np.asarray(positions, np.float64)
    n = len(x)
    out = np.full((n, k), -1, np.int32)
    groups = np.zeros(n, np.int64) if groups is None else np.asarray(groups)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        kk = min(k, len(idx) - 1)
        if kk < 1:
            continue
        _, nb = cKDTree(x[idx]).query(x[idx], k=kk + 1)
        out[idx, :kk] = idx[nb[:, 1:]]
    return out
