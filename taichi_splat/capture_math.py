"""Rotations and spherical harmonics of Gaussian-splat captures: quaternions <-> matrices (w x y z), the up-axis
rotation, the real SH basis of degree 0-3 (the 3DGS reference's utils/sh_utils.py), colours for view directions,
and rotating SH coefficients (least squares on 64 directions per band).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import InputError

C0 = 0.28209479177387814
UP_AXES = ("+y", "-y", "+z", "-z", "+x", "-x")

def sh_degree_of(k: int) -> int:
    degree = int(round(math.sqrt(k))) - 1
    if (degree + 1) ** 2 != k or not 0 <= degree <= 3:
        raise ValueError(f"{k} SH coefficients per channel is not (degree + 1)^2 for a degree 0-3")
    return degree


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
