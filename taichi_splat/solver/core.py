"""The composing Solver: the three kernels of a substep over a model/state pair, built from
the per-job mixins of this package."""
import numpy as np
import taichi as ti

from .. import runtime
from ..contact import Environment
from ..model import Model, _field_bytes
from ..state import State
from .constants import PieceBendSums, PieceSums, SERIAL_PIECES
from .clusters import ClusterMatching
from .frames import DrawnFrames
from .integration import SplatIntegration
from .pieces import PieceLevel
from .topology import Topology


@ti.data_oriented
class Solver(ClusterMatching, PieceLevel, SplatIntegration, DrawnFrames, Topology):
    """Kernels of one substep over a model/state pair."""

    def __init__(self, model: Model, state: State, env: Environment, elastic):
        self.model, self.state, self.env, self.elastic = model, state, env, elastic
        elastic.solver = self
        # Splat -> its elastic sample (-1: the object is not physical).
        self.splat_sample = ti.field(ti.i32, model.n)
        sample = np.full(model.n, -1, np.int32)
        sample[elastic.host_sample_splat[:elastic.n_surface]] = np.arange(elastic.n_surface, dtype=np.int32)
        self.splat_sample.from_numpy(sample)
        self.mem_goal = ti.Vector.field(3, ti.f32, model.membership_capacity)
        # Per block of a piece's splats: its partial sums (sum_piece_block).
        self.piece_sums = PieceSums.field(shape=state.piece_block_capacity)
        self.piece_bend_sums = PieceBendSums.field(shape=state.piece_block_capacity)
        self.cpu = runtime.on_cpu()

    def substep(self, h: float, iterations: int, spread: int, gx: float, gy: float, gz: float,
                fracture_on: int) -> None:
        """One substep: shape matching of every cluster and the sums of every piece's
        fit a block of splats at a time, then every piece's fit (the top level of
        the hierarchy) from its blocks, then one pass over the splats. Separate
        kernels, because each needs all of the one before (a sync across threads).
        (Two loops in one kernel also did not compile for SPIR-V (Vulkan) in Taichi
        1.7: "Value tmp... does not yet exist", taichi-dev/taichi#8741.) A launch
        costs microseconds."""
        self.match_clusters_and_piece_blocks(h, iterations, spread, self.state.n_piece_blocks)
        self.match_pieces(iterations, self.cpu and self.state.n_piece_slots <= SERIAL_PIECES)
        if self.elastic.active:  # physical objects: projective dynamics (elastic.py)
            self.elastic.substep(h, gx, gy, gz, iterations)
        self.integrate_splats(h, gx, gy, gz, fracture_on)

    def field_bytes(self) -> dict[str, int]:
        """Bytes of every Taichi field the solver owns (its per-substep scratch)."""
        return _field_bytes(self)

    @ti.kernel
    def match_clusters_and_piece_blocks(self, h: ti.f32, iterations: ti.i32, spread: ti.i32, blocks: ti.i32):
        """Shape matching of every cluster, and the sums of every block of a
        piece's splats, one thread each (`spread`: see runtime.parallel_spread).
        Every stored membership counts as active: anything that deactivates one
        (tears, cuts) rebuilds the memberships before the next substep
        (refresh_topology)."""
        k = self.model.k
        for t in range((k + blocks) * spread):
            if t % spread == 0:
                c = t // spread
                if c < k:
                    self.match_cluster(c, h, iterations)
                else:
                    self.sum_piece_block(c - k)

    @ti.kernel
    def match_pieces(self, iterations: ti.i32, serial: ti.template()):
        """Every piece's fit and rigid motion from the sums of its blocks; `serial`:
        in one thread (substep uses it on the CPU while pieces are few: a parallel
        loop costs a thread-pool hand-off, 60-90 us on a 2-core VM, against about
        12 us for a serial kernel)."""
        ti.loop_config(serialize=serial)
        for p in range(self.state.piece_capacity):
            self.match_piece(p, iterations)

    @ti.kernel
    def integrate_splats(self, h: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32, fracture_on: ti.i32):
        """Every splat: goal, fracture test, damping, integration, contact (integrate_splat)."""
        for i in range(self.model.n):
            self.integrate_splat(i, h, ti.Vector([gx, gy, gz]), fracture_on)
