"""Peer benchmark: the same shape-matching block in pypbd and in taichi_splat (issue #13).

    python -m taichi_splat.bench.peer [--n 20] [--spacing 0.1] [--rounds 9] [--steps 20] [--arch cpu]

The case: an n^3 grid block of particles (spacing 0.1), one rigid shape-matching
cluster per particle over its 3x3x3 neighbourhood (clipped at the faces: at
n = 20, 58^3 = 195,112 memberships), the x-min face pinned, gravity (0, -9.81, 0),
dt 0.005 in 5 substeps, no ground.

pypbd (Jan Bender's PositionBasedDynamics, C++ with OpenMP, `pip install pypbd`,
the optional `peer` extra) builds it with `SimulationModel.addShapeMatchingConstraint`
(its `solve_ShapeMatchingConstraint`: goal cm + R (x0 - x0_cm), R the polar
decomposition of A_pq, the correction divided by the number of clusters of the
particle), pinned particles of mass 0, its `TimeStepController` with 5 substeps,
1 position iteration (its default) and 0 velocity iterations (its default 5 runs
nothing for shape matching but empty parallel loops over the constraint groups).
Per substep it integrates, then projects the constraints colour group by colour
group (27 groups here), each group in parallel (OpenMP), Gauss-Seidel between groups.

taichi_splat builds it through the public API, `Body.from_arrays(positions,
normals, radii, offsets, members, pinned=...)` with the same CSR memberships, as
points and as splats (normals +y, radius 0.6 x spacing: disk moments and splat
frames, nothing else changes). The material that matches pypbd's clusters is
`Material(mode="rigid", solid=0, alpha=1, damping=0)`: rigid mode gives each
cluster the goal R_c q + cm (pypbd's, with allowStretch off); solid = 0 takes no
share of the goal from the whole piece (pypbd has no such level; rigid mode's
default solid = 1 would make the block one rigid body); damping 0 (pypbd has none);
alpha = 1 is the stiffest pull. Per substep: every cluster's A_pq and rotation
(one pass over the memberships), then every splat's averaged goal and integration
(a second pass, Jacobi). The two do not behave alike: pypbd projects fully and
Gauss-Seidel per substep, taichi_splat pulls alpha = 1 at 1/120 s (a frequency:
0.016 of the way per 1 ms substep, see Material.step_factors) and averages, so
without the whole-piece level its block is much softer. The "dynamics" table shows
both, and taichi_splat with its whole-piece level (solid = 0.5) as a third row.

Figure: ns per membership-sweep = wall time per substep / memberships, for pypbd,
ours as points and ours as splats, in rounds that alternate in one process
(pypbd, points, splats, then the reverse order), after a warm-up step each.
Reported: the best round of each (pypbd's OpenMP threads spin-wait and collapse
when the machine is busy) and the median over the rounds. Without pypbd the
benchmark says so and times taichi_splat alone.
"""
from __future__ import annotations

import argparse
import ctypes
import dataclasses
import datetime
import glob
import os
import platform
import statistics
import time

import numpy as np

from .. import runtime

DT = 0.005
SUBSTEPS = 5
GRAVITY = (0.0, -9.81, 0.0)
ENGINES = ("pypbd", "pypbd-1t", "points", "splats")  # pypbd-1t: pypbd's block run with omp_set_num_threads(1)


# ---------------------------------------------------------------------------- the case
@dataclasses.dataclass
class Block:
    """The grid block: positions (N, 3), CSR clusters (offsets (K+1,), members (M,)),
    clusters per particle (N,), pinned mask (N,)."""
    n: int
    spacing: float
    positions: np.ndarray
    offsets: np.ndarray
    members: np.ndarray
    counts: np.ndarray
    pinned: np.ndarray

    @property
    def memberships(self) -> int:
        return len(self.members)

    @property
    def size(self) -> float:
        """Largest extent of the block."""
        return float(np.ptp(self.positions, axis=0).max())


def block(n: int = 20, spacing: float = 0.1, origin=(0.0, 0.0, 0.0)) -> Block:
    """An n^3 grid of particles, one cluster per particle over its 3x3x3
    neighbourhood (clipped at the faces), the x-min face pinned."""
    if n < 2:
        raise ValueError("peer block: n must be at least 2")
    ijk = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
    index = np.arange(n ** 3).reshape(n, n, n)
    # Neighbour offsets -1..1 per axis; keep those inside the grid, cluster by cluster (row-major).
    shifts = np.stack(np.meshgrid(*(np.arange(-1, 2),) * 3, indexing="ij"), -1).reshape(-1, 3)
    nb = ijk[:, None, :] + shifts[None, :, :]
    inside = ((nb >= 0) & (nb < n)).all(-1)
    members = index[tuple(np.clip(nb, 0, n - 1)[inside].T)].astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum(inside.sum(1))]).astype(np.int64)
    counts = np.bincount(members, minlength=n ** 3).astype(np.int64)
    positions = ijk * float(spacing) + np.asarray(origin, np.float64)
    return Block(n, float(spacing), positions, offsets, members, counts, ijk[:, 0] == 0)


# ---------------------------------------------------------------------------- taichi_splat
def peer_material(solid: float = 0.0):
    """taichi_splat's material closest to pypbd's rigid shape-matching clusters (module docstring)."""
    from ..model import Material
    return Material(mode="rigid", solid=solid, alpha=1.0, damping=0.0, drag=0.0)


def ours_simulation(blk: Block, primitive: str = "splats", solid: float = 0.0):
    """The block in taichi_splat through the public API (one object, no ground)."""
    from ..contact import Environment
    from ..model import Body
    from ..simulation import Simulation
    runtime.ensure_init()
    radii = np.full(len(blk.positions), 0.6 * blk.spacing)
    body = Body.from_arrays(blk.positions, None, radii, blk.offsets, blk.members, primitive=primitive,
                            material=peer_material(solid), pinned=blk.pinned, name=f"block ({primitive})")
    return Simulation([body], Environment(ground=None), dt=DT, substeps=SUBSTEPS, gravity=GRAVITY)


def time_ours(sim, steps: int) -> float:
    """ns per membership-sweep (wall time per substep / memberships) over `steps` steps."""
    import taichi as ti
    ti.sync()
    start = time.perf_counter()
    sim.step(steps)
    ti.sync()
    return 1e9 * (time.perf_counter() - start) / (steps * sim.substeps * sim.model.m)


# ---------------------------------------------------------------------------- pypbd
def import_pypbd():
    """pypbd, or ImportError (the optional `peer` extra)."""
    import pypbd
    return pypbd


class PypbdBlock:
    """The block in pypbd (its Simulation is a process-wide singleton: each
    PypbdBlock replaces the model the last one built)."""

    def __init__(self, blk: Block):
        pbd = import_pypbd()
        self.pbd = pbd
        sim = pbd.Simulation.getCurrent()
        sim.initDefault()  # a new SimulationModel (and its default collision detection, empty here)
        model = sim.getModel()
        particles = model.getParticles()
        for p in blk.positions:
            particles.addVertex(np.asarray(p, np.float64))
        for i in np.flatnonzero(blk.pinned):
            particles.setMass(int(i), 0.0)  # mass 0: static
        members, counts = blk.members.tolist(), blk.counts
        for c in range(len(blk.offsets) - 1):
            mem = members[blk.offsets[c]:blk.offsets[c + 1]]
            model.addShapeMatchingConstraint(len(mem), mem, counts[mem].tolist(), 1.0)
        constraints = model.getConstraints()
        self.constraints = len(constraints)
        self.memberships = int(sum(len(c.bodies) for c in constraints))  # as pypbd holds them
        step = sim.getTimeStep()
        step.setValueUInt(pbd.TimeStepController.NUM_SUB_STEPS, SUBSTEPS)
        step.setValueUInt(pbd.TimeStepController.MAX_ITERATIONS, 1)
        step.setValueUInt(pbd.TimeStepController.MAX_ITERATIONS_V, 0)
        pbd.TimeManager.getCurrent().setTimeStepSize(DT)
        pbd.TimeManager.getCurrent().setTime(0.0)
        model.initConstraintGroups()
        self.groups = len(model.getConstraintGroups())
        self.sim, self.model, self.step_controller, self.particles = sim, model, step, particles
        self.substeps = SUBSTEPS

    def step(self, steps: int = 1) -> None:
        for _ in range(steps):
            self.step_controller.step(self.model)

    def positions(self) -> np.ndarray:
        return np.array(self.particles.getVertices(), np.float64)


def time_pypbd(peer: PypbdBlock, steps: int) -> float:
    start = time.perf_counter()
    peer.step(steps)
    return 1e9 * (time.perf_counter() - start) / (steps * peer.substeps * peer.memberships)


def _libgomp():
    """pypbd's bundled OpenMP runtime (already loaded with pypbd), or None."""
    try:
        pbd = import_pypbd()
        libs = glob.glob(os.path.join(os.path.dirname(pbd.__file__), "pypbd.libs", "libgomp*"))
        return ctypes.CDLL(libs[0]) if libs else None
    except (ImportError, OSError):
        return None


def pypbd_threads() -> int | None:
    """OpenMP threads pypbd's parallel loops will use (omp_get_max_threads), or None."""
    gomp = _libgomp()
    return int(gomp.omp_get_max_threads()) if gomp is not None else None


def time_pypbd_threads(peer: PypbdBlock, steps: int, threads: int) -> float:
    """time_pypbd with pypbd's OpenMP loops limited to `threads` (restored after)."""
    gomp = _libgomp()
    if gomp is None:
        raise RuntimeError("pypbd's OpenMP runtime (pypbd.libs/libgomp*) was not found")
    before = gomp.omp_get_max_threads()
    gomp.omp_set_num_threads(int(threads))
    try:
        return time_pypbd(peer, steps)
    finally:
        gomp.omp_set_num_threads(before)


# ---------------------------------------------------------------------------- measuring
def displacement(blk: Block, x: np.ndarray) -> dict:
    """Max displacement, the x-max face's mean vertical displacement (tip sag, +
    down) and the pinned face's largest displacement, in world units."""
    d = np.asarray(x, np.float64) - blk.positions
    tip = blk.positions[:, 0] >= blk.positions[:, 0].max() - 1e-9
    return {"max": float(np.linalg.norm(d, axis=1).max()), "tip_sag": float(-d[tip, 1].mean()),
            "pinned": float(np.linalg.norm(d[blk.pinned], axis=1).max())}


def environment() -> dict:
    import taichi as ti
    from importlib import metadata
    try:
        pypbd_version = metadata.version("pypbd")
    except metadata.PackageNotFoundError:
        pypbd_version = None
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"date": datetime.datetime.now().isoformat(timespec="minutes"), "arch": runtime.current_arch(),
            "taichi": ".".join(map(str, ti.__version__)), "pypbd": pypbd_version, "numpy": np.__version__,
            "python": platform.python_version(), "machine": platform.machine(), "cpu": cpu,
            "cores": os.cpu_count(), "taichi_threads": int(ti.lang.impl.current_cfg().cpu_max_num_threads),
            "pypbd_threads": pypbd_threads(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY")}


def check_dynamics(blk: Block, sims: dict, steps: int, solid_check: bool = True) -> list[dict]:
    """Displacements of every engine's block after `steps` steps from rest: pypbd
    on a fresh model (one OpenMP thread: its colour groups make the result the same
    at any thread count), taichi_splat after a reset; with `solid_check` also the
    splat block with half its goal from the whole piece (solid 0.5)."""
    out = []
    if any(e.startswith("pypbd") for e in sims):
        peer = PypbdBlock(blk)
        gomp = _libgomp()
        before = gomp.omp_get_max_threads() if gomp is not None else None
        if gomp is not None:
            gomp.omp_set_num_threads(1)
        try:
            peer.step(steps)
        finally:
            if gomp is not None:
                gomp.omp_set_num_threads(before)
        out.append({"engine": "pypbd", **displacement(blk, peer.positions())})
    for engine in ("points", "splats"):
        if engine in sims:
            sims[engine].reset()
            sims[engine].step(steps)
            out.append({"engine": engine, **displacement(blk, sims[engine].positions())})
    if solid_check and "splats" in sims:
        # taichi_splat's answer to the global softness of overlapping clusters, the
        # whole-piece level: the same splat block with half its goal from the piece
        # (the material is data: same kernels).
        sim = sims["splats"]
        material = sim.model.bodies[0].material
        material.solid = 0.5
        try:
            sim.model._upload()
            sim.model.substep_length = None  # per-substep factors anew
            sim.reset()
            sim.step(steps)
            out.append({"engine": "splats, solid 0.5", **displacement(blk, sim.positions())})
        finally:
            material.solid = 0.0
            sim.model._upload()
            sim.model.substep_length = None
    for row in out:
        row["steps"], row["seconds"] = steps, steps * DT
    return out


def run(n: int = 20, spacing: float = 0.1, rounds: int = 9, steps: int = 20, engines=ENGINES,
        solid_check: bool = True, check_steps: int = 100, progress=print) -> dict:
    """Build the block in every engine (pypbd left out when not installed), warm
    each up one step, then `rounds` alternating rounds of `steps` steps each.
    Returns {"env", "memberships", "rows" (one per engine: best, median, rounds),
    "dynamics" (check_dynamics: displacements after `check_steps` steps from rest),
    "pypbd_missing"}."""
    load_before = os.getloadavg()[0]
    blk = block(n, spacing)
    engines = list(engines)
    missing = None
    if any(e.startswith("pypbd") for e in engines):
        try:
            import_pypbd()
        except ImportError as exc:
            missing = f"pypbd is not installed ({exc}); `pip install pypbd` (or the `peer` extra) to compare"
            engines = [e for e in engines if not e.startswith("pypbd")]
    sims, build_s = {}, {}
    for engine in engines:
        start = time.perf_counter()
        if engine.startswith("pypbd"):
            # pypbd keeps one model per process: both pypbd rows time the same block.
            sims[engine] = sims.get("pypbd") or sims.get("pypbd-1t") or PypbdBlock(blk)
        else:
            sims[engine] = ours_simulation(blk, engine)
        sims[engine].step(1)  # warm-up (taichi_splat: compiles its kernels)
        build_s[engine] = time.perf_counter() - start
    times = {engine: [] for engine in engines}
    for r in range(rounds):
        for engine in (engines if r % 2 == 0 else engines[::-1]):
            sim = sims[engine]
            if engine == "pypbd":
                times[engine].append(time_pypbd(sim, steps))
            elif engine == "pypbd-1t":
                times[engine].append(time_pypbd_threads(sim, steps, 1))
            else:
                times[engine].append(time_ours(sim, steps))
        progress(f"[peer] round {r + 1}/{rounds}: " + "  ".join(f"{e} {times[e][-1]:.1f}" for e in engines)
                 + " ns/membership-sweep", flush=True)
    rows = [{"engine": e, "memberships": sims[e].memberships if e.startswith("pypbd") else sims[e].model.m,
             "clusters": sims[e].constraints if e.startswith("pypbd") else sims[e].model.k, "best_ns": min(times[e]),
             "median_ns": statistics.median(times[e]), "rounds_ns": times[e], "build_s": build_s[e]}
            for e in engines]
    dynamics = check_dynamics(blk, sims, check_steps, solid_check)
    env = environment()
    env["load_before"], env["load_after"] = load_before, os.getloadavg()[0]
    return {"env": env, "n": n, "spacing": spacing, "memberships": blk.memberships, "clusters": len(blk.offsets) - 1,
            "particles": len(blk.positions), "steps_per_round": steps, "rounds": rounds, "rows": rows,
            "dynamics": dynamics, "pypbd_missing": missing,
            "pypbd_groups": next((sims[e].groups for e in sims if e.startswith("pypbd")), None), "size": blk.size}


def tables(result: dict) -> str:
    env = result["env"]
    lines = [f"date {env['date']}  arch={env['arch']}  taichi {env['taichi']}  pypbd {env['pypbd']}  "
             f"numpy {env['numpy']}  Python {env['python']}",
             f"machine {env['machine']} ({env['cpu']}), {env['cores']} cores; threads: taichi cpu_max_num_threads="
             f"{env['taichi_threads']}, pypbd OpenMP {env['pypbd_threads']} (OMP_NUM_THREADS={env['OMP_NUM_THREADS']}, "
             f"OMP_WAIT_POLICY={env['OMP_WAIT_POLICY']}); 1-min load average {env['load_before']:.2f} at the start, "
             f"{env['load_after']:.2f} at the end",
             f"block {result['n']}^3 = {result['particles']} particles, spacing {result['spacing']}, "
             f"{result['clusters']} clusters, {result['memberships']} memberships; dt {DT}, {SUBSTEPS} substeps; "
             f"{result['rounds']} alternating rounds of {result['steps_per_round']} steps"
             + (f"; pypbd: {result['pypbd_groups']} constraint groups" if result["pypbd_groups"] else ""), ""]
    if result["pypbd_missing"]:
        lines += [f"SKIPPED pypbd: {result['pypbd_missing']}", ""]
    rows = {r["engine"]: r for r in result["rows"]}
    ref = rows.get("pypbd")
    lines.append(f"{'engine':<9} {'clusters':>8} {'memberships':>11} {'best ns/memb-sweep':>19} {'median':>8} "
                 f"{'best / pypbd':>13} {'median / pypbd':>15} {'build+warm-up s':>15}")
    for r in result["rows"]:
        ratio = (f"{r['best_ns'] / ref['best_ns']:>13.2f}", f"{r['median_ns'] / ref['median_ns']:>15.2f}") \
            if ref else (f"{'—':>13}", f"{'—':>15}")
        lines.append(f"{r['engine']:<9} {r['clusters']:>8} {r['memberships']:>11} {r['best_ns']:>19.1f} {r['median_ns']:>8.1f} {ratio[0]} {ratio[1]} "
                     f"{r['build_s']:>15.1f}")
    lines.append("(best: the fastest round of each; median: over the rounds; ratios against pypbd with its default "
                 "OpenMP threads; pypbd-1t: the same pypbd block with omp_set_num_threads(1); aim of issue #13: "
                 "splats <= 0.5x pypbd)")
    lines += ["", f"dynamics from rest, the same number of steps in each (block size {result['size']:.2f}; "
              "tip sag: the x-max face's mean drop):",
              f"{'engine':<18} {'steps':>5} {'sim s':>6} {'max displacement':>16} {'tip sag':>8} {'pinned moved':>12}"]
    for d in result["dynamics"]:
        lines.append(f"{d['engine']:<18} {d['steps']:>5} {d['seconds']:>6.3f} {d['max']:>16.4f} {d['tip_sag']:>8.4f} "
                     f"{d['pinned']:>12.2e}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    """Prints the tables and returns run()'s result (pypbd missing: taichi_splat alone)."""
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.peer", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="particles per side of the block")
    ap.add_argument("--spacing", type=float, default=0.1)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--steps", type=int, default=20, help="steps (of 5 substeps) per round")
    ap.add_argument("--engines", default=",".join(ENGINES))
    ap.add_argument("--check-steps", type=int, default=100, help="steps from rest of the dynamics check")
    ap.add_argument("--no-solid-check", action="store_true", help="skip the whole-piece dynamics row")
    ap.add_argument("--arch", default=None)
    args = ap.parse_args(argv)
    runtime.init(args.arch)
    result = run(args.n, args.spacing, args.rounds, args.steps, tuple(args.engines.split(",")),
                 solid_check=not args.no_solid_check, check_steps=args.check_steps)
    if result["pypbd_missing"]:
        print(f"[peer] {result['pypbd_missing']}: timing taichi_splat alone", flush=True)
    print(tables(result), flush=True)
    return result


if __name__ == "__main__":
    main()
