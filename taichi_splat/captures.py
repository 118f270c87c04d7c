"""Gaussian-splat captures in and out (METHOD.md section 9).

Reads the PLY files that 3D Gaussian Splatting (Kerbl et al. 2023), 2D Gaussian
Splatting (Huang et al. 2024) and SuperSplat's compressed layout store, with
NumPy only (one ``np.frombuffer`` per element, no loop per splat), and writes
the standard 3DGS / 2DGS layout back.

Conventions of the reference implementation: scales are stored as logs,
opacity as a logit, rotation as an unnormalised quaternion (w, x, y, z), the
colour of degree 0 is ``0.5 + C0 f_dc`` and ``f_rest`` holds the SH
coefficients of degree 1-3 grouped by channel.

A 3D Gaussian becomes a disk of the simulation in the plane of its two largest
axes (normal along the smallest); the disk's radius is DISK_SIGMAS times the
geometric mean of those two standard deviations. Its own scales, opacity and SH
coefficients are kept beside the disk (`GaussianRest`), so it is rendered and
exported as the Gaussian it was: only the simulation (contact, clusters,
moments) sees the round disk.
"""
from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from .errors import InputError

C0 = 0.28209479177387814
DISK_SIGMAS = 2.0  # a capture's simulation disk reaches 2 standard deviations (86 % of a 2D Gaussian's weight)
MESH_THICKNESS = 0.05  # a mesh's splat written as a 3D Gaussian: smallest scale / in-plane scale
MESH_OPACITY = 0.99  # and its opacity (the reference rasteriser clamps alpha at 0.99)
UP_AXES = ("+y", "-y", "+z", "-z", "+x", "-x")

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


# --------------------------------------------------------------------------- PLY reading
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


# --------------------------------------------------------------------------- the capture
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


def sh_degree_of(k: int) -> int:
    degree = int(round(math.sqrt(k))) - 1
    if (degree + 1) ** 2 != k or not 0 <= degree <= 3:
        raise ValueError(f"{k} SH coefficients per channel is not (degree + 1)^2 for a degree 0-3")
    return degree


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


# --------------------------------------------------------------------------- PLY writing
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


# --------------------------------------------------------------------------- rotations
def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of unit quaternions (w, x, y, z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], axis=1)


def matrix_quaternions(m: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z, w >= 0) of (N, 3, 3) rotation matrices
    (Shepperd's method: the largest of the four squared components first)."""
    m = np.asarray(m, np.float64)
    tr = np.trace(m, axis1=1, axis2=2)
    d = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(d, axis=1)
    q = np.zeros((len(m), 4))
    for case in range(4):
        sel = k == case
        if not sel.any():
            continue
        a = m[sel]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                               (a[:, 1, 0] - a[:, 0, 1]) / s], 1)
        else:
            i = case - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, i, i] - a[:, j, j] - a[:, l, l], 1e-300))
            out = np.zeros((len(a), 4))
            out[:, 0] = (a[:, l, j] - a[:, j, l]) / s
            out[:, 1 + i] = 0.25 * s
            out[:, 1 + j] = (a[:, j, i] + a[:, i, j]) / s
            out[:, 1 + l] = (a[:, l, i] + a[:, i, l]) / s
            q[sel] = out
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def up_rotation(up: str) -> np.ndarray:
    """The rotation taking a file's `up` axis to +y (the simulation's up)."""
    table = {"+y": np.eye(3), "-y": np.diag([1.0, -1.0, -1.0]),
             "+z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]), "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
             "+x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])}
    if up not in table:
        raise InputError(f"up = {up!r} is invalid; allowed: {', '.join(UP_AXES)}")
    return table[up]


# --------------------------------------------------------------------------- spherical harmonics
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(M, (degree + 1)^2) real SH of unit directions, in the order and signs of the
    3DGS reference (utils/sh_utils.py eval_sh)."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    out = [np.full(len(dirs), C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz, SH_C2[4] * (xx - yy)]
    if degree >= 3:
        out += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
                SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return np.stack(out, axis=1)


def sh_colors(sh: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """(N, 3) colours of SH coefficients (N, K, 3) seen along unit dirs (N, 3) (from
    the eye to the Gaussian): 0.5 + sum_k c_k Y_k(d), clamped at 0, as the reference."""
    basis = sh_basis(dirs, sh_degree_of(sh.shape[1]))
    return np.maximum(np.einsum("nk,nkc->nc", basis, sh) + 0.5, 0.0)


def _fibonacci_dirs(m: int) -> np.ndarray:
    i = np.arange(m) + 0.5
    z = 1.0 - 2.0 * i / m
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


_SH_DIRS = _fibonacci_dirs(64)


def rotate_sh(sh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """SH coefficients (N, K, 3) of the colour turned by `rotation` ((3, 3) or (N, 3, 3)):
    f'(d) = f(R^T d). Per degree l the coefficients map by a (2l+1)^2 matrix, fitted by
    least squares on 64 directions (exact: a rotation keeps each degree's span)."""
    n, k, _ = sh.shape
    degree = sh_degree_of(k)
    if degree == 0:
        return sh.copy()
    rot = np.broadcast_to(np.asarray(rotation, np.float64), (n, 3, 3))
    dirs = _SH_DIRS
    basis = sh_basis(dirs, degree)                              # (M, K)
    turned = np.einsum("nji,mj->nmi", rot, dirs)                # R^T d per splat: (N, M, 3)
    turned_basis = sh_basis(turned.reshape(-1, 3), degree).reshape(n, len(dirs), k)
    out = sh.copy()
    for l in range(1, degree + 1):
        band = slice(l * l, (l + 1) * (l + 1))
        pinv = np.linalg.pinv(basis[:, band])                   # (2l+1, M)
        mats = np.einsum("am,nmb->nab", pinv, turned_basis[:, :, band])  # c'_a = sum_b T_ab c_b
        out[:, band, :] = np.einsum("nab,nbc->nac", mats, sh[:, band, :])
    return out


# --------------------------------------------------------------------------- captures as splats
@dataclasses.dataclass
class GaussianRest:
    """What a capture's disks keep of their Gaussians, in the disk frame (t1, t2, n):
    the standard deviations along t1, t2, n relative to the disk radius (n: 0 for
    2DGS), the opacity, and the SH coefficients (N, K, 3) in the world rest frame
    (float32, as files store them: a read keeps them exactly)."""
    rel_scales: np.ndarray    # (N, 3)
    logit_opacity: np.ndarray  # (N,) as stored (the opacity before its sigmoid)
    sh: np.ndarray            # (N, K, 3)
    two_d: bool = False
    normals_stored: bool = True   # the file had nx ny nz (written back as zeros, as the reference)
    # The file's axis k of a Gaussian is the disk frame's axis j with axis_order[j] = k, times
    # axis_sign[j]: written back in the file's own order (None: the disk frame's order, signs +1)
    axis_order: np.ndarray | None = None   # (N, 3) int8
    axis_sign: np.ndarray | None = None    # (N, 3) float32

    def __len__(self) -> int:
        return len(self.logit_opacity)

    @property
    def opacity(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.logit_opacity))

    def turned(self, rotation: np.ndarray) -> "GaussianRest":
        """The same Gaussians placed with a rotation (the SH turn with it)."""
        if np.allclose(rotation, np.eye(3)):
            return self
        return dataclasses.replace(self, sh=rotate_sh(self.sh, rotation).astype(np.float32))

    def subset(self, keep) -> "GaussianRest":
        pick = lambda a: None if a is None else a[keep]  # noqa: E731
        return dataclasses.replace(self, rel_scales=self.rel_scales[keep], logit_opacity=self.logit_opacity[keep], sh=self.sh[keep],
                                   axis_order=pick(self.axis_order), axis_sign=pick(self.axis_sign))


@dataclasses.dataclass
class ImportReport:
    source: str
    layout: str
    read: int
    kept: int
    dropped_opacity: int = 0
    dropped_crop: int = 0
    dropped_components: int = 0
    sh_degree: int = 0
    thickness_ratio_median: float = 0.0   # smallest / middle standard deviation (3DGS): what the disk loses
    thickness_ratio_p90: float = 0.0
    anisotropy_median: float = 1.0        # largest / middle: the round simulation disk's approximation
    seconds: float = 0.0

    def summary(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in dataclasses.asdict(self).items()}

    def line(self) -> str:
        lost = (f"; the third axis is dropped for the simulation (smallest/middle axis: median "
                f"{self.thickness_ratio_median:.3f}, 90th percentile {self.thickness_ratio_p90:.3f})"
                if self.layout != "2dgs" else "")
        dropped = ", ".join(f"{v} {k}" for k, v in (("below min_opacity", self.dropped_opacity),
                                                     ("outside the crop box", self.dropped_crop),
                                                     ("outside the largest component", self.dropped_components)) if v)
        return (f"{self.source}: {self.kept} of {self.read} {self.layout.upper()} Gaussians (SH degree "
                f"{self.sh_degree}) as disks{' (dropped ' + dropped + ')' if dropped else ''}{lost}")


@dataclasses.dataclass
class ImportOptions:
    min_opacity: float = 1.0 / 255.0     # the renderer skips alpha below 1/255: such Gaussians never show
    crop_min: tuple | None = None
    crop_max: tuple | None = None
    largest_component: bool = False
    up: str = "+y"
    component_reach: float = 3.0         # Gaussians closer than this many (sum of) largest sigmas are connected


def capture_splats(cap: Capture, options: ImportOptions | None = None):
    """The disks of a capture (geometry.Splats, in the frame with `up` turned to +y)
    and what they keep of the Gaussians (GaussianRest), and an ImportReport."""
    import time

    from scipy.spatial import cKDTree

    from .geometry import Splats
    t0 = time.perf_counter()
    o = options or ImportOptions()
    n0 = len(cap)
    report = ImportReport(cap.source, cap.layout, n0, n0, sh_degree=cap.sh_degree)
    keep = cap.opacity >= o.min_opacity
    report.dropped_opacity = int(n0 - keep.sum())
    up = up_rotation(o.up)
    pos = cap.positions @ up.T
    if o.crop_min is not None or o.crop_max is not None:
        lo = np.asarray(o.crop_min if o.crop_min is not None else [-np.inf] * 3)
        hi = np.asarray(o.crop_max if o.crop_max is not None else [np.inf] * 3)
        inside = np.all((pos >= lo) & (pos <= hi), axis=1)
        report.dropped_crop = int((keep & ~inside).sum())
        keep &= inside
    scales = cap.scales
    if o.largest_component and keep.sum() > 1:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        idx = np.flatnonzero(keep)
        reach = o.component_reach * scales[idx].max(1)
        tree = cKDTree(pos[idx])
        pairs = tree.query_pairs(2.0 * float(np.quantile(reach, 0.9)), output_type="ndarray")
        d = np.linalg.norm(pos[idx][pairs[:, 0]] - pos[idx][pairs[:, 1]], axis=1)
        pairs = pairs[d <= reach[pairs[:, 0]] + reach[pairs[:, 1]]]
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
        _, labels = connected_components(graph, directed=False)
        main = labels == np.argmax(np.bincount(labels))
        report.dropped_components = int((~main).sum())
        keep[idx[~main]] = False
    if not keep.any():
        raise InputError(f"{cap.source}: no Gaussian is left after the import options (min_opacity "
                         f"{o.min_opacity}, crop box, largest component)")
    report.kept = int(keep.sum())
    pos, scales = pos[keep], scales[keep]
    rot = up @ quaternion_matrices(cap.quaternions[keep])        # columns: the Gaussian's axes, world frame
    n = len(pos)
    rows = np.arange(n)
    if cap.two_d:
        order = np.where((scales[:, 0] >= scales[:, 1])[:, None], [0, 1, 2], [1, 0, 2])
        sig = np.concatenate([scales, np.zeros((n, 1))], axis=1)
    else:
        order = np.argsort(-scales, axis=1)                      # largest, middle, smallest
        sig = scales
    s_sorted = sig[rows[:, None], order]
    t1 = rot[rows, :, order[:, 0]]
    normal = rot[rows, :, order[:, 2]]
    # A Gaussian's smallest axis has no sign: the normals are turned away from the
    # capture's centre (the opaque look shades and culls by them; the Gaussians ignore it)
    outward = np.where(np.einsum("ni,ni->n", normal, pos - pos.mean(0)) < 0, -1.0, 1.0)
    normal = normal * outward[:, None]
    t2 = np.cross(normal, t1)                                    # a right-handed frame (the middle axis, +-)
    radius = DISK_SIGMAS * np.sqrt(s_sorted[:, 0] * s_sorted[:, 1])
    radius = np.maximum(radius, 1e-12)
    rel = s_sorted / radius[:, None]
    if not cap.two_d:
        ratio = s_sorted[:, 2] / np.maximum(s_sorted[:, 1], 1e-30)
        report.thickness_ratio_median = float(np.median(ratio))
        report.thickness_ratio_p90 = float(np.quantile(ratio, 0.9))
    report.anisotropy_median = float(np.median(s_sorted[:, 0] / np.maximum(s_sorted[:, 1], 1e-30)))
    sub = cap if keep.all() else cap.subset(keep)
    colors = np.clip(sub.colors, 0.0, 1.0)
    splats = Splats(pos, normal, t1, t2, radius, colors=colors)
    if n > 1:  # the median distance to the nearest other centre (of up to 20k of them)
        probe = pos if n <= 20_000 else pos[np.random.default_rng(0).choice(n, 20_000, replace=False)]
        dist, _ = cKDTree(pos, balanced_tree=False, compact_nodes=False).query(probe, k=2)
        splats.spacing = float(np.median(dist[:, 1]))
    else:
        splats.spacing = float(radius[0])
    sign = np.ones((n, 3))
    sign[:, 2] = outward
    sign[:, 1] = np.sign(np.einsum("ni,ni->n", t2, rot[rows, :, order[:, 1]]))
    sign[sign == 0] = 1.0
    rest = GaussianRest(rel, sub.logit_opacity, sub.sh(np.float32), two_d=cap.two_d, normals_stored=cap.normals is not None,
                        axis_order=order.astype(np.int8), axis_sign=sign.astype(np.float32))
    rest = rest.turned(up)
    report.seconds = time.perf_counter() - t0
    return splats, rest, report


def load_capture_splats(path, options: ImportOptions | None = None):
    """read_capture + capture_splats."""
    return capture_splats(read_capture(path), options)


# --------------------------------------------------------------------------- back to Gaussians
def gaussians_from_frames(positions, axis_u, axis_v, normals, rest_t1, rest_t2, rest_n, radius,
                          rest: GaussianRest) -> Capture:
    """The Gaussians of disks now: each disk's local deformation F, from its drawn
    frame (F t1 = axis_u / r, F t2 = axis_v / r, F n = the unit normal: a shell keeps its
    thickness) and its rest frame; covariance F Sigma F^T stored back as log scales and
    a rotation (the eigenvectors matched to the rest axes, so a rigid motion turns the
    rotation and leaves the scales as they were); SH turned by the rotation of F."""
    pos = np.asarray(positions, np.float64)
    r = np.asarray(radius, np.float64)[:, None]
    a = np.stack([np.asarray(axis_u, np.float64) / r, np.asarray(axis_v, np.float64) / r,
                  _unit(np.asarray(normals, np.float64))], axis=2)   # columns F t1, F t2, F n
    b = np.stack([rest_t1, rest_t2, rest_n], axis=2).astype(np.float64)  # rest frame, orthonormal columns
    f = a @ b.transpose(0, 2, 1)
    u, _, vt = np.linalg.svd(f)
    flip = np.linalg.det(u @ vt) < 0
    u[flip, :, 2] *= -1
    turn = u @ vt                                                     # rotation of F (polar)
    stretch = turn.transpose(0, 2, 1) @ f                             # P, symmetric
    sig = rest.rel_scales * r                                         # standard deviations along (t1, t2, n)
    local = b.transpose(0, 2, 1) @ stretch @ b                        # the stretch in the rest frame
    # Sigma = A A^T with A = stretch diag(sig): its left singular vectors and squared
    # singular values (an SVD keeps the tiny third scale of a flat Gaussian accurate,
    # where the eigenvalues of A A^T would lose it under the largest one's rounding)
    q, sv, _ = np.linalg.svd(local * sig[:, None, :])
    q, w = _match_axes(q, sv ** 2)
    rot = turn @ b @ q                                                # the Gaussian's axes now
    sd = np.sqrt(np.maximum(w, 0.0))
    if rest.axis_order is not None:  # back in the file's order: its axis order[j] is our axis j (times sign[j])
        order = rest.axis_order.astype(np.int64)
        rows = np.arange(len(pos))[:, None]
        file_rot = np.empty_like(rot)
        file_rot[rows, :, order] = (rot * rest.axis_sign[:, None, :]).transpose(0, 2, 1)
        rot = file_rot
        file_sd = np.empty_like(sd)
        file_sd[rows, order] = sd
        sd = file_sd
    sd = sd[:, :2] if rest.two_d else sd
    sh = rotate_sh(rest.sh, turn)
    rest_dc = sh[:, 0, :]
    k = sh.shape[1]
    f_rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(len(pos), 3 * (k - 1))
    return Capture(positions=pos, log_scales=np.log(np.maximum(sd, 1e-30)), quaternions=matrix_quaternions(rot),
                   logit_opacity=rest.logit_opacity.copy(), f_dc=rest_dc, f_rest=f_rest,
                   normals=np.zeros_like(pos) if rest.normals_stored else None,
                   layout="2dgs" if rest.two_d else "3dgs")


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-30)


def _match_axes(q: np.ndarray, w: np.ndarray):
    """Eigenvectors (columns of q) reordered and signed to lie nearest the rest axes
    (the identity): a small deformation keeps each axis its own; det +1."""
    n = len(q)
    rows = np.arange(n)
    perm = np.argmax(np.abs(q), axis=2)          # for each rest axis (row), the column nearest it
    ok = np.sort(perm, axis=1) == np.arange(3)
    ok = ok.all(axis=1)
    perm = np.where(ok[:, None], perm, np.argsort(-w, axis=1))  # ties (isotropic): eigh's order, largest first
    q = q[rows[:, None], :, perm].transpose(0, 2, 1)
    w = w[rows[:, None], perm]
    sign = np.sign(q[rows[:, None], np.arange(3)[None, :], np.arange(3)[None, :]])
    sign[sign == 0] = 1.0
    q = q * sign[:, None, :]
    bad = np.linalg.det(q) < 0
    if bad.any():
        q[bad, :, 2] *= -1
    return q, w


def with_layout(rest: GaussianRest, two_d: bool) -> GaussianRest:
    """The Gaussians in the other layout: 2DGS drops the third axis (the disk's
    normal); 3DGS gives a 2D Gaussian a thickness of MESH_THICKNESS of its smaller axis."""
    if rest.two_d == two_d:
        return rest
    rel = rest.rel_scales.copy()
    rel[:, 2] = 0.0 if two_d else MESH_THICKNESS * rel[:, 1]
    # written in the disk frame's order (t1, t2, n): 2DGS's plane axes first, its normal third
    return dataclasses.replace(rest, rel_scales=rel, two_d=two_d, axis_order=None, axis_sign=None)


def disk_gaussians(colors: np.ndarray, sh_degree: int = 0, two_d: bool = False) -> GaussianRest:
    """Gaussians for sampled disks (a mesh's splats): in-plane standard deviation
    radius / DISK_SIGMAS (so that reading them back gives the same disks), thickness
    MESH_THICKNESS of that (3DGS), opacity MESH_OPACITY, colour as degree-0 SH (the
    higher degrees zero)."""
    n = len(colors)
    sh = np.zeros((n, (sh_degree + 1) ** 2, 3))
    sh[:, 0, :] = (np.asarray(colors, np.float64) - 0.5) / C0
    rel = np.tile([1.0 / DISK_SIGMAS, 1.0 / DISK_SIGMAS, 0.0 if two_d else MESH_THICKNESS / DISK_SIGMAS], (n, 1))
    return GaussianRest(rel_scales=rel, logit_opacity=np.full(n, math.log(MESH_OPACITY / (1.0 - MESH_OPACITY))),
                        sh=sh, two_d=two_d)


def with_sh_degree(rest: GaussianRest, degree: int) -> GaussianRest:
    """The Gaussians with SH of `degree` (higher coefficients added as zeros, or dropped)."""
    k = (degree + 1) ** 2
    if rest.sh.shape[1] == k:
        return rest
    sh = np.zeros((len(rest), k, 3))
    m = min(k, rest.sh.shape[1])
    sh[:, :m] = rest.sh[:, :m]
    return dataclasses.replace(rest, sh=sh)


def concatenate(caps: list[Capture]) -> Capture:
    """One capture of several (same layout and SH degree)."""
    cat = lambda name: np.concatenate([getattr(c, name) for c in caps])  # noqa: E731
    normals = None if any(c.normals is None for c in caps) else cat("normals")
    return Capture(positions=cat("positions"), log_scales=cat("log_scales"), quaternions=cat("quaternions"),
                   logit_opacity=cat("logit_opacity"), f_dc=cat("f_dc"), f_rest=cat("f_rest"),
                   normals=np.zeros((sum(len(c) for c in caps), 3)) if normals is None else normals,
                   layout=caps[0].layout)


BAKE_LIGHT = (0.35, 0.8, 0.5)  # direction towards the light whose shading bake_shading paints in


def bake_shading(colors: np.ndarray, normals: np.ndarray, ambient: float = 0.35) -> np.ndarray:
    """Colours with a fixed light's Lambert shading painted in, as a photo capture
    holds the lighting it was taken in (a mesh made into a capture-style file)."""
    light = np.asarray(BAKE_LIGHT) / np.linalg.norm(BAKE_LIGHT)
    lambert = np.clip(np.asarray(normals, np.float64) @ light, 0.0, 1.0)
    return np.clip(np.asarray(colors, np.float64) * (ambient + (1.0 - ambient) * lambert)[:, None], 0.0, 1.0)


def mesh_gaussians(splats, sh_degree: int = 0, two_d: bool = False, bake: bool = False) -> Capture:
    """A mesh's splats (geometry.Splats) as Gaussians (disk_gaussians); `bake`: with
    bake_shading's lighting in their colour."""
    radius = splats.radii.astype(np.float64)
    colors = splats.colors if splats.colors is not None else np.full((len(splats), 3), 0.8)
    if bake:
        colors = bake_shading(colors, splats.normals)
    rest = disk_gaussians(colors, sh_degree, two_d)
    t1, t2, nn = (getattr(splats, k).astype(np.float64) for k in ("tangent_u", "tangent_v", "normals"))
    return gaussians_from_frames(splats.positions, t1 * radius[:, None], t2 * radius[:, None], nn, t1, t2, nn,
                                 radius, rest)
