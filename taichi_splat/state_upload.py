"""Kernels that load host-built data into the state's fields (splats, memberships, cluster rest data, pieces and
their blocks) and reset them; called by State's host methods on set-up, reset and topology changes.

A mixin of `State` (state.py): its methods use the fields `State` allocates."""
import taichi as ti

from .contact import HELD_BY_ATTACHMENT
from .model import mat3, mat9, vec3, vec6, vec9


class StateUploads:
    # One kernel per group instead of a from_numpy per field: each from_numpy
    # compiles its own small kernel (~30 ms), which made setting up a
    # simulation take seconds.
    @ti.kernel
    def _load_splats(self, position: ti.types.ndarray(dtype=vec3, ndim=1), velocity: ti.types.ndarray(dtype=vec3, ndim=1),
                     axis_u: ti.types.ndarray(dtype=vec3, ndim=1),
                     axis_v: ti.types.ndarray(dtype=vec3, ndim=1), normal: ti.types.ndarray(dtype=vec3, ndim=1),
                     interior: ti.types.ndarray(dtype=vec3, ndim=1), pinned: ti.types.ndarray(dtype=ti.i32, ndim=1)):
        for i in range(self.model.n):
            self.position[i] = position[i]
            self.pin_target[i] = position[i]
            self.velocity[i] = velocity[i]
            self.rotation[i] = ti.Vector([1.0, 0.0, 0.0, 0.0])
            self.axis_u[i] = axis_u[i]
            self.axis_v[i] = axis_v[i]
            self.normal[i] = normal[i]
            self.interior_color[i] = interior[i]
            self.pinned[i] = pinned[i]
            self.contact[i] = HELD_BY_ATTACHMENT * pinned[i]

    @ti.kernel
    def _reset_splat_moments(self):
        """Frames at rest (identity rotations): each splat's moment is its rest moment."""
        for i in range(self.model.n):
            self.splat_moment[i] = self.model.moment[i]

    @ti.kernel
    def _reset_clusters(self):
        for c in range(self.model.k):
            self.cluster_rotation[c] = ti.Vector([1.0, 0.0, 0.0, 0.0])
            self.plastic[c] = ti.Matrix.identity(ti.f32, 3)
            self.cluster_push[c] = ti.Vector([0.0, 0.0, 0.0])
            self.cm[c] = self.rest_cm[c]
            self.cm_ref[c] = self.rest_cm[c]
            self.goal_offset[c] = ti.Vector([0.0, 0.0, 0.0])
            self.piece_rotation[c] = ti.Vector([1.0, 0.0, 0.0, 0.0])
            self.piece_velocity[c] = ti.Vector([0.0, 0.0, 0.0])
            self.piece_omega[c] = ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def _load_memberships(self, count: ti.i32, splat: ti.types.ndarray(dtype=ti.i32, ndim=1),
                          cluster: ti.types.ndarray(dtype=ti.i32, ndim=1), weight: ti.types.ndarray(dtype=ti.f32, ndim=1),
                          rest: ti.types.ndarray(dtype=vec3, ndim=1), mass_weight: ti.types.ndarray(dtype=ti.f32, ndim=1),
                          splat_mem: ti.types.ndarray(dtype=ti.i32, ndim=1)):
        """Memberships 0..count-1 sorted by cluster; splat_mem: their indices in splat order."""
        for j in range(self.model.membership_capacity):
            live = j < count
            self.mem_splat[j] = splat[j] if live else 0
            self.mem_cluster[j] = cluster[j] if live else 0
            self.mem_weight[j] = weight[j] if live else 0.0
            self.mem_rest[j] = rest[j] if live else ti.Vector([0.0, 0.0, 0.0])
            self.mem_mass_weight[j] = mass_weight[j] if live else 0.0
            self.mem_active[j] = 1 if live else 0
            jj = splat_mem[j] if live else 0
            self.splat_mem[j] = jj
            self.smem_cluster[j] = cluster[jj] if live else 0
            self.smem_weight[j] = weight[jj] if live else 0.0
            self.smem_rest[j] = rest[jj] if live else ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def _load_cluster_rest(self, cluster_offset: ti.types.ndarray(dtype=ti.i32, ndim=1),
                           splat_offset: ti.types.ndarray(dtype=ti.i32, ndim=1),
                           rest_cm: ti.types.ndarray(dtype=vec3, ndim=1), aqq_inv: ti.types.ndarray(dtype=mat3, ndim=1),
                           aqq9_inv: ti.types.ndarray(dtype=mat9, ndim=1), quad_mean: ti.types.ndarray(dtype=vec6, ndim=1),
                           lift_sum: ti.types.ndarray(dtype=vec9, ndim=1), proxy: ti.types.ndarray(dtype=ti.f32, ndim=1),
                           moment: ti.types.ndarray(dtype=mat3, ndim=1)):
        for c in range(self.model.k + 1):
            self.cluster_offset[c] = cluster_offset[c]
            if c < self.model.k:
                self.rest_cm[c] = rest_cm[c]
                self.aqq_inv[c] = aqq_inv[c]
                self.aqq9_inv[c] = aqq9_inv[c]
                self.quad_mean[c] = quad_mean[c]
                self.rest_lift_sum[c] = lift_sum[c]
                self.proxy_radius[c] = proxy[c]
                self.rest_moment[c] = moment[c]
        for i in range(self.model.n + 1):
            self.splat_mem_offset[i] = splat_offset[i]

    @ti.kernel
    def _load_pieces(self, splat_piece: ti.types.ndarray(dtype=ti.i32, ndim=1), rest: ti.types.ndarray(dtype=vec3, ndim=1),
                     order: ti.types.ndarray(dtype=ti.i32, ndim=1),
                     obj: ti.types.ndarray(dtype=ti.i32, ndim=1), plastic: ti.types.ndarray(dtype=ti.i32, ndim=1),
                     moment: ti.types.ndarray(dtype=mat3, ndim=1),
                     radius: ti.types.ndarray(dtype=ti.f32, ndim=1), rotation: ti.types.ndarray(dtype=ti.types.vector(4, ti.f32), ndim=1),
                     cm: ti.types.ndarray(dtype=vec3, ndim=1), rest_cm: ti.types.ndarray(dtype=vec3, ndim=1)):
        for i in range(self.model.n):
            self.splat_piece[i] = splat_piece[i]
            self.piece_rest[i] = rest[i]
            self.piece_order[i] = order[i]
        for p in range(self.piece_capacity):
            self.piece_object[p] = obj[p]
            self.piece_plastic[p] = plastic[p]
            self.piece_moment[p] = moment[p]
            self.piece_radius[p] = radius[p]
            self.piece_qbar[p] = ti.Vector([0.0, 0.0, 0.0])
            self.piece_rotation[p] = rotation[p]
            self.piece_ref[p] = cm[p]
            self.piece_shift[p] = ti.Vector([0.0, 0.0, 0.0])
            self.piece_rest_cm[p] = rest_cm[p]

    @ti.kernel
    def _load_piece_blocks(self, start: ti.types.ndarray(dtype=ti.i32, ndim=1), end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                           piece: ti.types.ndarray(dtype=ti.i32, ndim=1), offset: ti.types.ndarray(dtype=ti.i32, ndim=1)):
        for b in range(self.piece_block_capacity):
            self.block_start[b] = start[b]
            self.block_end[b] = end[b]
            self.block_piece[b] = piece[b]
        for p in range(self.piece_capacity + 1):
            self.piece_block_offset[p] = offset[p]
