"""Measures of how solid an object stays: shape error after the best rigid fit."""
import numpy as np


def best_rigid_fit(rest: np.ndarray, current: np.ndarray, weights: np.ndarray | None = None):
    """Rotation R and translation t minimising sum w |R rest + t - current|^2 (Kabsch)."""
    rest, current = np.asarray(rest, np.float64), np.asarray(current, np.float64)
    w = np.ones(len(rest)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    c0, c1 = w @ rest, w @ current
    h = ((rest - c0) * w[:, None]).T @ (current - c1)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, c1 - r @ c0


def shape_error(rest: np.ndarray, current: np.ndarray, weights: np.ndarray | None = None) -> dict:
    """What is left after the best rigid fit of `current` to `rest`, in units of
    the rest shape's largest extent: {'rms', 'max'} (fractions, not percent)."""
    rest, current = np.asarray(rest, np.float64), np.asarray(current, np.float64)
    r, t = best_rigid_fit(rest, current, weights)
    residual = np.linalg.norm(rest @ r.T + t - current, axis=1)
    size = float(np.max(rest.max(0) - rest.min(0)))
    w = np.ones(len(rest)) if weights is None else np.asarray(weights, np.float64)
    return {"rms": float(np.sqrt(np.sum(w * residual ** 2) / w.sum()) / size), "max": float(residual.max() / size)}


def angular_momentum(positions: np.ndarray, velocities: np.ndarray, masses: np.ndarray) -> np.ndarray:
    """Total angular momentum about the centre of mass."""
    x, v, m = (np.asarray(a, np.float64) for a in (positions, velocities, masses))
    c = m @ x / m.sum()
    return np.sum(m[:, None] * np.cross(x - c, v), axis=0)
