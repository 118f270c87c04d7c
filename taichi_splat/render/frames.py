"""Splat frames for the renderer: tangent axes of rest normals, and the
deformed ellipse axes and normals from per-splat deformation gradients."""

import numpy as np
import taichi as ti

__all__ = ["tangent_frame", "splat_axes_from_deformation"]


def tangent_frame(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents perpendicular to each (unit) normal, (N, 3) each."""
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, 0:1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return t1, t2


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
    latter computed as the cofactor form (F t1) x (F t2), oriented like n0.
    F: ti.Matrix.field(3, 3); t1, t2, normal0, outputs: ti.Vector.field(3);
    radius: ti.field(f32). A splat with radius 0 (dropped) gets zero axes."""
    for i in range(n):
        r = radius[i]
        u = F[i] @ t1[i]
        v = F[i] @ t2[i]
        nn = u.cross(v)
        if t1[i].cross(t2[i]).dot(normal0[i]) < 0.0:
            nn = -nn
        if r > 0.0 and nn.norm_sqr() > 0.0:
            axes_u[i] = u * r
            axes_v[i] = v * r
            normals[i] = nn.normalized()
        else:
            axes_u[i] = ti.math.vec3(0.0)
            axes_v[i] = ti.math.vec3(0.0)
            normals[i] = normal0[i]
