"""Tools and obstacles drawn in the frame (render/overlays.py): where the analytic
primitive projects, depth-tested against the objects and the ground, colour only
(ids, mask and depth stay the objects'), and hidden by the switch."""

import numpy as np
import pytest

from conftest import tiny_scene
from taichi_splat import runtime, scene
from taichi_splat.bench.render import sphere_splats
from taichi_splat.contact import Box, Cut, Environment, Probe, Sphere
from taichi_splat.render import Camera, PointRenderer, Shading, SplatRenderer
from taichi_splat.render.overlays import BLADE_LINGER, ToolPrimitive, environment_tools

WARM = np.array([0.85, 0.45, 0.4], np.float32)  # a warm object: tool pixels (steel grey-blue) stand apart
CAM = Camera((0.0, 0.4, 3.4), (0.0, 0.0, 0.0), fov_y=45.0)
W, H = 160, 120


@pytest.fixture(scope="module", autouse=True)
def _taichi():
    runtime.ensure_init()


_R = {}


def renderer(ss=1, ground_y=None, points=False):
    key = (ss, ground_y, points)
    if key not in _R:
        sh = Shading(ground_y=ground_y)
        _R[key] = PointRenderer(W, H, 20_000, shading=sh) if points else SplatRenderer(W, H, 20_000, ss, shading=sh)
    return _R[key]


SPLATS = sphere_splats(12_000)


def draw(r, tools, splats=SPLATS):
    c, u, v, n = splats
    r.set_tools(tools)
    col = np.broadcast_to(WARM, c.shape)
    if isinstance(r, PointRenderer):
        r.render(CAM, c, n, col)
    else:
        r.render(CAM, c, u, v, n, col)
    return r.to_numpy().astype(int), r.ids_numpy(), r.mask(), r.depth_numpy()


def ray_sphere_depth(centre, radius):
    """View depth of the nearest hit of every pixel ray with a sphere (inf: none), (H, W)."""
    o, d = CAM.pixel_rays(W, H)
    oc = o - np.asarray(centre, np.float64)
    a = (d * d).sum(-1)
    b = (oc * d).sum(-1)
    c = (oc * oc).sum(-1) - radius ** 2
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where(disc >= 0, t, np.inf)


def ray_box_depth(centre, half):
    o, d = CAM.pixel_rays(W, H)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(centre) - np.asarray(half) - o) / d
        t2 = (np.asarray(centre) + np.asarray(half) - o) / d
    tn = np.minimum(t1, t2).max(-1)
    tf = np.maximum(t1, t2).min(-1)
    return np.where((tn <= tf) & (tn > 0), tn, np.inf)


def steel(img):
    """Greyish, blue above red: the tools' colours, not the (warm) object's or the white background."""
    r, b = img[..., 0], img[..., 2]
    return (b > r) & (img.max(-1) - img.min(-1) < 70) & (img.max(-1) < 235)


def interior(mask, k=1):
    from scipy import ndimage
    return ndimage.binary_erosion(mask, iterations=k)


def dilated(mask, k=1):
    from scipy import ndimage
    return ndimage.binary_dilation(mask, iterations=k)


@pytest.mark.parametrize("ss", [1, 2])
def test_probe_sphere_visible_where_it_projects(ss):
    r = renderer(ss)
    base, ids0, mask0, depth0 = draw(r, [])
    centre, radius = (1.45, 0.6, 0.0), 0.3  # beside the unit sphere, nothing in front of it
    img, ids, mask, depth = draw(r, [ToolPrimitive.sphere(centre, radius)])
    probe = np.isfinite(ray_sphere_depth(centre, radius))
    assert probe.sum() > 300
    changed = np.abs(img - base).sum(-1) > 0
    inside = interior(probe) & ~dilated(mask0)
    assert changed[inside].mean() == 1.0 and steel(img)[inside].mean() > 0.98
    assert not changed[~dilated(probe)].any()  # nothing drawn outside its projection
    # colour only: ids, coverage and depth are the object's alone
    assert np.array_equal(ids, ids0) and np.array_equal(mask, mask0) and np.array_equal(depth, depth0)


def test_cleared_tools_give_the_identical_frame():
    r = renderer()
    base = draw(r, [])[0]
    draw(r, [ToolPrimitive.sphere((1.45, 0.6, 0.0), 0.3), ToolPrimitive.box((0, -1.3, 0), (1, 0.2, 1))])
    assert np.array_equal(draw(r, [])[0], base)
    fresh = SplatRenderer(W, H, 20_000)  # a renderer that never drew a tool
    c, u, v, n = SPLATS
    fresh.render(CAM, c, u, v, n, np.broadcast_to(WARM, c.shape))
    assert np.array_equal(fresh.to_numpy().astype(int), base)


def test_probe_pressed_into_object_shows_only_outside_part():
    r = renderer()
    base, ids0, mask0, _ = draw(r, [])
    centre, radius = (0.6, 0.8, 0.0), 0.35  # on the unit sphere's rim, half inside it: its lower part is hidden
    img, ids, mask, _ = draw(r, [ToolPrimitive.sphere(centre, radius)])
    zp = ray_sphere_depth(centre, radius)
    zo = ray_sphere_depth((0, 0, 0), 1.0)
    front = interior(zp < zo - 0.05, 2)          # the probe is nearer: drawn
    behind = interior(np.isfinite(zp) & (zp > zo + 0.05), 2)  # inside the object: hidden by it
    assert front.sum() > 200 and behind.sum() > 200
    changed = np.abs(img - base).sum(-1) > 0
    assert changed[front].mean() > 0.99 and steel(img)[front].mean() > 0.98
    assert not changed[behind].any()
    assert np.array_equal(ids, ids0) and np.array_equal(mask, mask0)


def test_box_obstacle_drawn_and_depth_tested_with_ground():
    r = renderer(ground_y=-1.0)
    base, ids0, mask0, _ = draw(r, [])
    centre, half = (0.0, -1.0, 0.0), (1.4, 0.1, 0.9)  # a tray half sunk into the ground, under the object
    img, ids, mask, _ = draw(r, [ToolPrimitive.box(centre, half)])
    zb = ray_box_depth(centre, half)
    # ground hit depth: the box shows only where its hit is above the ground
    o, d = CAM.pixel_rays(W, H)
    tg = np.where(d[..., 1] < 0, (-1.0 - o[..., 1]) / d[..., 1], np.inf)
    shown = interior((zb < tg - 1e-3) & ~dilated(mask0), 1)
    assert shown.sum() > 200
    changed = np.abs(img - base).sum(-1) > 0
    assert changed[shown].mean() > 0.99 and steel(img)[shown].mean() > 0.95
    assert not changed[~dilated(np.isfinite(zb))].any()
    assert np.array_equal(ids, ids0) and np.array_equal(mask, mask0)


def test_point_renderer_draws_tools_too():
    r = renderer(points=True)
    base, ids0, mask0, _ = draw(r, [])
    centre, radius = (1.45, 0.6, 0.0), 0.3
    img, ids, mask, _ = draw(r, [ToolPrimitive.sphere(centre, radius)])
    probe = interior(np.isfinite(ray_sphere_depth(centre, radius))) & ~dilated(mask0)
    assert probe.sum() > 200 and steel(img)[probe].mean() > 0.98
    assert np.array_equal(ids, ids0)


def test_blade_drawn_while_cutting():
    cut = Cut(1.0, (-0.8, 1.3, 0.6), blade_end=(0.8, 1.3, 0.6), sweep=(0.0, -0.8, 0.0), duration=1.0)
    env = Environment(ground=None, cuts=[cut])
    assert environment_tools(env, 0.9) == []                    # not yet
    assert environment_tools(env, 2.0 + BLADE_LINGER + 0.05) == []  # long done
    tools = environment_tools(env, 1.5)                         # half way: edge at y = 0.9
    kinds = sorted(t.kind for t in tools)
    assert kinds == ["capsule", "quad", "quad"]
    edge = next(t for t in tools if t.kind == "capsule")
    assert np.allclose(edge.p, (-0.8, 0.9, 0.6)) and np.allclose(edge.q, (0.8, 0.9, 0.6))
    swept = next(t for t in tools if t.alpha < 1)
    assert np.allclose(swept.p, cut.point) and np.allclose(swept.e2, (0.0, -0.4, 0.0))
    r = renderer()
    base, ids0, mask0, _ = draw(r, [])
    img, ids, mask, _ = draw(r, tools)
    changed = np.abs(img - base).sum(-1) > 0
    # the edge, near both ends (outside the unit sphere and not behind it)
    px, py, _ = CAM.project(np.array([[-0.7, 0.9, 0.6], [0.7, 0.9, 0.6]]), W, H)
    for x, y in zip(px, py):
        assert changed[int(y), int(x)] and steel(img)[int(y), int(x)]
    # the swept band above the edge is translucent: the background shows through, tinted
    x, y, _ = CAM.project(np.array([[-0.6, 1.15, 0.6]]), W, H)
    a, b = img[int(y[0]), int(x[0])], base[int(y[0]), int(x[0])]
    assert 5 < np.abs(a - b).sum() < 150 and a[2] >= a[0]
    assert np.array_equal(ids, ids0) and np.array_equal(mask, mask0)


def test_environment_tools_list():
    env = Environment(ground=0.0, spheres=[Sphere((1, 1, 1), 0.2)], boxes=[Box((0, 0.05, 0), (1, 0.05, 1))],
                      probes=[Probe(0.1, [(0.0, (0, 2, 0)), (1.0, (0, 1, 0))])])
    tools = environment_tools(env, 0.5)
    assert [t.kind for t in tools] == ["sphere", "box", "sphere"]
    assert np.allclose(tools[2].p, (0, 1.5, 0)) and tools[2].radius == 0.1  # the probe where it is at t
    # the ground plane is the checker floor's; other planes are finite translucent squares around the objects
    from taichi_splat.contact import Plane
    walls = Environment(ground=0.0, planes=[Plane((2, 0, 0), (-1, 0, 0))])
    assert environment_tools(walls, 0.0) == []  # no bounds: not drawn
    (wall,) = environment_tools(walls, 0.0, bounds=((-1, 0, -1), (1, 2, 1)))
    assert wall.kind == "quad" and wall.alpha < 1
    assert np.allclose(np.asarray(wall.p) + 0.5 * (np.asarray(wall.e1) + np.asarray(wall.e2)), (2, 1, 0))


def _built(extra: str):
    import tomllib
    return scene.build(scene.parse_scene(tomllib.loads(tiny_scene(extra=extra))))


PROBE = "[[tools.probes]]\nradius = 0.1\nkeyframes = [[0.0, 0.45, 0.5, 0.0]]\n"


def test_scene_switch_hides_tools_identically():
    import tomllib

    from taichi_splat.pipeline import SceneRenderer
    plain = SceneRenderer(_built("")).render()
    built = _built(PROBE)
    on = SceneRenderer(built)
    assert on.draw_tools and len(on.tools()) == 1
    shown = on.render()
    assert (np.abs(shown.astype(int) - plain).sum(-1) > 0).sum() > 10  # the probe is drawn
    text = tiny_scene(extra=PROBE).replace("[render]\n", "[render]\ndraw_tools = false\n", 1)
    built.config["render"] = scene.parse_scene(tomllib.loads(text))["render"]  # the scene's switch
    assert not SceneRenderer(built).draw_tools
    built.config["render"]["draw_tools"] = True
    assert not SceneRenderer(built, draw_tools=False).draw_tools  # the API switch overrides the scene's
    on.draw_tools = False  # (one renderer: each new one compiles its kernels)
    assert on.tools() == []
    assert np.array_equal(on.render(), plain)  # identical to a scene without the probe


def test_draw_tools_validation(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[render]\ndraw_tools = 'yes'\n[[objects]]\nshape = 'sphere'\n")
    with pytest.raises(Exception) as exc:
        scene.load_scene_dict(path)
    assert str(path) in str(exc.value) and "render.draw_tools = 'yes' is invalid; allowed: true or false" in str(exc.value)
    path.write_text("[[objects]]\nshape = 'sphere'\n")
    assert scene.load_scene_dict(path)["render"]["draw_tools"] is True


def test_surgery_renders_tray_and_probe_with_ids_unaffected():
    from taichi_splat.pipeline import SceneRenderer
    built = scene.build(scene.load_scene_dict(scene.find_scene("surgery")), resolution=(96, 72))
    r = SceneRenderer(built)
    assert sorted(t.kind for t in r.tools()) == ["box", "sphere"]  # the tray and the probe at t = 0
    shown = r.render().astype(int)
    ids, mask = r.splats.ids_numpy(), r.splats.mask()
    r.draw_tools = False
    hidden = r.render().astype(int)
    assert np.array_equal(ids, r.splats.ids_numpy()) and np.array_equal(mask, r.splats.mask())
    drawn = (np.abs(shown - hidden).sum(-1) > 0) & ~mask
    assert drawn.sum() > 0.05 * drawn.size and steel(shown)[drawn].mean() > 0.8


def test_surgery_cut_shows_the_interior_colour_only_after_it():
    """`surgery` drawn grey with a green interior: no interior-coloured pixel before its
    blade cut (t = 1.5 s), many along the cut once it is through (t = 2.6 s)."""
    from taichi_splat import pipeline, scene
    from taichi_splat.bench import fidelity as F
    config = scene.load_scene_dict(scene.find_scene("surgery"))
    config["objects"][0].update(color=list(F.GREY), interior_color=list(F.GREEN), count=3000)
    built = scene.build(config, resolution=(320, 240))
    renderer = pipeline.SceneRenderer(built, resolution=(320, 240), draw_tools=False)
    fps = built.fps
    built.sim.step(int(round(1.5 * fps)))
    before = F.interior_pixels(renderer.render())
    built.sim.step(int(round(1.1 * fps)))
    after_img = renderer.render()
    after = F.interior_pixels(after_img)
    assert before == 0, before
    # 36 here at 320x240 (the gap between the halves, seen obliquely); 56 with flat disks,
    # whose rims past the outline also showed specks of interior colour along it
    assert after >= 20, after
    # Along the cut: the interior pixels lie near the cut plane's image (x . (1, 0, 0.15) ~ 0).
    ys, xs = np.nonzero(F.interior_mask(after_img))
    assert np.ptp(xs) < 0.5 * after_img.shape[1], (xs.min(), xs.max())
