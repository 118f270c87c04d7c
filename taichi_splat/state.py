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

vec6 = ti.types.vector(6, ti.f32)


@ti.data_oriented
class State:
    def __init__(self, model: Model):
        self.model = model
        n, k, cap = model.n, model.k, model.membership_capacity
        # Splats.
        self.position = ti.Vector.field(3, ti.f32, n)
        self.velocity = ti.Vector.field(3, ti.f32, n)
        self.rotation = ti.Vector.field(4, ti.f32, n)      # quaternion (w, x, y, z) of the splat frame
        self.splat_moment = ti.Matrix.field(3, 3, ti.f32, n)  # R_i times the rest moment: the disk term of A_pq
        self.axis_u = ti.Vector.field(3, ti.f32, n)        # semi-axes of the (elliptical) splat, world
        self.axis_v = ti.Vector.field(3, ti.f32, n)
        self.normal = ti.Vector.field(3, ti.f32, n)
        self.interior_color = ti.Vector.field(3, ti.f32, n)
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
        self.n_pieces = 1
        self.host_mem_splat = model.host_mem_splat.copy()
        self.host_mem_cluster = model.host_mem_cluster.copy()
        self.reset()

    # ------------------------------------------------------------------ set-up
    def reset(self) -> None:
        """Back to the model's rest state, intact memberships, no plastic flow."""
        m = self.model
        f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
        self.position.from_numpy(f32(m.host_rest_position))
        self.velocity.from_numpy(f32(m.host_velocity))
        self.rotation.from_numpy(np.tile(np.array([1, 0, 0, 0], np.float32), (m.n, 1)))
        self.splat_moment.from_numpy(f32(m.host_moment))
        self.axis_u.from_numpy(f32(m.host_tangent_u * m.host_radius[:, None]))
        self.axis_v.from_numpy(f32(m.host_tangent_v * m.host_radius[:, None]))
        self.normal.from_numpy(f32(m.host_normal))
        self.interior_color.from_numpy(f32(np.asarray([b.interior_color for b in m.bodies])[m.host_object]))
        self.pinned.from_numpy(m.host_pinned.astype(np.int32))
        self.pin_target.from_numpy(f32(m.host_rest_position))
        self.cluster_rotation.from_numpy(np.tile(np.array([1, 0, 0, 0], np.float32), (m.k, 1)))
        self.plastic.from_numpy(np.tile(np.eye(3, dtype=np.float32), (m.k, 1, 1)))
        self.cluster_push.fill(0)
        self.host_mem_splat = m.host_mem_splat.copy()
        self.host_mem_cluster = m.host_mem_cluster.copy()
        self.upload_memberships(self.host_mem_splat, self.host_mem_cluster)
        self.cm.from_numpy(self.rest_cm.to_numpy())
        self.cm_ref.from_numpy(self.rest_cm.to_numpy())
        self.goal_offset.fill(0)

    def upload_memberships(self, mem_splat: np.ndarray, mem_cluster: np.ndarray) -> None:
        """Sort memberships by cluster, build both CSR indexes, recompute rest data."""
        m = self.model
        order = np.lexsort((mem_splat, mem_cluster))
        mem_splat, mem_cluster = mem_splat[order], mem_cluster[order]
        count = len(mem_splat)
        cap = m.membership_capacity
        rest = m.rest_data(mem_splat, mem_cluster)
        pad = lambda a, dt: np.concatenate([a, np.zeros(cap - count, dt)]).astype(dt)  # noqa: E731
        self.mem_splat.from_numpy(pad(mem_splat, np.int32))
        self.mem_cluster.from_numpy(pad(mem_cluster, np.int32))
        self.mem_weight.from_numpy(pad(rest["weight"], np.float32))
        self.mem_rest.from_numpy(np.concatenate([rest["q"], np.zeros((cap - count, 3))]).astype(np.float32))
        self.mem_mass_weight.from_numpy(pad(rest["weight"] * m.host_mass[mem_splat], np.float32))
        self.mem_active.from_numpy(pad(np.ones(count, np.int32), np.int32))
        self.cluster_offset.from_numpy(np.concatenate([[0], np.cumsum(np.bincount(mem_cluster, minlength=m.k))]).astype(np.int32))
        by_splat = np.argsort(mem_splat, kind="stable")
        self.splat_mem.from_numpy(pad(by_splat, np.int32))
        self.smem_cluster.from_numpy(pad(mem_cluster[by_splat], np.int32))
        self.smem_weight.from_numpy(pad(rest["weight"][by_splat], np.float32))
        self.smem_rest.from_numpy(np.concatenate([rest["q"][by_splat], np.zeros((cap - count, 3))]).astype(np.float32))
        self.splat_mem_offset.from_numpy(np.concatenate([[0], np.cumsum(np.bincount(mem_splat, minlength=m.n))]).astype(np.int32))
        self.rest_cm.from_numpy(rest["cm"].astype(np.float32))
        self.aqq_inv.from_numpy(rest["aqq_inv"].astype(np.float32))
        self.aqq9_inv.from_numpy(rest["aqq9_inv"].astype(np.float32))
        self.quad_mean.from_numpy(rest["quad_mean"].astype(np.float32))
        self.rest_lift_sum.from_numpy(rest["lift_sum"].astype(np.float32))
        self.proxy_radius.from_numpy(rest["proxy_radius"].astype(np.float32))
        self.host_mem_splat, self.host_mem_cluster = mem_splat, mem_cluster
        self.cluster_mass = rest["mass"]
        self.host_mem_mass_weight = rest["weight"] * m.host_mass[mem_splat]
        self._label_pieces()
        self.topology_dirty[None] = 0

    def recentre(self) -> None:
        """Cluster centres from the current positions, in float64: the next matching
        sums offsets from them, so they must be near the true centres (after the
        positions were set from outside)."""
        x = self.position.to_numpy().astype(np.float64)[self.host_mem_splat]
        wm, cl, k = self.host_mem_mass_weight, self.host_mem_cluster, self.model.k
        cm = self.cm.to_numpy().astype(np.float64)
        mass = np.bincount(cl, wm, k)
        live = mass > 0
        for d in range(3):
            cm[live, d] = np.bincount(cl, wm * x[:, d], k)[live] / mass[live]
        self.cm.from_numpy(cm.astype(np.float32))

    def _label_pieces(self) -> None:
        """Connected components of the cluster graph (clusters sharing a splat)."""
        m = self.model
        n_mem = len(self.host_mem_splat)
        # Bipartite splat-cluster graph: its components are the pieces.
        graph = coo_matrix((np.ones(n_mem), (self.host_mem_splat, m.n + self.host_mem_cluster)),
                           shape=(m.n + m.k, m.n + m.k))
        n_comp, labels = connected_components(graph, directed=False)
        cluster_labels = labels[m.n:]
        used = cluster_labels[np.bincount(self.host_mem_cluster, minlength=m.k) > 0]
        self.n_pieces = int(len(np.unique(used)))
        self.piece.from_numpy(cluster_labels.astype(np.int32))
        self.host_cluster_piece = cluster_labels
        self.host_splat_piece = labels[: m.n]

    def field_bytes(self) -> dict[str, int]:
        return _field_bytes(self)

    # ------------------------------------------------------------------ read back
    def positions(self) -> np.ndarray:
        return self.position.to_numpy()

    def velocities(self) -> np.ndarray:
        return self.velocity.to_numpy()

    def frames(self) -> dict[str, np.ndarray]:
        return {"axis_u": self.axis_u.to_numpy(), "axis_v": self.axis_v.to_numpy(),
                "normal": self.normal.to_numpy()}

    def active_memberships(self) -> tuple[np.ndarray, np.ndarray]:
        count = len(self.host_mem_splat)
        active = self.mem_active.to_numpy()[:count].astype(bool)
        return self.host_mem_splat[active], self.host_mem_cluster[active]

    def splat_pieces(self) -> np.ndarray:
        """Piece label of every splat (splats of one connected cluster group share it)."""
        return self.host_splat_piece
