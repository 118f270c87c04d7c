"""Quality tests of the surface-splat rasteriser (METHOD.md section 7)."""
import math

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from taichi_splat import runtime
from taichi_splat.bench.render import mesh_splats, sphere_splats
from taichi_splat.render.constants import DEPTH_FAR_BITS, NO_ID
from taichi_splat.render import (
    Camera,
    Light,
    PointRenderer,
    Shading,
    SplatRenderer,
    coverage_mask,
    hole_fraction,
    iou,
    mesh_silhouette,
    sphere_silhouette,
)

BLUE = np.array([0.3, 0.55, 0.85], np.float32)
RED = np.array([0.85, 0.25, 0.2], np.float32)


@pytest.fixture(scope="module", autouse=True)
def _taichi():
    runtime.ensure_init()


def _const(color, n):
    return np.tile(np.asarray(color, np.float32), (n, 1))


def _render(r, cam, splats, color=BLUE, interior=RED, lights=None, **kw):
    c, u, v, nr = splats
    n = len(c)
    r.render(cam, c, u, v, nr, _const(color, n), _const(interior, n), n=n, lights=lights, **kw)
    return r


# -- cached renderers (compilation dominates the runtime on CPU) --------------------
_RENDERERS = {}


def splat_renderer(w, h, cap=40_000, ss=1, ground_y=None):
    key = ("s", w, h, cap, ss, ground_y)
    if key not in _RENDERERS:
        _RENDERERS[key] = SplatRenderer(w, h, cap, supersample=ss, shading=Shading(ground_y=ground_y))
    return _RENDERERS[key]


SPHERE_CAM = Camera((0.3, 0.6, 3.2), (0.0, 0.0, 0.0), fov_y=45.0)


def test_sphere_matches_analytic_silhouette():
    r = splat_renderer(256, 256)
    _render(r, SPHERE_CAM, sphere_splats(20_000))
    mask = coverage_mask(r)
    sil = sphere_silhouette(SPHERE_CAM, 256, 256, (0, 0, 0), 1.0)
    assert iou(mask, sil) >= 0.98
    inner = ndimage.binary_erosion(sil)
    assert int((inner & ~mask).sum()) == 0, "uncovered pixels inside the silhouette"
    # every covered pixel names a real splat
    ids = r.ids_numpy()
    assert ids.max() < 20_000 and (ids[mask] >= 0).all()


def _check_mesh(mesh, n, cam, size=128, min_iou=0.97):
    splats = mesh_splats(mesh, n)
    r = splat_renderer(size, size)
    _render(r, cam, splats)
    mask = coverage_mask(r)
    sil = mesh_silhouette(mesh.vertices, mesh.faces, cam, size, size)
    assert sil.sum() > 0.05 * size * size
    score = iou(mask, sil)
    assert score >= min_iou, score
    inner = ndimage.binary_erosion(sil, iterations=1)
    # back faces of a closed surface are culled: a pixel just inside a
    # silhouette edge is covered by the visible side's splats alone
    assert hole_fraction(mask, inner) < 2e-3
    return r, mask, sil


def test_torus_matches_ray_cast_silhouette():
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=48, minor_sections=24)
    cam = Camera((0.0, 2.2, 2.6), (0.0, 0.0, 0.0), fov_y=50.0)
    _, mask, sil = _check_mesh(mesh, 15_000, cam)
    # the hole of the torus stays open
    h, w = sil.shape
    assert not mask[h // 2, w // 2] and not sil[h // 2, w // 2]


def test_nonconvex_l_shape_matches_ray_cast_silhouette():
    a = trimesh.creation.box(extents=(2.0, 0.8, 0.8))
    a.apply_translation((0.0, -0.4, 0.0))
    b = trimesh.creation.box(extents=(0.8, 1.6, 0.8))
    b.apply_translation((-0.6, 0.8, 0.0))
    mesh = trimesh.util.concatenate([a, b])
    cam = Camera((1.2, 1.0, 4.0), (0.0, 0.2, 0.0), fov_y=45.0)
    # sharp edges: splats overhang them by up to their radius, so they must be
    # small against a pixel for the silhouettes to agree to 3%
    _check_mesh(mesh, 40_000, cam, size=160)


def test_mesh_silhouette_agrees_with_trimesh_rays():
    pytest.importorskip("rtree")  # trimesh's ray casting needs it
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=24, minor_sections=12)
    cam = Camera((0.0, 2.2, 2.6), (0.0, 0.0, 0.0), fov_y=50.0)
    o, d = cam.pixel_rays(48, 48)
    ref = mesh.ray.intersects_any(o.reshape(-1, 3), d.reshape(-1, 3)).reshape(48, 48)
    ours = mesh_silhouette(mesh.vertices, mesh.faces, cam, 48, 48)
    assert (ref != ours).sum() <= 2


def test_nearer_object_hides_farther():
    near = sphere_splats(6000, radius=0.5, center=(0.0, 0.0, 0.8))
    far = sphere_splats(6000, radius=1.0, center=(0.0, 0.0, -1.0))
    both = tuple(np.concatenate([a, b]) for a, b in zip(near, far))
    colors = np.concatenate([_const((1.0, 0.0, 0.0), 6000), _const((0.0, 0.0, 1.0), 6000)])
    cam = Camera((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov_y=45.0)
    r = splat_renderer(128, 128)
    # draw in both orders: the result must not depend on it
    for order in (slice(None), slice(None, None, -1)):
        c, u, v, nr = (a[order] for a in both)
        r.render(cam, c, u, v, nr, colors[order], _const(RED, 12000), n=12000)
        img = r.to_numpy().astype(int)
        centre = img[64, 64]
        assert centre[0] > centre[2] + 40, centre  # red sphere in front
        # (a point well clear of the red sphere's silhouette, which the
        # prefilter of its sub-pixel splats grows by half a pixel)
        px, py, _ = cam.project(np.array([[0.0, 0.85, -1.0]]), 128, 128)
        side = img[int(py[0]), int(px[0])]
        assert side[2] > side[0] + 40, side  # only the blue one there


def test_back_faces_show_interior_colour():
    c, u, v, nr = sphere_splats(20_000)
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y=45.0)
    keep = c[:, 2] < 0.2  # drop the cap facing the camera: we look inside
    cut = tuple(a[keep] for a in (c, u, v, nr))
    r = splat_renderer(128, 128)
    _render(r, cam, cut, color=(0.1, 0.2, 0.9), interior=(0.9, 0.8, 0.1), open_splats=True)
    img = r.to_numpy().astype(int)
    inside = img[54:74, 54:74].reshape(-1, 3)
    assert (inside[:, 0] > inside[:, 2] + 60).all()  # yellow interior, not blue
    assert (inside[:, 1] > inside[:, 2] + 40).all()
    # not declared open: the back faces are culled, no interior colour anywhere
    _render(r, cam, cut, color=(0.1, 0.2, 0.9), interior=(0.9, 0.8, 0.1))
    img = r.to_numpy().astype(int).reshape(-1, 3)
    yellow = (img[:, 0] > img[:, 2] + 60) & (img[:, 1] > img[:, 2] + 40)
    assert yellow.sum() == 0
    # the same sphere whole is blue there
    _render(r, cam, (c, u, v, nr), color=(0.1, 0.2, 0.9), interior=(0.9, 0.8, 0.1))
    whole = r.to_numpy().astype(int)[54:74, 54:74].reshape(-1, 3)
    assert (whole[:, 2] > whole[:, 0] + 60).all()


def test_lit_side_is_brighter():
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y=45.0)
    r = splat_renderer(128, 128)
    _render(r, cam, sphere_splats(12_000), color=(0.7, 0.7, 0.7), lights=[Light((1.0, 0.0, 0.3), (1.0, 1.0, 1.0))])
    lum = r.to_numpy().astype(float).mean(axis=2)
    mask = coverage_mask(r)
    right = lum[:, 64:][mask[:, 64:]].mean()
    left = lum[:, :64][mask[:, :64]].mean()
    assert right > left + 40, (right, left)
    # smooth shading: no speckle between neighbouring object pixels
    inner = ndimage.binary_erosion(mask, iterations=3)
    jump = np.abs(np.diff(lum, axis=1))[inner[:, 1:] & inner[:, :-1]]
    assert np.percentile(jump, 99) < 12


def test_stretched_object_has_no_holes():
    c, u, v, nr = sphere_splats(12_000)
    s = np.array([2.5, 1.0, 1.0], np.float32)
    c, u, v = c * s, u * s, v * s  # F = diag(s): axes F t, normals F^-T n
    nr = nr / s
    nr /= np.linalg.norm(nr, axis=1, keepdims=True)
    cam = Camera((0.0, 0.5, 6.5), (0.0, 0.0, 0.0), fov_y=50.0)
    r = splat_renderer(160, 120)
    _render(r, cam, (c, u, v, nr))
    mask = coverage_mask(r)
    o, d = cam.pixel_rays(160, 120)  # analytic ellipsoid silhouette: scale space back
    o2, d2 = o / s, d / s
    a = (d2 * d2).sum(-1)
    b = 2 * (o2 * d2).sum(-1)
    cc = (o2 * o2).sum(-1) - 1.0
    sil = b * b - 4 * a * cc >= 0
    assert iou(mask, sil) >= 0.97
    assert int((ndimage.binary_erosion(sil) & ~mask).sum()) == 0


def test_points_leave_holes_splats_do_not():
    n = 8000
    splats = sphere_splats(n)
    cam = SPHERE_CAM
    sil = sphere_silhouette(cam, 128, 128, (0, 0, 0), 1.0)
    r = splat_renderer(128, 128)
    _render(r, cam, splats)
    p = PointRenderer(128, 128, n)
    c, u, v, nr = splats
    p.render(cam, c, nr, _const(BLUE, n), _const(RED, n))
    h_splat = hole_fraction(coverage_mask(r), sil)
    h_point = hole_fraction(coverage_mask(p), sil)
    assert h_splat < 1e-3
    assert h_point > 0.05
    assert p.to_numpy().shape == (128, 128, 3)


def test_zero_radius_splats_are_skipped():
    c, u, v, nr = sphere_splats(4000)
    u, v = u.copy(), v.copy()
    dropped = np.arange(4000) % 2 == 0
    u[dropped] = 0.0
    v[dropped] = 0.0
    r = splat_renderer(96, 96, cap=4000)
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    _render(r, cam, (c, u, v, nr))
    ids = r.ids_numpy()
    assert ids.max() >= 0
    assert not np.isin(ids[ids >= 0], np.nonzero(dropped)[0]).any()
    u[:] = 0.0
    _render(r, cam, (c, u, v, nr))
    assert not coverage_mask(r).any()
    assert (r.to_numpy() == r.to_numpy()[0, 0]).all()  # background only


def test_deterministic_and_field_inputs_match_numpy():
    import taichi as ti

    n = 5000
    c, u, v, nr = sphere_splats(n)
    r = splat_renderer(96, 96, cap=8000)
    cam = Camera((0.4, 0.3, 3.0), (0.0, 0.0, 0.0))
    _render(r, cam, (c, u, v, nr))
    a, ida = r.to_numpy(), r.ids_numpy()
    fields = []
    for arr in (c, u, v, nr, _const(BLUE, n), _const(RED, n)):
        f = ti.Vector.field(3, ti.f32, shape=8000)
        buf = np.zeros((8000, 3), np.float32)
        buf[:n] = arr
        f.from_numpy(buf)
        fields.append(f)
    r.render(cam, *fields, n=n)
    assert (r.to_numpy() == a).all() and (r.ids_numpy() == ida).all()
    r.render(cam, *fields, n=n)
    assert (r.to_numpy() == a).all()


def test_pick_returns_splat_under_cursor():
    c, u, v, nr = sphere_splats(5000)
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    r = splat_renderer(96, 96, cap=8000)
    _render(r, cam, (c, u, v, nr))
    pid, world = r.pick(0.5, 0.5)
    assert pid >= 0
    assert np.linalg.norm(world - np.array([0.0, 0.0, 1.0])) < 0.05
    assert np.linalg.norm(c[pid] - world) < 2.0 * np.linalg.norm(u[pid])
    assert r.pick(0.01, 0.01)[0] == -1


def test_ground_checker_and_occlusion():
    r = splat_renderer(128, 96, ground_y=-1.0)
    cam = Camera((0.0, 0.8, 3.5), (0.0, -0.2, 0.0), fov_y=50.0)
    _render(r, cam, sphere_splats(8000))
    img = r.to_numpy().astype(int)
    mask = coverage_mask(r)
    bottom = img[-12:][~mask[-12:]]
    assert len(np.unique(bottom // 16, axis=0)) >= 2  # two checker colours
    bg = np.array(Shading().background) * 255
    assert np.abs(img[2, 2] - bg).max() <= 2  # sky is background
    assert mask[48, 64]


def test_supersampling_keeps_coverage():
    r1 = splat_renderer(96, 96, cap=8000)
    r2 = splat_renderer(96, 96, cap=8000, ss=2)
    s = sphere_splats(6000)
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    m1 = coverage_mask(_render(r1, cam, s))
    m2 = coverage_mask(_render(r2, cam, s))
    assert r2.to_numpy().shape == (96, 96, 3)
    assert iou(m1, m2) > 0.97
    # Anti-aliasing happens: the silhouette's pixels change (147 of 228 by more than
    # 8 of 255 here), the inside does not (at most 4). An ignored setting gives 0.
    diff = np.abs(r1.to_numpy().astype(float) - r2.to_numpy().astype(float)).max(-1)
    edge = m1 ^ ndimage.binary_erosion(m1)
    ring = ndimage.binary_dilation(edge)
    assert (diff[ring] > 8).sum() >= 0.3 * edge.sum(), (diff[ring] > 8).sum()
    assert diff[~ring].max() <= 8


def test_camera_helpers():
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    d0 = cam.distance
    cam.orbit(90.0, 0.0)
    assert math.isclose(cam.distance, d0, rel_tol=1e-9)
    assert abs(cam.position[2]) < 1e-9 and abs(abs(cam.position[0]) - 3.0) < 1e-9
    cam.orbit(0.0, 200.0)  # clamped below the pole
    f, r, up = cam.basis()
    assert up[1] > 0 and np.isfinite(cam.position).all()
    cam.zoom(2.0)
    assert math.isclose(cam.distance, d0 / 2.0, rel_tol=1e-9)
    lo, hi = np.array([-1.0, 0.0, -0.5]), np.array([2.0, 1.5, 0.5])
    fr = Camera.framing(lo, hi, aspect=4 / 3)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    px, py, z = fr.project(corners, 640, 480)
    assert (z > 0).all() and (px > 0).all() and (px < 640).all() and (py > 0).all() and (py < 480).all()
    with pytest.raises(ValueError):
        Camera((0, 0, 0), (0, 0, 0))


def test_splat_axes_from_deformation():
    import taichi as ti

    from taichi_splat.render import splat_axes_from_deformation

    n = 3
    rng = np.random.default_rng(1)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    from taichi_splat.render import tangent_frame

    t1, t2 = tangent_frame(nrm)
    Fs = np.stack([np.diag([2.5, 1.0, 1.0]), np.eye(3) + 0.3 * rng.normal(size=(3, 3)), np.eye(3)])
    rad = np.array([0.1, 0.2, 0.0])
    fF = ti.Matrix.field(3, 3, ti.f32, shape=n)
    fF.from_numpy(Fs.astype(np.float32))

    def vec(a):
        f = ti.Vector.field(3, ti.f32, shape=n)
        f.from_numpy(np.asarray(a, np.float32))
        return f

    ft1, ft2, fn0 = vec(t1), vec(t2), vec(nrm)
    fr = ti.field(ti.f32, shape=n)
    fr.from_numpy(rad.astype(np.float32))
    out = [ti.Vector.field(3, ti.f32, shape=n) for _ in range(3)]
    splat_axes_from_deformation(fF, ft1, ft2, fr, fn0, *out, n)
    u, v, nn = (o.to_numpy() for o in out)
    for i in range(2):
        assert np.allclose(u[i], Fs[i] @ t1[i] * rad[i], atol=1e-5)
        ref = np.linalg.inv(Fs[i]).T @ nrm[i]
        assert np.allclose(nn[i], ref / np.linalg.norm(ref), atol=1e-4)
    assert not u[2].any() and not v[2].any()


def _disk_grid(x0, x1, y0, y1, spacing, radius):
    """Disks of one radius on a square grid in the plane z = 0, facing +z."""
    xs = np.arange(x0, x1 + 1e-9, spacing)
    ys = np.arange(y0, y1 + 1e-9, spacing)
    c = np.array([(x, y, 0.0) for x in xs for y in ys], np.float32)
    n = len(c)
    u = np.tile(np.float32([radius, 0, 0]), (n, 1))
    v = np.tile(np.float32([0, radius, 0]), (n, 1))
    return c, u, v, np.tile(np.float32([0, 0, 1]), (n, 1))


def test_pinholes_are_filled_and_real_gaps_are_not():
    """Screen-space pinhole filling (render/pinholes.py): background through one or two
    pixels surrounded by the object takes its neighbours' colour and the nearest one's
    depth and id; every pixel the splats cover is unchanged, and a gap a pixel wide
    between two objects stays open. Measured: 309 pinholes, 16 of them in pairs.
    A grid of disks 0.1 apart with radius 0.0568 (under 0.1/sqrt(2)) leaves a gap about
    a pixel across at each cell corner; the camera looks at one corner along a pixel ray."""
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y=45.0)
    r = SplatRenderer(65, 65, 8192, shading=Shading(ground_y=None))
    grid = _disk_grid(-1.5, 1.5, -1.5, 1.5, 0.1, 0.0568)   # corners at multiples of 0.1, one on the axis
    grid = (grid[0] + np.float32([0.05, 0.05, 0.0]), *grid[1:])
    inner = np.zeros((65, 65), bool)
    inner[2:-2, 2:-2] = True          # the grid covers the whole image; keep off its border
    images = {}
    for fill in (False, True):
        r.fill_pinholes = fill
        _render(r, cam, grid)
        images[fill] = (r.to_numpy().astype(int), coverage_mask(r), r.depth_numpy(), r.ids_numpy())
    (img0, m0, d0, ids0), (img1, m1, d1, ids1) = images[False], images[True]
    assert m0[32, 32] == 0 and (inner & ~m0).sum() >= 100   # the corner on the axis, and others
    assert (inner & ~m1).sum() == 0
    assert (img1[m0] == img0[m0]).all() and (ids1[m0] == ids0[m0]).all()   # covered pixels untouched
    filled = m1 & ~m0
    assert abs(img1[filled] - img0[m0].mean(0)).max() <= 12  # the surface's colour, not the background's
    pairs = 0
    for y, x in zip(*np.nonzero(filled)):
        near = np.zeros_like(m0)
        near[y - 1:y + 2, x - 1:x + 2] = True
        near &= m0
        depth = np.where(near, d0, np.inf)
        assert d1[y, x] == depth.min() and ids1[y, x] in ids0[depth == depth.min()]   # a nearest neighbour's
        pairs += int(filled[y - 1:y + 2, x - 1:x + 2].sum() > 1)
    assert pairs >= 2
    # Two slabs whose disks end 1.5 pixels apart: the gap between them stays open.
    right = _disk_grid(0.08, 1.5, -1.5, 1.5, 0.05, 0.05)
    left = (right[0] * np.float32([-1, 1, 1]), *right[1:])
    slabs = tuple(np.concatenate([a, b]) for a, b in zip(left, right))
    r.fill_pinholes = True
    _render(r, cam, slabs)
    m = coverage_mask(r)
    assert m[:, :32].all() and m[:, 33:].all()
    assert not m[:, 32].any()


# The pinhole rule on drawn coverage: '#' covered, 'o' uncovered and to be filled, '.'
# uncovered and to stay so. The bunny's last three holes at 2000 splats (tests/test_fidelity.py)
# were the first three: a pixel next to a pinhole (filled in the second pass), and the feet
# of two notches a pixel wide at steps of its outline.
_PINHOLE_CASES = {
    "next to a pinhole": ["######", "#o####", "##o###", "###.##", "###...", "###..."],
    "foot of a notch at a step": ["#########", "#########", "#######..", "####o#...", "####.....", "###......",
                                  "##......."],
    "foot of a notch at a corner": ["#########", "#########", "#########", "....o####", "....#####", "..#######",
                                    "#########"],
    "a notch 4 deep": ["#####", "##o##", "##o##", "##.##", "##.##"],
    "a gap a pixel wide": ["##.##", "##.##", "##.##", "##.##"],
    "a diagonal gap": ["#.####", "##.###", "###.##", "####.#"],
    "an outline and a square corner": ["######", "######", "###...", "###...", "###..."],
}


@pytest.mark.parametrize("ss", [1, 2])
def test_pinhole_rule_fills_pinholes_and_notch_feet_and_leaves_gaps_and_outlines(ss):
    """A background pixel is filled when its uncovered neighbours are at most two and
    next to each other; two passes. Switching the rule back to at most one uncovered
    neighbour, or to one pass, leaves some 'o' open; a rule that counts only covered
    neighbours (six of eight) closes the gaps. With supersampling (ss 2) the rule works
    on the high-res buffers, which the patterns are written into."""
    rows = []
    for case in _PINHOLE_CASES.values():   # stacked, two background rows and columns apart
        rows += [".." + line.ljust(10, ".") + ".." for line in case] + ["." * 14] * 2
    art = np.array([list(line) for line in ["." * 14] * 2 + rows])
    h, w = art.shape                      # both even: the high-res size at ss 2
    r = SplatRenderer(w // ss, h // ss, 16, supersample=ss, shading=Shading(ground_y=None))
    covered, colour = art == "#", np.float32([0.5, 0.25, 0.125])
    ids, image, depth = ((r.ids, r.image, r.depth_out) if ss == 1 else (r.id_hi, r.color_hi, r.depth))
    ids.from_numpy(np.where(covered, 7, -1 if ss == 1 else NO_ID).T.astype(np.int32))
    if ss == 1:
        r.id_hi.from_numpy(np.where(covered, 7, NO_ID).T.astype(np.int32))
        depth.from_numpy(np.where(covered, 2.0, 1e30).T.astype(np.float32))
    else:
        depth.from_numpy(np.where(covered, np.float32(2.0).view(np.int32), DEPTH_FAR_BITS).T.astype(np.int32))
    image.from_numpy(np.where(covered[..., None], colour, 0.0).transpose(1, 0, 2).astype(np.float32))
    r._fill_pinholes()
    got, img = ids.to_numpy().T, image.to_numpy().transpose(1, 0, 2)
    filled = (got >= 0) & (got != NO_ID)
    assert (filled == ((art == "#") | (art == "o"))).all(), "\n".join(
        "".join("#" if c else "." for c in row) for row in filled)
    assert (got[art == "o"] == 7).all() and np.allclose(img[art == "o"], colour)
    z = depth.to_numpy().T[art == "o"]
    assert (z == (2.0 if ss == 1 else np.float32(2.0).view(np.int32))).all()


def test_a_clipped_disk_draws_only_its_kept_side_and_the_clip_follows_its_axes():
    """A disk with clip (a, b, e) draws the points c + s u + t v with s a + t b <= e
    (geometry/clips.py): a clip (1, 0, 0.25) keeps s <= 0.25. The clip is in the disk's
    own coordinates, so when its axes turn and shear (a deformed disk) the kept part
    is the same part of it. Without clips the whole disk is drawn."""
    cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y=45.0)
    r = splat_renderer(96, 96)
    c, n = np.zeros((1, 3), np.float32), np.float32([[0, 0, 1]])
    def px(p):  # the pixel (column, row) that p falls in
        x, y, _ = cam.project(np.atleast_2d(p), 96, 96)
        return int(np.floor(x[0])), int(np.floor(y[0]))

    # at rest; sheared (u . v = 0.46: a clip taken along u / |u|^2 instead of the dual
    # axis would keep (0.1, 0.6) and drop (0.45, -0.5) the wrong way round)
    for u, v in (([0.8, 0, 0], [0, 0.8, 0]), ([0.8, 0.1, 0], [0.5, 0.6, 0])):
        u, v = np.float32([u]), np.float32([v])
        whole = coverage_mask(_render(r, cam, (c, u, v, n)))
        half = coverage_mask(_render(r, cam, (c, u, v, n), clips=np.float32([[1.0, 0.0, 0.25]])))
        assert half.sum() < 0.8 * whole.sum() and not (half & ~whole).any()
        for s, t, kept in ((-0.6, 0.0, True), (0.1, 0.6, True), (0.5, 0.0, False), (0.45, -0.5, False)):
            x, y = px(s * u[0] + t * v[0])
            assert half[y, x] == kept and whole[y, x], (u, v, s, t)


@pytest.mark.parametrize("far", [False, True])
def test_a_curved_splat_is_drawn_as_the_surface_its_normal_field_integrates_to(far):
    """A splat whose normal field tilts as a sphere's (du = u / R, dv = v / R) is drawn
    as the paraboloid cap y = -(x^2 + z^2) / 2R over its disk (render/splat_binning.py
    _splat_bend), seen 60 degrees off face-on: its pixels are those that the cap's points,
    sampled densely and projected by the camera, fall in (to a pixel's margin), while a
    flat disk reaches past the cap's far rim by its sag (r^2 / 2R = 0.25 r here).
    `far`: 200 radii away, zoomed in to fill a 1024-pixel image, 80 degrees off face-on
    (R = r): solved from the eye in float32, the quadratic left 8-10 pinholes on the fold."""
    from scipy.ndimage import binary_dilation, binary_erosion

    rad = 0.5
    if far:
        R, W, dist, off = rad, 1024, 200 * rad, math.radians(10)
        cam = Camera((0.0, dist * math.sin(off), dist * math.cos(off)), (0.0, 0.0, 0.0),
                     fov_y=math.degrees(2 * math.atan(3 * rad / dist)))
    else:
        R, W = 1.0, 96
        cam = Camera((0.0, 3.0 * math.sin(math.radians(30)), 3.0 * math.cos(math.radians(30))), (0.0, 0.0, 0.0),
                     fov_y=45.0)
    r = splat_renderer(W, W)
    c, n = np.zeros((1, 3), np.float32), np.float32([[0, 1, 0]])
    u, v = np.float32([[0, 0, rad]]), np.float32([[rad, 0, 0]])  # u x v along +y, the normal's side
    curved = coverage_mask(_render(r, cam, (c, u, v, n), normal_gradients=(u / R, v / R)))
    flat = coverage_mask(_render(r, cam, (c, u, v, n)))
    s, t = np.meshgrid(np.linspace(-1, 1, 1601), np.linspace(-1, 1, 1601))
    keep = s * s + t * t <= 1.0
    x, z = rad * t[keep], rad * s[keep]
    cap = np.stack([x, -(x * x + z * z) / (2 * R), z], axis=1)
    px, py, _ = cam.project(cap, W, W)
    inside = (px >= 0) & (px < W) & (py >= 0) & (py < W)
    ref = np.zeros((W, W), bool)
    ref[np.floor(py[inside]).astype(int), np.floor(px[inside]).astype(int)] = True
    assert not (curved & ~binary_dilation(ref)).any()
    assert not (binary_erosion(ref) & ~curved).any()
    assert (flat & ~binary_dilation(ref)).sum() >= 20   # the flat disk's far rim stands off the cap
