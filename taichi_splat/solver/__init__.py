"""Solver stage: one step maps the state to the next (METHOD.md sections 4 to 6).

Per substep, all objects at once, in three kernels (`Solver.substep`):
  1. `match_cluster`   one thread per cluster: centre of mass, A_pq (+ disk moments),
     rotation (warm-started Mueller 2016 extraction), goal matrix, plastic flow;
     `sum_piece_block` one thread per block of a piece's splats: the sums of the
     piece's fit (the top level of the hierarchy);
  2. `match_piece`     one thread per piece: its fit from its blocks' sums;
  3. `integrate_splat` one thread per splat: averaged goal over its clusters,
     fracture test, velocity/position update, contact (contact.py: obstacles,
     probes, pins, grabbers); the splat's rotation only for objects with
     per-splat moments (moments = "splat");
then, once an object has broken, collisions between its pieces (cluster-sphere
proxies). On the CPU every parallel loop costs a thread-pool hand-off, hence as
few loops per substep as the syncs allow, and contact in the last.
Topology changes (fracture, cuts) set a flag; the host then rebuilds the
memberships and their rest data before the next substep. The drawn splat frames
(rotation, ellipse axes, normal) are formed apart, only when read
(`Simulation.form_frames`: `form_splat_frames`, then `follow_surface_frames`).

Modules, bottom up: constants (constants, struct types), linalg (math helpers, rotation
extraction), then one mixin per job: clusters, pieces, integration, frames, topology;
core composes them into `Solver`. `Simulation` lives in taichi_splat.simulation.
"""
from .constants import (  # noqa: F401
    ROTATION_ITERATIONS, CONVERGE_ITERATIONS, ROTATION_TOLERANCE, SPLAT_ROTATION_ITERATIONS,
    SPLAT_ROTATION_TOLERANCE, MAX_VOLUME_SCALE, FRAME_CREASE_COS, FRAME_REACH2, SERIAL_PIECES, CONTACT_WEIGHT,
    CLUSTER_MOMENTS, SPLAT_MOMENTS, mat36, mat6, PieceSums, PieceBendSums, PIECE_SUM_NAMES, PIECE_BEND_SUM_NAMES)
from .core import Solver
from .linalg import (  # noqa: F401
    quat_to_matrix, quat_mul, extract_rotation, extract_rotation_within, quadratic_terms,
    quadratic_part_jacobian, matmul_3x9_9x9, solve_right_spd9, plastic_flow, volume_scale, inverse_psd3,
    safe_inverse3)
from .topology import plane_separates
from ..model import MODES


def __getattr__(name):
    # `from taichi_splat.solver import Simulation` keeps working (simulation.py imports this package).
    if name == "Simulation":
        from ..simulation import Simulation
        return Simulation
    raise AttributeError(f"module 'taichi_splat.solver' has no attribute {name!r}")


__all__ = ["Simulation", "Solver", "MODES", "plane_separates"]
