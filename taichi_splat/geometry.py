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
            radii=self.radii * scale, spacing=self.spacing * scale)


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


def _surface_normals(mesh: trimesh.Trimesh, points: np.ndarray, faces: np.ndarray,
                     crease_cos: float = np.cos(np.radians(30))) -> np.ndarray:
    """Face normals, smoothed by interpolated vertex normals away from sharp creases."""
    face_n = mesh.face_normals[faces]
    tri = mesh.triangles[faces]
    bary = trimesh.triangles.points_to_barycentric(tri, points)
    vn = mesh.vertex_normals[mesh.faces[faces]]            # (n, 3 corners, 3)
    smooth = _normalise(np.einsum("nc,ncd->nd", bary, vn))
    corner_ok = np.all(np.einsum("ncd,nd->nc", vn, face_n) > crease_cos, axis=1)
    return np.where(corner_ok[:, None], smooth, face_n)


def poisson_disk_sample(mesh: trimesh.Trimesh, spacing: float, seed: int = 0,
                        oversample: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Blue-noise points on the surface with no two closer than `spacing`.

    Dart throwing in a random order, computed in parallel rounds (Luby's maximal
    independent set with fixed priorities gives exactly the sequential
    dart-throwing result): a candidate is accepted when it outranks every live
    candidate within `spacing`; the neighbours of accepted ones die.
    """
    area = float(mesh.area)
    n_candidates = int(oversample * area / (spacing * spacing)) + 16
    if n_candidates > 40 * MAX_SPLATS:
        raise InputError(f"spacing {spacing:g} is too fine for a surface of area {area:g} "
                         f"(about {int(0.7 * area / spacing**2)} splats; limit {MAX_SPLATS})")
    points, faces = trimesh.sample.sample_surface(mesh, n_candidates, seed=seed)
    rng = np.random.default_rng(seed + 1)
    priority = rng.permutation(n_candidates)
    pairs = cKDTree(points).query_pairs(spacing, output_type="ndarray")
    state = np.zeros(n_candidates, np.int8)  # 0 live, 1 accepted, -1 dead
    a, b = pairs[:, 0], pairs[:, 1]          # invariant: only pairs of two live candidates
    while (state == 0).any():
        beaten = np.zeros(n_candidates, bool)
        a_wins = priority[a] > priority[b]
        beaten[b[a_wins]] = True
        beaten[a[~a_wins]] = True
        state[(state == 0) & ~beaten] = 1
        # Winners are never neighbours of each other, so their live neighbours die.
        state[b[state[a] == 1]] = -1
        state[a[state[b] == 1]] = -1
        keep = (state[a] == 0) & (state[b] == 0)
        a, b = a[keep], b[keep]
    chosen = np.flatnonzero(state == 1)
    # Spatial (Morton) order: neighbours on the surface are neighbours in memory,
    # which keeps the solver's per-cluster gathers in cache. Deterministic.
    chosen = chosen[morton_order(points[chosen])]
    return points[chosen], faces[chosen]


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


def spacing_for_count(area: float, count: int) -> float:
    """Spacing at which saturated dart throwing gives about `count` samples."""
    return float(np.sqrt(0.565 * area / count))  # measured for oversample 6 on smooth shapes


def sample_splats(mesh: trimesh.Trimesh, *, spacing: float | None = None, count: int | None = None,
                  coverage: float = 0.999, seed: int = 0, knn: int = 6, kappa: float = 0.55,
                  color=(0.85, 0.45, 0.40), label: str = "mesh") -> Splats:
    """Splats on `mesh` at a target spacing or count, sized to cover it hole-free."""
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
    points, faces = poisson_disk_sample(mesh, spacing, seed=seed)
    if count is not None and len(points) > 0 and abs(len(points) / count - 1) > 0.02:
        # One correction: saturation density varies a little with curvature.
        spacing *= float(np.sqrt(len(points) / count))
        points, faces = poisson_disk_sample(mesh, spacing, seed=seed)
    if len(points) < 4:
        raise InputError(f"{label}: spacing {spacing:g} is too coarse: only {len(points)} splats fit")
    normals = _surface_normals(mesh, points, faces)
    parts = face_components(mesh)[faces]
    _, parts = np.unique(parts, return_inverse=True)  # parts that got splats, numbered 0..C-1
    n_parts = int(parts.max()) + 1
    t1, t2 = tangent_frames(normals)
    k = min(knn, len(points) - 1)
    m = min(max(k, _CELL_NEIGHBOURS), len(points) - 1)
    dist, idx = cKDTree(points).query(points, k=m + 1, workers=-1)
    radii = kappa * dist[:, k]
    # Start no smaller than each splat's local Voronoi cell needs (a planar
    # covering bound), so that the sampled coverage loop below has little left to do.
    radii = np.maximum(radii, cell_radii(points, normals, t1, t2, idx[:, 1:], radii))
    splats = Splats(points, normals, t1, t2, radii,
                    colors=np.tile(np.asarray(color, np.float32), (len(points), 1)), spacing=spacing,
                    components=parts if n_parts > 1 else None)
    if n_parts > 1:
        warnings.warn(f"{label}: the mesh has {n_parts} disconnected parts; their splats never share a cluster, "
                      "so each part is a separate piece when simulated", stacklevel=2)
    grow_radii_to_cover(splats, mesh, target=coverage, seed=seed)
    if splats.coverage < coverage:
        warnings.warn(f"{label}: the splats cover {splats.coverage:.2%} of the surface, below the target "
                      f"{coverage:.2%} (thin parts or a rough mesh; more splats, a finer spacing or a lower "
                      "coverage target may help)", stacklevel=2)
    return splats


# --------------------------------------------------------------------------- coverage
def surface_test_points(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return points, mesh.face_normals[faces]


def _covering(splats: Splats, tree: cKDTree, points: np.ndarray, normals: np.ndarray,
              k: int = 8, plane_tol: float = 0.5, normal_cos: float = 0.3):
    """Per test point: covered?, and the nearest splat that could cover it with its in-plane distance."""
    k = min(k, len(splats))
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
    """Grow the radii of splats nearest to uncovered points until `target` is met.

    Each round draws fresh surface points, so coverage is not fitted to one
    sample: a round whose sample already meets the target (with a margin) before
    any growth is an independent measurement of the final radii, and its covered
    fraction is what gets stored and returned. Radii only grow, so a point once
    covered stays covered.
    """
    if len(splats) == 0:
        raise InputError("splats: cannot cover a surface with no splats")
    tree = cKDTree(splats.positions)
    n_test = int(np.clip(10 * len(splats), 50_000, 300_000))
    goal = min(1.0, target + 0.5 * (1 - target))  # a margin, so other samples also meet the target
    measured = float("nan")
    for round_ in range(max_rounds):
        points, normals = surface_test_points(mesh, n_test, seed + 1000 + round_)
        covered, best_idx, best_dist, has_candidate = _covering(splats, tree, points, normals)
        measured = float(covered.mean())
        if measured >= goal:
            break
        miss = ~covered & has_candidate
        np.maximum.at(splats.radii, best_idx[miss], (best_dist[miss] * growth).astype(np.float32))
        lost = ~covered & ~has_candidate
        if lost.any():  # no compatible splat near: grow the nearest one a little
            _, nearest = tree.query(points[lost])
            splats.radii[np.unique(nearest)] *= growth
    else:
        # Rounds ran out while still growing: measure the final radii on a fresh sample.
        measured = coverage_fraction(splats, mesh, n_samples=n_test, seed=seed + 99_991)
    splats.coverage = measured
    return measured


# --------------------------------------------------------------------------- PLY
_PLY_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
               ("radius", "<f4"), ("ux", "<f4"), ("uy", "<f4"), ("uz", "<f4"),
               ("vx", "<f4"), ("vy", "<f4"), ("vz", "<f4"),
               ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("cluster", "<i4")]
_PLY_TYPES = {"<f4": "float", "u1": "uchar", "<i4": "int"}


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
