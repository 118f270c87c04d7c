"""Splats (positions, normals, tangent frames, radii) on the host and their Taichi fields; tangent frames and
the shading neighbours of each splat.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError


# Checked before anything is allocated: past these a request is refused.
MAX_SPLATS = 4_000_000


@dataclasses.dataclass
class Splats:
    """Host copy of a set of oriented disks (or ellipses, via scaled tangent axes)."""
    positions: np.ndarray            # (N, 3) float32
    normals: np.ndarray              # (N, 3) unit, for shading (smooth)
    tangent_u: np.ndarray            # (N, 3) unit, first axis t1 of the disk
    tangent_v: np.ndarray            # (N, 3) unit, second axis t2; t1 x t2 = the disk's plane normal, which on a
    #                                  coarse mesh is its face's while the shading normal is smooth (plane_normals)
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
    # Clip lines (geometry/clips.py): each disk keeps the points x of its plane with
    # (x - position) . clip_normals[:, l] <= clip_offsets[:, l] for each line l; None: none clipped.
    clip_normals: np.ndarray | None = None  # (N, CLIP_LINES, 3) unit, in the disk's plane (0: no clip)
    clip_offsets: np.ndarray | None = None  # (N, CLIP_LINES) world length (inf: no clip)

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
        if (self.clip_normals is None) != (self.clip_offsets is None):
            raise InputError("splats: give both clip_normals and clip_offsets, or neither")
        if self.clip_normals is not None:
            from .clips import CLIP_LINES
            self.clip_normals = np.ascontiguousarray(self.clip_normals, dtype=np.float32).reshape(n, CLIP_LINES, 3)
            self.clip_offsets = np.ascontiguousarray(self.clip_offsets, dtype=np.float32).reshape(n, CLIP_LINES)

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def plane_normals(self) -> np.ndarray:
        """(N, 3) unit normals of the disks' planes, t1 x t2 (the shading `normals` may lean off them)."""
        return _normalise(np.cross(self.tangent_u.astype(np.float64), self.tangent_v.astype(np.float64)))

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
            interior=None if self.interior is None else self.interior @ lin.T + m[:3, 3],
            clip_normals=None if self.clip_normals is None else self.clip_normals @ rot.T,
            clip_offsets=None if self.clip_offsets is None else self.clip_offsets * scale)

    def disk_clips(self) -> np.ndarray:
        """(N, CLIP_LINES, 3) float32 (a, b, e): the clip lines in each disk's own
        coordinates, for the renderer: a point c + s r t1 + t r t2 is drawn where
        s a + t b <= e for every line (no clip: (0, 0, 2))."""
        from .clips import CLIP_LINES, NO_CLIP
        out = np.tile(np.float32(NO_CLIP), (len(self), CLIP_LINES, 1))
        if self.clip_normals is None:
            return out
        m = self.clip_normals.astype(np.float64)
        clipped = np.isfinite(self.clip_offsets) & (np.linalg.norm(m, axis=-1) > 0)
        r = np.maximum(self.radii.astype(np.float64), 1e-30)[:, None]
        a = np.einsum("nd,nld->nl", self.tangent_u, m)
        b = np.einsum("nd,nld->nl", self.tangent_v, m)
        e = np.minimum(np.where(clipped, self.clip_offsets, 0.0) / r, 2.0)
        out[..., 0], out[..., 1] = np.where(clipped, a, 0.0), np.where(clipped, b, 0.0)
        out[..., 2] = np.where(clipped, e, NO_CLIP[2])
        return out


class SplatFields:
    """Splats as Taichi fields (float32 vectors; cluster ids int32, -1 when unset).

    `from_splats` / `to_splats` round-trip a Splats exactly (float32 values).
    """

    def __init__(self, n: int):
        import taichi as ti

        from .. import runtime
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
