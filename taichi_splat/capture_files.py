"""Gaussian-splat PLY files (METHOD.md section 9), with NumPy only: reading any PLY's elements, recognising the
3DGS / 2DGS / SuperSplat compressed layouts, the activated `Capture` (log scales -> scales, logit -> opacity,
normalised w x y z quaternions), and writing 3DGS / 2DGS files back.
"""
from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from .capture_math import C0, sh_degree_of
from .geometry.splat_io import write_ply_atomic
from .errors import InputError

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply_elements(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], list[str]]:
    """Every element of a binary little-endian PLY as a structured array (and the
    header's comment lines). Errors name the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such Gaussian-splat file")
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    body = end + len(b"end_header")
    if data[body:body + 2] == b"\r\n":
        body += 2
    elif data[body:body + 1] in (b"\n", b"\r"):
        body += 1
    header = data[:end].decode("ascii", "replace").splitlines()
    elements, comments, fmt = [], [], None
    for line in header[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else ""
        elif parts[0] == "comment":
            comments.append(line[len("comment "):])
        elif parts[0] == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise InputError(f"{path}: bad PLY header line {line!r}")
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise InputError(f"{path}: PLY property before any element: {line!r}")
            if len(parts) >= 2 and parts[1] == "list":
                raise InputError(f"{path}: element '{elements[-1][0]}' has a list property ({parts[-1]}); a "
                                 "Gaussian-splat file has none")
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise InputError(f"{path}: bad PLY property line {line!r}")
            elements[-1][2].append((parts[2], "<" + _PLY_TYPES[parts[1]]))
    if fmt != "binary_little_endian":
        raise InputError(f"{path}: PLY format {fmt!r} is not supported for Gaussian splats; "
                         "allowed: binary_little_endian")
    out, offset = {}, body
    for name, count, props in elements:
        dtype = np.dtype(props)
        size = dtype.itemsize * count
        if offset + size > len(data):
            raise InputError(f"{path}: truncated: element '{name}' needs {size} bytes, "
                             f"{max(0, len(data) - offset)} are left")
        out[name] = np.frombuffer(data, dtype, count, offset)
        offset += size
    return out, comments


def gaussian_layout(names) -> str | None:
    """'3dgs', '2dgs' or 'supersplat' from a vertex element's property names (None: not a Gaussian file)."""
    names = set(names)
    if "packed_position" in names:
        return "supersplat"
    if "f_dc_0" in names or ("scale_0" in names and "rot_0" in names):
        return "2dgs" if "scale_1" in names and "scale_2" not in names else "3dgs"
    return None


def is_gaussian_ply(path: str | os.PathLike) -> bool:
    """Whether a PLY file's header describes Gaussian splats (reads the header only)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return False
    if not head.startswith(b"ply"):
        return False
    names = [line.split()[-1] for line in head.split(b"end_header")[0].decode("ascii", "replace").splitlines()
             if line.startswith("property")]
    return gaussian_layout(names) is not None


@dataclasses.dataclass
class Capture:
    """Gaussians as stored (before activation), float64, in the file's frame."""
    positions: np.ndarray        # (N, 3)
    log_scales: np.ndarray       # (N, 3) 3DGS, (N, 2) 2DGS
    quaternions: np.ndarray      # (N, 4) w, x, y, z, normalised
    logit_opacity: np.ndarray    # (N,)
    f_dc: np.ndarray             # (N, 3)
    f_rest: np.ndarray           # (N, 3 (K - 1)) by channel: red 0..K-2, green, blue (float32 when read)
    normals: np.ndarray | None = None  # (N, 3) nx ny nz as stored (None: absent)
    source: str = "<capture>"
    layout: str = "3dgs"         # 3dgs | 2dgs | supersplat (read); what a writer writes: 3dgs | 2dgs

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def two_d(self) -> bool:
        return self.log_scales.shape[1] == 2

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.f_rest.shape[1] // 3 + 1)

    @property
    def scales(self) -> np.ndarray:
        return np.exp(self.log_scales)

    @property
    def opacity(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.logit_opacity))

    @property
    def colors(self) -> np.ndarray:
        return np.maximum(0.5 + C0 * self.f_dc, 0.0)

    def sh(self, dtype=np.float64) -> np.ndarray:
        """(N, K, 3) SH coefficients, K = (degree + 1)^2, coefficient 0 the DC term."""
        k = self.f_rest.shape[1] // 3
        out = np.empty((len(self), k + 1, 3), dtype)
        out[:, 0, :] = self.f_dc
        out[:, 1:, :] = self.f_rest.reshape(len(self), 3, k).transpose(0, 2, 1)
        return out

    def subset(self, keep: np.ndarray) -> "Capture":
        return dataclasses.replace(self, positions=self.positions[keep], log_scales=self.log_scales[keep],
                                   quaternions=self.quaternions[keep], logit_opacity=self.logit_opacity[keep],
                                   f_dc=self.f_dc[keep], f_rest=self.f_rest[keep],
                                   normals=None if self.normals is None else self.normals[keep])


def read_capture(path: str | os.PathLike) -> Capture:
    """A Gaussian-splat PLY (3DGS of any SH degree 0-3, with or without nx ny nz and
    f_rest; 2DGS; SuperSplat compressed) as stored, in its own frame."""
    elements, _ = read_ply_elements(path)
    if "vertex" not in elements:
        raise InputError(f"{path}: no 'vertex' element (elements: {', '.join(elements) or 'none'})")
    vertex = elements["vertex"]
    names = vertex.dtype.names or ()
    layout = gaussian_layout(names)
    if layout is None:
        hint = (" (it is a taichi_splat splat PLY, e.g. from `simulate --export`; write Gaussians with "
                "--format 3dgs)" if "radius" in names else "")
        raise InputError(f"{path}: not a Gaussian-splat PLY: its vertex element has no f_dc_0/scale_0/rot_0 or "
                         f"packed_position property{hint}")
    if layout == "supersplat":
        return _read_supersplat(path, elements)
    n_scales = 2 if layout == "2dgs" else 3
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + \
        [f"scale_{i}" for i in range(n_scales)] + [f"rot_{i}" for i in range(4)]
    missing = [c for c in required if c not in names]
    if missing:
        raise InputError(f"{path}: {layout.upper()} vertex element lacks the properties {', '.join(missing)}")
    rest = sorted((c for c in names if c.startswith("f_rest_")), key=lambda c: int(c[7:]) if c[7:].isdigit() else -1)
    if rest and [c for c in rest] != [f"f_rest_{i}" for i in range(len(rest))]:
        raise InputError(f"{path}: f_rest properties are not numbered f_rest_0..f_rest_{len(rest) - 1}")
    if len(rest) not in (0, 9, 24, 45):
        raise InputError(f"{path}: {len(rest)} f_rest properties; allowed: 0, 9, 24 or 45 (SH degree 0-3)")
    if all(vertex.dtype.fields[c][0] == np.dtype("<f4") for c in names):  # the usual all-float32 file: one
        table = vertex.view("<f4").reshape(len(vertex), len(names))       # (n, properties) view, a gather per group
        index = {c: j for j, c in enumerate(names)}

        def col(cs, t=np.float64):
            idx = [index[c] for c in cs]
            if idx == list(range(idx[0], idx[0] + len(idx))):  # consecutive (as writers store them): a slice,
                return table[:, idx[0]:idx[0] + len(idx)].astype(t)  # ten times faster than a fancy gather
            return table[:, idx].astype(t)
    else:
        col = lambda cs, t=np.float64: np.stack([vertex[c].astype(t) for c in cs], axis=1)  # noqa: E731
    cap = Capture(positions=col(["x", "y", "z"]), log_scales=col([f"scale_{i}" for i in range(n_scales)]),
                  quaternions=col([f"rot_{i}" for i in range(4)]), logit_opacity=col(["opacity"])[:, 0],
                  f_dc=col(["f_dc_0", "f_dc_1", "f_dc_2"]),
                  f_rest=col(rest, np.float32) if rest else np.zeros((len(vertex), 0), np.float32),  # as stored
                  normals=col(["nx", "ny", "nz"]) if "nx" in names else None, source=str(path), layout=layout)
    _check_finite(cap, path)
    cap.quaternions = _normalised_quaternions(cap.quaternions, path)
    return cap


def _check_finite(cap: Capture, path) -> None:
    for name in ("positions", "log_scales", "quaternions", "logit_opacity", "f_dc", "f_rest"):
        arr = getattr(cap, name)
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise InputError(f"{path}: {_stored_name(name)} is not finite (NaN or inf) at vertex {row}")


def _stored_name(name: str) -> str:
    return {"positions": "x/y/z", "log_scales": "scale_*", "quaternions": "rot_*", "logit_opacity": "opacity",
            "f_dc": "f_dc_*", "f_rest": "f_rest_*"}[name]


def _normalised_quaternions(q: np.ndarray, path) -> np.ndarray:
    norm = np.linalg.norm(q, axis=1)
    if np.any(norm < 1e-12):
        raise InputError(f"{path}: rot_0..rot_3 is a zero quaternion at vertex {int(np.argmax(norm < 1e-12))}")
    return q / norm[:, None]


def _read_supersplat(path, elements) -> Capture:
    """SuperSplat's compressed PLY (playcanvas/splat-transform): a chunk of min/max
    per 256 splats, 11/10/11-bit positions and log scales, 2+10+10+10-bit smallest-three
    quaternions, RGBA8 colour (alpha = opacity after the sigmoid), optional 8-bit SH."""
    vertex = elements["vertex"]
    chunk = elements.get("chunk")
    names = vertex.dtype.names
    for c in ("packed_position", "packed_rotation", "packed_scale", "packed_color"):
        if c not in names:
            raise InputError(f"{path}: compressed PLY vertex element lacks the property {c}")
    if chunk is None:
        raise InputError(f"{path}: compressed PLY has packed vertices but no 'chunk' element")
    need = [f"{m}_{a}" for m in ("min", "max") for a in "xyz"] + \
        [f"{m}_scale_{a}" for m in ("min", "max") for a in "xyz"]
    missing = [c for c in need if c not in chunk.dtype.names]
    if missing:
        raise InputError(f"{path}: compressed PLY chunk element lacks the properties {', '.join(missing)}")
    n = len(vertex)
    if len(chunk) != (n + 255) // 256:
        raise InputError(f"{path}: compressed PLY has {len(chunk)} chunks for {n} splats; expected {(n + 255) // 256}")
    ci = np.arange(n) // 256
    ch = lambda c: chunk[c].astype(np.float64)[ci]  # noqa: E731

    def unorm(v, shift, bits):
        return ((v >> np.uint32(shift)) & np.uint32((1 << bits) - 1)).astype(np.float64) / ((1 << bits) - 1)

    def lerp(lo, hi, t):
        return lo * (1 - t) + hi * t

    p = vertex["packed_position"].astype(np.uint32)
    pos = np.stack([lerp(ch("min_x"), ch("max_x"), unorm(p, 21, 11)), lerp(ch("min_y"), ch("max_y"), unorm(p, 11, 10)),
                    lerp(ch("min_z"), ch("max_z"), unorm(p, 0, 11))], axis=1)
    s = vertex["packed_scale"].astype(np.uint32)
    log_s = np.stack([lerp(ch("min_scale_x"), ch("max_scale_x"), unorm(s, 21, 11)),
                      lerp(ch("min_scale_y"), ch("max_scale_y"), unorm(s, 11, 10)),
                      lerp(ch("min_scale_z"), ch("max_scale_z"), unorm(s, 0, 11))], axis=1)
    r = vertex["packed_rotation"].astype(np.uint32)
    abc = np.stack([(unorm(r, sh, 10) - 0.5) * math.sqrt(2.0) for sh in (20, 10, 0)], axis=1)
    largest = (r >> np.uint32(30)).astype(np.int64)
    m = np.sqrt(np.maximum(0.0, 1.0 - (abc ** 2).sum(1)))
    quat = np.zeros((n, 4))
    others = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])[largest]  # the three packed, in order
    np.put_along_axis(quat, others, abc, axis=1)
    quat[np.arange(n), largest] = m
    c = vertex["packed_color"].astype(np.uint32)
    rgb = np.stack([unorm(c, 24, 8), unorm(c, 16, 8), unorm(c, 8, 8)], axis=1)
    if "min_r" in chunk.dtype.names:
        lo = np.stack([ch("min_r"), ch("min_g"), ch("min_b")], axis=1)
        hi = np.stack([ch("max_r"), ch("max_g"), ch("max_b")], axis=1)
        rgb = lerp(lo, hi, rgb)
    alpha = np.clip(unorm(c, 0, 8), 1e-6, 1 - 1e-6)
    f_rest = np.zeros((n, 0))
    if "sh" in elements:
        sh = elements["sh"]
        k = len(sh.dtype.names)
        if k not in (9, 24, 45) or len(sh) != n:
            raise InputError(f"{path}: compressed PLY 'sh' element has {k} properties for {len(sh)} rows; "
                             f"allowed: 9, 24 or 45 properties, {n} rows")
        raw = np.stack([sh[f"f_rest_{i}"].astype(np.float64) for i in range(k)], axis=1)
        unit = np.where(raw == 0, 0.0, np.where(raw == 255, 1.0, (raw + 0.5) / 256.0))
        f_rest = (unit - 0.5) * 8.0
    cap = Capture(positions=pos, log_scales=log_s, quaternions=quat, logit_opacity=-np.log(1.0 / alpha - 1.0),
                  f_dc=(rgb - 0.5) / C0, f_rest=f_rest, normals=None, source=str(path), layout="supersplat")
    cap.quaternions = _normalised_quaternions(cap.quaternions, path)
    return cap


def write_capture(path: str | os.PathLike, cap: Capture, extra: dict[str, np.ndarray] | None = None) -> None:
    """The standard 3DGS layout (`x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2
    rot_0..3`, float32; 2DGS: scale_0, scale_1 only), written to a temporary name and
    renamed when complete. Normals are written as stored (zeros when none, as the
    reference does). `extra`: int32 properties appended (object, piece ids)."""
    n = len(cap)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(cap.f_rest.shape[1])]
    names += ["opacity"] + [f"scale_{i}" for i in range(cap.log_scales.shape[1])] + [f"rot_{i}" for i in range(4)]
    extra = extra or {}
    dtype = np.dtype([(c, "<f4") for c in names] + [(c, "<i4") for c in extra])
    data = np.zeros(n, dtype)
    cols = np.concatenate([cap.positions, np.zeros((n, 3)) if cap.normals is None else cap.normals, cap.f_dc,
                           cap.f_rest, cap.logit_opacity[:, None], cap.log_scales, cap.quaternions], axis=1)
    for i, c in enumerate(names):
        data[c] = cols[:, i]
    for c, arr in extra.items():
        data[c] = arr
    header = ["ply", "format binary_little_endian 1.0",
              f"comment taichi_splat {'2DGS' if cap.two_d else '3DGS'} gaussians, SH degree {cap.sh_degree}",
              f"element vertex {n}"]
    header += [f"property {'float' if t == '<f4' else 'int'} {c}" for c, (t, _) in
               ((c, (dtype.fields[c][0].str, 0)) for c in dtype.names)]
    header.append("end_header")
    write_ply_atomic(path, header, data)
