"""Disk-moment variants (Material.moments, METHOD.md section 4): how far apart
the default ("cluster": R_c M_c) and the per-splat variant ("splat": each splat's
moment turned by its own frame, sum w_i R_i J_i^0) take every shipped scene, and
what each costs.

    python -m taichi_splat.bench.moments [--scenes all|none|name,...] [--times 1,2,3] [--n 20000] [--rounds 4]

Differences: every scene in taichi_splat/scenes/ is built twice from its file,
once with `moments = "cluster"` and once with `moments = "splat"` on every object
(same splats, clusters, tools), and simulated to each of --times seconds (past
the scene's own duration where that is shorter); the figure is the largest
distance between the two variants' positions of one splat, over the size (largest
rest extent) of its object, the worst object of the scene (in %; the rms over all
splats beside it), and "shape": the same after each object of one variant is
rigidly fitted onto the other's (how differently they deform, not move). Points
objects have no moments: both variants are the same there.

Cost: a sphere of --n splats (K = N/50, overlap 2, on the ground; bench.solver's
case) with each variant, in rigid, quadratic and quadratic+plastic mode:
steps/s (one substep per step, not drawn: no splat frames formed) and frames/s
(frames of 4 substeps, each drawn once: the splat variant still turns every
splat's frame every substep). Rounds alternate the variants; medians and the best
round of each are printed.
"""
from __future__ import annotations

import argparse
import statistics
import time
import tomllib
from pathlib import Path

import numpy as np

from .. import runtime
from ..metrics import best_rigid_fit
from .solver import CASES, FRAME_SUBSTEPS, H

VARIANTS = ("cluster", "splat")


def shipped_scenes() -> list[Path]:
    from ..scene import PACKAGE_SCENES
    return sorted(PACKAGE_SCENES.glob("*.toml"))


def build_variant(path: Path, moments: str):
    """The scene of `path` with `moments` set in every object's material."""
    from .. import scene
    path = Path(path)
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    for obj in data.get("objects", []):
        obj.setdefault("material", {})["moments"] = moments
    return scene.build(scene.parse_scene(data, str(path), base_dir=path.parent))


def object_sizes(model) -> np.ndarray:
    """Largest rest extent of every object, per splat."""
    x, obj = model.host_rest_position, model.host_object
    sizes = np.array([np.ptp(x[obj == o], axis=0).max() for o in range(model.n_objects)])
    return sizes[obj]


def scene_difference(path: Path, times=(1.0, 2.0, 3.0)) -> dict:
    """Largest splat distance between the two variants over its object's size, at each time."""
    built = {v: build_variant(path, v) for v in VARIANTS}
    sims = {v: b.sim for v, b in built.items()}
    fps = built["cluster"].fps
    size = object_sizes(sims["cluster"].model)
    names = [b.name for b in sims["cluster"].model.bodies]
    obj = sims["cluster"].model.host_object
    done, out = 0, []
    start = time.perf_counter()
    for t in times:
        target = int(round(t * fps))
        for sim in sims.values():
            sim.step(target - done)
        done = target
        xa, xb = sims["cluster"].positions(), sims["splat"].positions()
        finite = bool(np.isfinite(xa).all() and np.isfinite(xb).all())
        rel = np.linalg.norm(xa.astype(np.float64) - xb, axis=1) / size
        worst = int(np.argmax(rel)) if finite else 0
        # The shape part: what is left once each object of one variant is rigidly
        # fitted onto the other's (a difference in how it moves vs how it deforms).
        shape = 0.0
        if finite:
            for o in range(len(names)):
                mine = obj == o
                r, tr = best_rigid_fit(xb[mine], xa[mine])
                left = np.linalg.norm(xb[mine].astype(np.float64) @ r.T + tr - xa[mine], axis=1) / size[mine]
                shape = max(shape, float(left.max()))
        out.append({"time": t, "max_rel": float(rel.max()) if finite else float("inf"),
                    "rms_rel": float(np.sqrt(np.mean(rel ** 2))) if finite else float("inf"),
                    "shape_rel": shape if finite else float("inf"),
                    "object": names[obj[worst]], "finite": finite,
                    "pieces": [s.n_pieces for s in sims.values()]})
    return {"scene": Path(path).stem, "splats": sims["cluster"].num_splats, "objects": len(names),
            "moment_objects": int(sum(m > 0 for m in sims["cluster"].model.object_moments)),
            "rows": out, "wall_s": time.perf_counter() - start}


def differences(paths=None, times=(1.0, 2.0, 3.0), progress=print) -> list[dict]:
    rows = []
    for path in paths or shipped_scenes():
        r = scene_difference(path, times)
        rows.append(r)
        progress(f"[moments] {r['scene']}: " + ", ".join(f"{x['time']:g} s {100 * x['max_rel']:.3f} %"
                                                       for x in r["rows"]), flush=True)
    return rows


def differences_markdown(rows) -> str:
    times = [x["time"] for x in rows[0]["rows"]] if rows else []
    head = " | ".join(f"{t:g} s max (rms) / shape %" for t in times)
    lines = [f"| scene | splats | objects (with moments) | {head} | worst object | pieces cluster / splat at the end |",
             "|---|---|---|" + "---|" * len(times) + "---|---|"]
    for r in rows:
        cells = " | ".join(f"{100 * x['max_rel']:.3f} ({100 * x['rms_rel']:.3f}) / {100 * x['shape_rel']:.3f}"
                           for x in r["rows"])
        last = r["rows"][-1]
        lines.append(f"| {r['scene']} | {r['splats']} | {r['objects']} ({r['moment_objects']}) | {cells} | "
                     f"{last['object']} | {last['pieces'][0]} / {last['pieces'][1]} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- cost
def cost(n: int = 20000, rounds: int = 4, steps: int = 100, progress=print) -> list[dict]:
    """steps/s and frames/s of both variants on bench.solver's sphere, alternating rounds."""
    import taichi as ti

    from .. import geometry
    from ..contact import Environment
    from ..model import Body, Material
    from ..simulation import Simulation
    mesh, _ = geometry.load_mesh("sphere", size=0.5)
    splats = geometry.sample_splats(mesh, count=n)
    k = max(1, len(splats) // 50)
    first = Body.from_splats(splats, k, area=mesh.area, material=Material(mode="quadratic", plastic=True))
    sims = {}
    for v in VARIANTS:
        body = Body(splats, first.clustering, material=Material(mode="quadratic", plastic=True, moments=v),
                    area=mesh.area)
        sims[v] = Simulation([body], Environment(ground=-0.45), dt=H, substeps=1)

    def timed(sim, substeps, count):
        """Seconds per step of `substeps` substeps; frames of more than one substep
        are drawn (the splat frames formed, the normal gradients fitted)."""
        sim.dt, sim.substeps = substeps * H, substeps
        ti.sync()
        start = time.perf_counter()
        for _ in range(count):
            sim.step(1)
            if substeps > 1:
                sim.shading_fields()
        ti.sync()
        return (time.perf_counter() - start) / count

    rows = []
    frames = max(1, steps // FRAME_SUBSTEPS)
    for mode, plastic in CASES:
        rates = {v: {"steps": [], "frames": []} for v in VARIANTS}
        for v, sim in sims.items():
            sim.model.switch_mode(0, mode, plastic)
            sim.reset()
            timed(sim, 1, 5)  # compile / settle
        for r in range(rounds):
            for v in (VARIANTS if r % 2 == 0 else VARIANTS[::-1]):
                rates[v]["steps"].append(1.0 / timed(sims[v], 1, steps))
                rates[v]["frames"].append(1.0 / timed(sims[v], FRAME_SUBSTEPS, frames))
        row = {"n": sims["cluster"].num_splats, "k": k, "mode": mode + ("+plastic" if plastic else "")}
        for v in VARIANTS:
            for what in ("steps", "frames"):
                row[f"{v}_{what}_median"] = statistics.median(rates[v][what])
                row[f"{v}_{what}_best"] = max(rates[v][what])
        rows.append(row)
        progress(f"[moments] {row['mode']}: steps/s cluster {row['cluster_steps_median']:.0f} splat "
                 f"{row['splat_steps_median']:.0f}; frames/s cluster {row['cluster_frames_median']:.0f} splat "
                 f"{row['splat_frames_median']:.0f}", flush=True)
    return rows


def cost_markdown(rows) -> str:
    lines = ["| N | mode | steps/s cluster / splat (median; best) | splat / cluster | "
             "frames/s cluster / splat (median; best) | splat / cluster |", "|---|---|---|---|---|---|"]
    for r in rows:
        cells = []
        for what in ("steps", "frames"):
            c, s = r[f"cluster_{what}_median"], r[f"splat_{what}_median"]
            cells.append(f"{c:.0f} / {s:.0f} ({r[f'cluster_{what}_best']:.0f} / {r[f'splat_{what}_best']:.0f}) | "
                         f"{s / c:.2f}")
        lines.append(f"| {r['n']} | {r['mode']} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    """Prints both tables and returns {"arch", "differences", "cost"}."""
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.moments", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="all", help="all, none, or scene names (file stems) separated by commas")
    ap.add_argument("--times", default="1,2,3", help="simulated seconds at which to compare")
    ap.add_argument("--n", type=int, default=20000, help="splats of the cost case (0: skip it)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--arch", default=None)
    args = ap.parse_args(argv)
    runtime.init(args.arch)
    paths = shipped_scenes()
    if args.scenes == "none":
        paths = []
    elif args.scenes != "all":
        wanted = args.scenes.split(",")
        paths = [p for p in paths if p.stem in wanted]
        unknown = set(wanted) - {p.stem for p in paths}
        if unknown:
            raise SystemExit(f"--scenes: unknown {', '.join(sorted(unknown))}; shipped: "
                             f"{', '.join(p.stem for p in shipped_scenes())}")
    times = tuple(float(t) for t in args.times.split(","))
    print(f"arch={runtime.current_arch()}  moments = cluster vs splat: largest splat distance over its object's "
          f"size, worst object (rms over all splats) / the same after the best rigid fit (shape)", flush=True)
    diff = differences(paths, times) if paths else []
    if diff:
        print(differences_markdown(diff), flush=True)
    rows = []
    if args.n > 0:
        print(f"\ncost, sphere of {args.n} splats (K = N/50), {args.rounds} alternating rounds of {args.steps} steps",
              flush=True)
        rows = cost(args.n, args.rounds, args.steps)
        print(cost_markdown(rows), flush=True)
    return {"arch": runtime.current_arch(), "differences": diff, "cost": rows}


if __name__ == "__main__":
    main()
