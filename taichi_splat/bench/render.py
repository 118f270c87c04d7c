"""Renderer benchmark: splats vs points, median milliseconds per frame.

    python -m taichi_splat.bench.render [--sizes 10000,50000,200000] [--width 640 --height 480] [--repeats 5]

Also holds the small synthetic splat sets the renderer tests use (a Fibonacci
sphere, splats sampled from a trimesh mesh), so tests and benchmark draw the
same inputs.
"""
import argparse
import sys
import time

import numpy as np

__all__ = ["sphere_splats", "mesh_splats", "run", "main"]


def _tangents(normals: np.ndarray):
    from ..render import tangent_frame

    return tangent_frame(normals)


def sphere_splats(n: int, radius: float = 1.0, center=(0.0, 0.0, 0.0), kappa: float = 1.3):
    """Fibonacci sphere of n splats: (centers, axes_u, axes_v, normals), float32.

    Splat radius r = kappa * sqrt(4 pi R^2 / n / pi), so the disks overlap."""
    i = np.arange(n, dtype=np.float64) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5.0**0.5) * i
    nrm = np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)
    r = kappa * np.sqrt(4.0 * np.pi * radius**2 / n / np.pi)
    t1, t2 = _tangents(nrm)
    c = np.asarray(center, np.float64)[None, :] + radius * nrm
    return tuple(a.astype(np.float32) for a in (c, t1 * r, t2 * r, nrm))


def mesh_splats(mesh, n: int, kappa: float = 1.5, k: int = 1, seed: int = 0):
    """Splats on a trimesh mesh: evenly sampled points, face normals, radius =
    kappa * mean distance to the k nearest neighbours (default: 1.5 x the
    nearest-neighbour distance, hole-free on sample_surface_even's spacing while
    keeping the overhang at sharp edges small)."""
    import trimesh
    from scipy.spatial import cKDTree

    pts, fid = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    nrm = mesh.face_normals[fid]
    dist, _ = cKDTree(pts).query(pts, k=k + 1)
    r = kappa * dist[:, 1:].mean(axis=1)
    t1, t2 = _tangents(nrm)
    return tuple(a.astype(np.float32) for a in (pts, t1 * r[:, None], t2 * r[:, None], nrm))


def _median_ms(fn, repeats: int) -> float:
    fn()  # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def run(sizes=(10_000, 50_000, 200_000), width: int = 640, height: int = 480, repeats: int = 5, out=sys.stdout):
    """Time SplatRenderer vs PointRenderer on Fibonacci spheres of each size
    (same camera, same image size, inputs already in Taichi fields), and the
    splat frame including its uint8 readback (``to_numpy``). Prints a table
    and returns a list of dicts."""
    import taichi as ti

    from .. import runtime
    from ..render import Camera, PointRenderer, SplatRenderer, hole_fraction, normal_gradients, sphere_silhouette

    runtime.ensure_init()
    cam = Camera((0.0, 0.35, 3.2), (0.0, 0.0, 0.0), fov_y=45.0)
    sil = sphere_silhouette(cam, width, height, (0.0, 0.0, 0.0), 1.0)
    cap = max(sizes)
    splats = SplatRenderer(width, height, cap)
    points = PointRenderer(width, height, cap)
    fields = [ti.Vector.field(3, ti.f32, shape=cap) for _ in range(6)]
    gradients = [ti.Vector.field(3, ti.f32, shape=cap) for _ in range(2)]  # Phong splatting's normal field
    rows = []
    print(f"render benchmark, {width}x{height}, arch={runtime.current_arch()}, median of {repeats}", file=out)
    print(f"{'splats':>9} {'splat ms':>10} {'point ms':>10} {'ratio':>7} {'splat holes':>12} {'point holes':>12} {'+to_numpy ms':>13}", file=out)
    for n in sizes:
        c, u, v, nr = sphere_splats(n)
        col = np.tile(np.array([0.3, 0.55, 0.85], np.float32), (n, 1))
        icol = np.tile(np.array([0.85, 0.25, 0.2], np.float32), (n, 1))
        for f, a in zip(fields, (c, u, v, nr, col, icol)):
            buf = np.zeros((cap, 3), np.float32)
            buf[:n] = a
            f.from_numpy(buf)
        for f, a in zip(gradients, normal_gradients(c, u, v, nr)):
            buf = np.zeros((cap, 3), np.float32)
            buf[:n] = a
            f.from_numpy(buf)

        def draw_splats():
            splats.render(cam, *fields, n=n, normal_gradients=gradients)
            ti.sync()

        def draw_points():
            points.render(cam, fields[0], fields[3], fields[4], fields[5], n=n)
            ti.sync()

        def frame_splats():  # what a sink or the pipeline pays: render plus the uint8 frame
            splats.render(cam, *fields, n=n, normal_gradients=gradients)
            splats.to_numpy()

        ms_s = _median_ms(draw_splats, repeats)
        hs = hole_fraction(splats.mask(), sil)
        ms_f = _median_ms(frame_splats, repeats)
        ms_p = _median_ms(draw_points, repeats)
        hp = hole_fraction(points.mask(), sil)
        row = dict(n=n, splat_ms=ms_s, point_ms=ms_p, ratio=ms_s / ms_p, splat_holes=hs, point_holes=hp, splat_frame_ms=ms_f)
        rows.append(row)
        print(f"{n:>9} {ms_s:>10.2f} {ms_p:>10.2f} {ms_s / ms_p:>7.2f} {hs:>12.5f} {hp:>12.5f} {ms_f:>13.2f}", file=out)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m taichi_splat.bench.render", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="10000,50000,200000", help="comma-separated splat counts")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)
    sizes = tuple(int(s) for s in a.sizes.split(",") if s)
    run(sizes, a.width, a.height, a.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
