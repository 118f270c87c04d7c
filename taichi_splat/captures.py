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

import numpy as np

from .errors import InputError
from .capture_math import (  # noqa: F401 (re-exported: captures is the public module)
    C0, UP_AXES, sh_degree_of, quaternion_matrices, matrix_quaternions, up_rotation, SH_C1, SH_C2, SH_C3,
    sh_basis, sh_colors, rotate_sh)
from .capture_files import (  # noqa: F401 (re-exported: captures is the public module)
    read_ply_elements, gaussian_layout, is_gaussian_ply, Capture, read_capture, write_capture)

DISK_SIGMAS = 2.0  # a capture's simulation disk reaches 2 standard deviations (86 % of a 2D Gaussian's weight)
MESH_THICKNESS = 0.05  # a mesh's splat written as a 3D Gaussian: smallest scale / in-plane scale
MESH_OPACITY = 0.99  # and its opacity (the reference rasteriser clamps alpha at 0.99)
# --------------------------------------------------------------------------- PLY reading
# --------------------------------------------------------------------------- the capture
# --------------------------------------------------------------------------- PLY writing
# --------------------------------------------------------------------------- rotations
# --------------------------------------------------------------------------- spherical harmonics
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
    t1, t2 = (getattr(splats, k).astype(np.float64) for k in ("tangent_u", "tangent_v"))
    nn = splats.plane_normals  # the disk's own frame: the shading normal may lean off its plane
    return gaussians_from_frames(splats.positions, t1 * radius[:, None], t2 * radius[:, None], nn, t1, t2, nn,
                                 radius, rest)
