"""Sampling fidelity benchmark (issue #12): how well splats respect the mesh outline.

    python -m taichi_splat.bench.sampling [--counts 1200,8000] [--objects liver,bunny,box,sphere] [--json out.json]

Per object and requested count: the splat count sample_splats returns, the
largest / median radius ratio, on the box and the plate how far disks reach past
the face edges (in spacings), the coverage it stored and an independent one
(coverage_fraction on a fresh sample), the fraction of splats whose normal is
their triangle's face normal, the time of sample_splats, and the silhouette IoU
of the splats (drawn by SplatRenderer at 320x240, axes = tangent frame x radius,
as the pipeline does at rest) against a ray cast of the mesh
(render.mesh_silhouette; by default computed as raster_silhouette, which gives
the same pixels much faster; --raycast for the ray cast itself) from three
directions framed on the mesh bounds (Camera.framing).

Objects: the shared real meshes (loaded with geometry.load_mesh, in their own
units), procedural shapes by name (make_shape, size 1) and "plate" (a thin box
2 x 2 x 0.1). Imports are absolute, so the file also runs against another
checkout put first on PYTHONPATH (for before/after figures).
"""
from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

SHARED_MESHES = Path(os.environ.get("TAICHI_SPLAT_MESHES", Path(__file__).resolve().parents[3] / "shared" / "meshes"))
MESHES = {"liver": SHARED_MESHES / "sofa_liver2.obj", "bunny": SHARED_MESHES / "sofa_Bunny.stl"}
DIRECTIONS = ((0.55, 0.4, 1.0), (-1.0, 0.25, -0.4), (0.2, -0.9, 0.5))
WIDTH, HEIGHT = 320, 240


def load(name: str):
    import trimesh

    from taichi_splat import geometry
    if name in MESHES:
        return geometry.load_mesh(str(MESHES[name]))[0]
    if name == "plate":
        return trimesh.creation.box(extents=(2.0, 2.0, 0.1))
    return geometry.make_shape(name)


def box_overhang(splats, half_extents) -> np.ndarray:
    """Per splat on an axis-aligned box centred at the origin (box, plate): how far,
    in units of the spacing, its disk reaches past the edges of its face."""
    n, c, r = splats.normals.astype(float), splats.positions.astype(float), splats.radii.astype(float)
    axis = np.argmax(np.abs(n), axis=1)
    out = np.zeros(len(splats))
    for a in range(3):
        sel = axis == a
        out[sel] = np.max([np.abs(c[sel, b]) + r[sel] - half_extents[b] for b in range(3) if b != a], axis=0)
    return out / splats.spacing


def face_normal_fraction(mesh, splats, tol_deg: float = 0.01) -> float:
    """Fraction of splats whose normal is (within tol_deg) the face normal of the
    nearest triangle."""
    import trimesh
    _, _, tri = trimesh.proximity.closest_point(mesh, splats.positions.astype(np.float64))
    cos = np.einsum("nd,nd->n", splats.normals.astype(np.float64), mesh.face_normals[tri])
    return float(np.mean(cos > np.cos(np.radians(tol_deg))))


def raster_silhouette(vertices, faces, camera, width: int, height: int) -> np.ndarray:
    """The silhouette render.mesh_silhouette ray casts (pixels whose centre ray meets
    the mesh), computed by testing pixel centres against the projected triangles:
    the same pixels (when the whole mesh is in front of the eye; otherwise this
    falls back to the ray cast), some thousand times faster."""
    from taichi_splat.render import mesh_silhouette
    px, py, z = camera.project(np.asarray(vertices, np.float64), width, height)
    tri = np.asarray(faces)
    if not np.all(z > camera.near):
        return mesh_silhouette(vertices, faces, camera, width, height)
    X, Y = px[tri], py[tri]                                   # (T, 3) pixel coordinates
    x0 = np.clip(np.ceil(X.min(1) - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(X.max(1) - 0.5) + 1, 0, width).astype(np.int64)
    y0 = np.clip(np.ceil(Y.min(1) - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(Y.max(1) - 0.5) + 1, 0, height).astype(np.int64)
    w, h = np.maximum(x1 - x0, 0), np.maximum(y1 - y0, 0)
    n = w * h
    t = np.repeat(np.arange(len(tri)), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    cx, cy = x0[t] + k % np.maximum(w[t], 1), y0[t] + k // np.maximum(w[t], 1)
    sx, sy = cx + 0.5, cy + 0.5
    e = [(X[t, j1] - X[t, j0]) * (sy - Y[t, j0]) - (Y[t, j1] - Y[t, j0]) * (sx - X[t, j0])
         for j0, j1 in ((0, 1), (1, 2), (2, 0))]
    inside = ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))
    out = np.zeros((height, width), bool)
    out[cy[inside], cx[inside]] = True
    return out


_SIL_CACHE: dict = {}
RAYCAST = False  # --raycast: the reference silhouettes by render.mesh_silhouette itself


def silhouettes(name: str, mesh):
    from taichi_splat.render import Camera, mesh_silhouette
    if name not in _SIL_CACHE:
        cams = [Camera.framing(*mesh.bounds, direction=d, aspect=WIDTH / HEIGHT) for d in DIRECTIONS]
        sil = mesh_silhouette if RAYCAST else raster_silhouette
        _SIL_CACHE[name] = [(c, sil(mesh.vertices, mesh.faces, c, WIDTH, HEIGHT)) for c in cams]
    return _SIL_CACHE[name]


def splat_ious(splats, sils, renderer=None, curved: bool = False) -> list[float]:
    """Silhouette IoU per (camera, silhouette). Flat disks (the sampler's own
    measure, as `measure` reports it), or `curved`: with the splats' linear normal
    fields, as a simulation draws them (Phong shading, curved splats)."""
    from taichi_splat.render import SplatRenderer, iou, normal_gradients
    r = splats.radii.astype(np.float32)[:, None]
    au, av = splats.tangent_u * r, splats.tangent_v * r
    col = np.tile(np.float32([0.85, 0.45, 0.40]), (len(splats), 1))
    if renderer is None or renderer.capacity < len(splats):
        renderer = SplatRenderer(WIDTH, HEIGHT, max(len(splats), 1))
    gradients = normal_gradients(splats.positions, au, av, splats.normals) if curved else None
    out = []
    for cam, sil in sils:
        renderer.render(cam, splats.positions, au, av, splats.normals, col, n=len(splats), clips=splats.disk_clips(),
                        normal_gradients=gradients)
        out.append(iou(renderer.mask(), sil))
    return out


def measure(name: str, count: int, seed: int = 0) -> dict:
    from taichi_splat import geometry
    mesh = load(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        s = geometry.sample_splats(mesh, count=count, seed=seed)
        dt = time.perf_counter() - t0
    radii = s.radii.astype(np.float64)
    ious = splat_ious(s, silhouettes(name, mesh))
    return {"object": name, "requested": count, "splats": len(s), "count_ratio": len(s) / count,
            "max_over_median_radius": float(radii.max() / np.median(radii)),
            "max_radius_over_spacing": float(radii.max() / s.spacing),
            "coverage": float(s.coverage),
            "coverage_independent": geometry.coverage_fraction(s, mesh, n_samples=200_000, seed=777),
            "face_normal_fraction": face_normal_fraction(mesh, s),
            "iou": ious, "iou_min": min(ious), "sample_s": dt,
            "overhang_max": float(box_overhang(s, mesh.bounds[1]).max()) if name in ("box", "plate") else None,
            "overhang_p99": float(np.percentile(box_overhang(s, mesh.bounds[1]), 99)) if name in ("box", "plate") else None,
            "warnings": [str(w.message) for w in caught]}


def main(argv=None) -> list[dict]:
    from taichi_splat import runtime
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.sampling", description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="1200,8000")
    ap.add_argument("--objects", default="liver,bunny,box,sphere")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--raycast", action="store_true", help="reference silhouettes by render.mesh_silhouette")
    ap.add_argument("--picture", default=None, help="only draw the coarse meshes' clipped splats beside the mesh (PNG)")
    ap.add_argument("--outline-picture", default=None,
                    help="only draw the shared liver's outline, flat disks beside curved splats (PNG)")
    args = ap.parse_args(argv)
    global RAYCAST
    RAYCAST = args.raycast
    runtime.ensure_init()
    if args.picture:
        clipped_picture(args.picture)
        return []
    if args.outline_picture:
        outline_picture(args.outline_picture)
        return []
    rows = []
    print(f"{'object':8} {'req':>6} {'splats':>6} {'ratio':>6} {'max/med r':>9} {'max r/d':>7} {'cover':>7} "
          f"{'indep':>7} {'facen':>6} {'IoU (3 views)':>22} {'time s':>7} {'over/d max,p99':>14}")
    for name in args.objects.split(","):
        if name in MESHES and not MESHES[name].exists():
            print(f"{name}: {MESHES[name]} missing, skipped")
            continue
        for count in (int(c) for c in args.counts.split(",")):
            row = measure(name, count, args.seed)
            rows.append(row)
            print(f"{name:8} {count:6d} {row['splats']:6d} {row['count_ratio']:6.3f} "
                  f"{row['max_over_median_radius']:9.2f} {row['max_radius_over_spacing']:7.2f} "
                  f"{row['coverage']:7.4f} {row['coverage_independent']:7.4f} {row['face_normal_fraction']:6.3f} "
                  f"{' '.join(f'{v:.4f}' for v in row['iou']):>22} {row['sample_s']:7.2f}"
                  + (f" {row['overhang_max']:6.2f},{row['overhang_p99']:5.2f}" if row["overhang_max"] is not None else ""),
                  flush=True)
            for w in row["warnings"]:
                print(f"    warning: {w}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


def clipped_picture(path, count: int = 2000, width: int = 640, height: int = 480) -> None:
    """An 80-face icosphere and an 8-sided cylinder at `count` splats (their disks clipped
    at the faces' edges, geometry/clips.py), each beside the ray-cast mesh (right)."""
    import imageio.v3 as iio
    import trimesh

    from .. import geometry
    from ..render import Camera
    from .fidelity import reference_render, render_splats

    rows = []
    for mesh in (trimesh.creation.icosphere(subdivisions=1, radius=0.5),
                 trimesh.creation.cylinder(radius=0.3, height=1.0, sections=8)):
        splats = geometry.sample_splats(mesh, count=count, seed=0)
        cam = Camera.framing(*mesh.bounds, direction=(0.7, 0.5, 1.0), aspect=width / height)
        rows.append(np.concatenate([render_splats(splats, cam, width, height)[0],
                                    reference_render(mesh, cam, width, height).rgb], 1))
    iio.imwrite(path, np.concatenate(rows, 0))


def outline_picture(path, name: str = "liver", count: int = 2000, width: int = 320, height: int = 240,
                    zoom: int = 4) -> None:
    """The shared liver's silhouette at `count` splats against the ray-cast mesh's, drawn
    as flat disks (left) and as curved splats (right): grey where both cover, red where
    the splats reach outside the mesh's silhouette, blue where they miss it."""
    import imageio.v3 as iio

    from .fidelity import framing_camera, object_mesh, object_splats, reference_render, render_splats

    mesh, splats = object_mesh(name), object_splats(name, count)
    cam = framing_camera(mesh, width, height)
    ref = reference_render(mesh, cam, width, height).mask
    ys, xs = np.nonzero(ref)
    y0, y1, x0, x1 = max(ys.min() - 6, 0), ys.max() + 7, max(xs.min() - 6, 0), xs.max() + 7  # the object, cropped
    panels = []
    for phong in (False, True):
        mask = render_splats(splats, cam, width, height, phong=phong)[1]
        img = np.full((height, width, 3), 255, np.uint8)
        img[mask & ref] = (170, 170, 170)
        img[mask & ~ref] = (220, 30, 30)
        img[ref & ~mask] = (30, 60, 220)
        panels.append(img[y0:y1, x0:x1].repeat(zoom, 0).repeat(zoom, 1))
    gap = np.zeros((panels[0].shape[0], 4, 3), np.uint8)
    iio.imwrite(path, np.concatenate([panels[0], gap, panels[1]], 1))


if __name__ == "__main__":
    main()
