"""Splat files: the project's own splat PLY, written and read with NumPy (binary little-endian).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from .clips import CLIP_LINES
from .splats import Splats, _normalise, tangent_frames


_PLY_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
               ("radius", "<f4"), ("ux", "<f4"), ("uy", "<f4"), ("uz", "<f4"),
               ("vx", "<f4"), ("vy", "<f4"), ("vz", "<f4"),
               ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("cluster", "<i4")]

_PLY_TYPES = {"<f4": "float", "u1": "uchar", "<i4": "int"}
# Written only for splats with clip lines (geometry/clips.py): the clip's normal and offset (inf: none).
_CLIP_FIELDS = [(f"clip{line}_{c}", "<f4") for line in range(CLIP_LINES) for c in ("nx", "ny", "nz", "d")]


def write_splats_ply(path: str | os.PathLike, splats: Splats, extra: dict[str, np.ndarray] | None = None) -> None:
    """Binary PLY, one vertex per splat; written to a temporary name, then renamed.

    `extra` adds int32 vertex properties (e.g. object ids). Tangent axes are stored
    scaled by nothing: u, v are unit vectors, the ellipse semi-axes are radius * |u|.
    """
    extra = extra or {}
    clipped = splats.clip_normals is not None and bool(np.isfinite(splats.clip_offsets).any())
    fields = _PLY_FIELDS + (_CLIP_FIELDS if clipped else []) + [(name, "<i4") for name in extra]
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
    if clipped:
        for line in range(CLIP_LINES):
            for i, c in enumerate("xyz"):
                data[f"clip{line}_n{c}"] = splats.clip_normals[:, line, i]
            data[f"clip{line}_d"] = splats.clip_offsets[:, line]
    for name, arr in extra.items():
        data[name] = arr
    header = ["ply", "format binary_little_endian 1.0",
              f"comment taichi_splat spacing {splats.spacing!r} coverage {splats.coverage!r}",
              f"element vertex {len(splats)}"]
    header += [f"property {_PLY_TYPES[t]} {name}" for name, t in fields]
    header.append("end_header")
    write_ply_atomic(path, header, data)


def write_ply_atomic(path: str | os.PathLike, header: list[str], data: np.ndarray) -> None:
    """A binary little-endian PLY of `header` lines (without the final newline) and the
    structured array `data`, complete under its final name or absent (also on Ctrl-C
    mid-write): written to a temporary name, then renamed."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    try:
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
    clipped = all(n in names for n, _ in _CLIP_FIELDS)
    splats = Splats(col("x", "y", "z"), normals, tu, tv, raw["radius"], colors=colors,
                    cluster_ids=raw["cluster"] if "cluster" in names else None,
                    spacing=spacing, coverage=coverage,
                    clip_normals=np.stack([col(f"clip{k}_nx", f"clip{k}_ny", f"clip{k}_nz") for k in range(CLIP_LINES)], 1)
                    if clipped else None,
                    clip_offsets=col(*(f"clip{k}_d" for k in range(CLIP_LINES))) if clipped else None)
    known = {n for n, _ in _PLY_FIELDS + _CLIP_FIELDS}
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
