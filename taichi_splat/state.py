"""State stage: where the objects are now.

Positions, velocities, splat frames (what the renderer draws), cluster
rotations and plastic state, and the memberships that fracture and cutting
change, with the cluster rest data that depends on them.
"""
import numpy as np
import taichi as ti
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .model import Model, _field_bytes, mat3, mat9, vec3, vec6, vec9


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
        self._load_splats(f32(m.host_rest_position), f32(m.host_velocity), f32(m.host_moment),
                          f32(m.host_tangent_u * m.host_radius[:, None]), f32(m.host_tangent_v * m.host_radius[:, None]),
                          f32(m.host_normal), f32(np.asarray([b.interior_color for b in m.bodies])[m.host_object]),
                          np.ascontiguousarray(m.host_pinned, np.int32))
        self.host_mem_splat = m.host_mem_splat.copy()
        self.host_mem_cluster = m.host_mem_cluster.copy()
        self.upload_memberships(self.host_mem_splat, self.host_mem_cluster)
        self._reset_clusters()

    # One kernel per group instead of a from_numpy per field: each from_numpy
    # compiles its own small kernel (~30 ms), which made setting up a
    # simulation take seconds.
    @ti.kernel
    def _load_splats(self, position: ti.types.ndarray(dtype=vec3, ndim=1), velocity: ti.types.ndarray(dtype=vec3, ndim=1),
                     moment: ti.types.ndarray(dtype=mat3, ndim=1), axis_u: ti.types.ndarray(dtype=vec3, ndim=1),
                     axis_v: ti.types.ndarray(dtype=vec3, ndim=1), normal: ti.types.ndarray(dtype=vec3, ndim=1),
                     interior: ti.types.ndarray(dtype=vec3, ndim=1), pinned: ti.types.ndarray(dtype=ti.i32, ndim=1)):
        for i in range(self.model.n):
            self.position[i] = position[i]
            self.pin_target[i] = position[i]
            self.velocity[i] = velocity[i]
            self.rotation[i] = ti.Vector([1.0, 0.0, 0.0, 0.0])
            self.splat_moment[i] = moment[i]
            self.axis_u[i] = axis_u[i]
            self.axis_v[i] = axis_v[i]
            self.normal[i] = normal[i]
            self.interior_color[i] = interior[i]
            self.pinned[i] = pinned[i]

    @ti.kernel
    def _reset_clusters(self):
        for c in range(self.model.k):
            self.cluster_rotation[c] = ti.Vector([1.0, 0.0, 0.0, 0.0])
            self.plastic[c] = ti.Matrix.identity(ti.f32, 3)
            self.cluster_push[c] = ti.Vector([0.0, 0.0, 0.0])
            self.cm[c] = self.rest_cm[c]
            self.cm_ref[c] = self.rest_cm[c]
            self.goal_offset[c] = ti.Vector([0.0, 0.0, 0.0])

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
                           lift_sum: ti.types.ndarray(dtype=vec9, ndim=1), proxy: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for c in range(self.model.k + 1):
            self.cluster_offset[c] = cluster_offset[c]
            if c < self.model.k:
                self.rest_cm[c] = rest_cm[c]
                self.aqq_inv[c] = aqq_inv[c]
                self.aqq9_inv[c] = aqq9_inv[c]
                self.quad_mean[c] = quad_mean[c]
                self.rest_lift_sum[c] = lift_sum[c]
                self.proxy_radius[c] = proxy[c]
        for i in range(self.model.n + 1):
            self.splat_mem_offset[i] = splat_offset[i]

    def upload_memberships(self, mem_splat: np.ndarray, mem_cluster: np.ndarray) -> None:
        """Sort memberships by cluster, build both CSR indexes, recompute rest data."""
        m = self.model
        order = np.lexsort((mem_splat, mem_cluster))
        mem_splat, mem_cluster = mem_splat[order], mem_cluster[order]
        count = len(mem_splat)
        rest = m.rest_data(mem_splat, mem_cluster)
        i32 = lambda a: np.ascontiguousarray(a, np.int32)  # noqa: E731
        f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
        by_splat = np.argsort(mem_splat, kind="stable")
        # Arrays of at least one row: a zero-length ndarray argument is refused.
        nonempty = lambda a: a if len(a) else np.zeros((1,) + a.shape[1:], a.dtype)  # noqa: E731
        self._load_memberships(count, nonempty(i32(mem_splat)), nonempty(i32(mem_cluster)), nonempty(f32(rest["weight"])),
                               nonempty(f32(rest["q"])), nonempty(f32(rest["mass_weight"])),
                               nonempty(i32(by_splat)))
        self._load_cluster_rest(i32(np.concatenate([[0], np.cumsum(np.bincount(mem_cluster, minlength=m.k))])),
                                i32(np.concatenate([[0], np.cumsum(np.bincount(mem_splat, minlength=m.n))])),
                                f32(rest["cm"]), f32(rest["aqq_inv"]), f32(rest["aqq9_inv"]), f32(rest["quad_mean"]),
                                f32(rest["lift_sum"]), f32(rest["proxy_radius"]))
        self.host_mem_splat, self.host_mem_cluster = mem_splat, mem_cluster
        self.cluster_mass = rest["mass"]
        self.host_mem_mass_weight = rest["mass_weight"]
        self._label_pieces()
        self.topology_dirty[None] = 0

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
