"""Render fidelity (issue #12): the ray-cast reference itself, the metrics, and
the issue's acceptance criteria.

The acceptance tests build their splats through the public functions
(geometry.sample_splats, bench.render.sphere_splats, the scene builder) and
draw them with the package's renderers via taichi_splat.bench.fidelity, so an
improved sampler or renderer is measured without changing them. Each
assertion message gives the measured figure.
"""
import functools
from pathlib import Path

import numpy as np
import pytest
import trimesh

from taichi_splat import runtime
from taichi_splat.bench import fidelity as F
from taichi_splat.render import DEFAULT_LIGHTS, Camera, Light, Shading, mesh_silhouette, sphere_silhouette

MESHES = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"
needs_meshes = pytest.mark.skipif(not (MESHES / "sofa_liver2.obj").exists(), reason="../shared/meshes not present")
W, H = 320, 240  # the image size


@pytest.fixture(scope="module", autouse=True)
def _taichi():
    runtime.ensure_init()


# ---------------------------------------------------------------------------- the reference itself
@pytest.mark.parametrize("camera", [
    Camera(**F.SPHERE_CAMERA),
    Camera((1.5, -0.7, 2.4), (0.2, 0.1, 0.0), fov_y=60.0),
])
def test_sphere_reference_mask_is_the_analytic_silhouette(camera):
    ref = F.reference_render(F.Sphere((0.2, 0.1, -0.1), 0.8), camera, W, H)
    sil = sphere_silhouette(camera, W, H, (0.2, 0.1, -0.1), 0.8)
    assert sil.sum() > 1000
    assert np.array_equal(ref.mask, sil)
    assert ref.rgb.shape == (H, W, 3) and ref.rgb.dtype == np.uint8
    assert np.isinf(ref.depth[~ref.mask]).all() and np.isfinite(ref.depth[ref.mask]).all()


def test_sphere_reference_geometry_and_shading_are_sane():
    cam = Camera(**F.SPHERE_CAMERA)
    ref = F.reference_render(F.Sphere((0.0, 0.0, 0.0), 1.0), cam, W, H)
    o, d = cam.pixel_rays(W, H)
    m = ref.mask
    p = o[m] + ref.depth[m][:, None].astype(np.float64) * d[m]
    # hit points on the sphere, normals radial, unit and facing the viewer
    assert np.abs(np.linalg.norm(p, axis=1) - 1.0).max() < 1e-5
    assert np.abs(ref.normal[m] - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-5
    view = -d[m] / np.linalg.norm(d[m], axis=1, keepdims=True)
    assert (np.einsum("nk,nk->n", ref.normal[m], view) >= 0).all()
    # background is the Shading background, as the renderer writes it
    bg = F.to_u8(np.asarray(Shading().background))
    assert (ref.rgb[~m] == bg).all()
    # the side facing the key light is brighter than the side facing away
    n = ref.normal[m]
    lum = ref.rgb[m].astype(float).sum(1)
    key = np.array(DEFAULT_LIGHTS[0].direction) / np.linalg.norm(DEFAULT_LIGHTS[0].direction)
    toward, away = n @ key > 0.8, n @ key < -0.5
    assert toward.any() and away.any() and lum[toward].mean() > lum[away].mean() + 150
    # Blinn-Phong by hand at one pixel, one white light, no specular
    sh = Shading(ambient=0.1, specular=0.0)
    one = [Light((0.0, 0.0, 1.0), (1.0, 1.0, 1.0))]
    r1 = F.reference_render(F.Sphere((0.0, 0.0, 0.0), 1.0), cam, W, H, shading=sh, lights=one, color=(0.5, 0.5, 0.5))
    r, c = H // 2, W // 2
    ndl = max(float(r1.normal[r, c] @ np.array([0.0, 0.0, 1.0])), 0.0)
    assert abs(int(r1.rgb[r, c, 0]) - int(np.clip(0.5 * (0.1 + ndl), 0, 1) * 255 + 0.5)) <= 1


def test_mesh_reference_of_an_icosphere_matches_the_analytic_sphere():
    """160x120: trimesh's ray casting costs ~0.1 ms per ray on a sphere this size."""
    w, h = 160, 120
    cam = Camera(**F.SPHERE_CAMERA)
    ico = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    mesh_ref = F.reference_render(ico, cam, w, h)
    exact = F.reference_render(F.Sphere((0.0, 0.0, 0.0), 1.0), cam, w, h)
    assert F.shading_error(mesh_ref.rgb, exact.rgb, mesh_ref.mask, exact.mask) < 0.25
    assert F.silhouette_iou(mesh_ref.mask, exact.mask) > 0.995
    assert not (mesh_ref.mask & ~exact.mask).any()  # the inscribed mesh only loses rim pixels
    # first hits lie on the mesh: between the nearest face plane to the centre and the sphere
    o, d = cam.pixel_rays(w, h)
    m = mesh_ref.mask
    radius = np.linalg.norm(o[m] + mesh_ref.depth[m][:, None].astype(np.float64) * d[m], axis=1)
    inner = np.einsum("fk,fk->f", ico.face_normals, ico.triangles[:, 0]).min()
    assert radius.min() > inner - 1e-6 and radius.max() < 1 + 1e-6
    both = m & exact.mask
    assert np.median(np.abs(mesh_ref.depth[both] - exact.depth[both])) < 2e-3
    cos = np.einsum("hwk,hwk->hw", mesh_ref.normal, exact.normal)[both]
    assert np.median(cos) > 0.99999 and cos.min() > 0.999  # smooth normals, close to radial


def test_mesh_reference_mask_matches_independent_ray_cast():
    """Same silhouette as render.mesh_silhouette (brute-force Moller-Trumbore) on
    a non-convex mesh, from an oblique view."""
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=32, minor_sections=16)
    cam = Camera((1.2, 2.0, 2.6), (0.0, 0.0, 0.0), fov_y=45.0)
    ref = F.reference_render(mesh, cam, 96, 72)
    sil = mesh_silhouette(mesh.vertices, mesh.faces, cam, 96, 72)
    assert sil.sum() > 500
    assert (ref.mask != sil).sum() <= 2  # edge-on ties may differ by the two tolerances


def test_box_reference_is_flat_shaded():
    """Creases: a box's faces are flat (face normals), not smoothed across the edges."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cam = Camera.framing(*box.bounds, aspect=W / H)
    ref = F.reference_render(box, cam, W, H)
    n = ref.normal[ref.mask]
    axis = np.abs(n).max(axis=1)
    assert axis.min() > 1 - 1e-9  # every normal is a coordinate axis
    assert len(np.unique(np.round(n, 6), axis=0)) == 3  # three faces visible


def test_box_keeps_sharp_edges_in_our_render():
    """Our Phong-splatting normal gradients leave out neighbours across a crease
    (render.frames._CREASE_COS): the luminance jump across each of the three visible
    edges of a box, between the pixels 1 and 2 px either side, is the ray-cast
    reference's to 15 %. Measured 0.94-1.01 of it (160x120, 1200 splats); fitted across
    the creases the jump 1 px out is 0.76, 0.28 and -0.58 of it (the far face's
    shading bleeds over the edge by a splat radius), so the bound is 2.5x what is
    measured and far inside the failure."""
    from scipy import ndimage

    w, h = 160, 120
    box = F.object_mesh("box")
    cam = F.framing_camera(box, w, h)
    ref = F.reference_render(box, cam, w, h)
    img, mask = F.render_splats(F.object_splats("box", 1200), cam, w, h, interior=F.SHADING_INTERIOR)
    ours, theirs = img.astype(float).mean(2), ref.rgb.astype(float).mean(2)
    _, face = np.unique(np.round(ref.normal[ref.mask], 6), axis=0, return_inverse=True)
    labels = np.full((h, w), -1)
    labels[ref.mask] = face.ravel()
    assert labels.max() == 2  # three faces in view, each pair sharing an edge
    inside = ndimage.binary_erosion(ref.mask & mask, iterations=3)  # away from the silhouette
    to_face = [ndimage.distance_transform_edt(labels != f) for f in range(3)]
    jumps = {}
    for a, b in ((0, 1), (0, 2), (1, 2)):
        for d in (1, 2):
            on_a = (labels == a) & (np.abs(to_face[b] - d) < 0.5) & inside  # face a, d px from face b
            on_b = (labels == b) & (np.abs(to_face[a] - d) < 0.5) & inside
            assert on_a.sum() >= 5 and on_b.sum() >= 5
            jumps[f"{a}|{b} {d} px"] = round(float((ours[on_a].mean() - ours[on_b].mean())
                                                   / (theirs[on_a].mean() - theirs[on_b].mean())), 3)
    assert all(abs(r - 1.0) <= 0.15 for r in jumps.values()), str(jumps)


def test_renderer_and_reference_agree_on_a_dense_sphere():
    """A cross-check of the conventions (rows, pixel centres, lights, background,
    uint8 rounding): 20k splats are close to the analytic sphere."""
    from taichi_splat.bench.render import sphere_splats

    cam = Camera(**F.SPHERE_CAMERA)
    ref = F.reference_render(F.Sphere((0.0, 0.0, 0.0), 1.0), cam, W, H)
    img, mask = F.render_splats(sphere_splats(20_000), cam, W, H, interior=F.SHADING_INTERIOR)
    assert F.shading_error(img, ref.rgb, mask, ref.mask) < 0.6
    assert F.silhouette_iou(mask, ref.mask) > 0.99
    both_bg = ~mask & ~ref.mask
    assert (img[both_bg] == ref.rgb[both_bg]).all()


# ---------------------------------------------------------------------------- the metrics
def test_metrics_on_synthetic_masks():
    m = np.zeros((20, 20), bool)
    m[2:18, 2:18] = True
    m[8:10, 8:11] = False  # a 6-pixel hole
    m[0:5, 15:20] = False  # a notch open to the outside: not a hole
    assert F.hole_pixels(m) == 6
    img = np.zeros((20, 20, 3), np.uint8)
    img[m] = (180, 180, 180)
    img[3, 3] = (30, 200, 20)   # interior colour
    img[4, 4] = (150, 160, 150)  # slight green tint, below the margin
    assert F.interior_pixels(img, m) == 1
    assert F.closed_hole_pixels(m, img) == 7
    ref = img.copy()
    ref[5, 5] = (183, 180, 177)
    assert F.shading_error(img, ref, m, m) == pytest.approx(6 / 3 / m.sum())
    assert F.silhouette_iou(m, m) == 1.0 and F.silhouette_iou(m, np.zeros_like(m)) == 0.0


def test_grey_object_shows_no_false_interior_pixels():
    """The interior threshold: an object drawn all grey (interior grey too)
    never counts, even at creases and rims under the default lights."""
    s = F.object_splats("box", 1200)
    cam = F.framing_camera(F.object_mesh("box"), W, H)
    img, mask = F.render_splats(s, cam, W, H, color=F.GREY, interior=F.GREY)
    assert mask.sum() > 10_000
    assert F.interior_pixels(img, mask) == 0


# ---------------------------------------------------------------------------- issue #12 acceptance
@functools.lru_cache(maxsize=None)
def _points_error():
    return F.points_shading_error(200_000, W, H)["error"]


@pytest.mark.parametrize("source", ["fibonacci", "sampled"])
def test_sphere_2000_splats_shade_as_well_as_200k_points(source):
    e = F.sphere_shading_error(source, 2000, W, H)["error"]
    pts = _points_error()
    assert e <= pts, f"{source} sphere, 2000 splats: shading error {e:.2f} > {pts:.2f} of 200k points"


@pytest.mark.parametrize("source", ["fibonacci", "sampled"])
def test_sphere_500_splats_shading_error_at_most_1(source):
    e = F.sphere_shading_error(source, 500, W, H)["error"]
    assert e <= 1.0, f"{source} sphere, 500 splats: shading error {e:.2f} > 1.0"


@pytest.mark.parametrize("count", [1200, 8000])
@pytest.mark.parametrize("name", ["sphere", "box", pytest.param("liver", marks=needs_meshes),
                                  pytest.param("bunny", marks=needs_meshes)])
def test_closed_object_shows_no_interior_colour(name, count):
    m = F.interior_measure(name, count, W, H)
    assert m["interior"] == 0, (f"{name}, {m['n']} splats: {m['interior']} interior-colour pixels "
                                f"({100 * m['fraction']:.2f} % of {m['object_pixels']})")


@needs_meshes
@pytest.mark.parametrize("name", [
    "liver",  # passes today (0.995 at this view; the issue measured 0.985)
    "bunny",
])
def test_silhouette_iou_at_8000_splats(name):
    m = F.silhouette_measure(name, 8000, W, H)
    assert m["iou"] >= 0.99, (f"{name}, {m['n']} splats: IoU {m['iou']:.4f} ({m['outside']} pixels outside the "
                              f"ray-cast silhouette, {m['missed']} missed, of {m['ref_pixels']})")


# ---------------------------------------------------------------------------- oblique rays (#23)
# Five views (the default framing and four around) of a mesh at rest; the splats' holes
# counted inside the mesh's own ray-cast silhouette shrunk by one pixel (its rim pixels
# may fall either way). Measured (sum of the five), 2000 / 8000 splats: 80-face
# icosphere, 8-sided cylinder (creases at its caps), liver and bunny 0 / 0. With the
# pinhole rule of one uncovered neighbour and one pass (render/pinholes.py) the bunny had
# 3 at 2000, single pixels 1.4-2 px inside the outline: two where view rays graze a
# curved splat within 1-2 % of its rim (the foot of a notch a pixel wide at a step of
# the outline, and a pixel next to a pinhole), one the tip of a background wedge between
# an ear and the head, detail finer than the spacing. Without the pinhole filling 0 / 1, 6 / 3,
# 11 / 1 and 30 / 5; without new splats where a missed view ray's disk is held at its
# bound (geometry/coverage.py VIEW_INSERT_FROM) as well the cylinder had 9 / 4 and the
# bunny 36 / 10; with the disks in the smooth normals' planes instead of their faces'
# too (geometry/fit.py FACET_PLANE pushed out of reach) the icosphere had 7 / 32 and
# the cylinder 125 / 177; with the view-ray test and the final margin off as well the
# icosphere had 66 / 100, the liver 2 and the bunny 23 at 8000.
_AROUND = ((1, 0.2, 0), (-0.3, 0.8, 0.6), (0.7, -0.5, -0.6), (-1, 0.3, -0.4))


def _views(mesh):
    return [F.framing_camera(mesh, W, H)] + [Camera.framing(*mesh.bounds, direction=d, aspect=W / H) for d in _AROUND]


def _holes_per_view(name, count, phong=True, specks=None):
    """Per view: the holes, and the silhouette IoU (`phong` False: flat disks); the
    dark specks along the outline (F.rim_specks) appended to `specks`."""
    from scipy.ndimage import binary_erosion

    mesh, splats = F.object_mesh(name), F.object_splats(name, count)
    holes, ious = [], []
    for cam in _views(mesh):
        ref = F.reference_render(mesh, cam, W, H).mask
        img, mask = F.render_splats(splats, cam, W, H, phong=phong)
        holes.append(int((binary_erosion(ref) & ~mask).sum()))
        ious.append(round(F.silhouette_iou(mask, ref), 4))
        if specks is not None:
            specks.append(F.rim_specks(img, mask))
    return holes, ious


@pytest.fixture(scope="module")
def coarse_meshes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("coarse")
    meshes = {"icosphere": trimesh.creation.icosphere(subdivisions=1, radius=0.5),  # 80 faces, 23 degrees apart
              "cylinder": trimesh.creation.cylinder(radius=0.3, height=1.0, sections=8)}  # 45 degrees; creases
    for name, mesh in meshes.items():
        mesh.export(folder / f"{name}.obj")
    return {name: str(folder / f"{name}.obj") for name in meshes}


@pytest.mark.parametrize("name, count, bound", [("icosphere", 2000, 0), ("icosphere", 8000, 0),
                                                ("cylinder", 2000, 0), ("cylinder", 8000, 0)])
def test_coarse_mesh_shows_no_cracks_from_any_side(coarse_meshes, name, count, bound):
    """No holes, and the outline the mesh's: its disks stop at their faces' edges
    (geometry/clips.py). Silhouette IoU, lowest of the five views, measured: icosphere
    0.9990 / 0.9994 at 2000 / 8000, cylinder 0.9958 / 0.9978; unclipped 0.9752 / 0.9695
    at 2000 (a ring of disks reaching past the outline's face edges); with one clip line
    per disk instead of two the icosphere had 0.9908 (corners still reached out). A coverage loop that
    sized the disks unclipped (the renderer clipping them) left 202 holes on the icosphere
    at 2000. Dark specks along the outline (F.rim_specks), sum of five views, on the
    icosphere: measured 0 at 2000 (82 when a normal facing away from the eye at the rim
    was mirrored instead of drawn edge-on)."""
    specks = []
    holes, ious = _holes_per_view(coarse_meshes[name], count, specks=specks)  # measured 0 (sum of five views)
    assert sum(holes) <= bound and min(ious) >= 0.99, (holes, ious)
    if name == "icosphere":
        assert sum(specks) <= 5, specks


def test_curved_splats_follow_a_curved_outline(tmp_path):
    """A splat bends as its linear normal field integrates to (render/splat_binning.py
    _splat_bend), so a curved outline is the surface's: a flat disk tangent near the
    outline reaches past it by the surface's sag, r^2 kappa / 2. A torus (no part
    thinner than a spacing) at 2000 splats, lowest IoU of the five views, measured
    0.9976 curved, 0.9846 flat (the normal fields off); no holes either way.

    And the outline is lit as the surface is: a normal that faces away from the eye
    there (the field tilted past the silhouette, or a back disk kept at the rim) is
    drawn edge-on. Dark specks along the outline (F.rim_specks), sum of five views,
    measured 3; 34 when such a normal was mirrored to face the eye instead (the ray-cast
    mesh reference, which turns its normals toward the eye, has 13)."""
    path = tmp_path / "torus.obj"
    trimesh.creation.torus(0.4, 0.15, 64, 32).export(path)
    specks = []
    holes, ious = _holes_per_view(str(path), 2000, specks=specks)
    flat_holes, flat_ious = _holes_per_view(str(path), 2000, phong=False)
    assert sum(holes) == 0 and min(ious) >= 0.995, (holes, ious)
    assert sum(flat_holes) == 0 and min(flat_ious) < 0.99, (flat_holes, flat_ious)
    assert sum(specks) <= 8, specks


@needs_meshes
@pytest.mark.parametrize("name, count, bound", [("liver", 2000, 0), ("liver", 8000, 0),
                                                ("bunny", 2000, 0), ("bunny", 8000, 0)])
def test_shared_meshes_show_no_cracks_from_any_side(name, count, bound):
    """And the outline is the mesh's where it has no part thinner than a spacing (the
    liver; the bunny's ears are thinner). Liver IoU, lowest of the five views, measured
    0.9944 / 0.9958 at 2000 / 8000 (0.9840 / 0.9940 with flat disks)."""
    holes, ious = _holes_per_view(name, count)  # measured 0 (sum of five views)
    assert sum(holes) <= bound, holes
    if name == "liver":
        assert min(ious) >= 0.99, ious


@functools.lru_cache(maxsize=None)
def _scene(name, until_torn=False):
    out = []
    for f in F.scene_frames(name, W, H, every=2):
        if until_torn and f["first_torn"] is not None:
            break
        out.append(f)
    return out


def _bad(frames, key):
    return [(f["frame"], f[key]) for f in frames if f[key] > 0]


def test_quadratic_wobble_has_no_holes():
    frames = _scene("quadratic_wobble")
    assert len(frames) >= 40
    assert not _bad(frames, "holes"), f"(frame, hole pixels): {_bad(frames, 'holes')}"


def test_stretch_tear_has_no_holes_before_the_tear():
    frames = _scene("stretch_tear", until_torn=True)
    assert len(frames) >= 5
    assert not _bad(frames, "holes"), f"(frame, hole pixels): {_bad(frames, 'holes')}"


def test_quadratic_wobble_closed_surface_shows_neither_holes_nor_interior():
    """The stricter variant for a closed uncut object: interior colour is a hole too."""
    frames = _scene("quadratic_wobble")
    assert not _bad(frames, "closed_holes"), f"(frame, hole or interior pixels): {_bad(frames, 'closed_holes')}"
