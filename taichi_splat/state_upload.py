"""What the state's fields are set to on set-up, reset and topology changes: (field, array) pairs built on the host,
written by `field_io.load_fields` in one kernel per occasion (a reset, a change of memberships).

A mixin of `State` (state.py): its methods use the fields `State` allocates."""
import numpy as np

from .contact import HELD_BY_ATTACHMENT

IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)


def _padded(a: np.ndarray, rows: int) -> np.ndarray:
    """`a` with zero rows after it up to `rows` (memberships below their capacity)."""
    a = np.asarray(a)
    return np.concatenate([a, np.zeros((rows - len(a),) + a.shape[1:], a.dtype)])


class StateUploads:
    def _splat_arrays(self) -> list:
        """Splats at rest: the model's rest positions and frames, its initial velocities."""
        m = self.model
        pinned = np.asarray(m.host_pinned, np.int32)
        pairs = [(self.position, m.host_rest_position), (self.pin_target, m.host_rest_position),
                 (self.velocity, m.host_velocity), (self.rotation, np.tile(IDENTITY_QUATERNION, (m.n, 1))),
                 (self.axis_u, m.host_tangent_u * m.host_radius[:, None]),
                 (self.axis_v, m.host_tangent_v * m.host_radius[:, None]), (self.normal, m.host_normal),
                 (self.interior_color, np.asarray([b.interior_color for b in m.bodies])[m.host_object]),
                 (self.pinned, pinned), (self.contact, HELD_BY_ATTACHMENT * pinned),
                 (self.open_surface, self.host_open_surface)]
        if m.splat_moments:  # frames at rest (identity rotations): each splat's moment is its rest moment
            pairs.append((self.splat_moment, m.host_moment))
        return pairs

    def _cluster_reset_arrays(self, rest_cm: np.ndarray) -> list:
        """Clusters unturned, unflowed and at their rest centres; pieces at rest (their rotations: _piece_arrays)."""
        k = self.model.k
        zeros = np.zeros((k, 3))
        identity = np.tile(IDENTITY_QUATERNION, (k, 1))
        return [(self.cluster_rotation, identity), (self.plastic, np.tile(np.eye(3), (k, 1, 1))),
                (self.cluster_push, zeros), (self.cm, rest_cm), (self.cm_ref, rest_cm), (self.goal_offset, zeros),
                (self.piece_velocity, zeros), (self.piece_omega, zeros)]

    def _membership_arrays(self, mem_splat, mem_cluster, rest: dict) -> list:
        """Memberships sorted by cluster, the same in splat order (splat_mem: their
        cluster-order index), and the cluster rest data and CSR offsets of them."""
        m, cap, count = self.model, self.model.membership_capacity, len(mem_splat)
        by_splat = np.argsort(mem_splat, kind="stable")
        pad = lambda a: _padded(a, cap)  # noqa: E731
        return [(self.mem_splat, pad(mem_splat)), (self.mem_cluster, pad(mem_cluster)),
                (self.mem_weight, pad(rest["weight"])), (self.mem_rest, pad(rest["q"])),
                (self.mem_mass_weight, pad(rest["mass_weight"])), (self.mem_active, pad(np.ones(count, np.int32))),
                (self.splat_mem, pad(by_splat)), (self.smem_cluster, pad(mem_cluster[by_splat])),
                (self.smem_weight, pad(rest["weight"][by_splat])), (self.smem_rest, pad(rest["q"][by_splat])),
                (self.cluster_offset, np.concatenate([[0], np.cumsum(np.bincount(mem_cluster, minlength=m.k))])),
                (self.splat_mem_offset, np.concatenate([[0], np.cumsum(np.bincount(mem_splat, minlength=m.n))])),
                (self.rest_cm, rest["cm"]), (self.aqq_inv, rest["aqq_inv"]), (self.aqq9_inv, rest["aqq9_inv"]),
                (self.quad_mean, rest["quad_mean"]), (self.rest_lift_sum, rest["lift_sum"]),
                (self.proxy_radius, rest["proxy_radius"]), (self.rest_moment, rest["moment"]),
                (self.topology_dirty, 0)]

    def _piece_arrays(self, splat_piece, rest: dict, order, obj, plastic, rot, cm, blocks) -> list:
        """The pieces (the top level of the hierarchy) and their blocks of splats."""
        block_start, block_end, block_piece, block_offset = blocks
        zeros = np.zeros((self.piece_capacity, 3))
        return [(self.splat_piece, splat_piece), (self.piece_rest, rest["q"]), (self.piece_order, order),
                (self.piece_object, obj), (self.piece_plastic, plastic), (self.piece_moment, rest["moment"]),
                (self.piece_radius, rest["radius"]), (self.piece_qbar, zeros), (self.piece_rotation, rot),
                (self.piece_ref, cm), (self.piece_shift, zeros), (self.piece_rest_cm, rest["cm"]),
                (self.block_start, block_start), (self.block_end, block_end), (self.block_piece, block_piece),
                (self.piece_block_offset, block_offset)]
