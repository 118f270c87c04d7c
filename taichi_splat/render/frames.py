"""Splat frames for the renderer: tangent axes of rest normals, and the
deformed ellipse axes and normals from per-splat deformation gradients."""

import numpy as np
import taichi as ti

from .. import runtime
from ..field_io import load_fields
from ..geometry import shading_neighbours

__all__ = ["tangent_frame", "splat_axes_from_deformation", "shading_neighbours", "fit_normal_gradients", "normal_gradients"]


def tangent_frame(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents perpendicular to each (unit) normal, (N, 3) each."""
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, 0:1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return t1, t2


@ti.func
def cofactor_times(f, m):
    """cofactor(F) m = det(F) F^-T m (columns f1 x f2, f2 x f0, f0 x f1 times m): how F
    turns a normal, with no inverse (finite for a singular F). The solver's
    update_splat_axes takes it too."""
    f0 = ti.Vector([f[0, 0], f[1, 0], f[2, 0]])
    f1 = ti.Vector([f[0, 1], f[1, 1], f[2, 1]])
    f2 = ti.Vector([f[0, 2], f[1, 2], f[2, 2]])
    return m[0] * f1.cross(f2) + m[1] * f2.cross(f0) + m[2] * f0.cross(f1)


@ti.kernel
def splat_axes_from_deformation(
    F: ti.template(),
    t1: ti.template(),
    t2: ti.template(),
    radius: ti.template(),
    normal0: ti.template(),
    axes_u: ti.template(),
    axes_v: ti.template(),
    normals: ti.template(),
    n: ti.i32,
):
    """Renderer inputs from a deformed state (METHOD.md section 5):
    axes_u = F t1 r, axes_v = F t2 r and normals = normalize(F^-T n0), the
    latter by the cofactor of F (columns f1 x f2, f2 x f0, f0 x f1) times n0, oriented
    like n0 (n0 may lean off the disk's plane t1 x t2: smooth normals on a coarse mesh).
    F: ti.Matrix.field(3, 3); t1, t2, normal0, outputs: ti.Vector.field(3);
    radius: ti.field(f32). A splat with radius 0 (dropped) gets zero axes."""
    for i in range(n):
        r = radius[i]
        u = F[i] @ t1[i]
        v = F[i] @ t2[i]
        f = F[i]
        nn = cofactor_times(f, normal0[i])
        if f.determinant() < 0.0:
            nn = -nn
        if r > 0.0 and nn.norm_sqr() > 0.0:
            axes_u[i] = u * r
            axes_v[i] = v * r
            normals[i] = nn.normalized()
        else:
            axes_u[i] = ti.math.vec3(0.0)
            axes_v[i] = ti.math.vec3(0.0)
            normals[i] = normal0[i]


_CREASE_COS = 0.77  # cos 40 deg: a neighbour whose normal differs more lies across a crease
_REACH2 = 9.0  # (s^2 + t^2) beyond which a neighbour is not the splat's (a tear, a cut)


@ti.kernel
def fit_normal_gradients(
    centers: ti.template(),
    axes_u: ti.template(),
    axes_v: ti.template(),
    normals: ti.template(),
    neighbours: ti.template(),
    du: ti.template(),
    dv: ti.template(),
    n: ti.i32,
):
    """Phong splatting's linear normal field n + s du + t dv (Botsch, Spernat &
    Kobbelt 2004) of every splat, by least squares over its neighbours'
    normals at their local coordinates (s, t) in the splat's current frame:
    refitted from the deformed state, so it follows bending and stretching.
    Neighbours across a crease (normals apart by more than 40 degrees) or out
    of reach (s^2 + t^2 > 9: torn or cut away) are left out; fewer than two
    independent directions give a constant normal."""
    for i in range(n):
        c, u, v, ni = centers[i], axes_u[i], axes_v[i], normals[i]
        uu, vv, uv = u.dot(u), v.dot(v), u.dot(v)
        det = uu * vv - uv * uv
        gs = ti.math.vec3(0.0)
        gt = ti.math.vec3(0.0)
        if uu > 0.0 and vv > 0.0 and det > 1e-12 * uu * vv:
            a = (vv * u - uv * v) / det  # dual axes: s = d.a, t = d.b for d in the plane
            b = (uu * v - uv * u) / det
            m00, m01, m11 = 0.0, 0.0, 0.0
            rs = ti.math.vec3(0.0)
            rt = ti.math.vec3(0.0)
            for k in ti.static(range(neighbours.n)):
                j = neighbours[i][k]
                if j >= 0:
                    d = centers[j] - c
                    s, t = d.dot(a), d.dot(b)
                    nj = normals[j]
                    if s * s + t * t <= _REACH2 and nj.dot(ni) > _CREASE_COS:
                        dn = nj - ni
                        dn -= dn.dot(ni) * ni  # tangential change only: the field stays near unit length
                        m00 += s * s
                        m01 += s * t
                        m11 += t * t
                        rs += s * dn
                        rt += t * dn
            ridge = 1e-3 * (m00 + m11)
            m00 += ridge
            m11 += ridge
            dm = m00 * m11 - m01 * m01
            if dm > 1e-6 * (m00 + m11) * (m00 + m11):
                gs = (m11 * rs - m01 * rt) / dm
                gt = (m00 * rt - m01 * rs) / dm
        du[i] = gs
        dv[i] = gt


def normal_gradients(centers, axes_u, axes_v, normals, neighbours=None) -> tuple[np.ndarray, np.ndarray]:
    """``fit_normal_gradients`` for numpy arrays (static splat sets, tests,
    benchmarks): (du, dv) as float32 (N, 3) arrays."""
    runtime.ensure_init()
    centers = np.ascontiguousarray(centers, np.float32)
    n = len(centers)
    if neighbours is None:
        neighbours = shading_neighbours(centers)
    fields, nb = _scratch_fields(n, neighbours.shape[1])
    pad = lambda a, dtype: np.pad(np.ascontiguousarray(a, dtype), [(0, nb.shape[0] - n)] + [(0, 0)] * (np.ndim(a) - 1))  # noqa: E731
    load_fields([*((f, pad(a, np.float32)) for f, a in zip(fields[:4], (centers, axes_u, axes_v, normals))),
                 (nb, pad(neighbours, np.int32))])
    fit_normal_gradients(*fields[:4], nb, fields[4], fields[5], n)
    return fields[4].to_numpy()[:n], fields[5].to_numpy()[:n]


_SCRATCH: dict = {}
runtime.on_restart(_SCRATCH.clear)


def _scratch_fields(n: int, k: int):
    """Fields for normal_gradients, reused while large enough (grown by powers
    of two): a new field after a kernel launch starts a new SNode tree, and
    Taichi's CPU backend holds at most 512 of them."""
    have = _SCRATCH.get(k)
    if have is None or have[1].shape[0] < n:
        cap = 1 << max(10, int(np.ceil(np.log2(max(n, 1)))))
        _SCRATCH[k] = ([ti.Vector.field(3, ti.f32, shape=cap) for _ in range(6)], ti.Vector.field(k, ti.i32, shape=cap))
    return _SCRATCH[k]
