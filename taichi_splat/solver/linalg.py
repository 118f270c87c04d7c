"""Small linear algebra of the solver: quaternions, rotation extraction (Mueller et al. 2016),
the quadratic lift, 9x9 solves, plastic flow and volume scaling; all ti.func."""
import taichi as ti

from ..model import mat3, vec6
from .constants import MAX_VOLUME_SCALE, ROTATION_TOLERANCE


@ti.func
def quat_to_matrix(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return mat3([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@ti.func
def quat_mul(a, b):
    return ti.Vector([a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                      a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                      a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                      a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]])


@ti.func
def extract_rotation(a, q, iterations, disk_trace):
    """Rotation of `a + R M` as a unit quaternion, refined from `q` (Mueller et al. 2016),
    R being the current iterate and M a symmetric disk-moment sum of trace `disk_trace`:
    R M adds no torque, only tr(M) to the denominator (METHOD.md section 4).

    Stops when the update is below ROTATION_TOLERANCE (radians) or after
    `iterations`. Always a proper rotation (det +1), finite for degenerate and
    inverted `a`."""
    return extract_rotation_within(a, q, iterations, disk_trace, ROTATION_TOLERANCE)


@ti.func
def extract_rotation_within(a, q, iterations, disk_trace, tolerance):
    """extract_rotation, stopping when the update is below `tolerance` radians.

    Each iteration turns R by omega. Mueller et al.'s step, omega = g / tr(R A^T)
    (g = sum of r_k x a_k over the columns), converges linearly, slowest about the
    axes along which a thin cluster is thin (it halves the error per iteration:
    7-10 iterations per substep, warm-started). Where the Hessian of tr(R^T A)
    in omega, H = tr(R A^T) I - sym(R A^T) (the disk-moment trace added to its
    diagonal as to Mueller's denominator), is positive definite, as it is near
    the solution, the Newton step H^-1 g is taken instead (at most 1 rad): it
    converges fast, and a step small enough that the error it leaves is below
    `tolerance` ends the extraction (warm-started at rest or in slow motion: one
    evaluation). Elsewhere (far from the solution, inverted or degenerate `a`)
    Mueller's step."""
    eye = ti.Matrix.identity(ti.f32, 3)
    for _ in range(iterations):
        r = quat_to_matrix(q)
        g = ti.Vector([0.0, 0.0, 0.0])
        for k in ti.static(range(3)):
            rk = ti.Vector([r[0, k], r[1, k], r[2, k]])
            ak = ti.Vector([a[0, k], a[1, k], a[2, k]])
            g += rk.cross(ak)
        b = r @ a.transpose()
        dots = b.trace() + disk_trace
        omega = g / (ti.abs(dots) + 1.0e-30)
        hess = dots * eye - 0.5 * (b + b.transpose())
        # Cofactors of the symmetric Hessian: its leading minors (positive definite
        # by Sylvester's test), its determinant and the Newton solve, in one.
        c00 = hess[1, 1] * hess[2, 2] - hess[1, 2] * hess[1, 2]
        c01 = hess[0, 2] * hess[1, 2] - hess[0, 1] * hess[2, 2]
        c02 = hess[0, 1] * hess[1, 2] - hess[0, 2] * hess[1, 1]
        c11 = hess[0, 0] * hess[2, 2] - hess[0, 2] * hess[0, 2]
        c12 = hess[0, 1] * hess[0, 2] - hess[0, 0] * hess[1, 2]
        c22 = hess[0, 0] * hess[1, 1] - hess[0, 1] * hess[0, 1]
        det = hess[0, 0] * c00 + hess[0, 1] * c01 + hess[0, 2] * c02
        newton = hess[0, 0] > 0 and c22 > 0 and det > 1.0e-9 * dots * dots * dots
        converged = False
        if newton:
            omega = ti.Vector([c00 * g[0] + c01 * g[1] + c02 * g[2],
                               c01 * g[0] + c11 * g[1] + c12 * g[2],
                               c02 * g[0] + c12 * g[1] + c22 * g[2]]) / det
            length = omega.norm()
            if length > 1.0:
                omega /= length
            # The error a Newton step leaves is about |omega|^3 (measured: at most
            # 0.25 |omega|^3 kappa), kappa = tr(RA^T) tr(H)^2 / (8 det H) bounding
            # tr(RA^T) / (2 lambda_min(H)): 1.7 for a round cluster, about 8 for a needle.
            trace_h = 3.0 * dots - b.trace()
            converged = length * length * length * dots * trace_h * trace_h < 8.0 * tolerance * det
        step2 = omega.norm_sqr()
        if step2 < tolerance * tolerance:
            break
        # Rotate by omega: (1, omega / 2) normalised turns by 2 atan(|omega| / 2), which
        # equals |omega| to second order and never overshoots; no sin/cos per iteration.
        dq = ti.Vector([1.0, 0.5 * omega[0], 0.5 * omega[1], 0.5 * omega[2]])
        q = quat_mul(dq, q)
        q /= q.norm() + 1.0e-30
        if converged:
            break  # no iteration is needed to find out
    return q


@ti.func
def quadratic_terms(q):
    return vec6([q[0] * q[0], q[1] * q[1], q[2] * q[2], q[0] * q[1], q[1] * q[2], q[2] * q[0]])


@ti.func
def quadratic_part_jacobian(goal, q):
    """d/dq of goal[:, 3:] @ quadratic_terms(q): its 6x3 Jacobian has 9 non-zeros,
    so three columns of three terms each."""
    out = mat3(0.0)
    for r in ti.static(range(3)):
        out[r, 0] = 2 * q[0] * goal[r, 3] + q[1] * goal[r, 6] + q[2] * goal[r, 8]
        out[r, 1] = 2 * q[1] * goal[r, 4] + q[0] * goal[r, 6] + q[2] * goal[r, 7]
        out[r, 2] = 2 * q[2] * goal[r, 5] + q[1] * goal[r, 7] + q[0] * goal[r, 8]
    return out


@ti.func
def matmul_3x9_9x9(a, b):
    """3x9 times 9x9 as loops, not unrolled (keeps compile time low)."""
    out = ti.Matrix.zero(ti.f32, 3, 9)
    for r in range(3):
        for k in range(9):
            acc = 0.0
            for j in range(9):
                acc += a[r, j] * b[j, k]
            out[r, k] = acc
    return out


@ti.func
def solve_right_spd9(b, a):
    """b a^-1 for a symmetric positive semi-definite 9x9 `a` (b: 3x9), by Cholesky
    with a ridge of 1e-4 of a's mean diagonal (directions a does not span, as
    the quadratic terms of a flat piece, get a zero column)."""
    ridge = 1.0e-4 * a.trace() / 9.0 + 1.0e-30
    low = ti.Matrix.zero(ti.f32, 9, 9)
    for j in range(9):
        diag = a[j, j] + ridge
        for k in range(j):
            diag -= low[j, k] * low[j, k]
        diag = ti.sqrt(ti.max(diag, ridge))
        low[j, j] = diag
        for i in range(j + 1, 9):
            t = a[i, j]
            for k in range(j):
                t -= low[i, k] * low[j, k]
            low[i, j] = t / diag
    out = ti.Matrix.zero(ti.f32, 3, 9)
    for r in range(3):
        y = ti.Vector.zero(ti.f32, 9)
        for i in range(9):
            t = b[r, i]
            for k in range(i):
                t -= low[i, k] * y[k]
            y[i] = t / low[i, i]
        for ii in range(9):
            i = 8 - ii
            t = y[i]
            for k in range(i + 1, 9):
                t -= low[k, i] * out[r, k]
            out[r, i] = t / low[i, i]
    return out


@ti.func
def plastic_flow(strain_s, sp, h, c_yield, c_creep, c_max):
    """Mueller 2005 sec. 4.4: S_p <- (I + h c_creep (S - I)) S_p past the yield, capped, det 1."""
    eye = ti.Matrix.identity(ti.f32, 3)
    strain = strain_s - eye
    if strain.norm() > c_yield:
        sp = (eye + h * c_creep * strain) @ sp
    flow = sp - eye
    flow_norm = flow.norm()
    if flow_norm > c_max:
        sp = eye + c_max * flow / flow_norm
    det_sp = sp.determinant()
    if det_sp > 1.0e-6:
        sp /= ti.pow(det_sp, 1.0 / 3.0)
    else:
        sp = eye
    return sp


@ti.func
def volume_scale(det):
    """1 / cbrt(det A), bounded: a thin cluster's ill-determined det must not blow A up."""
    return ti.min(ti.max(1.0 / ti.pow(det, 1.0 / 3.0), 1.0 / MAX_VOLUME_SCALE), MAX_VOLUME_SCALE)


@ti.func
def inverse_psd3(a):
    """Inverse of a symmetric positive semi-definite 3x3 matrix; identity times
    3 / trace where it is singular relative to its own size (a test free of units)."""
    tr = a.trace()
    out = ti.Matrix.identity(ti.f32, 3) * (3.0 / ti.max(tr, 1.0e-30))
    if a.determinant() > 1.0e-9 * (tr / 3.0) ** 3:
        out = a.inverse()
    return out


@ti.func
def safe_inverse3(a):
    out = mat3([[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    if ti.abs(a.determinant()) > 1.0e-12:
        out = a.inverse()
    return out
