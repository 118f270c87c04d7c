"""Held objects in physical units: a clamped beam under its own weight against the
Euler-Bernoulli formulas and a linear finite-element solution (scikit-fem).

    python -m taichi_splat.bench.beam [--quick] [--out renders/beam.json]
    python -m taichi_splat.bench.beam --cost 20000   # default vs physical material, time per simulated s

The beam: a box mesh L x 0.1 x 0.1 m (L = 1.2, and 2.4 for the length check),
density 1000 kg/m3, pinned over its first 5 % ([objects.pin] box), no ground,
Young's modulus chosen so that the 1.2 m beam's tip sags 5 % of its length by
the formula q L^4 / (8 E I) (q = rho A g, L the free length), 3 s with light
damping, then the mean drop of the splats at the tip. The first bending frequency
is read from the tip's swing after a release from straight (zero crossings of the
tip's motion about its mean) and compared with 3.516 / (2 pi L^2) sqrt(E I / (rho A)).
Rows: splat counts 2k, 4k, 16k; 20, 80 and 200 splats per cluster; both lengths;
linear and quadratic mode. The FEM reference (needs scikit-fem): P2 tetrahedra on
the same box, clamped over the same 5 %, gravity as a body force.
"""
import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

SIDE, DENSITY, GRAVITY = 0.1, 1000.0, 9.81
PIN_FRACTION = 0.05
SAG = 0.05  # of the length, at L = 1.2: what the reference Young's modulus gives


def section() -> tuple[float, float, float]:
    """(A, I, q): area, second moment and weight per length of the square section."""
    area = SIDE * SIDE
    return area, SIDE ** 4 / 12.0, DENSITY * area * GRAVITY


def free_length(length: float) -> float:
    return length * (1.0 - PIN_FRACTION)


def reference_modulus() -> float:
    """E for which the 1.2 m beam's tip sags SAG of its free length (Euler-Bernoulli)."""
    _, inertia, q = section()
    span = free_length(1.2)
    return q * span ** 4 / (8.0 * inertia * SAG * span)


def formula_tip(length: float, youngs: float) -> float:
    _, inertia, q = section()
    return q * free_length(length) ** 4 / (8.0 * youngs * inertia)


def formula_frequency(length: float, youngs: float) -> float:
    area, inertia, _ = section()
    span = free_length(length)
    return 3.516 / (2.0 * np.pi * span ** 2) * np.sqrt(youngs * inertia / (DENSITY * area))


def beam_curve(xi: np.ndarray) -> np.ndarray:
    """u(xi) / u_tip of a cantilever under a uniform load."""
    return xi ** 2 * (6.0 - 4.0 * xi + xi ** 2) / 3.0


def scene_text(mesh: str, length: float, *, count: int, splats_per_cluster: int, mode: str, youngs: float,
               poisson: float, damping: float, fps: int = 60, substeps: int = 4, auto_substeps: bool = True) -> str:
    pin_x = -length / 2.0 + PIN_FRACTION * length
    return f"""
[scene]
substeps = {substeps}
auto_substeps = {str(auto_substeps).lower()}
[render]
fps = {fps}
[environment]
ground_enabled = false
[[objects]]
mesh = "{mesh}"
count = {count}
splats_per_cluster = {splats_per_cluster}
position = [0.0, 1.0, 0.0]
[objects.pin]
box_min = [-10.0, -10.0, -10.0]
box_max = [{pin_x}, 10.0, 10.0]
[objects.material]
mode = "{mode}"
youngs_modulus = {youngs}
poisson_ratio = {poisson}
density = {DENSITY}
damping = {damping}
"""


def box_mesh(length: float, folder: Path) -> str:
    import trimesh
    path = folder / f"beam_{length:g}.obj"
    if not path.exists():
        trimesh.creation.box(extents=(length, SIDE, SIDE)).export(path)
    return str(path)


def simulate_beam(length: float = 1.2, *, count: int = 4000, splats_per_cluster: int = 80, mode: str = "linear",
                  youngs: float | None = None, poisson: float = 0.3, damping: float = 5.0, seconds: float = 3.0,
                  folder: Path | None = None, substeps: int = 4, auto_substeps: bool = True) -> dict:
    """The pinned beam as a user builds it (a scene); returns the tip's drop (m) over
    time, the final deflection profile in 12 bins of the free length, and counts."""
    from ..scene import build, parse_scene
    youngs = reference_modulus() if youngs is None else youngs
    folder = Path(folder or tempfile.mkdtemp(prefix="beam_"))
    text = scene_text(box_mesh(length, folder), length, count=count, splats_per_cluster=splats_per_cluster,
                      mode=mode, youngs=youngs, poisson=poisson, damping=damping, substeps=substeps,
                      auto_substeps=auto_substeps)
    config = parse_scene(tomllib.loads(text))
    sim = build(config).sim
    rest = sim.model.host_rest_position.copy()
    tip = rest[:, 0] > rest[:, 0].max() - 0.02 * length
    fps = config["render"]["fps"]
    started = time.perf_counter()
    drops = []
    for _ in range(int(round(seconds * fps))):
        sim.step(1)
        drops.append(float(rest[tip, 1].mean() - sim.positions()[tip, 1].mean()))
    wall = time.perf_counter() - started
    x = sim.positions()
    pin_x = rest[:, 0].min() + PIN_FRACTION * length
    xi = (rest[:, 0] - pin_x) / free_length(length)
    edges = np.linspace(0.0, 1.0, 13)
    drop = rest[:, 1] - x[:, 1]
    profile = np.array([drop[(xi >= a) & (xi < b)].mean() for a, b in zip(edges[:-1], edges[1:])])
    return {"drops": np.array(drops), "profile": profile, "xi": 0.5 * (edges[1:] + edges[:-1]), "fps": fps,
            "splats": sim.model.n, "samples": sim.elastic.n_samples, "clusters": sim.elastic.k, "wall": wall,
            "youngs": youngs, "length": length, "substeps": sim.substeps, "sim": sim}


def settled_tip(run: dict, last: float = 1.0) -> float:
    """Mean tip drop over the last `last` seconds (the swing about the sag averaged out)."""
    n = max(1, int(round(last * run["fps"])))
    return float(run["drops"][-n:].mean())


def frequency(run: dict, skip: float = 0.1) -> float:
    """Hz, from the zero crossings of the tip's motion about its mean (after `skip` s)."""
    drops = run["drops"][int(round(skip * run["fps"])):]
    centred = drops - drops.mean()
    signs = np.signbit(centred)
    crossings = np.flatnonzero(signs[1:] != signs[:-1])
    if len(crossings) < 3:
        return float("nan")
    # Sub-frame crossing times by linear interpolation.
    t = crossings + centred[crossings] / (centred[crossings] - centred[crossings + 1])
    periods = 2.0 * np.diff(t) / run["fps"]
    return float(1.0 / np.median(periods))


def profile_residual(run: dict) -> tuple[float, float]:
    """RMS misfit of the deflection profile against the beam curve and against a
    straight line through the pin, each fitted by least squares, in units of the tip deflection."""
    xi, u = run["xi"], run["profile"]
    tip = u[-1]
    curve = beam_curve(xi)
    scale = float(curve @ u / (curve @ curve))
    line_slope = float(xi @ u / (xi @ xi))
    return (float(np.sqrt(np.mean((u - scale * curve) ** 2)) / tip),
            float(np.sqrt(np.mean((u - line_slope * xi) ** 2)) / tip))


def fem_tip(length: float = 1.2, youngs: float | None = None, poisson: float = 0.3, cells: int = 4) -> float:
    """Tip deflection (m, mean of the tip face's vertical displacement) of the same
    beam by linear elasticity, P2 tetrahedra, `cells` elements across the section."""
    from skfem import Basis, ElementTetP2, ElementVector, LinearForm, MeshTet, asm, condense, solve
    from skfem.models.elasticity import lame_parameters, linear_elasticity
    youngs = reference_modulus() if youngs is None else youngs
    along = max(4, int(round(cells * length / SIDE)))
    mesh = MeshTet.init_tensor(np.linspace(0.0, length, along + 1), np.linspace(0.0, SIDE, cells + 1),
                               np.linspace(0.0, SIDE, cells + 1))
    basis = Basis(mesh, ElementVector(ElementTetP2()))
    stiffness = asm(linear_elasticity(*lame_parameters(youngs, poisson)), basis)

    @LinearForm
    def weight(v, w):
        return -DENSITY * GRAVITY * v[1]

    load = asm(weight, basis)
    clamp = basis.get_dofs(lambda x: x[0] <= PIN_FRACTION * length + 1e-9).all()
    u = solve(*condense(stiffness, load, D=clamp))
    tip_nodes = basis.get_dofs(lambda x: x[0] >= length - 1e-9)
    uy = u[tip_nodes.nodal["u^2"]]
    return float(-uy.mean())


def cost(count: int = 20000, rounds: int = 6, frames: int = 30) -> dict:
    """Wall time per simulated second of a sphere (radius 0.3, resting on the ground,
    default splats per cluster, 4 substeps at 30 frames/s) with the default material
    (goal blending), with a physical one (E = 1 MPa, 1000 kg/m3) at the substeps it
    picks (auto_substeps), and with the same physical one held at 4; stepped in
    alternating rounds in one process; medians."""
    from .. import scene
    sims = {}
    physical = {"youngs_modulus": 1.0e6, "density": 1000.0}
    for name, material, auto in (("default", None, True), ("physical", physical, True),
                                 ("physical_4", physical, False)):
        obj = {"shape": "sphere", "size": 0.3, "count": count, "above_ground": 0.0}
        if material:
            obj["material"] = material
        config = {"scene": {"auto_substeps": auto}, "render": {"fps": 30}, "objects": [obj]}
        sims[name] = scene.build(scene.parse_scene(config)).sim
        sims[name].step(5)  # compile
    times = {name: [] for name in sims}
    for _ in range(rounds):
        for name, sim in sims.items():
            started = time.perf_counter()
            sim.step(frames)
            times[name].append((time.perf_counter() - started) / (frames / 30.0))
    out = {name: float(np.median(t)) for name, t in times.items()}
    out["ratio"] = out["physical"] / out["default"]
    out["ratio_4"] = out["physical_4"] / out["default"]
    out["substeps"] = sims["physical"].substeps
    out["splats"] = sims["physical"].model.n
    out["samples"] = sims["physical"].elastic.n_samples
    out["clusters"] = sims["physical"].elastic.k
    return out


HELD_FRAMES = (0, 9, 18, 45)  # at 30 frames/s: rest, falling, near the bottom of the swing, settled


def held_liver_config(mesh: str) -> dict:
    """The shared liver (decimetres: scale 0.1 makes it 0.21 m long) with the `liver`
    preset, held at its left lobe (the 15 % of its length at lowest x), no ground."""
    import trimesh

    from .. import scene
    bounds = trimesh.load(mesh, force="mesh").bounds * 0.1
    span = bounds[1] - bounds[0]
    lobe = bounds[0][0] + 0.15 * span[0] - (bounds[0][0] + bounds[1][0]) / 2.0  # recentred at x = 0
    return scene.parse_scene({
        "scene": {"name": "held_liver", "substeps": 4}, "render": {"fps": 30},
        "camera": {"position": [0.0, 0.25, 0.55], "target": [0.0, 0.2, 0.0]},
        "environment": {"ground_enabled": False},
        "objects": [{"mesh": mesh, "scale": 0.1, "position": [0.0, 0.3, 0.0], "count": 4000,
                     "color": [0.62, 0.2, 0.18], "material": {"preset": "liver"},
                     "pin": {"box_min": [-1.0, -1.0, -1.0], "box_max": [lobe, 1.0, 1.0]}}]})


def pictures(out: Path, mesh: str, tile=(320, 240)) -> Path:
    """renders/examples/held.png: the shipped cantilever (top row) and the shared liver
    held at one lobe (bottom row) at HELD_FRAMES, as `taichi-splat render` draws them."""
    from .. import pipeline, scene
    from .gallery import _tiles, _write, render_frames
    images = render_frames("cantilever", HELD_FRAMES, tile)
    built = scene.build(held_liver_config(mesh), resolution=tile)
    renderer = pipeline.SceneRenderer(built, resolution=tile)
    done = 0
    for f in HELD_FRAMES:
        built.sim.step(f - done)
        done = f
        images.append(renderer.render())
    out.mkdir(parents=True, exist_ok=True)
    _write(out / "held.png", _tiles(images, len(HELD_FRAMES)))
    return out / "held.png"


def rows(quick: bool = False):
    """(label, keyword arguments of simulate_beam) of the README table."""
    if quick:
        return [("4k, 80/cluster, linear", dict(count=4000, splats_per_cluster=80))]
    out = [(f"{c // 1000}k, 80/cluster, linear", dict(count=c)) for c in (2000, 4000, 16000)]
    out += [(f"4k, {s}/cluster, linear", dict(splats_per_cluster=s)) for s in (20, 200)]
    out += [("4k, 80/cluster, quadratic", dict(mode="quadratic"))]
    out += [("4k, 80/cluster, linear, L = 2.4", dict(length=2.4))]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="one row")
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    parser.add_argument("--cost", type=int, default=0, metavar="N",
                        help="instead: wall time per simulated second, default vs physical material, N splats")
    parser.add_argument("--pictures", default=None, metavar="DIR",
                        help="instead: write DIR/held.png (the cantilever scene and the shared liver held at a lobe)")
    args = parser.parse_args(argv)
    if args.pictures:
        from .solid import SHARED_MESHES
        print(pictures(Path(args.pictures), str(SHARED_MESHES / "sofa_liver2.obj")))
        return 0
    if args.cost:
        c = cost(args.cost)
        print(f"sphere, {c['splats']} splats ({c['samples']} samples, {c['clusters']} elastic clusters), "
              f"s of wall time per simulated s (median of 6 alternating rounds): default {c['default']:.3f}, "
              f"physical at {c['substeps']} substeps (auto) {c['physical']:.3f} (ratio {c['ratio']:.2f}), "
              f"physical at 4 {c['physical_4']:.3f} (ratio {c['ratio_4']:.2f})")
        return 0
    youngs = reference_modulus()
    fem = {length: fem_tip(length, youngs) for length in (1.2, 2.4)}
    print(f"E = {youngs:.4g} Pa, nu = 0.3, rho = {DENSITY:g} kg/m3; FEM tip: "
          + ", ".join(f"L={k:g}: {v * 1000:.2f} mm" for k, v in fem.items()))
    print(f"{'row':34s} {'splats':>6s} {'samples':>7s} {'K':>4s} {'tip mm':>7s} {'/formula':>8s} {'/FEM':>6s} "
          f"{'f1 Hz':>6s} {'/formula':>8s} {'curve':>6s} {'line':>6s} {'wall s':>6s}")
    results = []
    for label, kw in rows(args.quick):
        length = kw.get("length", 1.2)
        run = simulate_beam(**kw, damping=0.5, seconds=4.0)
        tip = settled_tip(run, 2.0)
        f1 = frequency(run)
        curve, line = profile_residual(run)
        row = dict(row=label, splats=run["splats"], samples=run["samples"], clusters=run["clusters"], tip=tip,
                   formula=formula_tip(length, youngs), fem=fem[length], f1=f1,
                   f1_formula=formula_frequency(length, youngs), curve=curve, line=line, wall=run["wall"])
        results.append(row)
        print(f"{label:34s} {row['splats']:6d} {row['samples']:7d} {row['clusters']:4d} {tip * 1000:7.2f} "
              f"{tip / row['formula']:8.3f} {tip / row['fem']:6.3f} {f1:6.3f} {f1 / row['f1_formula']:8.3f} "
              f"{curve:6.3f} {line:6.3f} {run['wall']:6.1f}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
