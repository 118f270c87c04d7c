"""The renderer-independent reference for the fidelity benchmark: ray-cast images of an analytic sphere or a
mesh (numpy and trimesh only) shaded with the same Blinn-Phong formula and background as our renderer, and the
image metrics (shading error, silhouette IoU, interior and hole pixels) on (H, W) arrays, row 0 the top.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from collections import namedtuple

import numpy as np


Sphere = namedtuple("Sphere", "center radius")
Sphere.__doc__ = "Analytic sphere target of reference_render."

GREY = (0.7, 0.7, 0.7)   # object colour for the interior-colour measurement
GREEN = (0.0, 1.0, 0.0)  # interior colour for it
# A pixel shows interior colour when G - max(R, B) > INTERIOR_MARGIN (8-bit levels).
# Why 16: under DEFAULT_LIGHTS the grey surface's channels differ only by the
# lights' tints (key light (0.85, 0.84, 0.80): R >= G >= B by at most ~2 and ~7
# levels; fill light (0.25, 0.27, 0.32): B >= G >= R by at most ~9 and ~4;
# specular adds the same tints, <= 3 levels), and the two lights face nearly
# opposite ways, so G - max(R, B) of grey stays below ~5 levels everywhere
# (measured on the box, sphere, liver and bunny drawn all grey: at most 1). A pure-green
# interior gives G - max(R, B) >= 0.22 * 255 = 56 even where only the ambient
# term lights it, and about 255 where lit. 16 is >= 3x above the first and
# 3.5x below the second; a blended pixel counts once the interior's share of
# its colour weight exceeds ~30 % in shadow, ~6 % in full light (clearly visible).
INTERIOR_MARGIN = 16
DEFAULT_COLOR = (0.85, 0.45, 0.40)  # geometry.sample_splats' default splat colour
@dataclasses.dataclass
class Reference:
    """A reference frame: rgb (H, W, 3) uint8, mask (H, W) bool, depth (H, W)
    float32 view depth (inf on the background), normal (H, W, 3) unit normal
    facing the viewer (0 on the background); row 0 the top."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    normal: np.ndarray


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)


def blinn_phong(normals, albedo, view, shading=None, lights=None) -> np.ndarray:
    """The renderer's shading in numpy (float64): ambient * albedo + sum over
    lights of color * (albedo * n.l + specular * max(n.h, 0)^shininess) for
    lights with n.l > 0; l normalised, h = normalize(l + view). `normals`
    (..., 3) unit and facing the viewer, `view` (..., 3) unit toward the eye,
    `albedo` (3,) or (..., 3). Returns (..., 3), unclamped."""
    from ..render import DEFAULT_LIGHTS, Shading

    sh = shading or Shading()
    lights = tuple(lights) if lights is not None else DEFAULT_LIGHTS
    n = np.asarray(normals, np.float64)
    v = np.asarray(view, np.float64)
    alb = np.broadcast_to(np.asarray(albedo, np.float64), n.shape)
    c = sh.ambient * alb
    for lt in lights:
        ldir = np.asarray(lt.direction, np.float64).reshape(3)
        ldir = ldir / np.linalg.norm(ldir)
        col = np.asarray(lt.color, np.float64).reshape(3)
        ndl = n @ ldir
        h = _unit(ldir + v)
        spec = np.maximum(np.einsum("...k,...k->...", n, h), 0.0) ** sh.shininess
        lit = (ndl > 0.0)[..., None]
        c = c + np.where(lit, col * (alb * ndl[..., None] + sh.specular * spec[..., None]), 0.0)
    return c


def to_u8(rgb: np.ndarray) -> np.ndarray:
    """Float colour to uint8 as the renderer's readback: clamp(c, 0, 1) * 255 + 0.5, truncated."""
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _sphere_hits(o, d, center, radius):
    """Nearest t > 0 of o + t d on the sphere (inf where missed); d need not be unit."""
    c = np.asarray(center, np.float64).reshape(3)
    oc = o - c
    a = np.einsum("...k,...k->...", d, d)
    b = np.einsum("...k,...k->...", oc, d)
    cc = np.einsum("...k,...k->...", oc, oc) - float(radius) ** 2
    disc = b * b - a * cc
    ok = disc >= 0.0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    t = np.where(t0 > 0.0, t0, t1)  # the camera may be inside: then the far root
    return np.where(ok & (t > 0.0), t, np.inf)


def _mesh_hits(mesh, camera, o, d, width, height, crease_deg):
    """First hits of the pixel rays on a trimesh mesh: t (view depth, inf where
    missed) and the interpolated normal.

    The mesh is moved rigidly into the camera's frame (forward = +z) first: the
    hits do not change, but trimesh's candidate search, which tests each ray's
    axis-aligned box against an rtree of triangle boxes, then sees thin boxes
    (rays nearly along z) instead of boxes spanning the mesh for oblique views
    (10-20x faster there)."""
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector
    from trimesh.triangles import points_to_barycentric

    h, w = height, width
    t = np.full((h, w), np.inf)
    nrm = np.zeros((h, w, 3))
    f, r, u = camera.basis()
    rot = np.stack([r, u, f])
    if np.linalg.det(rot) < 0:  # keep it a proper rotation (no change of handedness)
        rot[0] = -rot[0]
    verts = (np.asarray(mesh.vertices, np.float64) - camera.position) @ rot.T
    faces = np.asarray(mesh.faces)
    local = trimesh.Trimesh(verts, faces, process=False)  # same faces, same order
    # only rays through the mesh's projected bounding box can hit it (when the
    # whole mesh is in front of the eye); every ray otherwise
    px, py, z = camera.project(np.asarray(mesh.vertices, np.float64), width, height)
    if np.all(z > 0):
        x0, x1 = int(max(0, math.floor(px.min() - 1))), int(min(w, math.ceil(px.max() + 1)))
        y0, y1 = int(max(0, math.floor(py.min() - 1))), int(min(h, math.ceil(py.max() + 1)))
    else:
        x0, x1, y0, y1 = 0, w, 0, h
    if x0 >= x1 or y0 >= y1:
        return t, nrm
    dd = d[y0:y1, x0:x1].reshape(-1, 3) @ rot.T
    oo = np.zeros_like(dd)
    tri, ray, loc = RayMeshIntersector(local).intersects_id(oo, dd, multiple_hits=False, return_locations=True)
    if len(tri) == 0:
        return t, nrm
    depth = loc[:, 2]  # the forward component: d has unit forward component, so t is the view depth
    bary = points_to_barycentric(local.triangles[tri], loc)
    fn = np.asarray(mesh.face_normals)[tri]
    vn = np.asarray(mesh.vertex_normals)[faces[tri]]  # (m, 3 corners, 3), world frame
    # a corner whose vertex normal is far from the face's (a sharp crease, e.g. a box edge) uses the face normal
    smooth_ok = np.einsum("mck,mk->mc", vn, fn) > math.cos(math.radians(crease_deg))
    vn = np.where(smooth_ok[..., None], vn, fn[:, None, :])
    n = _unit(np.einsum("mc,mck->mk", bary, vn))
    rows, cols = np.divmod(ray, x1 - x0)
    t[rows + y0, cols + x0] = depth
    nrm[rows + y0, cols + x0] = n
    return t, nrm


def reference_render(target, camera, width: int, height: int, shading=None, lights=None, color=DEFAULT_COLOR,
                     crease_deg: float = 30.0) -> Reference:
    """Ray-cast reference frame of `target`: a `Sphere(center, radius)` (or a
    (center, radius) pair) with exact normals, or a trimesh.Trimesh (first hit
    of each pixel-centre ray, `Camera.pixel_rays`; normals interpolated from
    vertex normals, flat where a corner's vertex normal is more than
    `crease_deg` from the face normal). Shaded with `blinn_phong` (the normal
    turned toward the viewer) in colour `color` over `shading.background`; no
    ground plane (compare with renderers built with Shading(ground_y=None))."""
    from ..render import Shading

    sh = shading or Shading(ground_y=None)
    o, d = camera.pixel_rays(width, height)
    if isinstance(target, Sphere) or (isinstance(target, tuple) and len(target) == 2):
        center, radius = target
        t = _sphere_hits(o, d, center, radius)
        p = o + np.where(np.isfinite(t), t, 0.0)[..., None] * d
        nrm = _unit(p - np.asarray(center, np.float64).reshape(3))
    else:
        t, nrm = _mesh_hits(target, camera, o, d, width, height, crease_deg)
    mask = np.isfinite(t)
    view = _unit(-d)
    flip = np.einsum("hwk,hwk->hw", nrm, view) < 0.0
    nrm = np.where(flip[..., None], -nrm, nrm)
    nrm[~mask] = 0.0
    col = blinn_phong(nrm, np.asarray(color, np.float64), view, sh, lights)
    bg = np.asarray(sh.background, np.float64).reshape(3)
    rgb = np.where(mask[..., None], col, bg)
    return Reference(to_u8(rgb), mask, t.astype(np.float32), nrm)


def shading_error(img, ref_img, mask, ref_mask) -> float:
    """Mean absolute 8-bit RGB difference over pixels inside both silhouettes
    (mean over those pixels and the 3 channels); nan when they do not overlap."""
    both = np.asarray(mask, bool) & np.asarray(ref_mask, bool)
    if not both.any():
        return float("nan")
    a = np.asarray(img, np.int16)[both]
    b = np.asarray(ref_img, np.int16)[both]
    return float(np.abs(a - b).mean())


def silhouette_iou(mask, ref_mask) -> float:
    a, b = np.asarray(mask, bool), np.asarray(ref_mask, bool)
    u = int((a | b).sum())
    return 1.0 if u == 0 else float((a & b).sum()) / u


def interior_mask(img, mask=None, margin: int = INTERIOR_MARGIN) -> np.ndarray:
    """(H, W) bool: pixels of a GREY/GREEN frame showing interior colour,
    G - max(R, B) > margin (see INTERIOR_MARGIN); within `mask` when given."""
    a = np.asarray(img, np.int16)
    out = a[..., 1] - np.maximum(a[..., 0], a[..., 2]) > margin
    if mask is not None:
        out &= np.asarray(mask, bool)
    return out


def interior_pixels(img, mask=None, margin: int = INTERIOR_MARGIN) -> int:
    """Count of interior-colour pixels of a frame drawn with object colour GREY
    and interior colour GREEN (see interior_mask)."""
    return int(interior_mask(img, mask, margin).sum())


def hole_mask(mask) -> np.ndarray:
    """(H, W) bool: pixels inside the filled silhouette (scipy binary_fill_holes
    of the object mask) that the mask leaves uncovered."""
    from scipy.ndimage import binary_fill_holes

    m = np.asarray(mask, bool)
    return binary_fill_holes(m) & ~m


def hole_pixels(mask) -> int:
    """Pixels inside the filled silhouette not covered by the object (the
    background showing through it)."""
    return int(hole_mask(mask).sum())


def closed_hole_pixels(mask, img, margin: int = INTERIOR_MARGIN) -> int:
    """For a closed uncut object drawn GREY/GREEN: holes plus interior-colour
    pixels (either way the surface fails to close the view)."""
    from scipy.ndimage import binary_fill_holes

    m = np.asarray(mask, bool)
    return int((hole_mask(m) | interior_mask(img, binary_fill_holes(m), margin)).sum())


def rim_specks(img, mask, ratio: float = 0.6) -> int:
    """Outline pixels (object pixels next to the background) darker than `ratio`
    of the median brightness of their object neighbours: a normal turned the wrong
    way at the rim shows as such a speck along a lit outline."""
    from scipy.ndimage import binary_erosion

    m = np.asarray(mask, bool)
    lum = np.asarray(img, np.float64).sum(-1)
    rim = m & ~binary_erosion(m)
    rim[[0, -1], :] = rim[:, [0, -1]] = False
    pad = np.pad(np.where(m, lum, np.nan), 1, constant_values=np.nan)
    h, w = m.shape
    around = np.stack([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # pixels with no object neighbour
        median = np.nanmedian(around, axis=0)
    return int((rim & (lum < ratio * median)).sum())
