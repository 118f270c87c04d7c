"""Benchmarks: splats vs points at equal visual quality, plus the geometry,
solver and render benchmarks (METHOD.md section 8).

    python -m taichi_splat.bench [--out DIR] [--what all|geometry|solver|render|compare|scaling] [--quick]

`compare` finds, for each model, how many points the PointRenderer needs to
show no holes against an independent mesh silhouette and how many splats the
SplatRenderer needs for the same, then simulates both at those counts with the
same clusters in every mode and reports primitives, bytes, ms per step, render
ms and fps, with the points/splats ratios.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HOLE_LIMIT = 1e-3
EXCESS_LIMIT = 5e-3  # and drawn pixels beyond a 1-pixel band around the silhouette, per silhouette pixel:
# big disks that cover the surface but overhang its outline do not count as equal quality
CLUSTERS_PER_AREA = 40.0
ALL_MODES = ("rigid", "linear", "quadratic", "quadratic+plastic", "fracture")
QUICK_MODES = ("quadratic+plastic",)  # each mode is a simulation per primitive to compile (about 10 s each)
COLOR = np.array([0.85, 0.45, 0.40], np.float32)


def log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- silhouette
def raster_silhouette(vertices, faces, camera, width: int, height: int) -> np.ndarray:
    """Silhouette (H, W) of a triangle mesh: pixel centres inside any projected
    triangle. Same definition as render.mesh_silhouette (a pixel-centre ray
    hits a triangle in front of the camera) for meshes entirely in front of the
    camera, but rasterised per triangle instead of rays x faces, so it is fast."""
    px, py, z = camera.project(np.asarray(vertices, np.float64), width, height)
    f = np.asarray(faces)
    keep = (z[f] > 1e-9).all(axis=1)
    if not keep.all():  # a triangle crosses the camera plane: fall back to ray casting
        from ..render import mesh_silhouette
        return mesh_silhouette(vertices, faces, camera, width, height)
    tx, ty = px[f], py[f]  # (F, 3)
    x0 = np.clip(np.ceil(tx.min(1) - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(tx.max(1) - 0.5), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(ty.min(1) - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(ty.max(1) - 0.5), -1, height - 1).astype(np.int64)
    w, h = x1 - x0 + 1, y1 - y0 + 1
    live = (w > 0) & (h > 0)
    hit = np.zeros(height * width, bool)
    idx = np.nonzero(live)[0]
    idx = idx[np.argsort((w * h)[idx], kind="stable")]
    eps = 1e-9
    chunk = 2048
    for s in range(0, len(idx), chunk):
        t = idx[s : s + chunk]
        mw, mh = int(w[t].max()), int(h[t].max())
        ox, oy = np.meshgrid(np.arange(mw), np.arange(mh))
        ox, oy = ox.ravel(), oy.ravel()
        cx = x0[t, None] + ox[None, :]
        cy = y0[t, None] + oy[None, :]
        valid = (ox[None, :] < w[t, None]) & (oy[None, :] < h[t, None])
        qx, qy = cx + 0.5, cy + 0.5
        ax, ay = tx[t, 0, None], ty[t, 0, None]
        bx, by = tx[t, 1, None], ty[t, 1, None]
        cx_, cy_ = tx[t, 2, None], ty[t, 2, None]
        e0 = (bx - ax) * (qy - ay) - (by - ay) * (qx - ax)
        e1 = (cx_ - bx) * (qy - by) - (cy_ - by) * (qx - bx)
        e2 = (ax - cx_) * (qy - cy_) - (ay - cy_) * (qx - cx_)
        inside = ((e0 >= -eps) & (e1 >= -eps) & (e2 >= -eps)) | ((e0 <= eps) & (e1 <= eps) & (e2 <= eps))
        inside &= valid
        hit[(cy[inside] * width + cx[inside])] = True
    return hit.reshape(height, width)


# ---------------------------------------------------------------------------- helpers
def _median_ms(fn, repeats: int) -> float:
    import taichi as ti
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ti.sync()
        times.append((time.perf_counter() - t) * 1e3)
    return float(statistics.median(times))


def _renderer_bytes(r) -> int:
    from ..model import _field_bytes
    return int(sum(_field_bytes(r).values()))


def _sample_points(mesh, n: int):
    from .. import geometry
    p, faces = geometry.poisson_disk_sample(mesh, geometry.spacing_for_count(float(mesh.area), int(n)))
    normals = np.asarray(mesh.face_normals)[faces].astype(np.float32)
    return np.asarray(p, np.float32), normals


def _render_points(pr, cam, pos, nrm):
    pr.render(cam, pos, nrm, COLOR)
    return pr


def _render_splats(sr, cam, s):
    from ..render import normal_gradients
    r = s.radii[:, None]
    u, v = s.tangent_u * r, s.tangent_v * r
    sr.render(cam, s.positions, u, v, s.normals, COLOR, normal_gradients=normal_gradients(s.positions, u, v, s.normals),
              clips=s.disk_clips())
    return sr


def dilate(mask: np.ndarray, pixels: int = 1) -> np.ndarray:
    out = mask.copy()
    for _ in range(pixels):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= out[:, :-1]
        grown[:, :-1] |= out[:, 1:]
        out = grown
    return out


def excess_fraction(mask: np.ndarray, silhouette: np.ndarray) -> float:
    """Drawn pixels more than one pixel outside the silhouette, per silhouette pixel."""
    return float((mask & ~dilate(silhouette)).sum() / max(silhouette.sum(), 1))


def _search(label, make, render_mask, silhouette, start, limit, factor=1.6, shading=None, shading_limit=float("inf")):
    """Geometric search over the count until the image matches the mesh: hole
    fraction inside the silhouette below HOLE_LIMIT, excess outside it (beyond
    a 1-pixel band, so pixel snapping is no fault) below EXCESS_LIMIT, and,
    with `shading` (the last frame's error against the ray-cast reference),
    that error at most `shading_limit`."""
    from ..render import hole_fraction, iou
    n, tried = int(start), []
    while True:
        n = min(n, limit)
        data = make(n)
        mask = render_mask(data)
        hole, excess, agreement = hole_fraction(mask, silhouette), excess_fraction(mask, silhouette), iou(mask, silhouette)
        error = shading() if shading is not None else float("nan")
        count = int(len(data[0]) if isinstance(data, tuple) else len(data))
        tried.append({"requested": n, "count": count, "holes": hole, "excess": excess, "iou": agreement,
                      "shading_error": error})
        log(f"  {label}: N={tried[-1]['count']:>8d}  holes={hole:.5f}  excess={excess:.5f}  IoU={agreement:.4f}"
            f"  shading error={error:.3f}")
        ok = hole < HOLE_LIMIT and excess < EXCESS_LIMIT and not error > shading_limit
        if ok or n >= limit:
            return data, tried, ok
        n = int(np.ceil(n * factor))


def _material(mode: str):
    from ..model import Material
    if mode == "rigid":
        return Material(mode="rigid")
    if mode == "linear":
        return Material(mode="linear")
    if mode == "quadratic":
        return Material(mode="quadratic")
    if mode == "quadratic+plastic":
        return Material(mode="quadratic", plastic=True)
    if mode == "fracture":
        return Material(mode="linear", fracture=0.5)
    raise ValueError(mode)


def _time_sim(splats, k, area, mode, primitive, cam, W, H, batches, steps_per_batch, render_repeats):
    """Build one simulation, deform it, time steps and rendering; returns a dict."""
    import taichi as ti
    from ..contact import Environment
    from ..model import Body
    from ..render import PointRenderer, SplatRenderer
    from ..simulation import Simulation

    body = Body.from_splats(splats, k, area=area, material=_material(mode), primitive=primitive)
    sim = Simulation([body], Environment(ground=None), gravity=(0.0, 0.0, 0.0))
    # initial deformation (stretch about the centre) and a spin, so the solver does real work
    x = sim.state.position.to_numpy()
    c = x.mean(0)
    d = (x - c) * np.array([1.15, 0.88, 1.0], np.float32)
    sim.state.position.from_numpy((c + d).astype(np.float32))
    omega = np.array([0.0, 2.0, 0.5], np.float32)
    sim.state.velocity.from_numpy(np.cross(omega, d).astype(np.float32))
    sim.converge_rotations()
    t = time.perf_counter()
    sim.step(1)  # warm-up: compiles the kernels
    ti.sync()
    compile_s = time.perf_counter() - t
    def steps():
        # Every step is drawn: splats form their frames and normal gradients for it
        # (what shading_fields() gives the renderer); points have neither.
        for _ in range(steps_per_batch):
            sim.step(1)
            if primitive == "splats":
                sim.shading_fields()
    step_ms = _median_ms(steps, batches) / steps_per_batch
    fields = sim.render_fields()
    n = sim.num_splats
    if primitive == "splats":
        r = SplatRenderer(W, H, n)
        draw = lambda: r.render(cam, *fields[:6], n=fields[6], **sim.shading_fields())  # noqa: E731
    else:
        r = PointRenderer(W, H, n, point_size=1)
        draw = lambda: r.render(cam, fields[0], fields[3], fields[4], fields[5], n=fields[6])  # noqa: E731
    draw()  # compile
    ti.sync()
    render_ms = _median_ms(draw, render_repeats)
    fb = sim.field_bytes()
    out = {"mode": mode, "primitive": primitive, "n": int(n), "k": int(k), "ms_per_step": step_ms,
           "render_ms": render_ms, "compile_s": compile_s, "sim_bytes": int(sim.memory_bytes()),
           "render_bytes": _renderer_bytes(r), "field_bytes": fb,
           "finite": bool(np.isfinite(sim.positions()).all())}
    out["bytes"] = out["sim_bytes"] + out["render_bytes"]
    out["fps"] = 1000.0 / (step_ms + render_ms)
    del sim, r
    return out


# ---------------------------------------------------------------------------- compare
def run_compare(out: Path, quick: bool) -> dict:
    from .. import clustering, geometry, runtime
    from ..render import Camera, PointRenderer, SplatRenderer, hole_fraction
    from . import fidelity

    runtime.ensure_init()
    W, H = (320, 240) if quick else (640, 480)
    models = ("sphere",) if quick else ("sphere", "blob", "torus")
    modes = QUICK_MODES if quick else ALL_MODES
    point_limit = 400_000 if quick else 2_000_000
    splat_limit = 200_000
    batches, spb, rrep = (5, 1, 5) if quick else (5, 2, 7)
    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
              "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                          "cpu_count": os.cpu_count(), "python": platform.python_version(),
                          "arch": runtime.current_arch()},
              "image": [W, H], "quick": quick, "hole_limit": HOLE_LIMIT, "excess_limit": EXCESS_LIMIT, "modes": list(modes),
              "clusters_per_area": CLUSTERS_PER_AREA, "models": {}}
    pr = PointRenderer(W, H, point_limit, point_size=1)
    sr = SplatRenderer(W, H, splat_limit)
    images = []
    for name in models:
        t0 = time.perf_counter()
        mesh, _ = geometry.load_mesh(name, size=0.5)
        area = float(mesh.area)
        cam = Camera.framing(mesh.bounds[0], mesh.bounds[1], aspect=W / H)
        sil = raster_silhouette(mesh.vertices, mesh.faces, cam, W, H)
        log(f"{name}: area {area:.4f}, silhouette {int(sil.sum())} px")

        # shading against an independent ray cast (trimesh, interpolated vertex normals)
        ref = fidelity.reference_render(mesh, cam, W, H, color=tuple(float(c) for c in COLOR))
        shade = lambda r: fidelity.shading_error(r.to_numpy(), ref.rgb, r.mask(), ref.mask)  # noqa: E731

        log(f"{name}: searching point count (PointRenderer, 1 px)")
        (ppos, pnrm), ptried, pok = _search(
            "points", lambda n: _sample_points(mesh, n),
            lambda d: _render_points(pr, cam, d[0], d[1]).mask(), sil, 50_000 if quick else 20_000, point_limit,
            shading=lambda: shade(pr))
        img_points = pr.to_numpy()
        point_error = ptried[-1]["shading_error"]
        log(f"{name}: searching splat count (SplatRenderer): coverage, outline and shading error <= {point_error:.3f}")
        splats, stried, sok = _search(
            "splats", lambda n: geometry.sample_splats(mesh, count=n),
            lambda s: _render_splats(sr, cam, s).mask(), sil, 200, splat_limit,
            shading=lambda: shade(sr), shading_limit=point_error)
        img_splats = sr.to_numpy()
        ns, np_ = len(splats), len(ppos)
        # same-count comparison: points at the splat count
        q_pos, q_nrm = _sample_points(mesh, ns)
        holes_same = hole_fraction(_render_points(pr, cam, q_pos, q_nrm).mask(), sil)
        img_same = pr.to_numpy()
        log(f"{name}: {ns} splats vs {np_} points; points at {len(q_pos)} show holes {holes_same:.4f}")
        images.append((name, img_splats, img_points, img_same))

        k = clustering.clusters_for_area(area, CLUSTERS_PER_AREA, ns)
        point_splats = geometry.Splats.from_arrays(ppos, pnrm, np.zeros(np_))
        sims = {"splats": {}, "points": {}}
        for mode in modes:
            for prim, sp in (("splats", splats), ("points", point_splats)):
                log(f"{name}: simulate {prim} mode={mode} (n={len(sp)}, K={k})")
                sims[prim][mode] = _time_sim(sp, k, area, mode, prim, cam, W, H, batches, spb, rrep)
                r = sims[prim][mode]
                log(f"    {r['ms_per_step']:.2f} ms/step, render {r['render_ms']:.2f} ms, "
                    f"{r['bytes'] / 1e6:.2f} MB, compile {r['compile_s']:.1f} s")
        ratios = {"primitives": np_ / ns,
                  "bytes": sims["points"][modes[0]]["bytes"] / sims["splats"][modes[0]]["bytes"],
                  "render_ms": sims["points"][modes[0]]["render_ms"] / sims["splats"][modes[0]]["render_ms"],
                  "ms_per_step": {m: sims["points"][m]["ms_per_step"] / sims["splats"][m]["ms_per_step"] for m in modes},
                  "fps": {m: sims["points"][m]["fps"] / sims["splats"][m]["fps"] for m in modes}}
        result["models"][name] = {
            "area": area, "silhouette_px": int(sil.sum()), "k": int(k),
            "splats": {"count": ns, "holes": stried[-1]["holes"], "iou": stried[-1]["iou"], "hole_free": sok,
                       "shading_error": stried[-1]["shading_error"], "search": stried},
            "points": {"count": np_, "holes": ptried[-1]["holes"], "iou": ptried[-1]["iou"], "hole_free": pok,
                       "shading_error": ptried[-1]["shading_error"], "search": ptried},
            "points_at_splat_count": {"count": int(len(q_pos)), "holes": holes_same},
            "sim": sims, "ratios": ratios, "seconds": time.perf_counter() - t0}
        for prim in sims:  # the per-field dicts are big: keep them once per model/primitive
            for m in modes[1:]:
                sims[prim][m].pop("field_bytes", None)
    _write_compare(out, result, images)
    return result


def _fmt_bytes(b: float) -> str:
    return f"{b / 1e6:.2f} MB"


def compare_markdown(res: dict) -> str:
    modes = res["modes"]
    m = res["machine"]
    lines = ["# Splats vs points at equal visual quality", "",
             f"Date: {res['date']}  ",
             f"Machine: {m['platform']}, {m['processor']}, {m['cpu_count']} CPUs, Taichi arch={m['arch']}, Python {m['python']}  ",
             f"Image {res['image'][0]}x{res['image'][1]}; equal quality means hole fraction < {res['hole_limit']} "
             f"inside the mesh silhouette and drawn pixels beyond a 1-pixel band outside it < {res['excess_limit']}; clusters {res['clusters_per_area']:g} per unit area (same K for both)"
             + ("; **quick run**" if res["quick"] else ""), ""]
    head = ["model", "primitive", "count", "K", "bytes"] + [f"ms/step {x}" for x in modes] + ["render ms"] + [f"fps {x}" for x in modes]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, d in res["models"].items():
        for prim in ("splats", "points"):
            s = d["sim"][prim]
            row = [name, prim, str(d[prim]["count"]), str(d["k"]), _fmt_bytes(s[modes[0]]["bytes"])]
            row += [f"{s[x]['ms_per_step']:.2f}" for x in modes]
            row += [f"{s[modes[0]]['render_ms']:.2f}"]
            row += [f"{s[x]['fps']:.1f}" for x in modes]
            lines.append("| " + " | ".join(row) + " |")
        r = d["ratios"]
        row = [name, "**points/splats**", f"{r['primitives']:.2f}x", "", f"{r['bytes']:.2f}x"]
        row += [f"{r['ms_per_step'][x]:.2f}x" for x in modes] + [f"{r['render_ms']:.2f}x"]
        row += [f"{r['fps'][x]:.2f}x" for x in modes]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Hole fractions and shading error (mean absolute 8-bit RGB difference against a trimesh ray cast; "
              "the splat count must also shade at most as far from it as the points):", "",
              "| model | splats (count: holes, shading error) | points (count: holes, shading error) | points at the splat count |",
              "|---|---|---|---|"]
    for name, d in res["models"].items():
        lines.append(f"| {name} | {d['splats']['count']}: {d['splats']['holes']:.5f}, {d['splats'].get('shading_error', float('nan')):.2f} | "
                     f"{d['points']['count']}: {d['points']['holes']:.5f}, {d['points'].get('shading_error', float('nan')):.2f}"
                     + ("" if d["points"]["hole_free"] else " (limit reached)") + " | "
                     f"{d['points_at_splat_count']['count']}: {d['points_at_splat_count']['holes']:.4f} |")
    lines += ["", "ms/step: median over 5 timed batches after one warm-up (compile) step; one step is one frame "
              "(1/60 s in 4 substeps), drawn: for splats it includes forming the splat frames and normal gradients "
              "(shading_fields). render ms: median, inputs already in Taichi fields. "
              "fps = 1000 / (ms/step + render ms). bytes: every Taichi field of the simulation plus the renderer's.",
              "", "Files: `compare.json`, `compare.png` (ms/step per mode, log scale; splats blue, points orange), "
              "`equal_quality.png` (hole-free splats | hole-free points, one row per model), "
              "`same_count.png` (splats | points at the splat count).", ""]
    return "\n".join(lines)


def _bar_chart(res: dict, path: Path) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    modes = res["modes"]
    labels, s, p = [], [], []
    for n, d in res["models"].items():
        for m in modes:
            labels.append(f"{n}\n{m}")
            s.append(d["sim"]["splats"][m]["ms_per_step"])
            p.append(d["sim"]["points"][m]["ms_per_step"])
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(labels)), 4))
    ax.bar(x - 0.2, s, 0.4, label="splats")
    ax.bar(x + 0.2, p, 0.4, label="points")
    ax.set_yscale("log")
    ax.set_ylabel("ms per step")
    ax.set_xticks(x, labels, fontsize=7)
    ax.legend()
    ax.set_title("splats vs points at equal visual quality")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return "matplotlib"


def _write_compare(out: Path, res: dict, images) -> None:
    import imageio.v3 as iio
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "compare.md").write_text(compare_markdown(res))
    res["plot"] = _bar_chart(res, out / "compare.png")
    sep = lambda img: np.full((img.shape[0], 4, 3), 255, np.uint8)  # noqa: E731
    eq = np.concatenate([np.concatenate([a, sep(a), b], axis=1) for _, a, b, _ in images], axis=0)
    same = np.concatenate([np.concatenate([a, sep(a), c], axis=1) for _, a, _, c in images], axis=0)
    iio.imwrite(out / "equal_quality.png", eq)
    iio.imwrite(out / "same_count.png", same)
    log(f"wrote {out}/compare.md, compare.json, compare.png ({res['plot']}), equal_quality.png, same_count.png")


# ---------------------------------------------------------------------------- others
def _run_captured(out: Path, name: str, fn, *args, **kwargs):
    """Run a benchmark that prints its table; echo it to stderr and save NAME.txt and NAME.json."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        result = fn(*args, **kwargs)
    text = buf.getvalue()
    sys.stderr.write(text)
    if not result:
        raise RuntimeError(f"the {name} benchmark returned no rows")  # never write an empty {name}.json
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.txt").write_text(text)
    (out / f"{name}.json").write_text(json.dumps(result, indent=1, default=str))
    return text


def run_geometry(out: Path, quick: bool):
    from . import geometry as bench_geometry
    argv = ["--splats", "5000", "--points", "10000", "--k", "50", "--repeats", "1"] if quick else []
    return _run_captured(out, "geometry", bench_geometry.main, argv)


def run_render(out: Path, quick: bool):
    from . import render as bench_render
    kw = dict(sizes=(5_000, 20_000), width=320, height=240, repeats=3) if quick else {}
    # sys.stdout is looked up at call time, inside the capture
    return _run_captured(out, "render", lambda: bench_render.run(out=sys.stdout, **kw))


def run_solver(out: Path, quick: bool):
    from . import solver as bench_solver
    # quick: one size and no point-primitive run (a simulation is about 10 s to compile here)
    argv = ["--sizes", "3000", "--repeats", "1", "--steps", "10", "--no-points"] if quick else []
    return _run_captured(out, "solver", bench_solver.main, argv)


SCALING_SIZES = (10_000, 30_000, 100_000, 300_000, 1_000_000)
QUICK_SCALING_SIZES = (3_000, 10_000)
NUMPY_LIMIT = 300_000  # the NumPy reference step is timed up to this many primitives


def run_scaling(out: Path, quick: bool) -> dict:
    """Time per step (quadratic+plastic) and per frame against the primitive count,
    splats and points, with the NumPy reference step of the same size."""
    from .. import geometry, runtime
    from . import numpy_reference as reference
    from ..contact import Environment
    from ..model import Body, Material
    from ..render import Camera, PointRenderer, SplatRenderer
    from ..simulation import Simulation
    import taichi as ti

    runtime.ensure_init()
    W, H = (320, 240) if quick else (640, 480)
    mesh, _ = geometry.load_mesh("sphere", size=0.5)
    cam = Camera.framing(mesh.bounds[0], mesh.bounds[1], aspect=W / H)
    rows = []
    for n in (QUICK_SCALING_SIZES if quick else SCALING_SIZES):
        splats = geometry.sample_splats(mesh, count=n)
        k = max(1, len(splats) // 50)
        clustering = None
        for prim in ("splats", "points"):
            material = Material(mode="quadratic", plastic=True)
            if clustering is None:
                body = Body.from_splats(splats, k, area=mesh.area, primitive=prim, material=material)
                clustering = body.clustering
            else:  # the same clusters for the points: K-means once per size
                body = Body(splats, clustering, material, primitive=prim, area=mesh.area)
            sim = Simulation([body], Environment(ground=-0.45), dt=1 / 240, substeps=1)
            sim.step(2)
            ti.sync()
            steps = max(2, int(2_000_000 / len(splats)))
            step_ms = _median_ms(lambda: (sim.step(steps), ti.sync()), 3) / steps
            f = sim.render_fields()
            if prim == "splats":
                r = SplatRenderer(W, H, sim.num_splats)
                draw = lambda: r.render(cam, *f[:6], n=f[6], **sim.shading_fields())  # noqa: E731
            else:
                r = PointRenderer(W, H, sim.num_splats, point_size=1)
                draw = lambda: r.render(cam, f[0], f[3], f[4], f[5], n=f[6])  # noqa: E731
            draw()
            render_ms = _median_ms(draw, 3)
            row = {"n": len(splats), "primitive": prim, "k": k, "memberships": sim.model.m,
                   "ms_per_step": step_ms, "render_ms": render_ms, "bytes": sim.memory_bytes(),
                   "frame_ms": step_ms + render_ms}
            if prim == "splats" and len(splats) <= NUMPY_LIMIT:
                m = sim.model
                mem = reference.Memberships(m.host_rest_position, m.host_mass, m.host_mem_splat,
                                            m.host_mem_cluster, m.k)
                x, v = sim.positions().astype(np.float64), sim.state.velocities().astype(np.float64)
                mat = body.material
                row["numpy_ms_per_step"] = _median_ms(lambda: reference.step(
                    x, v, mem, mode="quadratic", alpha=mat.step_factors(1 / 240)[0], beta=mat.beta, drag=mat.step_factors(1 / 240)[2], h=1 / 240,
                    gravity=(0, -9.81, 0), plastic=(mat.yield_, mat.creep, mat.max_plastic)), 2)
                row["x_numpy"] = row["numpy_ms_per_step"] / step_ms
            rows.append(row)
            log(f"scaling: {prim:6s} N={len(splats):>8d}  {step_ms:8.2f} ms/step  render {render_ms:7.2f} ms"
                + (f"  numpy {row['numpy_ms_per_step']:.1f} ms ({row['x_numpy']:.1f}x)" if "x_numpy" in row else ""))
            del sim, r
    res = {"image": [W, H], "mode": "quadratic+plastic", "substeps": 1, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.json").write_text(json.dumps(res, indent=1))
    lines = ["| N | primitive | K | ms/step | render ms | frame ms | NumPy ms/step | x NumPy |", "|---|---|---|---|---|---|---|---|"]
    for r_ in rows:
        lines.append(f"| {r_['n']} | {r_['primitive']} | {r_['k']} | {r_['ms_per_step']:.2f} | {r_['render_ms']:.1f} | "
                     f"{r_['frame_ms']:.1f} | " + (f"{r_['numpy_ms_per_step']:.1f} | {r_['x_numpy']:.1f} |"
                                                   if "x_numpy" in r_ else "— | — |"))
    (out / "scaling.md").write_text("\n".join(lines) + "\n")
    _scaling_plot(res, out / "scaling.png")
    return res


def _scaling_plot(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for prim, style in (("splats", "-"), ("points", "--")):
        rows = [r for r in res["rows"] if r["primitive"] == prim]
        n = [r["n"] for r in rows]
        ax.loglog(n, [r["ms_per_step"] for r in rows], "o" + style, color="tab:blue", label=f"{prim}: solver step")
        ax.loglog(n, [r["render_ms"] for r in rows], "s" + style, color="tab:orange", label=f"{prim}: render")
    ref = [r for r in res["rows"] if "numpy_ms_per_step" in r]
    ax.loglog([r["n"] for r in ref], [r["numpy_ms_per_step"] for r in ref], "^:", color="tab:gray",
              label="NumPy reference step")
    ax.axhline(1000 / 30, color="tab:red", lw=0.8, label="33 ms (30 fps)")
    ax.set_xlabel("primitives")
    ax.set_ylabel("ms")
    ax.set_title(f"quadratic+plastic, {res['image'][0]}x{res['image'][1]}, one substep")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _readme_table(out: Path, done: dict) -> None:
    parts = ["# Benchmarks", ""]
    if "compare" in done:
        res = done["compare"]
        modes = res["modes"]
        parts += ["## Splats vs points at equal visual quality", "",
                  f"{res['date']}, {res['machine']['platform']}, {res['machine']['cpu_count']} CPUs, "
                  f"{res['image'][0]}x{res['image'][1]}" + (" (quick)" if res["quick"] else ""), "",
                  "| model | splats | points | points/splats primitives | bytes ratio | "
                  + " | ".join(f"ms/step ratio {m}" for m in modes) + " | render ratio | fps splats | fps points |",
                  "|" + "---|" * (8 + len(modes))]
        for name, d in res["models"].items():
            r = d["ratios"]
            m0 = modes[-1]
            parts.append(f"| {name} | {d['splats']['count']} | {d['points']['count']} | {r['primitives']:.2f}x | "
                         f"{r['bytes']:.2f}x | " + " | ".join(f"{r['ms_per_step'][m]:.2f}x" for m in modes)
                         + f" | {r['render_ms']:.2f}x | {d['sim']['splats'][m0]['fps']:.1f} | "
                           f"{d['sim']['points'][m0]['fps']:.1f} |")
        parts += ["", f"(fps for mode {modes[-1]}; details in compare.md)", ""]
    if isinstance(done.get("scaling"), dict):
        parts += ["## Scaling (quadratic+plastic, one substep)", "", (out / "scaling.md").read_text(), ""]
    for key, title in (("geometry", "Geometry"), ("solver", "Solver"), ("render", "Render")):
        if key in done:
            parts += [f"## {title}", "", "```", str(done[key]).rstrip(), "```", ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "README_table.md").write_text("\n".join(parts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="renders/bench", help="output folder")
    ap.add_argument("--what", default="all", choices=("all", "geometry", "solver", "render", "compare", "scaling"))
    ap.add_argument("--quick", action="store_true", help="small sizes, scaling skipped in 'all' (under a minute)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # --quick skips scaling in `all`: at one small size it repeats the solver benchmark, and each
    # simulation costs about 10 s of kernel compilation here (`--what scaling --quick` runs it alone).
    if args.what == "all":
        which = ("geometry", "solver", "render", "compare") + (() if args.quick else ("scaling",))
    else:
        which = (args.what,)
    t_all = time.perf_counter()
    runners = {"geometry": run_geometry, "solver": run_solver, "render": run_render, "compare": run_compare,
               "scaling": run_scaling}
    done, rc = {}, 0
    for w in which:
        log(f"== {w} ==")
        t = time.perf_counter()
        try:
            done[w] = runners[w](out, args.quick)
        except Exception as e:  # keep going with the others; report and fail at the end
            if args.what != "all":
                raise
            log(f"{w} failed: {type(e).__name__}: {e}")
            done[w] = f"failed: {type(e).__name__}: {e}"
            rc = 1
        log(f"{w} took {time.perf_counter() - t:.1f} s")
    _readme_table(out, done)
    log(f"wrote {out / 'README_table.md'}" + (" (quick: scaling skipped; run --what scaling)" if
                                             args.quick and args.what == "all" else "")
        + f"; {time.perf_counter() - t_all:.0f} s in all")
    return rc


if __name__ == "__main__":
    sys.exit(main())
