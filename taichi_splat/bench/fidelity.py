"""Render fidelity (issue #12): an independent ray-cast reference renderer and
image metrics, and a table of today's figures.

    python -m taichi_splat.bench.fidelity [--quick] [--width 320 --height 240] [--json PATH]

The reference (`reference_render`) is numpy and trimesh only, independent of
the Taichi rasterisers: an analytic sphere (exact normals) or a triangle mesh
ray cast through the pixel centres (trimesh's rtree-backed ray_triangle
intersector, first hit only, smooth normals interpolated barycentrically from
the vertex normals, flat across sharp creases). It shades with the renderer's
Blinn-Phong formula re-implemented in numpy and the same background, with no
ground plane, and quantises to uint8 as `SplatRenderer.to_numpy()` does.

Metrics (all on (H, W) arrays, row 0 the top):

* `shading_error`: mean absolute 8-bit RGB difference over the pixels inside
  both silhouettes (mean over pixels and channels);
* `silhouette_iou`: intersection over union of two masks;
* `interior_pixels`: pixels showing the interior colour, for a frame drawn with
  object colour `GREY` and interior colour `GREEN` (see `INTERIOR_MARGIN`);
* `hole_pixels`: pixels inside the filled silhouette that no primitive covers
  (background showing through the object); `closed_hole_pixels` also counts the
  interior-colour pixels, for closed uncut objects where either is a hole.

Helpers render through the public renderer API (`taichi_splat.render`) and
build splats through the public sampling functions (`geometry.sample_splats`,
`bench.render.sphere_splats`, the scene builder), so that tests asserting
thresholds on these numbers measure whatever sampling and rendering the
package ships.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .reference_render import (  # noqa: F401 (re-exported: __all__)
    Sphere, GREY, GREEN, INTERIOR_MARGIN, DEFAULT_COLOR, Reference, blinn_phong, to_u8, reference_render,
    shading_error, silhouette_iou, interior_mask, interior_pixels, hole_mask, hole_pixels, closed_hole_pixels, rim_specks)

__all__ = [
    "Sphere",
    "Reference",
    "GREY",
    "GREEN",
    "INTERIOR_MARGIN",
    "DEFAULT_COLOR",
    "SPHERE_CAMERA",
    "SHADING_INTERIOR",
    "sphere_camera",
    "framed_sphere_camera",
    "SHARED_MESHES",
    "blinn_phong",
    "to_u8",
    "reference_render",
    "shading_error",
    "silhouette_iou",
    "interior_mask",
    "interior_pixels",
    "hole_mask",
    "hole_pixels",
    "rim_specks",
    "closed_hole_pixels",
    "splat_arrays",
    "render_splats",
    "render_points",
    "object_mesh",
    "object_splats",
    "framing_camera",
    "sphere_shading_error",
    "points_shading_error",
    "interior_measure",
    "silhouette_measure",
    "radius_stats",
    "scene_frames",
    "run",
    "main",
]

# --------------------------------------------------------------------------- constants
SHADING_INTERIOR = (0.70, 0.12, 0.12)  # the scene format's default interior colour (shading-error frames)

# The renderer benchmark's view of the unit sphere (bench/render.py).
SPHERE_CAMERA = dict(position=(0.0, 0.35, 3.2), target=(0.0, 0.0, 0.0), fov_y=45.0)

# The project's shared real meshes (../shared/meshes beside the checkout), as bench/solid.
from .solid import SHARED_MESHES  # noqa: E402

MESHES = {"liver": "sofa_liver2.obj", "bunny": "sofa_Bunny.stl"}


def log(msg: str) -> None:
    print(f"[fidelity] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- reference
# --------------------------------------------------------------------------- metrics
# --------------------------------------------------------------------------- rendering helpers
_RENDERERS: dict = {}


def _shading_key(sh) -> tuple:
    return tuple((f.name, repr(getattr(sh, f.name))) for f in dataclasses.fields(sh))


def _renderer(kind: str, width: int, height: int, n: int, shading, supersample: int = 1, point_size: int = 1):
    """A cached renderer (construction and kernel compilation are what cost on
    the CPU); capacity rounded up to a power of two."""
    from ..render import PointRenderer, SplatRenderer

    key = (kind, width, height, supersample, point_size, _shading_key(shading))
    r = _RENDERERS.get(key)
    if r is None or r.capacity < n:
        cap = 1 << max(12, int(math.ceil(math.log2(max(n, 1)))))
        if kind == "splats":
            r = SplatRenderer(width, height, cap, supersample=supersample, shading=shading)
        else:
            r = PointRenderer(width, height, cap, point_size=point_size, shading=shading)
        _RENDERERS[key] = r
    return r


def splat_arrays(splats):
    """(centers, axes_u, axes_v, normals) float32 of a geometry.Splats (axes =
    tangent * radius, as the pipeline and benchmarks draw them), or the tuple itself."""
    if isinstance(splats, tuple):
        return tuple(np.asarray(a, np.float32) for a in splats[:4])
    r = splats.radii[:, None]
    return (splats.positions, (splats.tangent_u * r).astype(np.float32), (splats.tangent_v * r).astype(np.float32),
            splats.normals)


def _const(color, n):
    return np.tile(np.asarray(color, np.float32).reshape(1, 3), (n, 1))


def render_splats(splats, camera, width: int, height: int, color=DEFAULT_COLOR, interior=GREEN, shading=None,
                  supersample: int = 1, lights=None, phong: bool = True):
    """Draw splats (geometry.Splats or (c, u, v, n)) with the package's
    SplatRenderer, no ground; returns (rgb uint8, mask). `phong`: with the splats'
    linear normal fields, as the pipeline draws (smooth shading, curved splats);
    False: flat disks of constant normal."""
    from ..render import Shading, normal_gradients

    c, u, v, nr = splat_arrays(splats)
    n = len(c)
    r = _renderer("splats", width, height, n, shading or Shading(ground_y=None), supersample)
    clips = None if isinstance(splats, tuple) else splats.disk_clips()  # a coarse mesh's disks stop at face edges
    r.render(camera, c, u, v, nr, _const(color, n), _const(interior, n), n=n, lights=lights,
             normal_gradients=normal_gradients(c, u, v, nr) if phong else None, clips=clips)
    return r.to_numpy(), r.mask()


def render_points(centers, normals, camera, width: int, height: int, point_size: int = 1, color=DEFAULT_COLOR,
                  interior=GREEN, shading=None, lights=None):
    """Draw points with the package's PointRenderer, no ground; returns (rgb uint8, mask)."""
    from ..render import Shading

    n = len(centers)
    r = _renderer("points", width, height, n, shading or Shading(ground_y=None), point_size=point_size)
    r.render(camera, np.asarray(centers, np.float32), np.asarray(normals, np.float32), _const(color, n),
             _const(interior, n), n=n, lights=lights)
    return r.to_numpy(), r.mask()


def sphere_camera():
    """SPHERE_CAMERA: the renderer benchmark's view of the unit sphere."""
    from ..render import Camera

    return Camera(**SPHERE_CAMERA)


def framed_sphere_camera(width: int = 320, height: int = 240):
    """The scene builder's default view of the unit sphere (Camera.framing of its bounds)."""
    from ..render import Camera

    return Camera.framing((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), aspect=width / height)


def framing_camera(mesh, width: int, height: int):
    """The scene builder's default view of an object: Camera.framing of its
    bounds (direction (0.55, 0.4, 1), fov 40, margin 1.15)."""
    from ..render import Camera

    return Camera.framing(mesh.bounds[0], mesh.bounds[1], aspect=width / height)


def object_mesh(name: str):
    """'sphere', 'box' (geometry.make_shape, size 1), 'liver', 'bunny' (the shared
    meshes, loaded with geometry.load_mesh in their own units), or a mesh path."""
    import warnings

    from .. import geometry

    if name in geometry.SHAPES:
        return geometry.make_shape(name)
    path = SHARED_MESHES / MESHES[name] if name in MESHES else Path(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mesh, _ = geometry.load_mesh(str(path))
    return mesh


_SPLAT_CACHE: dict = {}


def object_splats(name: str, count: int, seed: int = 0):
    """geometry.sample_splats(object_mesh(name), count=count) (cached)."""
    import warnings

    from .. import geometry

    key = (name, count, seed)
    if key not in _SPLAT_CACHE:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _SPLAT_CACHE[key] = geometry.sample_splats(object_mesh(name), count=count, seed=seed, label=name)
    return _SPLAT_CACHE[key]


# --------------------------------------------------------------------------- measurements
def sphere_shading_error(source: str, n: int, width: int = 320, height: int = 240, camera=None,
                         color=DEFAULT_COLOR, interior=SHADING_INTERIOR, supersample: int = 1) -> dict:
    """Shading error of a unit sphere of n splats against the analytic
    reference, from `camera` (default SPHERE_CAMERA). source 'fibonacci'
    (bench.render.sphere_splats) or 'sampled' (geometry.sample_splats on
    geometry.make_shape('sphere'), an icosphere of 5 subdivisions)."""
    cam = camera or sphere_camera()
    if source == "fibonacci":
        from .render import sphere_splats

        splats = sphere_splats(n)
    elif source == "sampled":
        splats = object_splats("sphere", n)
    else:
        raise ValueError(f"unknown sphere source {source!r}")
    ref = reference_render(Sphere((0.0, 0.0, 0.0), 1.0), cam, width, height, color=color)
    img, mask = render_splats(splats, cam, width, height, color=color, interior=interior, supersample=supersample)
    count = len(splats[0]) if isinstance(splats, tuple) else len(splats)
    return {"source": source, "n": int(count), "error": shading_error(img, ref.rgb, mask, ref.mask),
            "iou": silhouette_iou(mask, ref.mask), "holes": hole_pixels(mask), "img": img, "ref": ref.rgb}


def points_shading_error(n: int = 200_000, width: int = 320, height: int = 240, camera=None, color=DEFAULT_COLOR,
                         interior=SHADING_INTERIOR, max_point_size: int = 4, hole_limit: float = 1e-3) -> dict:
    """Shading error of n points (bench.render.sphere_splats' centres and exact
    normals) against the analytic reference, at the smallest point_size that is
    hole-free in bench/compare's sense (uncovered fraction < hole_limit), where
    "uncovered" counts, inside the analytic silhouette shrunk by one pixel (rim
    pixels may snap either way), both background pixels and pixels where a
    point of the far side shows through (interior colour): bench/compare's
    mask-only test calls those covered."""
    from scipy.ndimage import binary_erosion

    from ..render import sphere_silhouette
    from .render import sphere_splats

    cam = camera or sphere_camera()
    c, _, _, nr = sphere_splats(n)
    core = binary_erosion(sphere_silhouette(cam, width, height, (0.0, 0.0, 0.0), 1.0))
    for ps in range(1, max_point_size + 1):
        img, mask = render_points(c, nr, cam, width, height, point_size=ps, color=GREY, interior=GREEN)
        seen_through = int((core & (~mask | interior_mask(img, mask))).sum())
        if seen_through < hole_limit * core.sum():
            break
    ref = reference_render(Sphere((0.0, 0.0, 0.0), 1.0), cam, width, height, color=color)
    img, mask = render_points(c, nr, cam, width, height, point_size=ps, color=color, interior=interior)
    return {"source": "points", "n": n, "point_size": ps, "seen_through": seen_through,
            "error": shading_error(img, ref.rgb, mask, ref.mask), "iou": silhouette_iou(mask, ref.mask),
            "holes": hole_pixels(mask), "img": img, "ref": ref.rgb}


def interior_measure(name: str, count: int, width: int = 320, height: int = 240, camera=None) -> dict:
    """Interior-colour pixels of a closed object at rest: splats from
    geometry.sample_splats, drawn GREY with interior GREEN under the default
    lights, no ground, from `camera` (default framing_camera)."""
    splats = object_splats(name, count)
    cam = camera or framing_camera(object_mesh(name), width, height)
    img, mask = render_splats(splats, cam, width, height, color=GREY, interior=GREEN)
    ip = interior_pixels(img, mask)
    obj = int(mask.sum())
    return {"name": name, "n": len(splats), "interior": ip, "object_pixels": obj,
            "fraction": ip / max(obj, 1), "holes": hole_pixels(mask), "closed_holes": closed_hole_pixels(mask, img),
            "img": img}


_REF_CACHE: dict = {}


def _drop_renderers() -> None:
    _RENDERERS.clear()


def _register_restart() -> None:
    from .. import runtime
    runtime.on_restart(_drop_renderers)


_register_restart()


def silhouette_measure(name: str, count: int, width: int = 320, height: int = 240, color=DEFAULT_COLOR) -> dict:
    """Silhouette IoU (and shading error) of splats from geometry.sample_splats
    against the ray-cast mesh reference, framing_camera view."""
    mesh = object_mesh(name)
    cam = framing_camera(mesh, width, height)
    key = (name, width, height, tuple(color))
    if key not in _REF_CACHE:
        _REF_CACHE[key] = reference_render(mesh, cam, width, height, color=color)
    ref = _REF_CACHE[key]
    splats = object_splats(name, count)
    img, mask = render_splats(splats, cam, width, height, color=color, interior=SHADING_INTERIOR)
    return {"name": name, "n": len(splats), "iou": silhouette_iou(mask, ref.mask),
            "outside": int((mask & ~ref.mask).sum()), "missed": int((ref.mask & ~mask).sum()),
            "ref_pixels": int(ref.mask.sum()), "error": shading_error(img, ref.rgb, mask, ref.mask),
            "img": img, "ref": ref.rgb}


def radius_stats(splats, mesh=None) -> dict:
    """Largest and median splat radius: absolute, over the sampling spacing,
    and over the object's largest extent."""
    if isinstance(splats, tuple):
        r = np.linalg.norm(np.asarray(splats[1], np.float64), axis=1)
        spacing = float("nan")
    else:
        r = np.asarray(splats.radii, np.float64)
        spacing = float(splats.spacing)
    ext = float(np.max(mesh.extents)) if mesh is not None else float("nan")
    mx, md = float(r.max()), float(np.median(r))
    return {"max": mx, "median": md, "max_spacing": mx / spacing, "median_spacing": md / spacing,
            "max_extent": mx / ext, "median_extent": md / ext, "spacing": spacing, "extent": ext}


def scene_frames(name: str, width: int = 320, height: int = 240, every: int = 2, frames: int | None = None,
                 images: bool = False):
    """Build a shipped scene (or scene file) with the scene builder, every
    object coloured GREY with interior GREEN and the checker floor off (nothing
    else changes: colours are applied after sampling), step it as the
    pipeline does (frame 0 the initial state, one sim.step(1) per frame, the
    pipeline's health guard) and draw every `every`-th frame with the
    pipeline's own SceneRenderer at width x height (the scene camera and
    supersampling). Yields one dict per drawn frame: frame, time, pieces
    (sim.n_pieces), first_torn (the first frame, drawn or not, where a membership
    has torn or with more pieces than frame 0; None before it), holes, interior, closed_holes,
    object_pixels (and img, mask when `images`)."""
    from .. import pipeline, scene

    config = scene.load_scene_dict(scene.find_scene(name))
    for obj in config["objects"]:
        obj["color"], obj["interior_color"] = GREY, GREEN
    config["render"]["checker_floor"] = False
    built = scene.build(config, resolution=(width, height), frames=frames)
    sim = built.sim
    guard = pipeline.health_guard(built)
    renderer = pipeline.SceneRenderer(built, resolution=(width, height))
    pieces0, first_torn = int(sim.n_pieces), None
    opened0 = sim.open_objects()
    for frame in range(built.frames):
        if frame > 0:
            sim.step(1)
            guard.check(frame)
        # the tear begins with the first torn membership (the surface opens), a
        # few frames before the pieces part
        if first_torn is None and (int(sim.n_pieces) > pieces0 or sim.open_objects() != opened0):
            first_torn = frame
        if frame % every:
            continue
        img = renderer.render()
        mask = _scene_mask(renderer)
        out = {"frame": frame, "time": frame / built.fps, "pieces": int(sim.n_pieces), "first_torn": first_torn,
               "holes": hole_pixels(mask), "interior": interior_pixels(img, mask),
               "closed_holes": closed_hole_pixels(mask, img), "object_pixels": int(mask.sum())}
        if images:
            out["img"], out["mask"] = img, mask
        yield out


def _scene_mask(renderer) -> np.ndarray:
    """Object pixels of a pipeline.SceneRenderer's last frame: its splat
    renderer's coverage, and its point renderer's where the scene has point
    primitives."""
    mask = renderer.splats.mask()
    if getattr(renderer, "points", None) is not None:
        mask = mask | renderer.points.mask()
    return mask


# --------------------------------------------------------------------------- CLI
ISSUE = {  # measured on main by the issue filer (#12), 320x240
    ("shading", "fibonacci", 2000): 0.90, ("shading", "fibonacci", 500): 1.98, ("shading", "points", 200_000): 0.42,
    ("interior", "box", 1200): 0.128, ("interior", "sphere", 1200): 0.004, ("interior", "liver", 1200): 0.093,
    ("iou", "liver", 8000): 0.985,
}


def _have_meshes() -> bool:
    return all((SHARED_MESHES / f).exists() for f in MESHES.values())


def run(width: int = 320, height: int = 240, quick: bool = False, out=sys.stdout, images: Path | None = None,
        figure: Path | None = None) -> dict:
    """Measure everything and print the table; returns the figures as a dict."""
    import taichi as ti

    from .. import runtime

    t_all = time.perf_counter()
    runtime.ensure_init()
    meshes = [m for m in ("liver", "bunny") if _have_meshes()]
    res: dict = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "arch": runtime.current_arch(),
                 "taichi": ".".join(map(str, ti.__version__)), "image": [width, height], "quick": quick}
    p = lambda *a: print(*a, file=out, flush=True)  # noqa: E731
    p(f"render fidelity (#12), {res['date']}, arch={res['arch']}, taichi {res['taichi']}, {width}x{height}"
      + (" (quick)" if quick else ""))
    p("reference: numpy/trimesh ray cast, shaded with the renderer's Blinn-Phong (DEFAULT_LIGHTS), "
      "no ground; SplatRenderer supersample 1")
    saved = []

    # (a) shading error of the unit sphere
    npts = 50_000 if quick else 200_000
    cams = (("bench", "eye (0, 0.35, 3.2) -> origin, fov 45 (bench/render's view)", sphere_camera()),
            ("framed", "Camera.framing of the sphere's bounds (the scene builder's default view)",
             framed_sphere_camera(width, height)))[: 1 if quick else 2]
    p(f"\n(a) shading error, unit sphere, colour {DEFAULT_COLOR}, interior {SHADING_INTERIOR}: "
      "mean |8-bit RGB diff| over pixels inside both silhouettes")
    rows = []
    for cam_name, cam_text, cam in cams:
        p(f"  camera '{cam_name}': {cam_text}")
        p(f"    {'primitives':<36} {'n':>7} {'error':>7} {'IoU':>7} {'holes':>6} {'issue':>6}")
        for n in (500, 2000):
            for source in ("fibonacci", "sampled"):
                m = sphere_shading_error(source, n, width, height, camera=cam)
                label = ("bench.render.sphere_splats" if source == "fibonacci" else "geometry.sample_splats(icosphere)")
                issue = ISSUE.get(("shading", source, n))
                p(f"    {label:<36} {m['n']:>7} {m['error']:>7.2f} {m['iou']:>7.4f} {m['holes']:>6} "
                  f"{'' if issue is None else f'{issue:.2f}':>6}")
                saved.append((f"sphere_{cam_name}_{source}_{n}", m["img"], m["ref"]))
                rows.append({"camera": cam_name, **{k: m[k] for k in ("source", "n", "error", "iou", "holes")}})
        m = points_shading_error(npts, width, height, camera=cam)
        issue = ISSUE[("shading", "points", 200_000)] if npts == 200_000 else ""
        p(f"    {'PointRenderer, point_size ' + str(m['point_size']) + ' (*)':<36} {m['n']:>7} {m['error']:>7.2f} "
          f"{m['iou']:>7.4f} {m['holes']:>6} {issue:>6}")
        saved.append((f"sphere_{cam_name}_points", m["img"], m["ref"]))
        rows.append({"camera": cam_name, **{k: m[k] for k in ("source", "n", "error", "iou", "point_size",
                                                              "seen_through", "holes")}})
    p("  (*) smallest point_size with < 0.1 % of the silhouette's core uncovered or showing a far-side point "
      "(interior colour); holes: background pixels inside the filled silhouette")
    res["shading"] = rows
    log(f"(a) done, {time.perf_counter() - t_all:.0f} s")

    # (b) interior colour + (d) radii
    objects = ["box", "sphere"] + meshes
    counts = (1200,) if quick else (1200, 8000)
    p(f"\n(b) interior-colour pixels, closed objects at rest, grey (0.7) with green interior, "
      f"G - max(R, B) > {INTERIOR_MARGIN}; camera Camera.framing(bounds) (eye direction (0.55, 0.4, 1), fov 40)")
    p(f"  {'object':<8} {'n':>7} {'interior':>9} {'object px':>10} {'fraction':>9} {'holes':>6} {'issue':>6}")
    rows = []
    for name in objects:
        for n in counts:
            m = interior_measure(name, n, width, height)
            issue = ISSUE.get(("interior", name, n))
            p(f"  {name:<8} {m['n']:>7} {m['interior']:>9} {m['object_pixels']:>10} {100 * m['fraction']:>8.2f}% "
              f"{m['holes']:>6} {'' if issue is None else f'{100 * issue:.1f}%':>6}")
            saved.append((f"interior_{name}_{n}", m["img"], None))
            rows.append({k: m[k] for k in ("name", "n", "interior", "object_pixels", "fraction", "holes", "closed_holes")})
    res["interior"] = rows
    log(f"(b) done, {time.perf_counter() - t_all:.0f} s")

    p("\n(d) splat radii (geometry.sample_splats): largest and median, over the spacing and over the largest extent")
    p(f"  {'object':<8} {'n':>7} {'spacing':>9} {'r max':>9} {'r median':>9} {'max/sp':>7} {'med/sp':>7} "
      f"{'max/ext':>8} {'med/ext':>8}")
    rows = []
    for name in objects:
        for n in counts:
            s = object_splats(name, n)
            st = radius_stats(s, object_mesh(name))
            p(f"  {name:<8} {len(s):>7} {st['spacing']:>9.4g} {st['max']:>9.4g} {st['median']:>9.4g} "
              f"{st['max_spacing']:>7.2f} {st['median_spacing']:>7.2f} {st['max_extent']:>8.4f} {st['median_extent']:>8.4f}")
            rows.append({"name": name, "n": len(s), **st})
    for n in (500, 2000):
        from .render import sphere_splats
        st = radius_stats(sphere_splats(n))
        p(f"  {'fib.sph':<8} {n:>7} {'':>9} {st['max']:>9.4g} {st['median']:>9.4g} (sphere_splats, radius 1)")
    res["radii"] = rows

    # (c) silhouette IoU against the ray cast
    p("\n(c) silhouette IoU vs the ray-cast mesh (same framing camera), 8000 splats")
    p(f"  {'object':<8} {'n':>7} {'IoU':>7} {'outside':>8} {'missed':>7} {'ref px':>7} {'shading':>8} {'issue':>6}")
    rows = []
    for name in meshes:
        m = silhouette_measure(name, 8000, width, height)
        issue = ISSUE.get(("iou", name, 8000))
        p(f"  {name:<8} {m['n']:>7} {m['iou']:>7.4f} {m['outside']:>8} {m['missed']:>7} {m['ref_pixels']:>7} "
          f"{m['error']:>8.2f} {'' if issue is None else f'{issue:.3f}':>6}")
        saved.append((f"iou_{name}", m["img"], m["ref"]))
        rows.append({k: m[k] for k in ("name", "n", "iou", "outside", "missed", "ref_pixels", "error")})
    if not meshes:
        p(f"  (skipped: {SHARED_MESHES} not present)")
    res["iou"] = rows
    log(f"(c) done, {time.perf_counter() - t_all:.0f} s")

    # (e) holes per frame in the shipped scenes
    every, n_frames = (3, 30) if quick else (2, None)
    p(f"\n(e) hole pixels per frame (background inside the filled silhouette), shipped scenes, scene camera, "
      f"every {_ordinal(every)} frame (pipeline.SceneRenderer, objects GREY/GREEN, no floor); "
      "'+interior': holes or interior-colour pixels")
    res["scenes"] = {}
    for sname in ("quadratic_wobble", "stretch_tear"):
        frames = list(scene_frames(sname, width, height, every=every, frames=n_frames))
        res["scenes"][sname] = frames
        torn = next((f["first_torn"] for f in frames if f["first_torn"] is not None), None)
        intact = [f for f in frames if torn is None or f["frame"] < torn]
        holes = [f["holes"] for f in intact]
        p(f"  {sname}: {len(frames)} frames drawn" + (f" (of the first {n_frames})" if n_frames else "") + "; "
          + (f"torn at frame {torn} (pieces {frames[0]['pieces']} -> {frames[-1]['pieces']}); before the tear: "
             if torn is not None else "no tear (pieces stay 1); ")
          + f"holes max {max(holes)}, median {int(np.median(holes))}, in {sum(h > 0 for h in holes)} of {len(intact)} "
          f"frames; +interior max {max(f['closed_holes'] for f in intact)}, median "
          f"{int(np.median([f['closed_holes'] for f in intact]))}")
        p(f"    {'frame':>5} {'t s':>5} {'pieces':>6} {'holes':>6} {'interior':>8} {'+interior':>9} {'obj px':>7}")
        for f in frames:
            mark = "  torn" if torn is not None and f["frame"] >= torn else ""
            p(f"    {f['frame']:>5} {f['time']:>5.2f} {f['pieces']:>6} {f['holes']:>6} {f['interior']:>8} "
              f"{f['closed_holes']:>9} {f['object_pixels']:>7}{mark}")
        log(f"(e) {sname} done, {time.perf_counter() - t_all:.0f} s")
    res["seconds"] = time.perf_counter() - t_all
    p(f"\n{res['seconds']:.0f} s in all")
    if images is not None:
        _save_images(images, saved)
        log(f"wrote images to {images}")
    if figure is not None:
        _save_figure(figure, saved)
        log(f"wrote {figure}")
    return res


def _ordinal(k: int) -> str:
    return {1: "", 2: "2nd", 3: "3rd"}.get(k, f"{k}th")


def _save_images(folder: Path, saved) -> None:
    import imageio.v3 as iio

    folder.mkdir(parents=True, exist_ok=True)
    for name, img, ref in saved:
        out = img if ref is None else np.concatenate([img, np.full((img.shape[0], 4, 3), 255, np.uint8), ref], axis=1)
        iio.imwrite(folder / f"{name}.png", out)


FIGURE = ("sphere_bench_fibonacci_500", "sphere_bench_fibonacci_2000", "iou_liver", "iou_bunny")


def _save_figure(path: Path, saved) -> None:
    """The README figure: renderer | ray-cast reference, one row each for the
    sphere at 500 and 2000 splats and the shared meshes at 8000."""
    import imageio.v3 as iio

    pairs = {name: (img, ref) for name, img, ref in saved if ref is not None}
    rows = [np.concatenate([pairs[k][0], np.full((pairs[k][0].shape[0], 4, 3), 255, np.uint8), pairs[k][1]], axis=1)
            for k in FIGURE if k in pairs]
    gap = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    image = np.concatenate([x for r in rows for x in (r, gap)][:-1], axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.png")
    iio.imwrite(tmp, image)
    tmp.replace(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.fidelity", description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--quick", action="store_true", help="160x120 (unless --width/--height), one sphere camera, 50k points, 1200 splats only "
                    "in (b) and (d), the first 30 scene frames, every 3rd")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--images", default=None, help="folder for PNGs (renderer | reference side by side)")
    ap.add_argument("--figure", default=None, help="PNG of the README figure (sphere at 500 and 2000 splats, the shared "
                    "meshes at 8000: renderer | reference)")
    a = ap.parse_args(argv)
    w, h = (a.width, a.height)
    if a.quick and (w, h) == (320, 240):
        w, h = 160, 120
    res = run(w, h, quick=a.quick, images=Path(a.images) if a.images else None,
              figure=Path(a.figure) if a.figure else None)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
