"""Image measurements independent of the rasterisers (numpy): coverage,
holes, IoU and ray-cast silhouettes of spheres and meshes."""

import numpy as np

from .camera import Camera, _vec3

__all__ = ["coverage_mask", "hole_fraction", "iou", "sphere_silhouette", "mesh_silhouette"]


def coverage_mask(renderer) -> np.ndarray:
    """Object pixels (id >= 0) of the renderer's last frame, (H, W) bool, row 0 top."""
    return renderer.mask()


def hole_fraction(mask: np.ndarray, silhouette: np.ndarray) -> float:
    """Fraction of the silhouette's pixels that the mask leaves uncovered."""
    sil = np.asarray(silhouette, bool)
    total = int(sil.sum())
    if total == 0:
        return 0.0
    return float((sil & ~np.asarray(mask, bool)).sum()) / total


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    u = int((a | b).sum())
    return 1.0 if u == 0 else float((a & b).sum()) / u


def sphere_silhouette(camera: Camera, width: int, height: int, center, radius: float) -> np.ndarray:
    """Analytic silhouette (H, W) of a sphere: pixels whose centre ray meets it."""
    o, d = camera.pixel_rays(width, height)
    c = _vec3(center)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    oc = c - o
    tproj = np.einsum("hwk,hwk->hw", oc, dn)
    dist2 = np.einsum("hwk,hwk->hw", oc, oc) - tproj**2
    return (dist2 <= radius * radius) & (tproj > 0)


def mesh_silhouette(vertices: np.ndarray, faces: np.ndarray, camera: Camera, width: int, height: int, chunk: int | None = None) -> np.ndarray:
    """Silhouette (H, W) of a triangle mesh by Moller-Trumbore ray casting of
    every pixel-centre ray, in numpy (no acceleration structure needed)."""
    if chunk is None:  # keep the (rays x faces x 3) temporaries near 50 MB
        chunk = int(max(16, 2_000_000 // max(1, len(faces))))
    o, d = camera.pixel_rays(width, height)
    d = d.reshape(-1, 3)
    org = camera.position
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    tvec = org[None, :] - v0  # (F, 3), shared origin
    qvec = np.cross(tvec, e1)  # (F, 3)
    hit = np.zeros(d.shape[0], bool)
    for s in range(0, d.shape[0], chunk):
        dd = d[s : s + chunk]  # (R, 3)
        pvec = np.cross(dd[:, None, :], e2[None, :, :])  # (R, F, 3)
        det = np.einsum("rfk,fk->rf", pvec, e1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        uu = np.einsum("rfk,fk->rf", pvec, tvec) * inv
        vv = (dd @ qvec.T) * inv
        tt = np.einsum("fk,fk->f", e2, qvec)[None, :] * inv
        h = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (tt > 0)
        hit[s : s + chunk] = h.any(axis=1)
    return hit.reshape(height, width)
