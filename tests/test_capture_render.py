"""Captures rendered as captured (issue 24): the Taichi Gaussian rasteriser against
the NumPy reference written from the 3DGS equations, the axis markers' colours and
positions, 2DGS splats by ray-plane intersection, and the view-dependent colour
turning with the object."""
import math
from pathlib import Path

import numpy as np
import pytest

from taichi_splat import captures as C
from taichi_splat.render import Camera

from gaussian_reference import render_reference

SHARED = Path("/work/shared/gaussians")
needs_shared = pytest.mark.skipif(not (SHARED / "lod4_tile_0.ply").exists(), reason="shared captures absent")
W, H = 320, 240


@pytest.fixture(scope="module")
def renderer():
    from taichi_splat import runtime
    runtime.ensure_init()
    from taichi_splat.render.gaussians import GaussianRenderer
    g = GaussianRenderer(W, H, 2000)  # one renderer for all tests: its kernels compile once
    g.shading.background = (1.0, 1.0, 1.0)
    return g


def draw(renderer, splats, rest, camera, rotation=None, shift=None):
    """Render imported disks, optionally moved rigidly (x -> R x + shift) first."""
    r = splats.radii[:, None]
    pos, u, v, n = splats.positions, splats.tangent_u * r, splats.tangent_v * r, splats.normals
    if rotation is not None:
        pos, u, v, n = pos @ rotation.T + shift, u @ rotation.T, v @ rotation.T, n @ rotation.T
    renderer.set_gaussians(splats.tangent_u, splats.tangent_v, splats.normals, splats.radii, rest.rel_scales,
                           rest.opacity, rest.sh, np.full(len(splats), 2 if rest.two_d else 1))
    renderer.render(camera, pos, u, v, n)
    return renderer.to_numpy()


def reference_u8(cap, camera):
    return np.clip(render_reference(cap, camera, W, H) * 255 + 0.5, 0, 255).astype(np.uint8)


def framing(splats):
    return Camera.framing(splats.positions.min(0), splats.positions.max(0), fov_y=40, aspect=W / H)


@needs_shared
def test_tile_matches_the_numpy_reference(renderer):
    cap = C.read_capture(SHARED / "lod4_tile_0.ply")
    splats, rest, _ = C.capture_splats(cap)
    cam = framing(splats)
    img = draw(renderer, splats, rest, cam)
    ref = reference_u8(cap, cam)
    assert np.abs(img.astype(float) - ref).mean() <= 2.0       # measured 0.005
    assert (np.abs(img.astype(float) - 255).sum(2) > 30).mean() > 0.2  # and it drew something: a fifth or more


def test_exported_mesh_capture_matches_the_numpy_reference(renderer, tmp_path):
    from taichi_splat import geometry
    mesh, label = geometry.load_mesh("blob", size=0.5)
    splats = geometry.sample_splats(mesh, count=800, seed=0, label=label)
    splats.colors = np.clip(0.5 + 0.4 * splats.normals, 0, 1)  # a colour that varies over the surface
    C.write_capture(tmp_path / "m.ply", C.mesh_gaussians(splats, sh_degree=1))
    cap = C.read_capture(tmp_path / "m.ply")
    cap.f_rest[:] = np.random.default_rng(0).normal(size=cap.f_rest.shape) * 0.3  # view-dependent colour too
    disks, rest, _ = C.capture_splats(cap)
    cam = framing(disks).orbit(30, 20)
    img = draw(renderer, disks, rest, cam)
    assert np.abs(img.astype(float) - reference_u8(cap, cam)).mean() <= 2.0


@needs_shared
def test_axis_markers_at_their_places_in_their_colours(renderer):
    cap = C.read_capture(SHARED / "axis_markers.ply")
    splats, rest, _ = C.capture_splats(cap)
    cam = Camera(np.array([0.0, 0.0, 3.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]), 40.0)
    img = draw(renderer, splats, rest, cam).astype(int)
    px, py, _ = cam.project(cap.positions, W, H)
    expect = {0: (255, 0, 0), 1: (0, 255, 0), 2: (0, 0, 255)}
    for axis, rgb in expect.items():
        on = np.flatnonzero((cap.positions[:, axis] > 0.1) & (np.abs(np.delete(cap.positions, axis, 1)).max(1) < 1e-6))
        for i in on:
            x, y = int(px[i]), int(py[i])  # (centres at +0.5)
            assert np.abs(img[y, x] - rgb).max() < 60, (axis, i, img[y, x])
        if axis == 0:  # red to the right of the centre, green above it
            assert np.all(px[on] > W / 2 + 10)
        if axis == 1:
            assert np.all(py[on] < H / 2 - 10)
    # blue, nearest the camera, over the white origin at the centre
    assert img[H // 2, W // 2, 2] > 200 and img[H // 2, W // 2, 0] < 60


def test_2dgs_by_ray_plane_covers_what_the_3dgs_file_covers(renderer, tmp_path):
    from taichi_splat import geometry
    mesh, label = geometry.load_mesh("sphere", size=0.5)
    splats = geometry.sample_splats(mesh, count=600, seed=0, label=label)
    masks = []
    for two_d in (False, True):
        C.write_capture(tmp_path / "s.ply", C.mesh_gaussians(splats, two_d=two_d))
        disks, rest, _ = C.load_capture_splats(tmp_path / "s.ply")
        img = draw(renderer, disks, rest, framing(disks))
        masks.append(np.abs(img.astype(float) - 255).sum(2) > 60)
    inter, union = (masks[0] & masks[1]).sum(), (masks[0] | masks[1]).sum()
    assert inter / union > 0.95
    # the 2DGS path is the ray-plane one: a disk seen edge-on has only the 1-pixel screen floor
    disks, rest, _ = C.load_capture_splats(tmp_path / "s.ply")
    one = slice(0, 1)
    big = dataclass_subset(disks, rest, one)
    side = Camera(disks.positions[0] + 2.0 * disks.tangent_u[0], disks.positions[0], disks.normals[0], 30.0)
    img = draw(renderer, *big, side)
    assert (np.abs(img.astype(float) - 255).sum(2) > 30).sum() < 12


def dataclass_subset(splats, rest, sel):
    import dataclasses
    s = dataclasses.replace(splats, positions=splats.positions[sel], normals=splats.normals[sel],
                            tangent_u=splats.tangent_u[sel], tangent_v=splats.tangent_v[sel], radii=splats.radii[sel] * 20,
                            colors=None)
    return s, rest.subset(sel)


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def test_turned_capture_equals_the_counter_turned_camera(renderer):
    """View-dependent colour turns with the object: the capture turned by R and seen
    by a camera equals the capture as it is seen by the camera turned by R^T."""
    rng = np.random.default_rng(1)
    cap = C.Capture(positions=rng.normal(size=(300, 3)) * 0.3, log_scales=np.log(rng.uniform(0.03, 0.08, (300, 3))),
                    quaternions=C.matrix_quaternions(np.stack([rotation(rng.normal(size=3), 1.0)] * 300)),
                    logit_opacity=np.full(300, 2.0), f_dc=rng.normal(size=(300, 3)) * 0.5,
                    f_rest=rng.normal(size=(300, 45)) * 0.4)
    splats, rest, _ = C.capture_splats(cap)
    rot = rotation([0.2, 1.0, 0.3], 0.9)
    cam = Camera(np.array([0.4, 0.5, 2.5]), np.zeros(3), np.array([0.0, 1.0, 0.0]), 40.0)
    turned = draw(renderer, splats, rest, cam, rotation=rot, shift=np.zeros(3))
    back = Camera(rot.T @ cam.position, np.zeros(3), rot.T @ cam.up, 40.0)
    plain = draw(renderer, splats, rest, back)
    assert np.abs(turned.astype(float) - plain).mean() < 0.5
    # and the colour does depend on the view: without turning the SH it would differ
    still = C.GaussianRest(rest.rel_scales, rest.logit_opacity, C.rotate_sh(rest.sh, rot.T), two_d=False)
    wrong = draw(renderer, splats, still, back)
    assert np.abs(wrong.astype(float) - plain).mean() > 2.0


def test_shipped_capture_scene_draws_its_gaussians_over_the_opaque_pass():
    """capture_press: its capture is drawn by the Gaussian rasteriser (its file's colours,
    the probe and floor from the opaque pass behind and in front), not by the opaque one."""
    from taichi_splat import scene
    from taichi_splat.pipeline import SceneRenderer, state_gaussians
    built = scene.build(scene.load_scene_dict(scene.find_scene("capture_press")), resolution=(80, 60))
    r = SceneRenderer(built)
    assert r.gaussians is not None and int(r.gaussians.drawn.to_numpy().sum()) == built.sim.num_splats
    img = r.render().astype(float)
    ids = r.gaussians.ids_numpy()
    covered = ids >= 0
    assert 0.1 < covered.mean() < 0.6
    assert np.all(r.splats.ids_numpy()[covered] < 0)  # the opaque pass drew none of the capture
    cap = C.read_capture(scene.find_scene("capture_press").with_name("capture_blob.ply"))
    seen, own = img[covered].mean(0), cap.colors.mean(0)  # its own colours (their hue: the lit side faces us)
    assert np.abs(seen / seen.sum() - own / own.sum()).max() < 0.03
    # written back before any step: the file's Gaussians, moved onto the ground
    out = state_gaussians(built.sim)
    shift = out.positions.mean(0) - cap.positions.mean(0)
    assert np.abs(out.positions - cap.positions - shift).max() < 1e-5
    assert np.abs(out.log_scales - cap.log_scales).max() < 1e-5 and np.abs(out.f_dc - cap.f_dc).max() < 1e-5
