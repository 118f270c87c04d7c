"""Meshes in: procedural shapes, loading with units and repair (welding, STL checks), validation, and the
mesh's parts (face connectivity; touching parts joined into one piece).
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import InputError


SHAPES = ("sphere", "box", "torus", "capsule", "blob")

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")

MAX_MESH_FACES = 5_000_000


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
