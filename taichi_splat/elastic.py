"""Elasticity of physical materials: projective dynamics over clusters of surface
and interior samples (METHOD.md section 4, "Held and long objects; physical units").

An object with a physical material (Material.youngs_modulus > 0) is a solid: its
surface splats and its interior samples (geometry.interior_samples, never drawn)
form K-means clusters of their own (3-D blobs through the volume, overlapping).
Cluster c stores the co-rotational energy

    E_c = k_c / 2 sum_i a_ic |x_i - t_c - G_c q_ic|^2,   a_ic = m_i / (clusters of i),

G_c = (1 - b) R_c + b T_c its goal map (R_c the rotation of its fit F_c, T_c =
F_c / cbrt(det F_c) the volume-keeping stretch), k_c = k' V_c / (sum a |q|^2 / 6),
V_c the cluster's volume share. With k' = E / 2 and b = 0 (cluster_energy_weights)
an isotropic cluster under an affine F stores (E / 2) |F - R|^2 per unit volume:
uniaxial and bending stiffness E, no lateral contraction (nu is not modelled).

Per substep, implicit Euler: minimise sum_i m_i / (2 h^2) |x_i - y_i|^2 + sum_c E_c
(y the inertial prediction) by local steps (every G_c from the current iterate)
and global steps, solved exactly: with the cluster centres t_c as unknowns too, the
samples' equations are diagonal; eliminating them leaves one K x K system per
object, S tau = r, S constant (masses, weights, h and which samples are held),
inverted once on the host (float64) and applied as a dense product. Unknowns are
offsets from the prediction (x = y + e, t = mean y + tau), small numbers, so the
float32 product keeps its precision. Held samples (pins, grabbers) are known.
"""
import numpy as np
import taichi as ti
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from .clustering import cluster_splats
from .errors import InputError
from .field_io import load_fields
from .geometry import elastic_cluster_count
from .model import _field_bytes, group_sums, stable_inverse
from .elastic_step import ElasticStep

ELASTIC_ITERATIONS = 2  # local/global iterations per substep
OVERLAP = 0.5           # of the elastic clusters (clustering.overlapping_memberships)
MAX_CLUSTERS_PER_OBJECT = 4000  # the dense inverse is K^2 floats per object
# Substeps for stiff objects (substeps_for). The local/global iteration leaves a share
# rho of the elastic correction of the slow (bending, rotation-led) modes each
# substep, so with few iterations a stiff object vibrates too slowly while its sag
# stays right: with kappa = rho / (1 - rho), ELASTIC_ITERATIONS = 2 applies
# 1 - rho^2 of its stiffness. Measured on bench.beam (first frequency against the
# formula, 4k splats): the 1.2 m beam 0.52x / 0.78x / 0.91x at 4 / 8 / 16 substeps
# (kappa 5.9 / 1.7 / 0.7: it scales as h^2), the 2.4 m beam, 16x stiffer, 0.27x at 4
# (kappa 27): kappa = KAPPA_FIT (c h / L)^2, c = sqrt(E / rho), L the object's longest
# extent (12 fits both within 10 %). Substeps are raised until kappa <= KAPPA.
KAPPA_FIT = 12.0
KAPPA = 0.5
MAX_SUBSTEPS = 64


def cluster_energy_weights(youngs_modulus: float, poisson_ratio: float) -> tuple[float, float]:
    """(k', b): the energy's stiffness per unit volume and the volume share of the goal.
    k' = E / 2 and b = 0: the co-rotational energy (E / 2) |F - R|^2, whose uniaxial and
    bending stiffness is E with no lateral contraction (nu_eff = 0; the shear modulus is
    E / 2, 1 + nu times the real one). The volume share b with k' = 3 K / 2 would give
    both moduli under affine strain, but the same weight then acts on every cluster's
    non-affine part: a beam with nu = 0.3 came out twice as stiff (README)."""
    return 0.5 * float(youngs_modulus), 0.0


def _object_clusters(body, o: int, seed: int):
    """A physical object's interior samples and its elastic clusters over surface + interior samples."""
    x_in = body.splats.interior if body.splats.interior is not None else np.zeros((0, 3), np.float32)
    x_surface = body.splats.positions.astype(np.float64)
    x = np.concatenate([x_surface, x_in.astype(np.float64)])
    parts = None
    if body.splats.components is not None:  # an interior sample belongs to its nearest splat's part
        near = cKDTree(x_surface).query(x_in, k=1)[1] if len(x_in) else np.zeros(0, np.int64)
        parts = np.concatenate([body.splats.components, body.splats.components[near]])
    k = elastic_cluster_count(len(x), body.splats.depth, body.splats.volume, body.clustering.k)
    if k > MAX_CLUSTERS_PER_OBJECT:
        raise InputError(f"objects[{o}]: {k} elastic clusters, above {MAX_CLUSTERS_PER_OBJECT} "
                         "(the dense inverse holds K^2 numbers): raise splats_per_cluster")
    return x_in, cluster_splats(x.astype(np.float32), k, overlap=OVERLAP, seed=seed, components=parts)


@ti.data_oriented
class Elastic(ElasticStep):
    """The samples, clusters and kernels of every physical object of a model.

    Samples 0..n_surface-1 are surface splats (`sample_splat`: their splat in the
    model), the rest interior samples, whose positions and velocities live here."""

    def __init__(self, model, state, env, bodies, *, seed: int = 0):
        self.model, self.state, self.env = model, state, env
        # The global step in float64 where the backend has it (CPU, CUDA): a stiff
        # object's K x K system is ill-conditioned (stiff clusters, soft bending), and
        # its float32 rounding shook a beam 16x stiffer than bench.beam's by 1e-3 m.
        self.real = ti.f64 if ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64, ti.cuda) else ti.f32
        self.solver = None  # set by the Solver: its splat_turn turns grabbed offsets
        self.objects = [o for o, b in enumerate(bodies) if b.material.physical()]
        self.active = bool(self.objects)
        self._build_host(bodies, seed)
        self._allocate()
        self._upload()
        self._factored_for = None

    # ------------------------------------------------------------------ host set-up (float64)
    def _build_host(self, bodies, seed):
        """Samples, clusters and memberships of every physical object (float64)."""
        model = self.model
        surface_ids, inner, inner_mass, inner_pinned, inner_object = [], [], [], [], []
        clusters = []  # per object: (members in object sample numbering, cluster of each, n surface)
        cluster_object, stiffness, share, density = [], [], [], []
        for o in self.objects:
            b = bodies[o]
            mat = b.material
            s0, ns = int(model.splat_start[o]), len(b.splats)
            x_in, cl = _object_clusters(b, o, seed)
            clusters.append((cl.members.astype(np.int64), np.repeat(np.arange(cl.k), np.diff(cl.offsets)), ns))
            surface_ids.append(np.arange(s0, s0 + ns))
            inner.append(x_in.astype(np.float64))
            inner_mass.append(np.full(len(x_in), b.interior_mass))
            inner_pinned.append(np.zeros(len(x_in), bool) if b.interior_pinned is None
                                else np.asarray(b.interior_pinned, bool))
            inner_object.append(np.full(len(x_in), o))
            kp, bv = cluster_energy_weights(mat.youngs_modulus, mat.poisson_ratio)
            cluster_object += [o] * cl.k
            stiffness += [kp] * cl.k
            share += [bv] * cl.k
            density += [mat.density] * cl.k
        cat = lambda parts, empty: np.concatenate(parts) if parts else empty  # noqa: E731
        splats = cat(surface_ids, np.zeros(0, np.int64))
        self.n_surface = len(splats)
        self.host_interior_rest = cat(inner, np.zeros((0, 3)))
        self.n_interior = len(self.host_interior_rest)
        self.n_samples = self.n_surface + self.n_interior
        # Sample numbering: the surface samples of all objects, then their interior samples.
        mem_sample, mem_cluster = [], []
        surface_before, inner_before, k_before = 0, self.n_surface, 0
        for (members, cluster, ns), x_in in zip(clusters, inner):
            mem_sample.append(np.where(members < ns, surface_before + members, inner_before + members - ns))
            mem_cluster.append(cluster + k_before)
            surface_before += ns
            inner_before += len(x_in)
            k_before += int(cluster.max()) + 1 if len(cluster) else 0
        self.k = k_before
        self.host_sample_splat = np.concatenate([splats, np.full(self.n_interior, -1)]).astype(np.int64)
        self.host_sample_object = np.concatenate([model.host_object[splats], cat(inner_object, np.zeros(0))]
                                                 ).astype(np.int64)
        self.host_sample_mass = np.concatenate([model.host_mass[splats], cat(inner_mass, np.zeros(0))])
        self.host_interior_pinned = cat(inner_pinned, np.zeros(0, bool))
        self.host_sample_rest = np.concatenate([model.host_rest_position[splats], self.host_interior_rest])
        self.host_mem_sample = cat(mem_sample, np.zeros(0, np.int64))
        self.host_mem_cluster = cat(mem_cluster, np.zeros(0, np.int64))
        self.host_cluster_object = np.asarray(cluster_object, np.int64)
        self.host_stiffness_per_volume = np.asarray(stiffness)
        self.host_share = np.asarray(share)
        self.host_density = np.asarray(density)
        self._rest_data()

    def _rest_data(self):
        """Cluster rest data of the current memberships (they change with cuts)."""
        n, k = self.n_samples, self.k
        ms, mc = self.host_mem_sample, self.host_mem_cluster
        count = np.bincount(ms, minlength=n).astype(np.float64)
        a = self.host_sample_mass[ms] / np.maximum(count[ms], 1.0)
        amass = np.bincount(mc, a, minlength=k)
        safe = np.maximum(amass, 1e-300)
        x0 = self.host_sample_rest
        cm = np.stack([np.bincount(mc, a * x0[ms, d], k) for d in range(3)], 1) / safe[:, None]
        q = x0[ms] - cm[mc]
        spread = np.bincount(mc, a * np.einsum("md,md->m", q, q), k)
        aqq = group_sums(mc, a[:, None, None] * q[:, :, None] * q[:, None, :], k)
        volume = amass / self.host_density
        self.host_k = np.where(spread > 0, self.host_stiffness_per_volume * volume / np.maximum(spread / 6.0, 1e-300), 0.0)
        self.host_a, self.host_amass, self.host_q, self.host_cm = a, amass, q, cm
        self.host_aqq_inv = stable_inverse(aqq)
        # Memberships in sample order too (the per-sample passes read them contiguously).
        self.host_sample_order = np.lexsort((mc, ms))
        self.host_sample_offset = np.concatenate([[0], np.cumsum(np.bincount(ms, minlength=n))])
        self.host_cluster_offset = np.concatenate([[0], np.cumsum(np.bincount(mc, minlength=k))])
        # Dense blocks: each object's clusters are consecutive.
        starts = np.searchsorted(self.host_cluster_object, self.objects)
        ends = np.searchsorted(self.host_cluster_object, self.objects, side="right")
        self.host_block = np.zeros((k, 2), np.int64)
        self.host_row_offset = np.zeros(k, np.int64)
        total = 0
        for s, e in zip(starts, ends):
            self.host_block[s:e] = (s, e)
            self.host_row_offset[s:e] = total + (np.arange(s, e) - s) * (e - s)
            total += (e - s) ** 2
        self.inverse_size = max(total, 1)

    # ------------------------------------------------------------------ fields
    def _allocate(self):
        n, k = max(self.n_samples, 1), max(self.k, 1)
        cap = max(len(self.host_mem_sample), 1)
        self.capacity = cap
        self.sample_splat = ti.field(ti.i32, n)
        self.sample_object = ti.field(ti.i32, n)
        self.sample_mass = ti.field(self.real, n)
        self.sample_anchor = ti.field(ti.i32, n)          # a surface splat near it (its piece damps it)
        self.interior_position = ti.Vector.field(3, self.real, n)
        self.interior_velocity = ti.Vector.field(3, self.real, n)
        self.interior_rest = ti.Vector.field(3, ti.f32, n)
        self.interior_pinned = ti.field(ti.i32, n)
        self.previous = ti.Vector.field(3, self.real, n)     # position before the substep
        self.predicted = ti.Vector.field(3, self.real, n)    # y = x + h v + h^2 g
        self.iterate = ti.Vector.field(3, self.real, n)
        self.target = ti.Vector.field(3, self.real, n)       # held samples: where they are held
        self.held = ti.field(ti.i32, n)
        self.inv_diagonal = ti.field(self.real, n)           # 1 / (m / h^2 + sum k a); 0 for held samples
        self.beta = ti.Vector.field(3, self.real, n)
        # Memberships by cluster, and by sample (sample_mem: their cluster-order index).
        self.mem_sample = ti.field(ti.i32, cap)
        self.mem_weight = ti.field(self.real, cap)           # a_ic
        self.mem_rest = ti.Vector.field(3, ti.f32, cap)   # q0
        self.cluster_offset = ti.field(ti.i32, k + 1)
        self.sample_offset = ti.field(ti.i32, n + 1)
        self.smem_cluster = ti.field(ti.i32, cap)
        self.smem_weight = ti.field(self.real, cap)
        self.smem_rest = ti.Vector.field(3, ti.f32, cap)
        # Clusters.
        self.cluster_object = ti.field(ti.i32, k)
        self.cluster_k = ti.field(self.real, k)
        self.cluster_mass = ti.field(self.real, k)
        self.cluster_share = ti.field(ti.f32, k)
        self.aqq_inv = ti.Matrix.field(3, 3, ti.f32, k)
        self.rotation = ti.Vector.field(4, ti.f32, k)
        self.plastic = ti.Matrix.field(3, 3, ti.f32, k)
        self.goal = ti.Matrix.field(3, 3, ti.f32, k)      # G_c S_p: acts on q0
        self.mean_predicted = ti.Vector.field(3, self.real, k)
        self.centre = ti.Vector.field(3, self.real, k)
        self.rhs = ti.Vector.field(3, self.real, k)
        self.tau = ti.Vector.field(3, self.real, k)
        self.block = ti.Vector.field(2, ti.i32, k)
        self.row_offset = ti.field(ti.i32, k)
        self.inverse = ti.field(self.real, self.inverse_size)

    def _upload(self):
        if not self.active:
            return
        n = self.n_samples
        rest = np.zeros((n, 3))
        rest[self.n_surface:] = self.host_interior_rest
        pinned = np.zeros(n, np.int32)
        pinned[self.n_surface:] = self.host_interior_pinned
        anchor = self.host_sample_splat.copy()
        if self.n_interior:
            surface = self.model.host_rest_position[self.host_sample_splat[:self.n_surface]]
            near = cKDTree(surface).query(self.host_interior_rest, k=1)[1]
            anchor[self.n_surface:] = self.host_sample_splat[near]
        load_fields([(self.sample_splat, self.host_sample_splat), (self.sample_object, self.host_sample_object),
                     (self.sample_mass, self.host_sample_mass), (self.interior_rest, rest),
                     (self.interior_pinned, pinned), (self.sample_anchor, anchor),
                     (self.cluster_object, self.host_cluster_object), (self.cluster_share, self.host_share),
                     (self.block, self.host_block), (self.row_offset, self.host_row_offset),
                     *self._membership_arrays()])
        self.reset()

    def upload_memberships(self):
        """Memberships and the cluster rest data of them (after cuts; _upload loads the first)."""
        load_fields(self._membership_arrays())
        self._factored_for = None

    def _membership_arrays(self) -> list:
        cap, m = self.capacity, len(self.host_mem_sample)
        pad = lambda a, shape=(): np.concatenate([np.asarray(a).reshape((m,) + shape),  # noqa: E731
                                                  np.zeros((cap - m,) + shape)])
        order = self.host_sample_order
        return [(self.mem_sample, pad(self.host_mem_sample)), (self.mem_weight, pad(self.host_a)),
                (self.mem_rest, pad(self.host_q, (3,))), (self.smem_cluster, pad(self.host_mem_cluster[order])),
                (self.smem_weight, pad(self.host_a[order])), (self.smem_rest, pad(self.host_q[order], (3,))),
                (self.cluster_offset, self.host_cluster_offset), (self.sample_offset, self.host_sample_offset),
                (self.cluster_k, self.host_k), (self.cluster_mass, self.host_amass), (self.aqq_inv, self.host_aqq_inv)]

    def reset(self):
        if not self.active:
            return
        self._reset_fields()
        self._factored_for = None

    def field_bytes(self) -> dict[str, int]:
        return _field_bytes(self) if self.active else {}

    # ------------------------------------------------------------------ the global matrix
    def factor(self, h: float) -> None:
        """S^-1 of every object for substeps of length h and the samples held now
        (pins, grabbers): rebuilt when either changes (a few ms for hundreds of clusters)."""
        key = (h, self.env.grab_version)
        if key == self._factored_for:
            return
        held = self._held_now()
        n, k = self.n_samples, self.k
        ms, mc, a = self.host_mem_sample, self.host_mem_cluster, self.host_a
        ka = self.host_k[mc] * a
        diag = self.host_sample_mass / h ** 2 + np.bincount(ms, ka, minlength=n)
        inv_d = np.where(held, 0.0, 1.0 / diag)
        inverse = np.zeros(self.inverse_size)
        b = csr_matrix((ka, (ms, mc)), shape=(n, k))
        schur = (b.T @ csr_matrix((inv_d, (np.arange(n), np.arange(n))), shape=(n, n)) @ b).toarray()
        for s, e in {tuple(v) for v in self.host_block}:
            block = np.diag(self.host_k[s:e] * self.host_amass[s:e]) - schur[s:e, s:e]
            # Clusters left without members (after cuts) get an identity row.
            empty = self.host_amass[s:e] <= 0
            block[empty, :] = 0.0
            block[:, empty] = 0.0
            block[empty, empty] = 1.0
            inv = np.linalg.inv(block)
            r0 = self.host_row_offset[s]
            inverse[r0:r0 + (e - s) ** 2] = inv.reshape(-1)
        load_fields([(self.inverse, inverse), (self.inv_diagonal, inv_d)])
        self._factored_for = key

    def _held_now(self) -> np.ndarray:
        held = np.zeros(self.n_samples, bool)
        splats = self.host_sample_splat[:self.n_surface]
        pinned = self.state.pinned.to_numpy().astype(bool)
        grabbed = self.env.grabbed.to_numpy().astype(bool)
        held[:self.n_surface] = pinned[splats] | grabbed[splats]
        held[self.n_surface:] = self.host_interior_pinned
        return held

    # ------------------------------------------------------------------ per substep
    def substep(self, h: float, gx: float, gy: float, gz: float, iterations: int) -> None:
        """Move every sample of the physical objects to the minimiser of the substep's
        energy (ELASTIC_ITERATIONS local/global iterations); the surface samples'
        results wait in `iterate` for the solver's per-splat pass (contact)."""
        self.factor(h)
        self.predict(h, gx, gy, gz)
        for it in range(ELASTIC_ITERATIONS):
            self.local_step(h, iterations, int(it == 0))
            self.sample_rhs()
            self.cluster_rhs()
            self.solve_centres()
            self.move_samples(int(it == ELASTIC_ITERATIONS - 1), h)

    # ------------------------------------------------------------------ stiffness and the substep
    def stiffness_kappa(self, h: float) -> float:
        """kappa at substeps of length h, the largest over the physical objects:
        KAPPA_FIT (c h / L)^2, c = sqrt(E / rho) the material's wave speed, L the
        object's longest extent (see KAPPA_FIT for where the law comes from)."""
        out = 0.0
        for o in self.objects:
            mat = self.model.bodies[o].material
            x = self.host_sample_rest[self.host_sample_object == o]
            extent = float(np.ptp(x, axis=0).max()) if len(x) else 0.0
            if extent > 0:
                out = max(out, KAPPA_FIT * mat.youngs_modulus / mat.density * (h / extent) ** 2)
        return out

    def substeps_for(self, dt: float, substeps: int) -> int:
        """The substeps per frame of length dt: at least `substeps`, raised until
        kappa <= KAPPA (kappa scales as h^2), at most MAX_SUBSTEPS."""
        kappa = self.stiffness_kappa(dt / substeps)
        needed = int(np.ceil(substeps * np.sqrt(kappa / KAPPA))) if kappa > KAPPA else substeps
        return int(min(needed, max(substeps, MAX_SUBSTEPS)))

    # ------------------------------------------------------------------ cuts
    def cut(self, side_of) -> int:
        """Remove the memberships a cut separates: `side_of(points)` gives the signed
        side (and 0 outside the cut's reach) of sample and cluster centre positions;
        a membership goes when its sample and its cluster centre lie on opposite sides."""
        if not self.active:
            return 0
        x = self.positions_now()
        centre = self.centre.to_numpy().astype(np.float64)
        ms, mc = self.host_mem_sample, self.host_mem_cluster
        cross = side_of(x[ms], centre[mc])
        if not cross.any():
            return 0
        keep = ~cross
        self.host_mem_sample, self.host_mem_cluster = ms[keep], mc[keep]
        self._rest_data()
        self.upload_memberships()
        return int(cross.sum())

    def interior_momentum(self) -> np.ndarray:
        if not self.n_interior:
            return np.zeros(3)
        v = self.interior_velocity.to_numpy()[self.n_surface:self.n_samples].astype(np.float64)
        return (self.host_sample_mass[self.n_surface:, None] * v).sum(0)

    def positions_now(self) -> np.ndarray:
        """Every sample's position (float64)."""
        x = self.interior_position.to_numpy().astype(np.float64)
        surface = self.state.position.to_numpy().astype(np.float64)
        x[:self.n_surface] = surface[self.host_sample_splat[:self.n_surface]]
        return x
