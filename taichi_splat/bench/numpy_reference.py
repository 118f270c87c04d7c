"""Vectorised NumPy (float64) reference of one substep of clustered shape matching
(Mueller et al. 2005), written from the published equations, for point primitives.

Used by the tests (tests/numpy_reference.py) and by the solver benchmark. The
plastic rest offsets are formed explicitly (q = S_p q0) and A_qq is recomputed;
rotations are the polar factor from an SVD with the determinant fixed to +1.
"""
import numpy as np

MODES = ("rigid", "linear", "quadratic")
MAX_VOLUME_SCALE = 1.5  # as in taichi_splat/solver/constants.py


def polar_rotation(a: np.ndarray) -> np.ndarray:
    """Closest proper rotation to each 3x3 matrix (..., 3, 3): U diag(1, 1, det) V^T."""
    u, _, vt = np.linalg.svd(a)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def quadratic_terms(q: np.ndarray) -> np.ndarray:
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    return np.stack([x * x, y * y, z * z, x * y, y * z, z * x], axis=-1)


def _segment_sum(values: np.ndarray, cluster: np.ndarray, k: int) -> np.ndarray:
    """Sum of values (M, ...) per cluster -> (K, ...)."""
    flat = values.reshape(len(values), -1)
    out = np.stack([np.bincount(cluster, flat[:, d], k) for d in range(flat.shape[1])], 1)
    return out.reshape((k,) + values.shape[1:])


class Memberships:
    """Static membership data: weights 1/n_memberships, rest centres, rest offsets q0."""

    def __init__(self, rest, mass, mem_splat, mem_cluster, k):
        self.rest, self.mass = np.asarray(rest, np.float64), np.asarray(mass, np.float64)
        self.splat, self.cluster, self.k = np.asarray(mem_splat), np.asarray(mem_cluster), int(k)
        n = len(self.rest)
        count = np.bincount(self.splat, minlength=n).astype(np.float64)
        self.weight = 1.0 / np.maximum(count[self.splat], 1.0)
        self.wm = self.weight * self.mass[self.splat]
        self.cmass = np.bincount(self.cluster, self.wm, self.k)
        self.wsum = np.bincount(self.splat, self.weight, n)
        self.rest_cm = _segment_sum(self.wm[:, None] * self.rest[self.splat], self.cluster, self.k) / self.cmass[:, None]
        self.q0 = self.rest[self.splat] - self.rest_cm[self.cluster]


def step(x, v, mem: Memberships, *, mode="linear", alpha=0.5, beta=0.5, drag=0.0, h=1 / 240,
         gravity=(0.0, 0.0, 0.0), plastic=None, sp=None, volume=True, centred=True):
    """One substep. x, v (N, 3); sp (K, 3, 3) plastic state or None (identity);
    plastic = (c_yield, c_creep, c_max) or None; alpha: the fraction of the way to the
    goal this substep; drag: the fraction of the velocity lost. Returns x, v, sp, R (K, 3, 3)."""
    x, v = np.asarray(x, np.float64), np.asarray(v, np.float64)
    k, cl, wm = mem.k, mem.cluster, mem.wm
    sp = np.tile(np.eye(3), (k, 1, 1)) if sp is None else np.asarray(sp, np.float64)
    cm = _segment_sum(wm[:, None] * x[mem.splat], cl, k) / mem.cmass[:, None]
    p = x[mem.splat] - cm[cl]
    q = np.einsum("mij,mj->mi", sp[cl], mem.q0)               # q = S_p q0
    apq = _segment_sum(wm[:, None, None] * p[:, :, None] * q[:, None, :], cl, k)
    aqq = np.linalg.inv(_segment_sum(wm[:, None, None] * q[:, :, None] * q[:, None, :], cl, k))
    rot = polar_rotation(apq)
    a = apq @ aqq
    det = np.linalg.det(a)
    scale = volume_scale(det) if volume else np.ones(k)
    a = a * scale[:, None, None]
    if mode == "rigid":
        g = np.einsum("mij,mj->mi", rot[cl], q)
    elif mode == "linear":
        goal = beta * a + (1 - beta) * rot
        g = np.einsum("mij,mj->mi", goal[cl], q)
    elif mode == "quadratic":
        quad = quadratic_terms(q)
        mu = _segment_sum(wm[:, None] * quad, cl, k) / mem.cmass[:, None] if centred else np.zeros((k, 6))
        qt = np.concatenate([q, quad - mu[cl]], axis=1)
        apq9 = _segment_sum(wm[:, None, None] * p[:, :, None] * qt[:, None, :], cl, k)
        aqq9 = np.linalg.inv(_segment_sum(wm[:, None, None] * qt[:, :, None] * qt[:, None, :], cl, k))
        a9 = apq9 @ aqq9
        a9 *= scale[:, None, None]  # the linear fit's volume correction, on the whole map (see volume_scale)
        goal = beta * a9
        goal[:, :, :3] += (1 - beta) * rot
        g = np.einsum("mij,mj->mi", goal[cl], qt)
    else:
        raise ValueError(f"mode {mode!r}")
    g = g + cm[cl]
    goal_x = np.stack([np.bincount(mem.splat, mem.weight * g[:, d], len(x)) for d in range(3)], 1)
    has = mem.wsum > 0
    goal_x[has] /= mem.wsum[has, None]
    goal_x[~has] = x[~has]
    v = v + alpha * (goal_x - x) / h + h * np.asarray(gravity, np.float64)
    v = v * (1.0 - drag)
    x = x + h * v
    if plastic is not None and mode != "rigid":
        sp = plastic_flow(np.einsum("kji,kjl->kil", rot, a), sp, h, *plastic)
    return x, v, sp, rot


def volume_scale(det, bound=MAX_VOLUME_SCALE):
    """1 / cbrt(det A) where det > 0 (else 1), bounded to [1/bound, bound]. The quadratic
    mode scales its whole map by the linear fit's factor: the quadratic fit's own
    linear block is ill-determined on thin clusters, and scaling only that block
    would make the goals exert a torque."""
    s = np.where(det > 1e-12, 1.0 / np.cbrt(np.maximum(det, 1e-300)), 1.0)
    return np.where(det > 1e-12, np.clip(s, 1.0 / bound, bound), 1.0)


def plastic_flow(s, sp, h, c_yield, c_creep, c_max):
    """Mueller 2005 sec. 4.4 per cluster: S = R^T A; creep past the yield; cap; det 1."""
    eye = np.eye(3)
    strain = s - eye
    over = np.linalg.norm(strain, axis=(1, 2)) > c_yield
    sp = np.where(over[:, None, None], (eye + h * c_creep * strain) @ sp, sp)
    flow = sp - eye
    fn = np.linalg.norm(flow, axis=(1, 2))
    cap = fn > c_max
    sp = np.where(cap[:, None, None], eye + c_max * flow / np.maximum(fn, 1e-300)[:, None, None], sp)
    det = np.linalg.det(sp)
    return np.where((det > 1e-6)[:, None, None], sp / np.cbrt(np.maximum(det, 1e-300))[:, None, None], eye)
