"""Capture benchmark (issue 24): loading a synthetic 1M-Gaussian 3DGS file, and
drawing 100k Gaussians as captured against 100k opaque splats at 640x480.

    python -m taichi_splat.bench.captures [--load 1000000] [--render 100000] [--width 640 --height 480]

Prints one JSON line: load seconds (read + disks; scipy and trimesh already
imported), the write time of the file, and the median milliseconds per frame of
both renderers (after a warm-up frame).
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .. import captures as C


def synthetic_capture(n: int, degree: int = 3, seed: int = 0) -> C.Capture:
    """n Gaussians on a unit sphere, flat along its normal, random colours and SH."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    q = rng.normal(size=(n, 4))
    size = np.sqrt(4 * np.pi / n)
    scales = np.log(np.stack([rng.uniform(0.8, 1.2, n) * size, rng.uniform(0.5, 0.9, n) * size,
                              np.full(n, 0.05 * size)], 1))
    k = (degree + 1) ** 2
    return C.Capture(positions=p, log_scales=scales, quaternions=q / np.linalg.norm(q, axis=1, keepdims=True),
                     logit_opacity=rng.uniform(0, 4, n), f_dc=rng.normal(size=(n, 3)) * 0.5,
                     f_rest=rng.normal(size=(n, 3 * (k - 1))) * 0.1, normals=np.zeros((n, 3)))


def bench_load(n: int) -> dict:
    from scipy.spatial import cKDTree  # noqa: F401 - the modules a load uses, imported before the clock starts
    from .. import geometry  # noqa: F401
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "synthetic.ply"
        cap = synthetic_capture(n)
        t0 = time.perf_counter()
        C.write_capture(path, cap)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        read = C.read_capture(path)
        t_read = time.perf_counter() - t0
        splats, rest, report = C.capture_splats(read)
        t_total = time.perf_counter() - t0
        return {"load_gaussians": n, "file_bytes": path.stat().st_size, "write_s": round(t_write, 2),
                "read_s": round(t_read, 2), "load_s": round(t_total, 2), "kept": len(splats)}


def bench_render(n: int, width: int, height: int, repeats: int = 5) -> dict:
    from .. import runtime
    runtime.ensure_init()
    from ..render import Camera, SplatRenderer
    from ..render.gaussians import GaussianRenderer
    splats, rest, _ = C.capture_splats(synthetic_capture(n, seed=1))
    r = splats.radii[:, None]
    pos, u, v, nrm = splats.positions, splats.tangent_u * r, splats.tangent_v * r, splats.normals
    cam = Camera.framing(pos.min(0), pos.max(0), fov_y=40, aspect=width / height)
    gauss = GaussianRenderer(width, height, n)
    gauss.set_gaussians(splats.tangent_u, splats.tangent_v, splats.normals, splats.radii, rest.rel_scales,
                        rest.opacity, rest.sh, np.ones(n, np.int32))
    opaque = SplatRenderer(width, height, n)
    colors = splats.colors
    out = {}
    for name, draw in (("opaque_ms", lambda: opaque.render(cam, pos, u, v, nrm, colors)),
                       ("gaussian_ms", lambda: gauss.render(cam, pos, u, v, nrm))):
        draw()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            draw()
            out_img = (opaque if name == "opaque_ms" else gauss).to_numpy()
            times.append((time.perf_counter() - t0) * 1e3)
        out[name] = round(float(np.median(times)), 1)
        del out_img
    out.update({"render_gaussians": n, "resolution": f"{width}x{height}",
                "ratio": round(out["gaussian_ms"] / out["opaque_ms"], 2)})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--load", type=int, default=1_000_000)
    ap.add_argument("--render", type=int, default=100_000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    result = {}
    if args.load:
        result.update(bench_load(args.load))
    if args.render:
        result.update(bench_render(args.render, args.width, args.height, args.repeats))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
