"""State stage: where the objects are now.

Positions, velocities, splat frames (what the renderer draws), cluster
rotations and plastic state, and the memberships that fracture and cutting
change, with the cluster rest data that depends on them.
"""
import numpy as np
import taichi as ti
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .model import Model, _field_bytes
from .field_io import load_fields, read_fields
from .state_upload import IDENTITY_QUATERNION, StateUploads

PIECE_BLOCK = 64   # splats per partial sum of a piece's fit (Solver.sum_piece_block)


def piece_blocks(offset: np.ndarray, capacity: int):
    """Blocks of PIECE_BLOCK consecutive entries of every piece's run
    offset[p]:offset[p+1] of piece_order: first and end entry and piece of every
    block (padded to `capacity`), and each piece's first block (length pieces + 1)."""
    offset = np.asarray(offset, np.int64)
    counts = -(-(offset[1:] - offset[:-1]) // PIECE_BLOCK)
    block_offset = np.concatenate([[0], np.cumsum(counts)])
    total = int(block_offset[-1])
    assert total <= capacity, "more piece blocks than their capacity"
    piece = np.repeat(np.arange(len(counts)), counts)
    start = offset[piece] + (np.arange(total) - block_offset[piece]) * PIECE_BLOCK
    end = np.minimum(start + PIECE_BLOCK, offset[piece + 1])
    pad = lambda a: np.concatenate([a, np.zeros(capacity - total, np.int64)])  # noqa: E731
    return pad(start), pad(end), pad(piece), block_offset


@ti.data_oriented
class State(StateUploads):
    def __init__(self, model: Model):
        self.model = model
        n, k, cap = model.n, model.k, model.membership_capacity
        # Splats.
        self.position = ti.Vector.field(3, ti.f32, n)
        self.velocity = ti.Vector.field(3, ti.f32, n)
        self.rotation = ti.Vector.field(4, ti.f32, n)      # quaternion (w, x, y, z) of the splat frame (drawn frames)
        # R_i J_i^0: a splat's rest disk moment turned by its frame, for the "splat" moments
        # variant (Material.moments); one unused element when no object uses it.
        self.splat_moment = ti.Matrix.field(3, 3, ti.f32, n if model.splat_moments else 1)
        self.axis_u = ti.Vector.field(3, ti.f32, n)        # semi-axes of the (elliptical) splat, world
        self.axis_v = ti.Vector.field(3, ti.f32, n)
        self.normal = ti.Vector.field(3, ti.f32, n)
        self.interior_color = ti.Vector.field(3, ti.f32, n)
        self.normal_du = ti.Vector.field(3, ti.f32, n)     # Phong splatting: normal n + s du + t dv over the splat
        self.normal_dv = ti.Vector.field(3, ti.f32, n)
        self.open_surface = ti.field(ti.i32, n)            # 1: back faces show the interior colour (open mesh, cut, torn)
        self.pinned = ti.field(ti.i32, n)
        self.pin_target = ti.Vector.field(3, ti.f32, n)
        # Memberships, sorted by cluster; splat_mem indexes them by splat.
        self.mem_splat = ti.field(ti.i32, cap)
        self.mem_cluster = ti.field(ti.i32, cap)
        self.mem_weight = ti.field(ti.f32, cap)
        self.mem_active = ti.field(ti.i32, cap)
        self.mem_rest = ti.Vector.field(3, ti.f32, cap)     # q0 = x0_i - x0_cm, exact float64 difference
        self.mem_mass_weight = ti.field(ti.f32, cap)        # weight * splat mass
        self.cluster_offset = ti.field(ti.i32, k + 1)
        # The same memberships in splat order (splat_mem: their cluster-order index),
        # so the per-splat pass reads them contiguously.
        self.splat_mem_offset = ti.field(ti.i32, n + 1)
        self.splat_mem = ti.field(ti.i32, cap)
        self.smem_cluster = ti.field(ti.i32, cap)
        self.smem_weight = ti.field(ti.f32, cap)
        self.smem_rest = ti.Vector.field(3, ti.f32, cap)
        # Clusters: rest data (depends on memberships) and current shape.
        self.rest_cm = ti.Vector.field(3, ti.f32, k)
        self.aqq_inv = ti.Matrix.field(3, 3, ti.f32, k)
        self.aqq9_inv = ti.Matrix.field(9, 9, ti.f32, k)
        self.quad_mean = ti.Vector.field(6, ti.f32, k)
        self.rest_lift_sum = ti.Vector.field(9, ti.f32, k)  # sum of w m [q0, quadratic terms of q0]
        self.proxy_radius = ti.field(ti.f32, k)
        self.rest_moment = ti.Matrix.field(3, 3, ti.f32, k)  # M_c: sum of rest disk moments; enters A_pq as R_c M_c
        # (in A_qq in any case; with moments = "splat", A_pq gets the members' R_i J_i^0 instead)
        self.piece = ti.field(ti.i32, k)
        self.cm = ti.Vector.field(3, ti.f32, k)
        # Goal of a membership: x + (cm_ref - x) + goal_offset + G [q0, quad(q0)]. The small
        # terms are summed apart from cm_ref (no rounded |cm| enters: momentum-exact in float32);
        # goal_offset = cm - cm_ref minus the quadratic part of the centring.
        self.cm_ref = ti.Vector.field(3, ti.f32, k)
        self.goal_offset = ti.Vector.field(3, ti.f32, k)
        self.cluster_rotation = ti.Vector.field(4, ti.f32, k)
        self.plastic = ti.Matrix.field(3, 3, ti.f32, k)    # S_p
        self.goal_matrix = ti.Matrix.field(3, 9, ti.f32, k)
        self.cluster_push = ti.Vector.field(3, ti.f32, k)  # proxy-collision displacement
        self.topology_dirty = ti.field(ti.i32, ())
        # Top level of the cluster hierarchy: one cluster per piece (connected cluster
        # group) holding all of its splats. At most one piece per cluster.
        self.piece_capacity = k
        self.splat_piece = ti.field(ti.i32, n)            # -1: in no cluster
        self.piece_rest = ti.Vector.field(3, ti.f32, n)   # offset from the piece's rest centre (plastic flow moves it)
        self.piece_order = ti.field(ti.i32, n)            # splats sorted by piece
        # Each piece's run of piece_order in blocks of PIECE_BLOCK splats: the piece's
        # sums are formed a block per thread, then added in block order (deterministic).
        self.piece_block_capacity = n // PIECE_BLOCK + k + 1
        self.block_start = ti.field(ti.i32, self.piece_block_capacity)
        self.block_end = ti.field(ti.i32, self.piece_block_capacity)
        self.block_piece = ti.field(ti.i32, self.piece_block_capacity)
        self.piece_block_offset = ti.field(ti.i32, k + 1)
        self.n_piece_blocks = 0
        self.piece_object = ti.field(ti.i32, k)
        self.piece_plastic = ti.field(ti.i32, k)
        self.piece_moment = ti.Matrix.field(3, 3, ti.f32, k)
        self.piece_radius = ti.field(ti.f32, k)           # rms rest radius
        # Centre of the piece's (contact-weighted) fit, match_piece: ref + shift (piece_centre), kept apart so
        # that offsets (x - ref) - shift keep their float32 precision far from the origin.
        self.piece_ref = ti.Vector.field(3, ti.f32, k)
        self.piece_shift = ti.Vector.field(3, ti.f32, k)
        self.contact = ti.field(ti.i32, n)                  # held last substep: 0, or contact.HELD_BY_CONTACT / HELD_BY_ATTACHMENT
        self.piece_rest_cm = ti.Vector.field(3, ti.f32, k)  # rest centre the offsets were measured from
        self.piece_qbar = ti.Vector.field(3, ti.f32, k)   # mean rest offset (non-zero after plastic flow)
        self.piece_rotation = ti.Vector.field(4, ti.f32, k)
        self.piece_goal = ti.Matrix.field(3, 3, ti.f32, k)
        # Quadratic mode: the piece's goal also bends. Its quadratic part acts on
        # quad(q / piece_radius) - piece_quad_mean (columns 3..8; 0..2 unused).
        self.piece_goal_quad = ti.Matrix.field(3, 9, ti.f32, k)
        self.piece_quad_mean = ti.Vector.field(6, ti.f32, k)
        self.piece_velocity = ti.Vector.field(3, ti.f32, k)  # rigid motion of the piece (for damping)
        self.piece_omega = ti.Vector.field(3, ti.f32, k)
        self.piece_vref = ti.Vector.field(3, ti.f32, k)     # this substep's centre velocity is vref + vshift
        self.piece_vshift = ti.Vector.field(3, ti.f32, k)
        self.host_piece_rest_cm = np.zeros((k, 3))
        self.n_pieces = 1
        self.host_mem_splat = model.host_mem_splat.copy()
        self.host_mem_cluster = model.host_mem_cluster.copy()
        self.reset()

    # ------------------------------------------------------------------ set-up
    def reset(self) -> None:
        """Back to the model's rest state, intact memberships, no plastic flow: every
        field in one kernel (field_io.load_fields)."""
        m = self.model
        self.host_mem_splat = m.host_mem_splat.copy()
        self.host_mem_cluster = m.host_mem_cluster.copy()
        self.host_open_surface = m.host_open_surface.copy()
        # The positions as the field will hold them (float32), for the pieces' centres.
        at_rest = m.host_rest_position.astype(np.float32).astype(np.float64)
        self.upload_memberships(self.host_mem_splat, self.host_mem_cluster, plastic_rest=m.host_rest_position,
                                reset_positions=at_rest)

    def upload_memberships(self, mem_splat: np.ndarray, mem_cluster: np.ndarray, plastic_rest=None,
                           reset_positions=None) -> None:
        """Sort memberships by cluster, build both CSR indexes, recompute rest data
        (of the clusters and of the pieces; `plastic_rest`: the rest positions the
        pieces' plastic flow has reached, default: read back from the state).
        `reset_positions`: reset everything else too (reset()), the splats being there."""
        m = self.model
        order = np.lexsort((mem_splat, mem_cluster))
        mem_splat, mem_cluster = mem_splat[order], mem_cluster[order]
        rest = m.rest_data(mem_splat, mem_cluster)
        pairs = self._membership_arrays(mem_splat, mem_cluster, rest)
        self.host_mem_splat, self.host_mem_cluster = mem_splat, mem_cluster
        self.cluster_mass = rest["mass"]
        self.host_mem_mass_weight = rest["mass_weight"]
        pairs.append(self._label_pieces())
        if plastic_rest is None:
            plastic_rest = self.plastic_rest_positions()
        pairs += self._upload_pieces(plastic_rest, reset_positions)
        if reset_positions is not None:
            pairs += self._splat_arrays() + self._cluster_reset_arrays(rest["cm"])
        load_fields(pairs)

    def recentre(self) -> None:
        """Cluster centres from the current positions, in float64: the next matching
        sums offsets from them, so they must be near the true centres (after the
        positions were set from outside)."""
        x = self.position.to_numpy().astype(np.float64)[self.host_mem_splat]
        wm, cl, k = self.host_mem_mass_weight, self.host_mem_cluster, self.model.k
        cm = self.cm.to_numpy().astype(np.float64)
        live = self.cluster_mass > 0
        for d in range(3):
            cm[live, d] = np.bincount(cl, wm * x[:, d], k)[live] / self.cluster_mass[live]
        self.cm.from_numpy(cm.astype(np.float32))
        self.piece_ref.from_numpy(self._piece_centres().astype(np.float32))
        self.piece_shift.fill(0.0)

    def _piece_centres(self, positions=None) -> np.ndarray:
        """Current centre of mass of every piece slot (float64), of `positions` (default: read back)."""
        m, cap = self.model, self.piece_capacity
        piece = self.host_splat_piece_slot
        live = piece >= 0
        x = self.position.to_numpy().astype(np.float64) if positions is None else positions
        mass, idx = np.where(live, m.host_mass, 0.0), np.where(live, piece, 0)
        total = np.maximum(np.bincount(idx, mass, cap), 1e-300)
        return np.stack([np.bincount(idx, mass * x[:, d], cap) for d in range(3)], 1) / total[:, None]

    def _label_pieces(self):
        """Connected components of the cluster graph (clusters sharing a splat):
        the field of every cluster's piece label and its values."""
        m = self.model
        n_mem = len(self.host_mem_splat)
        # Bipartite splat-cluster graph: its components are the pieces.
        graph = coo_matrix((np.ones(n_mem), (self.host_mem_splat, m.n + self.host_mem_cluster)),
                           shape=(m.n + m.k, m.n + m.k))
        n_comp, labels = connected_components(graph, directed=False)
        cluster_labels = labels[m.n:]
        used = cluster_labels[np.bincount(self.host_mem_cluster, minlength=m.k) > 0]
        self.n_pieces = int(len(np.unique(used)))
        self.host_cluster_piece = cluster_labels
        self.host_splat_piece = labels[: m.n]
        return self.piece, cluster_labels

    def plastic_rest_positions(self) -> np.ndarray:
        """Rest positions as the pieces' plastic flow has moved them (float64)."""
        q = self.piece_rest.to_numpy().astype(np.float64)
        piece = self.splat_piece.to_numpy()
        out = self.model.host_rest_position.copy()
        live = piece >= 0
        out[live] = q[live] + self.host_piece_rest_cm[piece[live]]
        return out

    def _upload_pieces(self, plastic_rest: np.ndarray, reset_positions=None) -> list:
        """The top level of the hierarchy: a cluster per piece, over all its splats
        (its fields' arrays). `reset_positions`: where the splats are, at reset (else
        read back, and a piece keeps the rotation of the piece its first splat was in)."""
        m = self.model
        has_cluster = np.bincount(self.host_mem_splat, minlength=m.n) > 0
        labels = np.where(has_cluster, self.host_splat_piece, -1)
        used, piece_of = np.unique(labels[has_cluster], return_inverse=True)
        splat_piece = np.full(m.n, -1, np.int64)
        splat_piece[has_cluster] = piece_of
        p_count = len(used)
        cap = self.piece_capacity
        assert p_count <= cap, "a piece without a cluster"
        rest = m.piece_rest(np.asarray(plastic_rest, np.float64), splat_piece, cap)
        self.host_piece_rest_cm = rest["cm"]
        order = np.argsort(np.where(splat_piece >= 0, splat_piece, cap), kind="stable")
        offset = np.concatenate([[0], np.cumsum(np.bincount(splat_piece[splat_piece >= 0], minlength=cap))])
        first = order[np.minimum(offset[:-1], max(m.n - 1, 0))]
        obj = np.where(offset[1:] > offset[:-1], m.host_object[first], 0)
        plastic = np.array([b.material.flows() for b in m.bodies])[obj]
        # A piece keeps the rotation of the piece its first splat was in (warm start
        # after a split) and starts from its current centre (the reference of its sums).
        rot = np.tile(IDENTITY_QUATERNION, (cap, 1))
        if reset_positions is None:
            old_piece, old_rot = self.splat_piece.to_numpy(), self.piece_rotation.to_numpy()
            was = old_piece[first]
            inherit = (offset[1:] > offset[:-1]) & (was >= 0)
            rot[inherit] = old_rot[was[inherit]]
            rot[np.linalg.norm(rot, axis=1) < 0.5] = IDENTITY_QUATERNION
        self.host_splat_piece_slot = splat_piece
        cm = self._piece_centres(reset_positions)
        blocks = piece_blocks(offset, self.piece_block_capacity)
        self.n_piece_blocks = int(blocks[3][-1])
        self.n_piece_slots = p_count
        return self._piece_arrays(splat_piece, rest, order, obj, plastic, rot, cm, blocks)


    @ti.func
    def piece_centre(self, p):
        """Centre of piece p's last fit (match_piece)."""
        return self.piece_ref[p] + self.piece_shift[p]

    def field_bytes(self) -> dict[str, int]:
        return _field_bytes(self)

    # ------------------------------------------------------------------ read back
    def positions(self) -> np.ndarray:
        return self.position.to_numpy()

    def velocities(self) -> np.ndarray:
        return self.velocity.to_numpy()

    def frames(self) -> dict[str, np.ndarray]:
        u, v, n = read_fields((self.axis_u, self.axis_v, self.normal))
        return {"axis_u": u, "axis_v": v, "normal": n}

    def open_objects(self, objects) -> None:
        """Objects cut or torn: their inside shows from now on (until reset)."""
        opened = np.isin(self.model.host_object, np.asarray(objects))
        if (opened & ~self.host_open_surface).any():
            self.host_open_surface = self.host_open_surface | opened
            self.open_surface.from_numpy(self.host_open_surface.astype(np.int32))

    def active_memberships(self) -> tuple[np.ndarray, np.ndarray]:
        count = len(self.host_mem_splat)
        active = self.mem_active.to_numpy()[:count].astype(bool)
        return self.host_mem_splat[active], self.host_mem_cluster[active]

    def splat_pieces(self) -> np.ndarray:
        """Piece label of every splat (splats of one connected cluster group share it)."""
        return self.host_splat_piece
