"""Solid-object benchmark: how well default materials keep their shape.

    python -m taichi_splat.bench.solid [--counts 4000,16000] [--objects sphere,...] [--quick]

Each object (procedural shapes and the shared real meshes, scaled so that the
largest extent is 0.6) is built as a user would: a scene with no material table
(the default elastic solid) and the default cluster density, resting on the
ground. It is simulated for 3 s resting on the ground, and 3 s after a drop from
0.3 above it; "shape error" is what is left after the best rigid fit of the final
splat positions to the rest positions (metrics.shape_error), in % of the largest
extent. Also the sag (loss of height against the rest shape in the same pose) and the bounce (highest rebound
of the lowest point, in % of the drop). Variants: the default substeps, 4x as
many, and 24 and 60 frames/s (30 is the default); the same in rigid mode and in
any preset (--modes). Also the wall time per simulated second.
"""
import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from .. import runtime
from ..metrics import best_rigid_fit, shape_error

# The project's shared real meshes (../shared/meshes beside the checkout), or TAICHI_SPLAT_MESHES.
SHARED_MESHES = Path(os.environ.get("TAICHI_SPLAT_MESHES", Path(__file__).resolve().parents[3] / "shared" / "meshes"))
OBJECTS = {"sphere": "sphere", "capsule": "capsule", "blob": "blob", "torus": "torus",
           "liver": str(SHARED_MESHES / "sofa_liver2.obj"), "bunny": str(SHARED_MESHES / "sofa_Bunny.stl")}
VARIANTS = {"default": (4, 30.0), "4x substeps": (16, 30.0), "24 fps": (4, 24.0), "60 fps": (4, 60.0)}
DROP = 0.3
SECONDS = 3.0


def build_object(source: str, count: int, material: dict | None = None, size: float = 0.3, seed: int = 0,
                 substeps: int = 4, fps: float = 30.0, extra: dict | None = None):
    """The simulation of one object placed on the ground, built through the scene
    format (the user's path)."""
    from .. import scene
    obj = {"count": count, "size": size, "above_ground": 0.0, **(extra or {})}
    obj["shape" if source in OBJECTS and OBJECTS[source] == source else "mesh"] = OBJECTS.get(source, source)
    if material:
        obj["material"] = dict(material)
    config = scene.parse_scene({"scene": {"substeps": substeps, "seed": seed}, "render": {"fps": fps},
                                "objects": [obj]}, f"<{source}>")
    return scene.build(config).sim


def sag_of(rest: np.ndarray, x: np.ndarray) -> float:
    """Loss of height of `x` against the rest shape in the same pose (best rigid fit),
    so that tipping over is not sag; a fraction of the posed height."""
    r, _ = best_rigid_fit(rest, x)
    return 1.0 - float(np.ptp(x[:, 1])) / float(np.ptp(rest @ r[1]))  # posed heights: R rest + t


def run(sim, drop: float, substeps: int, fps: float, seconds: float = SECONDS) -> dict:
    """Reset, lift by `drop`, simulate `seconds`; shape error, sag at the end (and, as
    `sags`, after every frame when resting: its wobble settling; empty after a drop),
    bounce and wall time."""
    sim.reset()
    sim.dt, sim.substeps = 1.0 / fps, substeps
    rest = sim.model.host_rest_position
    if drop:
        lifted = (rest + [0.0, drop, 0.0]).astype(np.float32)
        sim.state.position.from_numpy(lifted)
        sim.state.pin_target.from_numpy(lifted)
        sim.converge_rotations()
    frames = int(round(seconds * fps))
    ground = float(rest[:, 1].min())
    height = float(np.ptp(rest[:, 1]))   # scale of "touching the ground"
    touched, bounce, wall, sags = False, 0.0, 0.0, []
    for _ in range(frames):
        start = time.perf_counter()
        sim.step(1)
        wall += time.perf_counter() - start
        now = sim.state.position.to_numpy()
        lowest = float(now[:, 1].min()) - ground
        if lowest < 1e-3 * height:
            touched = True
        elif touched:
            bounce = max(bounce, lowest)
        if not drop:
            sags.append(sag_of(rest, now))
    x = sim.positions()
    error = shape_error(rest, x)
    if not np.all(np.isfinite(x)):
        error = {"rms": float("inf"), "max": float("inf")}
    # bounce: highest rebound of the lowest point, over the drop
    return {**error, "sag": sag_of(rest, x), "sags": sags, "bounce": bounce / drop if drop else 0.0,
            "wall_per_second": wall / seconds}


def measure(objects, counts, modes=("default", "rigid"), variants=VARIANTS, progress=print) -> list[dict]:
    rows = []
    for name in objects:
        for count in counts:
            for mode in modes:
                sim = build_object(name, count, None if mode == "default" else {"preset": mode})
                for variant, (substeps, fps) in variants.items():
                    row = {"object": name, "splats": sim.num_splats, "clusters": sim.model.k, "material": mode,
                           "variant": variant}
                    for case, drop in (("rest", 0.0), ("drop", DROP)):
                        r = run(sim, drop, substeps, fps)
                        row[f"{case}_rms"], row[f"{case}_max"] = 100 * r["rms"], 100 * r["max"]
                        row[f"{case}_wall"] = r["wall_per_second"]
                        row[f"{case}_sag"], row[f"{case}_bounce"] = 100 * r["sag"], 100 * r["bounce"]
                    rows.append(row)
                    progress(f"{name:8s} {row['splats']:6d} {mode:8s} {variant:12s} rest {row['rest_rms']:.2f}/"
                             f"{row['rest_max']:.2f} % sag {row['rest_sag']:.2f} %  drop {row['drop_rms']:.2f}/"
                             f"{row['drop_max']:.2f} % bounce {row['drop_bounce']:.0f} %  "
                             f"{row['drop_wall']:.2f} s per simulated s", flush=True)
    return rows


def markdown(rows) -> str:
    lines = ["| object | splats | clusters | material | variant | resting rms / max % | sag % "
             "| 3 s after a drop rms / max % | bounce % of the drop |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['object']} | {r['splats']} | {r['clusters']} | {r['material']} | {r['variant']} | "
                     f"{r['rest_rms']:.2f} / {r['rest_max']:.2f} | {r['rest_sag']:.2f} | "
                     f"{r['drop_rms']:.2f} / {r['drop_max']:.2f} | {r['drop_bounce']:.0f} |")
    return "\n".join(lines)


def summary_markdown(rows) -> str:
    """One line per object, resolution and material: the default variant, and the
    worst case and the rms spread over all variants (substeps, frame rates)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["object"], r["splats"], r["clusters"], r["material"]), []).append(r)
    lines = ["| object | splats | clusters | material | resting rms / max % | sag % | 3 s after a 0.3 drop rms / max % "
             "| bounce % (default; over variants) | worst over variants rms / max % | rms spread over variants |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for (name, splats, clusters, material), group in groups.items():
        base = next((r for r in group if r["variant"] == "default"), group[0])
        rms = [r[f"{case}_rms"] for r in group for case in ("rest", "drop")]
        worst_max = max(r[f"{case}_max"] for r in group for case in ("rest", "drop"))
        spread = max(max(r[f"{case}_rms"] for r in group) - min(r[f"{case}_rms"] for r in group)
                     for case in ("rest", "drop"))
        bounces = [r["drop_bounce"] for r in group]
        lines.append(f"| {name} | {splats} | {clusters} | {material} | {base['rest_rms']:.2f} / {base['rest_max']:.2f} | "
                     f"{base['rest_sag']:.2f} | {base['drop_rms']:.2f} / {base['drop_max']:.2f} | "
                     f"{base['drop_bounce']:.0f} ({min(bounces):.0f}-{max(bounces):.0f}) | "
                     f"{max(rms):.2f} / {worst_max:.2f} | {spread:.2f} |")
    return "\n".join(lines)


def presets_markdown(rows) -> str:
    """The presets' parameters beside their measured sag and bounce (rows from
    measure() with the presets as modes; "default" is the material with no table)."""
    from ..model import PRESETS, Material
    lines = ["| preset | mode | alpha | beta | solid | damping 1/s | plastic | restitution | sag %: sphere, liver "
             "| bounce % of the drop: sphere, liver (4 / 16 substeps) | 3 s after the drop, rms %: sphere, liver |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in ("default", *PRESETS):
        m = Material() if name == "default" else Material.preset(name)
        mine = [r for r in rows if r["material"] == name]
        if not mine:
            continue
        pick = lambda obj, variant: next((r for r in mine if r["object"] == obj and r["variant"] == variant), None)
        objs = [o for o in ("sphere", "liver") if pick(o, "default")]
        sag = ", ".join(f"{pick(o, 'default')['rest_sag']:.1f}" for o in objs)
        bounce = ", ".join(f"{pick(o, 'default')['drop_bounce']:.0f} / "
                           f"{pick(o, '4x substeps')['drop_bounce'] if pick(o, '4x substeps') else float('nan'):.0f}"
                           for o in objs)
        after = ", ".join(f"{pick(o, 'default')['drop_rms']:.2f}" for o in objs)
        label = "(no material table)" if name == "default" else f"`{name}`"
        lines.append(f"| {label} | {m.mode} | {m.alpha} | {m.beta} | {m.solid_share()} | {m.damping} | {m.plastic} | "
                     f"{m.restitution} | {sag} | {bounce} | {after} |")
    return "\n".join(lines)


def picture_strip(path, source: str = "liver", count: int = 8000, resolution=(320, 240)) -> Path:
    """A picture strip of one object with the default material: dropped from 0.3
    above the ground (at rest in the air, at impact, 1.4 s later), then pressed 0.1
    deep at its centre by a probe of radius 0.12 (hidden, so that the dent shows;
    1.9-2.2 s), and 1 s after the probe has lifted."""
    import imageio.v3 as iio

    from .. import scene
    from ..pipeline import SceneRenderer

    def frames_of(obj_extra, tools, times):
        obj = {"count": count, "size": 0.3, **obj_extra}
        obj["shape" if OBJECTS.get(source) == source else "mesh"] = OBJECTS.get(source, source)
        config = scene.parse_scene({"render": {"resolution": list(resolution)}, "objects": [obj], "tools": tools},
                                   f"<strip {source}>")
        built = scene.build(config)
        renderer, done, out = SceneRenderer(built, draw_tools=False), 0, []  # the probe would hide the dent
        for t in times:
            target = int(round(t * built.fps))
            built.sim.step(target - done)
            done = target
            out.append(renderer.render())
        return out, built.sim.positions()

    drop, landed = frames_of({"above_ground": DROP}, {}, (0.0, 0.27, 1.4))
    # The press comes down on the settled object (deterministic: the same run as the drop) at its centre.
    centre = landed.mean(axis=0)
    near = np.hypot(landed[:, 0] - centre[0], landed[:, 2] - centre[2]) < 0.05
    top, radius = float(landed[near, 1].max()), 0.12
    at = lambda t, y: [t, float(centre[0]), y, float(centre[2])]
    probe = {"radius": radius, "keyframes": [at(0.0, top + radius + 0.4), at(1.4, top + radius + 0.3),
                                             at(1.9, top + radius - 0.1), at(2.2, top + radius - 0.1),
                                             at(2.6, top + radius + 0.5)]}
    press, _ = frames_of({"above_ground": DROP}, {"probes": [probe]}, (2.1, 3.6))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial.png")
    iio.imwrite(partial, np.concatenate(drop + press, axis=1))
    partial.replace(path)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.solid", description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--counts", default="4000,16000")
    ap.add_argument("--modes", default="default,rigid")
    ap.add_argument("--quick", action="store_true", help="4000 splats, default variant only")
    ap.add_argument("--out", default="renders/bench")
    ap.add_argument("--arch", default=None)
    ap.add_argument("--strip", metavar="PNG", help="only write the picture strip (liver: rest, impact, after "
                    "the drop, pressed, after the press) to this file")
    args = ap.parse_args(argv)
    runtime.init(args.arch)
    if args.strip:
        print(picture_strip(args.strip))
        return 0
    print(f"arch={runtime.current_arch()}", flush=True)
    counts = [4000] if args.quick else [int(c) for c in args.counts.split(",")]
    variants = {"default": VARIANTS["default"]} if args.quick else VARIANTS
    rows = measure(args.objects.split(","), counts, tuple(args.modes.split(",")), variants)
    print(markdown(rows))
    print()
    print(summary_markdown(rows))
    print()
    print(presets_markdown(rows))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "solid.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
