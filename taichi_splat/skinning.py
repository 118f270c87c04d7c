"""The deformed source mesh: every input-mesh vertex follows the splats around it.

Two ways, chosen by measurement (docs/meshes.md):

- "splats" (the default): each vertex is bound at rest to its `influences` (4)
  nearest splats i and drawn at x = sum_i w_i (x_i + R (x_rest - x0_i)), the
  splats' current positions plus its rest offsets from them turned by R, the
  blend sum_c w_c R_c of its 4 nearest clusters' rotations. It follows a dent
  or a bulge as the splats do (0.02-0.08 of a spacing rms from the deformed
  splat surface where cluster skinning is 0.07-0.6).
- "linear" / "rotation": linear blend skinning as NVIDIA FleX skins a render
  mesh to its shape-matching clusters (flexExtSoft.cpp, CreateSkinning;
  METHOD.md section 10): x = sum_c w_c (t_c + A_c (x_rest - c_c)) over the 4
  nearest cluster rest centres, t_c and c_c the cluster's current and rest
  centres of mass, A_c its least-squares linear map A_c = (A_pq + R_c M_c)
  (A_qq + M_c)^-1 (regularised by the splats' disk moments M_c, as the solver's
  goals are, so a flat cluster turns its normal direction rigidly) or its
  rotation R_c.

Weights are FleX's, 1 / ((d / s)^(2 falloff) + 1e-4) normalised, falloff 2, d in
units of the object's splat spacing s (free of the unit of length). The cluster
maps are fitted each frame to where the splats are (not to the goals they are
pulled to), so at rest the input mesh comes back and under a rigid motion the
moved mesh, exactly. Normals are recomputed from the deformed triangles.

Pieces: each triangle belongs to the piece of the splat nearest its centroid
at rest; a vertex used by triangles of several pieces is duplicated, one copy
per piece, each bound to its own piece's splats and clusters only. A piece is
the simulation's (clusters that share splats), split further where neighbour
splats have torn apart (a link stretched TEAR_STRETCH-fold: a cluster may still
hold splats on both sides of a tear). After a cut or a tear the binding is
rebuilt, so no triangle spans two pieces.
"""
import dataclasses

import numpy as np
import taichi as ti
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import InputError
from .model import cluster_rest_data, mat3, vec3
from .solver import extract_rotation, quat_to_matrix

INFLUENCES = 4
FALLOFF = 2.0
MODES = ("splats", "linear", "rotation")
ROTATION_ITERATIONS = 20  # warm-started from the last frame's rotation (stops when converged)
LINKS = 8           # each splat is linked to its 8 nearest splats at rest
TEAR_STRETCH = 3.0  # a link stretched past this factor is torn: the mesh parts there
MIN_PIECE_SPLATS = 10  # a torn-off group of fewer splats (a stray splat, debris) holds no part of the mesh


@dataclasses.dataclass
class MeshPiece:
    """One piece of one object's skinned mesh, now."""
    object: int          # object index in the simulation
    name: str            # the object's name
    piece: int           # 0, 1, ... within the object (in the order of their first triangle)
    vertices: np.ndarray  # (V, 3) float64, world
    faces: np.ndarray    # (F, 3) int64, into vertices
    normals: np.ndarray  # (V, 3) unit vertex normals
    source_vertices: np.ndarray  # (V,) the input mesh's vertex each one copies
    source_faces: np.ndarray     # (F,) the input mesh's face each one is
    color: tuple | None = None   # the object's colour


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals, weighted by the faces' angles at the vertex (as trimesh
    computes a mesh's own vertex normals)."""
    tri = vertices[faces]
    face_n, valid = trimesh.triangles.normals(tri)
    full = np.zeros((len(faces), 3))
    full[valid] = face_n
    angles = np.nan_to_num(trimesh.triangles.angles(tri))
    return trimesh.geometry.weighted_vertex_normals(len(vertices), faces, full, angles)


@ti.data_oriented
class Skinning:
    """The simulation's source meshes, skinned to its clusters (objects without a
    mesh are skipped). `pieces()` gives the deformed meshes now."""

    def __init__(self, sim, *, mode: str = "linear", influences: int = INFLUENCES, falloff: float = FALLOFF):
        if mode not in MODES:
            raise InputError(f"skinning mode {mode!r}: allowed: {', '.join(MODES)}")
        if not 1 <= int(influences) <= 16:
            raise InputError(f"skinning influences {influences!r}: must be in [1, 16]")
        if not falloff > 0:
            raise InputError(f"skinning falloff {falloff!r}: must be > 0")
        self.sim, self.mode, self.influences, self.falloff = sim, mode, int(influences), float(falloff)
        m = sim.model
        self.objects = [o for o, b in enumerate(m.bodies) if getattr(b, "mesh", None) is not None]
        if not self.objects:
            raise InputError("skinning: no object has a source mesh (objects made from arrays have none)")
        self.meshes = {o: (np.asarray(m.bodies[o].mesh.vertices, np.float64),
                           np.asarray(m.bodies[o].mesh.faces, np.int64)) for o in self.objects}
        # Length scale of the weights: each object's splat spacing (else the mean radius).
        self.scale = np.array([b.splats.spacing or float(np.mean(b.splats.radii)) or 1.0 for b in m.bodies])
        k, cap = m.k, m.membership_capacity
        self.position, self.cluster_cm = sim.state.position, sim.state.cm
        self.splat_rest = m.rest_position
        self.mem_splat = ti.field(ti.i32, cap)
        self.mem_q = ti.Vector.field(3, ti.f32, cap)       # rest offset from the cluster's rest centre
        self.mem_wm = ti.field(ti.f32, cap)
        self.offset = ti.field(ti.i32, k + 1)
        self.rest_cm = ti.Vector.field(3, ti.f32, k)
        self.fit_inv = ti.Matrix.field(3, 3, ti.f32, k)    # (A_qq + M)^-1
        self.moment = ti.Matrix.field(3, 3, ti.f32, k)     # M: the members' disk moments
        self.quat = ti.Vector.field(4, ti.f32, k)
        self.centre = ti.Vector.field(3, ti.f32, k)        # t_c
        self.linear = ti.Matrix.field(3, 3, ti.f32, k)     # A_c
        self._key = None
        # Neighbour links between the splats of each object: a cluster may hold splats
        # on both sides of a tear (the simulation counts one piece), but a link
        # stretched TEAR_STRETCH-fold is torn, and the mesh parts along it.
        pairs = []
        for o in self.objects:
            ids = np.flatnonzero(m.host_object == o)
            nk = min(LINKS + 1, len(ids))
            _, near = cKDTree(m.host_rest_position[ids]).query(m.host_rest_position[ids], k=nk)
            near = near.reshape(len(ids), nk)
            found = np.stack([np.repeat(np.arange(len(ids)), nk - 1), near[:, 1:].reshape(-1)], 1)
            pairs.append(ids[np.unique(np.sort(found, axis=1), axis=0)])
        self.links = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
        self.link_rest = np.linalg.norm(m.host_rest_position[self.links[:, 0]] - m.host_rest_position[self.links[:, 1]],
                                        axis=1)
        self.link_alive = np.ones(len(self.links), bool)
        self._initial_memberships = sim.state.host_mem_splat.copy(), sim.state.host_mem_cluster.copy()
        self.quat.from_numpy(np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (k, 1)))
        self._rebind()

    # ------------------------------------------------------------------ binding
    def _topology_changed(self) -> bool:
        return self._key is not self.sim.state.host_mem_splat

    def _rebind(self) -> None:
        """Memberships' rest data for the fit, pieces of the triangles, vertex copies
        and their cluster weights (host, float64; after set-up, a cut, a tear, a reset)."""
        sim, m = self.sim, self.sim.model
        st = sim.state
        mem_splat, mem_cluster = st.host_mem_splat, st.host_mem_cluster  # sorted by cluster
        k = m.k
        rest = cluster_rest_data(m.host_rest_position, m.host_mass, m.host_moment, mem_splat, mem_cluster, k,
                                 moments_on=np.ones(k, bool), centred=np.ones(k, bool))
        cap = m.membership_capacity
        pad = lambda a, shape=(): np.concatenate([a, np.zeros((cap - len(a),) + shape, a.dtype)])  # noqa: E731
        self._load_memberships(pad(mem_splat.astype(np.int32)), pad(rest["q"].astype(np.float32), (3,)),
                               pad(rest["mass_weight"].astype(np.float32)),
                               np.concatenate([[0], np.cumsum(np.bincount(mem_cluster, minlength=k))]).astype(np.int32),
                               rest["cm"].astype(np.float32), rest["aqq_inv"].astype(np.float32),
                               rest["moment"].astype(np.float32))
        live_cluster = rest["mass"] > 0
        has_cluster = np.bincount(mem_splat, minlength=m.n) > 0
        cluster_label = st.host_cluster_piece
        if self._key is not None and self._key is not mem_splat and all(
                np.array_equal(a, b) for a, b in zip((mem_splat, mem_cluster), self._initial_memberships)):
            self.link_alive[:] = True  # memberships uploaded intact again (a reset): nothing is torn
        # A splat's mesh piece: its simulation piece, split along torn links.
        alive = self.links[self.link_alive]
        graph = coo_matrix((np.ones(len(alive)), (alive[:, 0], alive[:, 1])), shape=(m.n, m.n))
        _, component = connected_components(graph, directed=False)
        _, splat_label = np.unique(st.host_splat_piece.astype(np.int64) * (m.n + 1) + component, return_inverse=True)
        sim_label = st.host_splat_piece
        sizes = np.bincount(splat_label[has_cluster], minlength=int(splat_label.max()) + 1)
        # Clusters across a tear (members in two mesh pieces) turn nothing: their fit is not a motion.
        counted = sizes[splat_label[mem_splat]] >= MIN_PIECE_SPLATS
        pairs = np.unique(np.stack([mem_cluster[counted], splat_label[mem_splat[counted]]], 1), axis=0)
        whole = np.bincount(pairs[:, 0], minlength=k) == 1
        cluster_mesh_piece = np.full(k, -1, np.int64)  # a whole cluster's mesh piece (-1: none, or several)
        single = whole[pairs[:, 0]]
        cluster_mesh_piece[pairs[single, 0]] = pairs[single, 1]
        pieces, copy_rest, copy_index, copy_weight, copy_splat, copy_splat_weight = [], [], [], [], [], []
        start = 0
        for o in self.objects:
            verts, faces = self.meshes[o]
            splats = np.flatnonzero((m.host_object == o) & has_cluster)
            big = splats[sizes[splat_label[splats]] >= MIN_PIECE_SPLATS]
            splats = big if len(big) else splats
            clusters = np.flatnonzero((m.host_cluster_object == o) & live_cluster)
            if not len(splats) or not len(clusters):
                continue  # nothing holds this object any more
            centroid = verts[faces].mean(axis=1)
            _, near = cKDTree(m.host_rest_position[splats]).query(centroid)
            face_label = splat_label[splats[near]]
            labels, first = np.unique(face_label, return_index=True)
            for p, label in enumerate(labels[np.argsort(first)]):
                fsel = np.flatnonzero(face_label == label)
                used, local = np.unique(faces[fsel], return_inverse=True)
                mine = splats[splat_label[splats] == label]
                own = clusters[cluster_label[clusters] == sim_label[mine[0]]]
                if (cluster_mesh_piece[own] == label).any():  # the piece's own whole clusters (not
                    own = own[cluster_mesh_piece[own] == label]  # those across the tear, nor the other side's)
                elif whole[own].any():
                    own = own[whole[own]]
                if not len(own):  # the piece's splats lost their clusters: hold it by the object's
                    own = clusters
                full_idx, full_w = self._bind(verts[used], rest["cm"][own], own, self.scale[o])
                if self.mode == "splats":
                    s_idx, s_w = self._bind(verts[used], m.host_rest_position[mine], mine, self.scale[o])
                    copy_splat.append(s_idx)
                    copy_splat_weight.append(s_w)
                copy_rest.append(verts[used])
                copy_index.append(full_idx)
                copy_weight.append(full_w)
                pieces.append((o, p, start, len(used), local.reshape(-1, 3), used, fsel))
                start += len(used)
        self.layout = pieces
        n_copies = max(start, 1)  # (arrays of at least one row: a zero-length ndarray argument is refused)
        cat = lambda parts, shape, dtype: (np.concatenate(parts).astype(dtype) if parts  # noqa: E731
                                           else np.zeros((1,) + shape, dtype))
        self.n_copies = start
        self.copy_rest = cat(copy_rest, (3,), np.float32)
        self.copy_index = cat(copy_index, (self.influences,), np.int32)
        self.copy_weight = cat(copy_weight, (self.influences,), np.float32)
        self.copy_splat = cat(copy_splat, (self.influences,), np.int32)
        self.copy_splat_weight = cat(copy_splat_weight, (self.influences,), np.float32)
        self.skinned = np.zeros((n_copies, 3), np.float32)
        self._key = st.host_mem_splat

    def _bind(self, points, centres, ids, scale):
        """The `influences` nearest of `centres` to every point and their weights
        1 / ((d / scale)^(2 falloff) + 1e-4), normalised (unused slots: weight 0)."""
        nk = min(self.influences, len(ids))
        dist, idx = cKDTree(centres).query(points, k=nk)
        dist, idx = dist.reshape(len(points), nk), idx.reshape(len(points), nk)
        w = 1.0 / ((dist / scale) ** (2.0 * self.falloff) + 1e-4)
        w /= w.sum(axis=1, keepdims=True)
        full_idx = np.zeros((len(points), self.influences), np.int64)
        full_w = np.zeros((len(points), self.influences))
        full_idx[:, :nk], full_w[:, :nk] = ids[idx], w
        return full_idx, full_w

    @ti.kernel
    def _load_memberships(self, splat: ti.types.ndarray(dtype=ti.i32, ndim=1), q: ti.types.ndarray(dtype=vec3, ndim=1),
                          wm: ti.types.ndarray(dtype=ti.f32, ndim=1), offset: ti.types.ndarray(dtype=ti.i32, ndim=1),
                          rest_cm: ti.types.ndarray(dtype=vec3, ndim=1), fit_inv: ti.types.ndarray(dtype=mat3, ndim=1),
                          moment: ti.types.ndarray(dtype=mat3, ndim=1)):
        for j in range(self.mem_splat.shape[0]):
            self.mem_splat[j], self.mem_q[j], self.mem_wm[j] = splat[j], q[j], wm[j]
        for c in range(self.rest_cm.shape[0]):
            self.rest_cm[c], self.fit_inv[c], self.moment[c] = rest_cm[c], fit_inv[c], moment[c]
        for c in range(self.offset.shape[0]):
            self.offset[c] = offset[c]

    # ------------------------------------------------------------------ per frame
    @ti.kernel
    def fit_clusters(self, linear: ti.i32):
        """t_c, and A_c (rotation, or the moment-regularised least-squares linear map)
        of every cluster from its members' current positions."""
        for c in range(self.rest_cm.shape[0]):
            start, end = self.offset[c], self.offset[c + 1]
            msum = 0.0
            xsum = ti.Vector([0.0, 0.0, 0.0])
            ref = self.cluster_cm[c]  # the solver's centre: offsets from it are small
            for j in range(start, end):
                msum += self.mem_wm[j]
                xsum += self.mem_wm[j] * (self.position[self.mem_splat[j]] - ref)
            if msum > 0:
                cm = ref + xsum / msum
                apq = mat3(0.0)
                for j in range(start, end):
                    y = self.position[self.mem_splat[j]] - cm
                    apq += self.mem_wm[j] * y.outer_product(self.mem_q[j])
                moment = self.moment[c]
                qr = extract_rotation(apq, self.quat[c], ROTATION_ITERATIONS, moment.trace())
                rot = quat_to_matrix(qr)
                a = rot
                if linear:
                    a = (apq + rot @ moment) @ self.fit_inv[c]
                self.quat[c] = qr
                self.centre[c] = cm
                self.linear[c] = a

    @ti.kernel
    def skin_vertices(self, count: ti.i32, rest: ti.types.ndarray(dtype=vec3, ndim=1),
                      index: ti.types.ndarray(ndim=2), weight: ti.types.ndarray(ndim=2),
                      out: ti.types.ndarray(dtype=vec3, ndim=1)):
        """x = sum_c w_c (t_c + A_c (x_rest - c_c)) for every vertex copy."""
        for v in range(count):
            x = ti.Vector([0.0, 0.0, 0.0])
            for r in range(index.shape[1]):
                c = index[v, r]
                x += weight[v, r] * (self.centre[c] + self.linear[c] @ (rest[v] - self.rest_cm[c]))
            out[v] = x

    @ti.kernel
    def follow_splats(self, count: ti.i32, rest: ti.types.ndarray(dtype=vec3, ndim=1),
                      index: ti.types.ndarray(ndim=2), weight: ti.types.ndarray(ndim=2),
                      splat: ti.types.ndarray(ndim=2), splat_weight: ti.types.ndarray(ndim=2),
                      out: ti.types.ndarray(dtype=vec3, ndim=1)):
        """x = sum_i w_i (x_i + A (x_rest - x0_i)) over the vertex's nearest splats i,
        A = sum_c w_c A_c the blend of its clusters' maps."""
        for v in range(count):
            a = mat3(0.0)
            for r in range(index.shape[1]):
                a += weight[v, r] * self.linear[index[v, r]]
            x = ti.Vector([0.0, 0.0, 0.0])
            for r in range(splat.shape[1]):
                i = splat[v, r]
                x += splat_weight[v, r] * (self.position[i] + a @ (rest[v] - self.splat_rest[i]))
            out[v] = x

    def update(self) -> np.ndarray:
        """Skin every vertex copy to the current state; their positions (float64)."""
        if len(self.links):
            x = self.position.to_numpy()
            stretch = np.linalg.norm(x[self.links[:, 0]] - x[self.links[:, 1]], axis=1) > TEAR_STRETCH * self.link_rest
            torn = stretch & self.link_alive
        if self._topology_changed() or (len(self.links) and torn.any()):
            if len(self.links):
                self.link_alive &= ~torn
            self._rebind()
        # "splats": the offsets from the splats are short, so their clusters' rotations
        # turn them (a torn cluster's linear map would stretch them across the tear).
        self.fit_clusters(int(self.mode == "linear"))
        if self.mode == "splats":
            if self.n_copies:
                self.follow_splats(self.n_copies, self.copy_rest, self.copy_index, self.copy_weight,
                                   self.copy_splat, self.copy_splat_weight, self.skinned)
        else:
            if self.n_copies:
                self.skin_vertices(self.n_copies, self.copy_rest, self.copy_index, self.copy_weight, self.skinned)
        return self.skinned[: self.n_copies].astype(np.float64)

    def pieces(self) -> list[MeshPiece]:
        """The skinned meshes now: one per object and piece."""
        x = self.update()
        bodies = self.sim.model.bodies
        out = []
        for o, p, start, count, faces, used, fsel in self.layout:
            verts = x[start:start + count]
            out.append(MeshPiece(o, bodies[o].name, p, verts, faces, vertex_normals(verts, faces), used, fsel,
                                 tuple(bodies[o].color)))
        return out


def distance_to_splats(points: np.ndarray, positions: np.ndarray, axis_u: np.ndarray, axis_v: np.ndarray,
                       normals: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """Distance of every point to the nearest of the splat disks (ellipses of
    semi-axes axis_u, axis_v at positions): along the normal inside a disk, to its
    rim outside (the rim distance measured along the ellipse's radial scale)."""
    k = min(neighbours, len(positions))
    _, idx = cKDTree(positions).query(points, k=k)
    idx = idx.reshape(len(points), k)
    d = points[:, None, :] - positions[idx]
    u, v = axis_u[idx], axis_v[idx]
    n = np.cross(u, v)  # the disk's plane (`normals`, for shading, may lean off it)
    n = n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-30)
    h = np.einsum("pkd,pkd->pk", d, n)
    a = np.einsum("pkd,pkd->pk", d, u) / np.maximum(np.einsum("pkd,pkd->pk", u, u), 1e-30)
    b = np.einsum("pkd,pkd->pk", d, v) / np.maximum(np.einsum("pkd,pkd->pk", v, v), 1e-30)
    rho = np.sqrt(a * a + b * b)
    radius = 0.5 * (np.linalg.norm(u, axis=2) + np.linalg.norm(v, axis=2))
    outside = np.maximum(rho - 1.0, 0.0) * radius
    return np.sqrt(h * h + outside * outside).min(axis=1)


def splat_surface_distance(sim, pieces: list[MeshPiece]) -> np.ndarray:
    """Distance of every skinned vertex to its own object's deformed splats, in
    units of the object's splat spacing."""
    m = sim.model
    frames = sim.frames()
    x = sim.state.position.to_numpy().astype(np.float64)
    out = []
    for pc in pieces:
        sel = m.host_object == pc.object
        d = distance_to_splats(pc.vertices, x[sel], frames["axis_u"][sel], frames["axis_v"][sel],
                               frames["normal"][sel])
        spacing = m.bodies[pc.object].splats.spacing or float(np.mean(m.host_radius[sel]))
        out.append(d / spacing)
    return np.concatenate(out) if out else np.zeros(0)
