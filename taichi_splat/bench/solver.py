"""Solver benchmark: substeps per second and time per membership of the Taichi
solver against the vectorised NumPy float64 reference (taichi_splat/bench/numpy_reference.py)
of the same step, in one process.

    python -m taichi_splat.bench.solver [--sizes 10000,50000,200000] [--repeats 5]
    python -m taichi_splat.bench.solver --interactive 50000   # simulate + render frames/s

One step here is one substep (match clusters and pieces, integrate splats,
contact) of a sphere on the ground under gravity; K = N / 50 clusters (overlap
2). Figures are medians over the repeats. "steps/s": substeps=1, no frame drawn
(the splat frames are formed only when read); "drawn st/s": the same with the
frame drawn after every step (Simulation.shading_fields: the splat frames and
the normal gradients, what the renderer is given); "frames/s": frames of
FRAME_SUBSTEPS substeps of the same h, each drawn once, "sub/s" is
FRAME_SUBSTEPS * frames/s.

The NumPy reference is the classical point method (no disk moments, no splat
frames), so "x numpy" compares the splat step with a smaller computation; "point
st/s" times the Taichi solver on the same clusters as point primitives, which is
the reference's own computation ("x numpy same step").
"""
import argparse
import time

import numpy as np

from .. import geometry, runtime
from . import numpy_reference as reference
from ..contact import Environment
from ..model import Body, Material
from ..simulation import Simulation

CASES = [("rigid", False), ("quadratic", False), ("quadratic", True)]
FRAME_SUBSTEPS = 4
H = 1 / 240


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _use_material(sim, mode, plastic):
    """Same compiled kernels for every case: the material is data (per-object fields)."""
    sim.model.switch_mode(0, mode, plastic)
    sim.reset()
    sim.step(5)
    sim.dt, sim.substeps = H, 1


def _step_time(sim, steps, repeats, draw=False):
    """Median seconds per sim.step(1); with `draw` the frame is drawn after each
    step (shading_fields forms the splat frames and fits the normal gradients)."""
    def run():
        for _ in range(steps):
            sim.step(1)
            if draw:
                sim.shading_fields()
        sim.state.position.to_numpy()[:1]
    return _median_time(run, repeats) / steps


def bench_size(n, repeats=5, steps=100, numpy_repeats=3, splats_per_cluster=50, points=True):
    """Rows for one size, one per case. `points=False` skips the same clusters as
    point primitives (a second simulation to compile: --quick leaves it out)."""
    mesh, _ = geometry.load_mesh("sphere", size=0.5)
    splats = geometry.sample_splats(mesh, count=n)
    n = len(splats)
    k = max(1, n // splats_per_cluster)
    material = Material(mode="quadratic", plastic=True)
    body = Body.from_splats(splats, k, area=mesh.area, material=material)
    sim = Simulation([body], Environment(ground=-0.45), dt=H, substeps=1)
    if points:
        points_body = Body(splats, body.clustering, material=material, primitive="points", area=mesh.area)
        points_sim = Simulation([points_body], Environment(ground=-0.45), dt=H, substeps=1)
    m = sim.model
    mem = reference.Memberships(m.host_rest_position, m.host_mass, m.host_mem_splat, m.host_mem_cluster, m.k)
    rows = []
    for mode, plastic in CASES:
        _use_material(sim, mode, plastic)
        ti_time = _step_time(sim, steps, repeats)
        drawn_time = _step_time(sim, steps, repeats, draw=True)
        if points:
            _use_material(points_sim, mode, plastic)
            points_time = _step_time(points_sim, steps, repeats)
        sim.dt, sim.substeps = FRAME_SUBSTEPS * H, FRAME_SUBSTEPS
        frames = max(1, steps // FRAME_SUBSTEPS)
        frame_time = _step_time(sim, frames, repeats, draw=True)
        sim.dt, sim.substeps = H, 1
        x, v = sim.positions().astype(np.float64), sim.state.velocities().astype(np.float64)
        mat = body.material
        np_time = _median_time(lambda: reference.step(x, v, mem, mode=mode, alpha=mat.step_factors(H)[0], beta=mat.beta,
                                                      drag=mat.step_factors(H)[2], h=H, gravity=(0, -9.81, 0),
                                                      plastic=(mat.yield_, mat.creep, mat.max_plastic) if plastic else None),
                               numpy_repeats)
        rows.append({"n": n, "k": m.k, "memberships": m.m, "mode": mode + ("+plastic" if plastic else ""),
                     "steps_per_s": 1.0 / ti_time, "us_per_membership": 1e6 * ti_time / m.m,
                     "drawn_steps_per_s": 1.0 / drawn_time,
                     "frames_per_s": 1.0 / frame_time, "substeps_per_s_in_frames": FRAME_SUBSTEPS / frame_time,
                     "points_steps_per_s": 1.0 / points_time if points else None,
                     "numpy_steps_per_s": 1.0 / np_time, "speedup": np_time / ti_time,
                     "speedup_same_step": np_time / points_time if points else None})
    return rows


INTERACTIVE_CASES = [("rigid", False), ("linear", False), ("quadratic", True)]


def interactive_fps(n=50000, substeps=(1, 4), frames=30, repeats=5, width=640, height=480):
    """Frames per second of what a live view pays per frame: `substeps` substeps of
    the step, the splat render at width x height and the uint8 frame read back."""
    from ..render import Camera, SplatRenderer
    mesh, _ = geometry.load_mesh("sphere", size=0.5)
    splats = geometry.sample_splats(mesh, count=n)
    body = Body.from_splats(splats, max(1, len(splats) // 50), area=mesh.area,
                            material=Material(mode="quadratic", plastic=True))
    sim = Simulation([body], Environment(ground=-0.45), dt=1 / 60, substeps=1)
    renderer = SplatRenderer(width, height, sim.num_splats)
    cam = Camera.framing(*mesh.bounds, aspect=width / height)
    fields = sim.render_fields()

    def frame():
        sim.step(1)
        renderer.render(cam, *fields[:6], n=fields[6], **sim.shading_fields())
        renderer.to_numpy()

    rows = []
    for mode, plastic in INTERACTIVE_CASES:
        for sub in substeps:
            sim.model.switch_mode(0, mode, plastic)
            sim.reset()
            sim.substeps = sub
            frame()
            t = _median_time(lambda: [frame() for _ in range(frames)], repeats) / frames
            rows.append({"n": sim.num_splats, "mode": mode + ("+plastic" if plastic else ""), "substeps": sub,
                         "ms_per_frame": 1e3 * t, "fps": 1.0 / t})
    return rows


def main(argv=None) -> dict:
    """Prints the table and returns {"arch", "rows"} (or {"arch", "interactive"})."""
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.solver", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,20000,50000,200000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--arch", default=None)
    ap.add_argument("--no-points", action="store_true", help="skip the same clusters as point primitives")
    ap.add_argument("--interactive", type=int, metavar="N", default=0,
                    help="instead: frames/s of step + render + frame read-back with N splats")
    args = ap.parse_args(argv)
    runtime.init(args.arch)
    if args.interactive:
        print(f"arch={runtime.current_arch()}  simulate + render 640x480 + read back, medians of {args.repeats}")
        print(f"{'N':>7} {'mode':<18} {'substeps':>8} {'ms/frame':>9} {'fps':>6}")
        rows = interactive_fps(args.interactive, repeats=args.repeats)
        for r in rows:
            print(f"{r['n']:>7} {r['mode']:<18} {r['substeps']:>8} {r['ms_per_frame']:>9.1f} {r['fps']:>6.1f}", flush=True)
        return {"arch": runtime.current_arch(), "interactive": rows}
    print(f"arch={runtime.current_arch()}  (one step = one substep, not drawn; drawn st/s: each step drawn; "
          f"one frame = {FRAME_SUBSTEPS} substeps, drawn once; medians of {args.repeats} repeats)")
    print(f"{'N':>7} {'K':>5} {'M':>7} {'mode':<18} {'steps/s':>9} {'us/memb':>8} {'drawn st/s':>10} "
          f"{'frames/s':>9} {'sub/s':>8} "
          f"{'numpy st/s':>10} {'x numpy':>8} {'point st/s':>10} {'x numpy same step':>17}")

    def fmt(value, width, digits=1):
        return f"{'—':>{width}}" if value is None else f"{value:>{width}.{digits}f}"

    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        steps = max(10, int(args.steps * 20000 / max(n, 20000)))
        for r in bench_size(n, args.repeats, steps, points=not args.no_points):
            rows.append(r)
            print(f"{r['n']:>7} {r['k']:>5} {r['memberships']:>7} {r['mode']:<18} {r['steps_per_s']:>9.1f} "
                  f"{r['us_per_membership']:>8.4f} {r['drawn_steps_per_s']:>10.1f} {r['frames_per_s']:>9.1f} {r['substeps_per_s_in_frames']:>8.1f} "
                  f"{r['numpy_steps_per_s']:>10.2f} {r['speedup']:>8.1f} {fmt(r['points_steps_per_s'], 10)} "
                  f"{fmt(r['speedup_same_step'], 17)}", flush=True)
    return {"arch": runtime.current_arch(), "rows": rows}


if __name__ == "__main__":
    main()
