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
"""
import warnings

import numpy as np
import taichi as ti

from . import runtime
from .contact import HELD_BY_ATTACHMENT, Environment, cut_problem
from .errors import InputError
from .model import MODES, MOMENTS, Body, Model, _field_bytes, mat3, vec3, vec6
from .render.frames import fit_normal_gradients
from .state import State


ROTATION_ITERATIONS = 16       # at most, per cluster per substep, warm-started (stops when converged)
CONVERGE_ITERATIONS = 80       # at most, first substep after a reset or a state/topology change
ROTATION_TOLERANCE = 3.0e-7    # radians: an update below this ends the rotation extraction
SPLAT_ROTATION_ITERATIONS = 8  # per drawn splat frame, warm-started
SPLAT_ROTATION_TOLERANCE = 1.0e-4  # radians: a drawn frame's rotation (only drawn, never fed back)
MAX_VOLUME_SCALE = 1.5
FRAME_CREASE_COS = 0.77       # cos 40 deg: neighbours across a sharper crease do not shape a drawn frame
FRAME_REACH2 = 25.0            # a neighbour 5x farther than at rest is torn away: it shapes no drawn frame
SERIAL_PIECES = 32             # on the CPU, up to this many pieces are fitted in one thread (match_pieces)
CONTACT_WEIGHT = 200.0         # extra weight of a held splat in its piece's fit (match_piece)
CLUSTER_MOMENTS, SPLAT_MOMENTS = MOMENTS["cluster"], MOMENTS["splat"]  # Model.obj_moments values


mat36 = ti.types.matrix(3, 6, ti.f32)
mat6 = ti.types.matrix(6, 6, ti.f32)
# Sums of a piece's fit over a block of its splats (Solver.sum_piece_block): masses
# m and contact weights w; offsets y (position), v (velocity) and rest offsets q.
PieceSums = ti.types.struct(msum=ti.f32, wsum=ti.f32, ym=vec3, qm=vec3, yw=vec3, qw=vec3, vw=vec3, lw=vec3,
                            ayq=mat3, aqq=mat3, ayy=mat3)
# ... and, in quadratic mode, of its bending fit (weights f, lift s = quad(q / L)).
PieceBendSums = ti.types.struct(fw=ti.f32, fy=vec3, fq=vec3, fyq=mat3, fqq=mat3, ys=mat36, qs=mat36, ss=mat6,
                                fs=vec6, sw=vec6)
PIECE_SUM_NAMES, PIECE_BEND_SUM_NAMES = list(PieceSums.members), list(PieceBendSums.members)


# ---------------------------------------------------------------------- math helpers
@ti.func
def quat_to_matrix(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return mat3([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@ti.func
def quat_mul(a, b):
    return ti.Vector([a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                      a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                      a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                      a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]])


@ti.func
def extract_rotation(a, q, iterations, disk_trace):
    """Rotation of `a + R M` as a unit quaternion, refined from `q` (Mueller et al. 2016),
    R being the current iterate and M a symmetric disk-moment sum of trace `disk_trace`:
    R M adds no torque, only tr(M) to the denominator (METHOD.md section 4).

    Stops when the update is below ROTATION_TOLERANCE (radians) or after
    `iterations`. Always a proper rotation (det +1), finite for degenerate and
    inverted `a`."""
    return extract_rotation_within(a, q, iterations, disk_trace, ROTATION_TOLERANCE)


@ti.func
def extract_rotation_within(a, q, iterations, disk_trace, tolerance):
    """extract_rotation, stopping when the update is below `tolerance` radians.

    Each iteration turns R by omega. Mueller et al.'s step, omega = g / tr(R A^T)
    (g = sum of r_k x a_k over the columns), converges linearly, slowest about the
    axes along which a thin cluster is thin (it halves the error per iteration:
    7-10 iterations per substep, warm-started). Where the Hessian of tr(R^T A)
    in omega, H = tr(R A^T) I - sym(R A^T) (the disk-moment trace added to its
    diagonal as to Mueller's denominator), is positive definite, as it is near
    the solution, the Newton step H^-1 g is taken instead (at most 1 rad): it
    converges fast, and a step small enough that the error it leaves is below
    `tolerance` ends the extraction (warm-started at rest or in slow motion: one
    evaluation). Elsewhere (far from the solution, inverted or degenerate `a`)
    Mueller's step."""
    eye = ti.Matrix.identity(ti.f32, 3)
    for _ in range(iterations):
        r = quat_to_matrix(q)
        g = ti.Vector([0.0, 0.0, 0.0])
        for k in ti.static(range(3)):
            rk = ti.Vector([r[0, k], r[1, k], r[2, k]])
            ak = ti.Vector([a[0, k], a[1, k], a[2, k]])
            g += rk.cross(ak)
        b = r @ a.transpose()
        dots = b.trace() + disk_trace
        omega = g / (ti.abs(dots) + 1.0e-30)
        hess = dots * eye - 0.5 * (b + b.transpose())
        # Cofactors of the symmetric Hessian: its leading minors (positive definite
        # by Sylvester's test), its determinant and the Newton solve, in one.
        c00 = hess[1, 1] * hess[2, 2] - hess[1, 2] * hess[1, 2]
        c01 = hess[0, 2] * hess[1, 2] - hess[0, 1] * hess[2, 2]
        c02 = hess[0, 1] * hess[1, 2] - hess[0, 2] * hess[1, 1]
        c11 = hess[0, 0] * hess[2, 2] - hess[0, 2] * hess[0, 2]
        c12 = hess[0, 1] * hess[0, 2] - hess[0, 0] * hess[1, 2]
        c22 = hess[0, 0] * hess[1, 1] - hess[0, 1] * hess[0, 1]
        det = hess[0, 0] * c00 + hess[0, 1] * c01 + hess[0, 2] * c02
        newton = hess[0, 0] > 0 and c22 > 0 and det > 1.0e-9 * dots * dots * dots
        converged = False
        if newton:
            omega = ti.Vector([c00 * g[0] + c01 * g[1] + c02 * g[2],
                               c01 * g[0] + c11 * g[1] + c12 * g[2],
                               c02 * g[0] + c12 * g[1] + c22 * g[2]]) / det
            length = omega.norm()
            if length > 1.0:
                omega /= length
            # The error a Newton step leaves is about |omega|^3 (measured: at most
            # 0.25 |omega|^3 kappa), kappa = tr(RA^T) tr(H)^2 / (8 det H) bounding
            # tr(RA^T) / (2 lambda_min(H)): 1.7 for a round cluster, about 8 for a needle.
            trace_h = 3.0 * dots - b.trace()
            converged = length * length * length * dots * trace_h * trace_h < 8.0 * tolerance * det
        step2 = omega.norm_sqr()
        if step2 < tolerance * tolerance:
            break
        # Rotate by omega: (1, omega / 2) normalised turns by 2 atan(|omega| / 2), which
        # equals |omega| to second order and never overshoots; no sin/cos per iteration.
        dq = ti.Vector([1.0, 0.5 * omega[0], 0.5 * omega[1], 0.5 * omega[2]])
        q = quat_mul(dq, q)
        q /= q.norm() + 1.0e-30
        if converged:
            break  # no iteration is needed to find out
    return q


@ti.func
def quadratic_terms(q):
    return vec6([q[0] * q[0], q[1] * q[1], q[2] * q[2], q[0] * q[1], q[1] * q[2], q[2] * q[0]])


@ti.func
def quadratic_part_jacobian(goal, q):
    """d/dq of goal[:, 3:] @ quadratic_terms(q): its 6x3 Jacobian has 9 non-zeros,
    so three columns of three terms each."""
    out = mat3(0.0)
    for r in ti.static(range(3)):
        out[r, 0] = 2 * q[0] * goal[r, 3] + q[1] * goal[r, 6] + q[2] * goal[r, 8]
        out[r, 1] = 2 * q[1] * goal[r, 4] + q[0] * goal[r, 6] + q[2] * goal[r, 7]
        out[r, 2] = 2 * q[2] * goal[r, 5] + q[1] * goal[r, 7] + q[0] * goal[r, 8]
    return out


@ti.func
def matmul_3x9_9x9(a, b):
    """3x9 times 9x9 as loops, not unrolled (keeps compile time low)."""
    out = ti.Matrix.zero(ti.f32, 3, 9)
    for r in range(3):
        for k in range(9):
            acc = 0.0
            for j in range(9):
                acc += a[r, j] * b[j, k]
            out[r, k] = acc
    return out


@ti.func
def solve_right_spd9(b, a):
    """b a^-1 for a symmetric positive semi-definite 9x9 `a` (b: 3x9), by Cholesky
    with a ridge of 1e-4 of a's mean diagonal (directions a does not span, as
    the quadratic terms of a flat piece, get a zero column)."""
    ridge = 1.0e-4 * a.trace() / 9.0 + 1.0e-30
    low = ti.Matrix.zero(ti.f32, 9, 9)
    for j in range(9):
        diag = a[j, j] + ridge
        for k in range(j):
            diag -= low[j, k] * low[j, k]
        diag = ti.sqrt(ti.max(diag, ridge))
        low[j, j] = diag
        for i in range(j + 1, 9):
            t = a[i, j]
            for k in range(j):
                t -= low[i, k] * low[j, k]
            low[i, j] = t / diag
    out = ti.Matrix.zero(ti.f32, 3, 9)
    for r in range(3):
        y = ti.Vector.zero(ti.f32, 9)
        for i in range(9):
            t = b[r, i]
            for k in range(i):
                t -= low[i, k] * y[k]
            y[i] = t / low[i, i]
        for ii in range(9):
            i = 8 - ii
            t = y[i]
            for k in range(i + 1, 9):
                t -= low[k, i] * out[r, k]
            out[r, i] = t / low[i, i]
    return out


@ti.func
def plastic_flow(strain_s, sp, h, c_yield, c_creep, c_max):
    """Mueller 2005 sec. 4.4: S_p <- (I + h c_creep (S - I)) S_p past the yield, capped, det 1."""
    eye = ti.Matrix.identity(ti.f32, 3)
    strain = strain_s - eye
    if strain.norm() > c_yield:
        sp = (eye + h * c_creep * strain) @ sp
    flow = sp - eye
    flow_norm = flow.norm()
    if flow_norm > c_max:
        sp = eye + c_max * flow / flow_norm
    det_sp = sp.determinant()
    if det_sp > 1.0e-6:
        sp /= ti.pow(det_sp, 1.0 / 3.0)
    else:
        sp = eye
    return sp


@ti.func
def volume_scale(det):
    """1 / cbrt(det A), bounded: a thin cluster's ill-determined det must not blow A up."""
    return ti.min(ti.max(1.0 / ti.pow(det, 1.0 / 3.0), 1.0 / MAX_VOLUME_SCALE), MAX_VOLUME_SCALE)


@ti.func
def inverse_psd3(a):
    """Inverse of a symmetric positive semi-definite 3x3 matrix; identity times
    3 / trace where it is singular relative to its own size (a test free of units)."""
    tr = a.trace()
    out = ti.Matrix.identity(ti.f32, 3) * (3.0 / ti.max(tr, 1.0e-30))
    if a.determinant() > 1.0e-9 * (tr / 3.0) ** 3:
        out = a.inverse()
    return out


@ti.func
def safe_inverse3(a):
    out = mat3([[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    if ti.abs(a.determinant()) > 1.0e-12:
        out = a.inverse()
    return out


# ---------------------------------------------------------------------- solver
@ti.data_oriented
class Solver:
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

    def form_frames(self, iterations: int) -> None:
        """The splats' drawn frames from the last match. Two kernels: fused into
        one, the surface-following pass ran slower (2.7 ms instead of 1.4-1.8 at
        20k splats), though it reads only the splat's own frame."""
        self.form_splat_frames(iterations)
        self.follow_surface_frames()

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

    @ti.func
    def needs_local_goals(self, o):
        """Rigid objects move with their piece alone; their clusters only mark
        where fracture would tear and where cuts separate."""
        return self.model.obj_solid[o] < 1.0 or self.model.obj_fracture[o] > 0

    @ti.func
    def match_cluster(self, c, h, iterations):
        """With plastic state S_p the rest offsets are q = S_p q0. Since then
        A_pq = A_pq0 S_p^T and A_qq^-1 = S_p^-T A_qq0^-1 S_p^-1 (also for the
        quadratic basis, whose lift of S_p q0 is a linear map of the lift of q0),
        A = A0 S_p^-1 and A q = A0 q0: the sums run over the unchanging rest
        offsets q0, and S_p enters only through the rigid part R q = R S_p q0.
        The goal matrix stored acts on the uncentred rest lift [q0, quad(q0)];
        the centring of the quadratic terms is in the per-cluster goal offset.
        The disk moments enter as R_c M_c (cluster rotation, rest moment sum), or
        with Material.moments = "splat" as the sum of the members' own R_i J_i^0
        (cluster_goal).

        One pass: with y = x - ref (ref: last centre, so y is small) and d the
        new centre minus ref, sum w m (x - cm) q~^T = sum w m y q~^T - d (sum w m q~)^T,
        and sum w m q~ is rest data. The centring of the quadratic terms drops out
        of A_pq, since sum w m (x - cm) = 0.
        """
        o = self.model.cluster_object[c]
        start, end = self.state.cluster_offset[c], self.state.cluster_offset[c + 1]
        ref = self.state.cm[c]
        full = self.needs_local_goals(o)
        quadratic = self.model.obj_mode[o] == 2
        per_splat = 0
        if ti.static(self.model.splat_moments):
            per_splat = full and self.model.obj_moments[o] == SPLAT_MOMENTS
        msum = 0.0
        ysum = ti.Vector([0.0, 0.0, 0.0])
        apq9 = ti.Matrix.zero(ti.f32, 3, 9)
        splat_disks = mat3(0.0)  # moments = "splat": sum w_i R_i J_i^0 (each splat's own frame)
        for j in range(start, end):
            i = self.state.mem_splat[j]
            wm = self.state.mem_mass_weight[j]
            y = wm * (self.state.position[i] - ref)
            msum += wm
            ysum += y
            if full:
                q0 = self.state.mem_rest[j]
                for r in ti.static(range(3)):
                    for k in ti.static(range(3)):
                        apq9[r, k] += y[r] * q0[k]
                if quadratic:
                    quad = quadratic_terms(q0)
                    for r in ti.static(range(3)):
                        for k in ti.static(range(6)):
                            apq9[r, 3 + k] += y[r] * quad[k]
                if ti.static(self.model.splat_moments):
                    if per_splat:
                        splat_disks += self.state.mem_weight[j] * self.state.splat_moment[i]
        if msum > 0:
            d = ysum / msum
            self.state.cm[c] = ref + d
            self.state.cm_ref[c] = ref
            if full:
                self.cluster_goal(c, o, h, iterations, d, apq9, splat_disks)

    @ti.func
    def cluster_goal(self, c, o, h, iterations, d, apq9, splat_disks):
        """Rotation, goal matrix and plastic flow of cluster c from its A_pq sums.

        Disk moments (Material.moments): "cluster" adds R_c M_c, R_c the rotation
        being extracted (it adds no torque, only tr(M_c) to the extraction's
        denominator); "splat" adds `splat_disks`, the sum of every member's rest
        moment turned by its own frame, to A_pq before the rotation is extracted
        (the variant before commit 1e917bf; zero otherwise)."""
        mode = self.model.obj_mode[o]
        lift = self.state.rest_lift_sum[c]
        for r in ti.static(range(3)):
            for k in ti.static(range(3)):
                apq9[r, k] -= d[r] * lift[k]
        if mode == 2:  # the quadratic columns are used by the quadratic fit only
            for r in ti.static(range(3)):
                for k in ti.static(range(3, 9)):
                    apq9[r, k] -= d[r] * lift[k]
        moment = mat3(0.0)
        if self.model.obj_moments[o] == CLUSTER_MOMENTS:
            moment = self.state.rest_moment[c]
        apq0 = ti.Matrix([[apq9[r, k] for k in range(3)] for r in range(3)])
        if ti.static(self.model.splat_moments):
            apq0 += splat_disks
        sp = self.state.plastic[c]
        qr = extract_rotation(apq0 @ sp.transpose(), self.state.cluster_rotation[c], iterations,
                              (moment * sp).sum())  # tr(M S_p^T)
        rot = quat_to_matrix(qr)
        rot_sp = rot @ sp
        a_lin = mat3(0.0)
        scale = 1.0
        if mode != 0 or self.model.obj_plastic[o]:  # a rigid goal needs no linear fit
            disk_term = rot @ moment
            apq0 += disk_term
            if ti.static(self.model.splat_moments):
                disk_term += splat_disks
            for r in ti.static(range(3)):
                for k in ti.static(range(3)):
                    apq9[r, k] += disk_term[r, k]
            a_lin = apq0 @ self.state.aqq_inv[c]          # = A S_p (A maps q, A0 maps q0)
            det = a_lin.determinant()
            if self.model.obj_volume[o] and det > 1.0e-12:
                scale = volume_scale(det)
            a_lin *= scale
        beta = self.model.obj_beta[o]
        goal = ti.Matrix.zero(ti.f32, 3, 9)
        offset = d
        for r in ti.static(range(3)):
            for k in ti.static(range(3)):
                goal[r, k] = rot_sp[r, k]
        if mode == 1:
            for r in ti.static(range(3)):
                for k in ti.static(range(3)):
                    goal[r, k] = beta * a_lin[r, k] + (1 - beta) * rot_sp[r, k]
        elif mode == 2:
            a9 = matmul_3x9_9x9(apq9, self.state.aqq9_inv[c])
            # The whole quadratic map is scaled (by the linear fit's volume factor:
            # the quadratic fit's linear block is ill-determined on thin clusters);
            # scaling only its linear block would make the goals exert a torque.
            mean = self.state.quad_mean[c]
            for r in ti.static(range(3)):
                for k in ti.static(range(9)):
                    if ti.static(k < 3):
                        goal[r, k] = beta * scale * a9[r, k] + (1 - beta) * rot_sp[r, k]
                    else:
                        goal[r, k] = beta * scale * a9[r, k]
                        offset[r] -= goal[r, k] * mean[k - 3]  # centring, folded into the offset
        if self.model.obj_plastic[o]:
            self.state.plastic[c] = plastic_flow(rot.transpose() @ a_lin @ safe_inverse3(sp), sp, h,
                                                 self.model.obj_yield[o], self.model.obj_creep[o],
                                                 self.model.obj_max_plastic[o])
        self.state.goal_offset[c] = offset
        self.state.cluster_rotation[c] = qr
        self.state.goal_matrix[c] = goal

    @ti.func
    def sum_piece_block(self, b):
        """The sums of piece p's fit over one block of its splats (state.PIECE_BLOCK
        of them; match_piece adds the blocks up in order). Offsets are from ref
        (the piece's last centre) and vref (its last centre velocity), so the
        terms are small; a partial sum per block also keeps the float32 rounding
        of large pieces near that of one block, which keeps their centre and
        momentum exact. Weights: see match_piece."""
        p = self.state.block_piece[b]
        start, end = self.state.block_start[b], self.state.block_end[b]
        o = self.state.piece_object[p]
        ref = self.state.piece_cm[p]
        vref = self.state.piece_velocity[p]
        sums = PieceSums(msum=0.0, wsum=0.0, ym=vec3(0.0), qm=vec3(0.0), yw=vec3(0.0), qw=vec3(0.0),
                         vw=vec3(0.0), lw=vec3(0.0), ayq=mat3(0.0), aqq=mat3(0.0), ayy=mat3(0.0))
        for jj in range(start, end):
            i = self.state.piece_order[jj]
            m = self.model.mass[i]
            w = m * (1.0 + CONTACT_WEIGHT * ti.min(self.state.contact[i], 1))
            y = self.state.position[i] - ref
            v = self.state.velocity[i] - vref
            q = self.state.piece_rest[i]
            my, mq, wy = m * y, m * q, w * y
            sums.msum += m
            sums.wsum += w
            sums.ym += my
            sums.qm += mq
            sums.yw += wy
            sums.qw += w * q
            sums.vw += w * v
            sums.lw += wy.cross(v)   # sum w y x v
            sums.ayq += my.outer_product(q)
            sums.aqq += mq.outer_product(q)
            sums.ayy += wy.outer_product(y)
        self.piece_sums[b] = sums
        if self.model.obj_mode[o] == 2:  # a second loop, so that the linear modes' loop stays lean
            # Sums of the lift s = quad(q / L), L the piece's rms radius (dimensionless,
            # so that the 9x9 fit is as well conditioned in any unit). The bending fit
            # weighs splats held by a pin or a grabber (not those resting on an
            # obstacle) as the placement does, so that the bend meets the supports
            # instead of kinking next to them: weights f.
            inv_len = 1.0 / ti.max(self.state.piece_radius[p], 1.0e-30)
            bend = PieceBendSums(fw=0.0, fy=vec3(0.0), fq=vec3(0.0), fyq=mat3(0.0), fqq=mat3(0.0),
                                 ys=mat36(0.0), qs=mat36(0.0), ss=mat6(0.0), fs=vec6(0.0), sw=vec6(0.0))
            for jj in range(start, end):
                i = self.state.piece_order[jj]
                m = self.model.mass[i]
                held = self.state.contact[i]
                w = m * (1.0 + CONTACT_WEIGHT * ti.min(held, 1))
                f = m
                if held == HELD_BY_ATTACHMENT:
                    f = w
                y = self.state.position[i] - ref
                q = self.state.piece_rest[i]
                lift = quadratic_terms(q * inv_len)
                fl = f * lift
                bend.fw += f
                bend.fy += f * y
                bend.fq += f * q
                bend.fyq += (f * y).outer_product(q)
                bend.fqq += (f * q).outer_product(q)
                bend.ys += y.outer_product(fl)
                bend.qs += (q * inv_len).outer_product(fl)
                bend.ss += lift.outer_product(fl)
                bend.fs += fl
                bend.sw += w * lift
            self.piece_bend_sums[b] = bend

    @ti.func
    def match_piece(self, p, iterations):
        """Shape matching of piece p as one cluster of all its splats (the top of
        the hierarchy: it keeps the object a solid, whatever the number of
        clusters), and its rigid motion (centre velocity, angular velocity) for the
        damping, from the sums of its blocks (sum_piece_block), added in order.

        The goal's shape (rotation, linear map) is the mass-weighted fit; its
        placement (centre) and the rigid motion weigh a splat held by something
        immovable (the ground, an obstacle, a probe, a pin, a grabber: `contact`)
        CONTACT_WEIGHT times its mass, as PBD scales the mass of constrained
        particles: the goal then follows the supports instead of pulling them back
        in, so a resting object stands on them instead of sinking around a few
        contact splats, and the damping stills bouncing on them. Without contact
        the weights are the masses and the goals and the damping conserve linear
        and angular momentum."""
        first, last = self.state.piece_block_offset[p], self.state.piece_block_offset[p + 1]
        if last > first:
            o = self.state.piece_object[p]
            ref = self.state.piece_cm[p]
            vref = self.state.piece_velocity[p]
            quadratic = self.model.obj_mode[o] == 2
            inv_len = 1.0 / ti.max(self.state.piece_radius[p], 1.0e-30)
            total = self.piece_sums[first]
            bend = self.piece_bend_sums[first]
            for b in range(first + 1, last):
                part = self.piece_sums[b]
                for name in ti.static(PIECE_SUM_NAMES):
                    total[name] += part[name]
                if quadratic:
                    more = self.piece_bend_sums[b]
                    for name in ti.static(PIECE_BEND_SUM_NAMES):
                        bend[name] += more[name]
            msum, wsum, ym, qm, yw, qw = total.msum, total.wsum, total.ym, total.qm, total.yw, total.qw
            vw, lw, ayq, aqq, ayy = total.vw, total.lw, total.ayq, total.aqq, total.ayy
            dm, qbar_m = ym / msum, qm / msum
            d, qbar = yw / wsum, qw / wsum
            moment = self.state.piece_moment[p]
            apq = ayq - msum * dm.outer_product(qbar_m)
            qr = extract_rotation(apq, self.state.piece_rotation[p], iterations, moment.trace())
            rot = quat_to_matrix(qr)
            goal = rot
            goal_quad = ti.Matrix.zero(ti.f32, 3, 9)
            if self.model.obj_mode[o] != 0:
                a_lin = (apq + rot @ moment) @ inverse_psd3(aqq - msum * qbar_m.outer_product(qbar_m) + moment)
                det = a_lin.determinant()
                scale = 1.0
                if self.model.obj_volume[o] and det > 1.0e-12:
                    scale = volume_scale(det)
                a_lin *= scale
                beta = self.model.obj_beta[o]
                goal = beta * a_lin + (1 - beta) * rot
                if quadratic:
                    fw = bend.fw
                    fd, fqbar = bend.fy / fw, bend.fq / fw
                    goal, goal_quad = self.piece_quadratic_goal(
                        bend.fyq - fw * fd.outer_product(fqbar) + rot @ moment,
                        bend.fqq - fw * fqbar.outer_product(fqbar) + moment, bend.ys, bend.qs, bend.ss, bend.fs,
                        fw, fd, fqbar, inv_len, rot, beta, scale)
                    self.state.piece_quad_mean[p] = bend.sw / wsum
            self.state.piece_goal_quad[p] = goal_quad
            # Rigid motion (same weights): v_cm and omega = I^-1 L about the centre;
            # held splats dominate it, so the damping also stills bouncing on a support.
            spread = ayy - wsum * d.outer_product(d)
            inertia = spread.trace() * ti.Matrix.identity(ti.f32, 3) - spread
            ang = lw - d.cross(vw)
            omega = ti.Vector([0.0, 0.0, 0.0])
            if ti.abs(inertia.determinant()) > 1.0e-20 * ti.pow(inertia.trace(), 3.0):
                omega = inertia.inverse() @ ang
            self.state.piece_cm[p] = ref + d
            self.state.piece_ref[p] = ref
            self.state.piece_shift[p] = d
            self.state.piece_qbar[p] = qbar
            self.state.piece_rotation[p] = qr
            self.state.piece_goal[p] = goal
            self.state.piece_velocity[p] = vref + vw / wsum
            self.state.piece_vref[p] = vref
            self.state.piece_vshift[p] = vw / wsum
            self.state.piece_omega[p] = omega

    @ti.func
    def piece_quadratic_goal(self, apq_lin, aqq_lin, ys, qs, ss, sm, msum, dm, qbar_m, inv_len, rot, beta, scale):
        """Quadratic mode at the top level: the piece's goal bends as its clusters'
        do (a linear fit of the whole piece only shears it, and a pinned or grabbed
        object kinks at its supports). The fit maps the centred lift
        [q / L, s - mean(s)] (s = quad(q / L)) by A_pq9 A_qq9^-1, the disk moments
        in its linear block; as for the clusters the whole map is scaled by the
        linear fit's volume factor and blended with the rotation by beta.
        Returns the linear goal (acting on q) and the quadratic one (columns 3..8,
        acting on s minus the stored placement mean)."""
        mean_s = sm / msum
        mean_q = qbar_m * inv_len
        apq9 = ti.Matrix.zero(ti.f32, 3, 9)
        aqq9 = ti.Matrix.zero(ti.f32, 9, 9)
        quad_y = ys - msum * dm.outer_product(mean_s)
        quad_q = qs - msum * mean_q.outer_product(mean_s)
        quad_quad = ss - msum * mean_s.outer_product(mean_s)
        for r in ti.static(range(3)):
            for k in ti.static(range(3)):
                apq9[r, k] = apq_lin[r, k] * inv_len
                aqq9[r, k] = aqq_lin[r, k] * inv_len * inv_len
            for k in ti.static(range(6)):
                apq9[r, 3 + k] = quad_y[r, k]
                aqq9[r, 3 + k] = quad_q[r, k]
                aqq9[3 + k, r] = quad_q[r, k]
        for r in ti.static(range(6)):
            for k in ti.static(range(6)):
                aqq9[3 + r, 3 + k] = quad_quad[r, k]
        a9 = solve_right_spd9(apq9, aqq9)
        goal = mat3(0.0)
        goal_quad = ti.Matrix.zero(ti.f32, 3, 9)
        for r in ti.static(range(3)):
            for k in ti.static(range(3)):
                goal[r, k] = beta * scale * a9[r, k] * inv_len + (1 - beta) * rot[r, k]
            for k in ti.static(range(3, 9)):
                goal_quad[r, k] = beta * scale * a9[r, k]
        return goal, goal_quad

    @ti.func
    def integrate_splat(self, i, h, gravity, fracture_on):
        """Splat i: its goal blended over the two levels (the mean of its clusters'
        goals, and its piece's), fracture test, damping, integration, contact
        (contact.py), plastic flow of its piece rest offset. Its drawn frame is
        formed apart, when it is read (form_splat_frames); with moments = "splat"
        its rotation here, every substep."""
        o = self.model.object_id[i]
        if self.splat_sample[i] >= 0:
            self.integrate_elastic_splat(i, o, h)
        else:
            self.integrate_goal_splat(i, o, h, gravity, fracture_on)

    @ti.func
    def integrate_elastic_splat(self, i, o, h):
        """A splat of a physical object: the elastic solve's position (its damping,
        drag and gravity included), then contact."""
        x = self.state.position[i]
        free = ti.cast(self.elastic.iterate[self.splat_sample[i]], ti.f32)
        v = (free - x) / h
        turn = ti.Matrix.identity(ti.f32, 3)
        if self.env.grabbed[i]:
            turn = self.splat_turn(i, o)
        x_new, v_new, held = self.env.contact_splat(i, o, free, v, x, h, turn)
        self.state.contact[i] = held
        self.state.velocity[i] = v_new
        self.state.position[i] = x_new

    @ti.func
    def integrate_goal_splat(self, i, o, h, gravity, fracture_on):
        """A splat moved towards its goals (the alpha/beta/solid materials)."""
        x = self.state.position[i]
        gsum = ti.Vector([0.0, 0.0, 0.0])
        wsum = 0.0
        tear = fracture_on and self.model.obj_fracture[o] > 0
        quadratic = self.model.obj_mode[o] == 2
        solid = self.model.obj_solid[o]
        start, end = self.state.splat_mem_offset[i], self.state.splat_mem_offset[i + 1]
        if self.needs_local_goals(o):
            for jj in range(start, end):
                c = self.state.smem_cluster[jj]
                w = self.state.smem_weight[jj]
                q0 = self.state.smem_rest[jj]
                goal_m = self.state.goal_matrix[c]
                d = (self.state.cm_ref[c] - x) + self.state.goal_offset[c]
                for r in ti.static(range(3)):
                    for k in ti.static(range(3)):
                        d[r] += goal_m[r, k] * q0[k]
                if quadratic:
                    quad = quadratic_terms(q0)
                    for r in ti.static(range(3)):
                        for k in ti.static(range(6)):
                            d[r] += goal_m[r, 3 + k] * quad[k]
                if tear:
                    self.mem_goal[self.state.splat_mem[jj]] = x + d
                gsum += w * d
                wsum += w
        disp = ti.Vector([0.0, 0.0, 0.0])  # goal - x
        if wsum > 0:
            disp = gsum / wsum
        if tear:
            self.tear_worst_membership(i, start, end, x, self.model.obj_fracture[o])
        v = self.state.velocity[i]
        p = self.state.splat_piece[i]
        if p >= 0:
            # Offsets from the centre as (x - ref) - shift: small terms apart from
            # the rounded centre, so that the goals conserve momentum in float32.
            offset = (x - self.state.piece_ref[p]) - self.state.piece_shift[p]
            piece_goal = self.state.piece_goal[p]
            rest = self.state.piece_rest[i] - self.state.piece_qbar[p]
            piece_disp = piece_goal @ rest - offset
            if quadratic:  # the piece's goal bends too (piece_quadratic_goal)
                goal_quad = self.state.piece_goal_quad[p]
                inv_len = 1.0 / ti.max(self.state.piece_radius[p], 1.0e-30)
                lift = quadratic_terms(self.state.piece_rest[i] * inv_len) - self.state.piece_quad_mean[p]
                for r in ti.static(range(3)):
                    for k in ti.static(range(6)):
                        piece_disp[r] += goal_quad[r, 3 + k] * lift[k]
            if wsum > 0:
                disp = (1.0 - solid) * disp + solid * piece_disp
            else:
                disp = piece_disp
            # Damping of the motion relative to the piece's rigid motion: conserves
            # linear and angular momentum, leaves a spinning or falling body alone.
            spin = self.state.piece_omega[p].cross(offset)
            damp = self.model.obj_damp[o]
            if damp >= 1.0:  # rigid: the rigid motion itself
                v = self.state.piece_vref[p] + (self.state.piece_vshift[p] + spin)
            else:
                v += damp * ((self.state.piece_vref[p] - v) + self.state.piece_vshift[p] + spin)
            if self.state.piece_plastic[p]:
                self.piece_plastic_flow(i, p, o, offset, rest, h)
        v += self.model.obj_pull[o] * disp / h + h * gravity
        v *= 1.0 - self.model.obj_drag[o]
        free = x + h * v
        turn = ti.Matrix.identity(ti.f32, 3)
        if self.env.grabbed[i]:
            turn = self.splat_turn(i, o)
        x, v, held = self.env.contact_splat(i, o, free, v, x, h, turn)
        self.state.contact[i] = held
        self.state.velocity[i] = v
        self.state.position[i] = x
        if ti.static(self.model.splat_moments):
            if self.model.obj_moments[o] == SPLAT_MOMENTS and not self.model.obj_points[o]:
                frame, deformed = self.deformation_gradient(i, o)
                if deformed:
                    self.update_splat_rotation(i, frame, SPLAT_ROTATION_ITERATIONS)
                self.state.splat_moment[i] = quat_to_matrix(self.state.rotation[i]) @ self.model.moment[i]

    @ti.func
    def deformation_gradient(self, i, o):
        """F of splat i (object o) under the goals of the last match: the Jacobian
        of its goal, blended over the two levels as its goal is (integrate_splat),
        and whether any goal holds it (a cluster or a piece)."""
        fsum = mat3(0.0)
        wsum = 0.0
        quadratic = self.model.obj_mode[o] == 2
        if self.needs_local_goals(o):
            for jj in range(self.state.splat_mem_offset[i], self.state.splat_mem_offset[i + 1]):
                c = self.state.smem_cluster[jj]
                w = self.state.smem_weight[jj]
                goal_m = self.state.goal_matrix[c]
                jac = ti.Matrix([[goal_m[r, k] for k in range(3)] for r in range(3)])
                if quadratic:
                    jac += quadratic_part_jacobian(goal_m, self.state.smem_rest[jj])
                fsum += w * jac
                wsum += w
        frame = mat3(0.0)
        if wsum > 0:
            frame = fsum / wsum
        p = self.state.splat_piece[i]
        if p >= 0:
            piece_goal = self.state.piece_goal[p]
            if quadratic:
                inv_len = 1.0 / ti.max(self.state.piece_radius[p], 1.0e-30)
                piece_goal += quadratic_part_jacobian(self.state.piece_goal_quad[p],
                                                      self.state.piece_rest[i] * inv_len) * inv_len
            if wsum > 0:
                solid = self.model.obj_solid[o]
                frame = (1.0 - solid) * frame + solid * piece_goal
            else:
                frame = piece_goal
        return frame, wsum > 0 or p >= 0

    @ti.kernel
    def form_splat_frames(self, iterations: ti.i32):
        """Every splat's drawn frame (rotation, ellipse axes, normal) from the goals
        of the last match; `iterations`: of its warm-started rotation."""
        for i in range(self.model.n):
            o = self.model.object_id[i]
            if not self.model.obj_points[o]:  # points have no frame
                frame, deformed = self.deformation_gradient(i, o)
                if deformed:
                    self.update_splat_frame(i, frame, iterations)

    @ti.func
    def splat_turn(self, i, o):
        """Rotation of the material around splat i: the weighted mean of its
        clusters' rotations (sign-aligned quaternions), or its piece's rotation
        where the clusters are not matched (rigid objects)."""
        q = ti.Vector([1.0, 0.0, 0.0, 0.0])
        p = self.state.splat_piece[i]
        if p >= 0:
            q = self.state.piece_rotation[p]
        start, end = self.state.splat_mem_offset[i], self.state.splat_mem_offset[i + 1]
        if self.needs_local_goals(o) and end > start:
            first = self.state.cluster_rotation[self.state.smem_cluster[start]]
            acc = ti.Vector([0.0, 0.0, 0.0, 0.0])
            for jj in range(start, end):
                qc = self.state.cluster_rotation[self.state.smem_cluster[jj]]
                w = self.state.smem_weight[jj]
                if qc.dot(first) < 0:
                    w = -w
                acc += w * qc
            if acc.norm() > 1.0e-12:
                q = acc / acc.norm()
        return quat_to_matrix(q)

    @ti.kernel
    def express_grab_offsets(self):
        """A grab has begun: its offsets are stored in the frame of the material
        around each grabbed splat, which contact then turns (splat_turn)."""
        for i in range(self.model.n):
            if self.env.grabbed[i]:
                turn = self.splat_turn(i, self.model.object_id[i])
                self.env.grab_offset[i] = turn.transpose() @ self.env.grab_offset[i]

    @ti.func
    def piece_plastic_flow(self, i, p, o, offset, rest, h):
        """Plastic flow of the top level: where splat i has left its place in the
        rotated rest shape by more than c_yield times the piece's radius, its rest
        offset creeps towards where it is (rate c_creep), at most c_max times the
        radius from where it started."""
        radius = self.state.piece_radius[p]
        rot = quat_to_matrix(self.state.piece_rotation[p])
        strain = rot.transpose() @ offset - rest
        if strain.norm() > self.model.obj_yield[o] * radius:
            q = self.state.piece_rest[i] + ti.min(1.0, h * self.model.obj_creep[o]) * strain
            origin = self.model.rest_position[i] - self.state.piece_rest_cm[p]
            flow = q - origin
            cap = self.model.obj_max_plastic[o] * radius
            if flow.norm() > cap:
                q = origin + flow * (cap / flow.norm())
            self.state.piece_rest[i] = q

    @ti.kernel
    def follow_surface_frames(self):
        """Drawn splat frames follow the surface where the clusters' smooth
        deformation cannot (a probe's dent, a stretch at a tear): each splat's
        axes are corrected by the least-squares fit of how its neighbours moved
        beyond what its frame predicts, so neighbouring disks keep overlapping
        and the deformed surface stays covered. Exact under rigid motion (the
        prediction is then exact and the correction zero)."""
        for i in range(self.model.n):
            if (self.model.radius[i] > 0.0 and self.state.splat_piece[i] >= 0
                    and not self.model.obj_points[self.model.object_id[i]]):  # points have no frame
                self.follow_surface_frame(i)

    @ti.func
    def follow_surface_frame(self, i):
        r = self.model.radius[i]
        x0, x = self.model.rest_position[i], self.state.position[i]
        t1, t2, n0 = self.model.rest_tangent_u[i], self.model.rest_tangent_v[i], self.model.rest_normal[i]
        u, v, nf = self.state.axis_u[i] / r, self.state.axis_v[i] / r, self.state.normal[i]  # F t1, F t2, F^-T n0
        m00, m01, m11 = 0.0, 0.0, 0.0
        ea = ti.Vector([0.0, 0.0, 0.0])
        eb = ti.Vector([0.0, 0.0, 0.0])
        piece = self.state.splat_piece[i]
        nb = self.model.shading_neighbours[i]
        k_max = ti.static(nb.n)
        # the neighbours' offsets, kept in registers for the growth below (one load each)
        offsets = ti.Matrix.zero(ti.f32, k_max, 3)
        rest2 = ti.Vector.zero(ti.f32, k_max)  # in-plane rest distance^2; 0: not a neighbour that counts
        for k in ti.static(range(k_max)):
            j = nb[k]
            if j >= 0:
                if self.state.splat_piece[j] == piece and self.model.rest_normal[j].dot(n0) > FRAME_CREASE_COS:
                    dX = self.model.rest_position[j] - x0
                    dx = self.state.position[j] - x
                    if dx.norm_sqr() <= FRAME_REACH2 * dX.norm_sqr():  # not torn away
                        a, b, c = dX.dot(t1), dX.dot(t2), dX.dot(n0)
                        e = dx - (a * u + b * v + c * nf)  # how it moved beyond the frame's prediction
                        m00 += a * a
                        m01 += a * b
                        m11 += b * b
                        ea += a * e
                        eb += b * e
                        for d in ti.static(range(3)):
                            offsets[k, d] = dx[d]
                        rest2[k] = a * a + b * b
        ridge = 1e-3 * (m00 + m11)
        m00 += ridge
        m11 += ridge
        dm = m00 * m11 - m01 * m01
        if dm > 1e-6 * (m00 + m11) * (m00 + m11):
            uu = u + (m11 * ea - m01 * eb) / dm
            vv = v + (m00 * eb - m01 * ea) / dm
            n = uu.cross(vv)
            if n.dot(nf) > 0.5 * n.norm():  # not folded over: take it
                u, v, nf = uu, vv, n.normalized()
        # A linear fit smooths a sharp stretch (next to a pin or a grabber) and
        # leaves the disks short of each other: grow the splat until it reaches
        # the midpoint to every neighbour as far, in its own radii, as at rest.
        grow = self.coverage_growth(u, v, offsets, rest2)
        self.state.axis_u[i] = u * (r * grow)
        self.state.axis_v[i] = v * (r * grow)
        self.state.normal[i] = nf

    @ti.func
    def coverage_growth(self, u, v, offsets, rest2):
        """Factor (1 to sqrt(FRAME_REACH2)) by which the frame (u, v) must grow so
        that every neighbour's midpoint (offsets: rows, rest2: in-plane rest
        distance^2, 0 for none) lies as deep inside the disk as at rest."""
        uu, vv, uv = u.dot(u), v.dot(v), u.dot(v)
        det = uu * vv - uv * uv
        grow2 = 1.0
        if det > 1e-12 * uu * vv:
            da = (vv * u - uv * v) / det  # dual axes: disk coordinates of an offset in its plane
            db = (uu * v - uv * u) / det
            for k in ti.static(range(rest2.n)):
                if rest2[k] > 0.0:
                    dx = ti.Vector([offsets[k, 0], offsets[k, 1], offsets[k, 2]])
                    s, t = dx.dot(da), dx.dot(db)
                    grow2 = ti.max(grow2, (s * s + t * t) / rest2[k])
        # The midpoints only bound the gaps, which open between three splats: once
        # the neighbourhood deforms, a margin of up to 8 % (none at rest, or rigid).
        grow2 = ti.min(grow2, FRAME_REACH2)
        return ti.sqrt(grow2) * (1.0 + 0.08 * ti.tanh(20.0 * (grow2 - 1.0)))

    @ti.func
    def update_splat_frame(self, i, f, iterations):
        """Frame of a drawn splat: rotation of F (warm-started), ellipse axes F t r
        and normal F^-T n0 (METHOD.md 5)."""
        qr = self.update_splat_rotation(i, f, iterations)
        self.update_splat_axes(i, f, qr)

    @ti.func
    def update_splat_rotation(self, i, f, iterations):
        """The rotation of F (warm-started from the last one), stored and returned."""
        qr = extract_rotation_within(f, self.state.rotation[i], iterations, 0.0, SPLAT_ROTATION_TOLERANCE)
        self.state.rotation[i] = qr
        return qr

    @ti.func
    def update_splat_axes(self, i, f, qr):
        r = self.model.radius[i]
        u = f @ (self.model.rest_tangent_u[i] * r)
        v = f @ (self.model.rest_tangent_v[i] * r)
        self.state.axis_u[i] = u
        self.state.axis_v[i] = v
        n = u.cross(v)  # cofactor: F^-T n0 up to a positive factor when det F > 0
        if f.determinant() <= 0 or n.norm() < 1.0e-12:
            n = quat_to_matrix(qr) @ self.model.rest_normal[i]
        self.state.normal[i] = n / (n.norm() + 1.0e-12)

    @ti.func
    def tear_worst_membership(self, i, start, end, x, eps):
        """Tear splat i from the cluster whose goal is farther from it, when two of
        its clusters disagree by more than eps times their mean proxy radius."""
        active = 0
        for jj in range(start, end):
            active += self.state.mem_active[self.state.splat_mem[jj]]
        worst = -1
        worst_d = 0.0
        if active > 1:
            for a in range(start, end):
                ja = self.state.splat_mem[a]
                if self.state.mem_active[ja]:
                    for b in range(a + 1, end):
                        jb = self.state.splat_mem[b]
                        if self.state.mem_active[jb]:
                            gap = (self.mem_goal[ja] - self.mem_goal[jb]).norm()
                            limit = eps * 0.5 * (self.state.proxy_radius[self.state.mem_cluster[ja]] + self.state.proxy_radius[self.state.mem_cluster[jb]])
                            if gap > limit and gap > worst_d:
                                worst_d = gap
                                worst = ja
                                if (self.mem_goal[jb] - x).norm() > (self.mem_goal[ja] - x).norm():
                                    worst = jb
        if worst >= 0:
            self.state.mem_active[worst] = 0
            self.state.topology_dirty[None] = 1

    @ti.kernel
    def cut_memberships(self, point: ti.types.vector(3, ti.f32), normal: ti.types.vector(3, ti.f32),
                        radius: ti.f32, dual_edge: ti.types.vector(3, ti.f32),
                        dual_sweep: ti.types.vector(3, ti.f32), blade: ti.i32) -> ti.i32:
        """Remove memberships whose splat and cluster centre lie on opposite sides
        of the plane; with radius > 0, only where the crossing is within radius of
        point; with `blade`, only where it lies in the parallelogram point + s edge
        + u sweep (0 <= s, u <= 1) a blade edge sweeps, s and u being the crossing's
        dot products with the dual vectors of edge and sweep."""
        removed = 0
        for j in range(self.model.membership_capacity):
            if j < self.state.cluster_offset[self.model.k] and self.state.mem_active[j]:
                x = self.state.position[self.state.mem_splat[j]]
                c = self.state.cm[self.state.mem_cluster[j]]
                dx = (x - point).dot(normal)
                dc = (c - point).dot(normal)
                if dx * dc < 0:
                    t = dx / (dx - dc)
                    crossing = x + t * (c - x)
                    inside = radius <= 0 or (crossing - point).norm() <= radius
                    if blade:
                        s_, u_ = (crossing - point).dot(dual_edge), (crossing - point).dot(dual_sweep)
                        inside = 0.0 <= s_ <= 1.0 and 0.0 <= u_ <= 1.0
                    if inside:
                        self.state.mem_active[j] = 0
                        removed += 1
        if removed > 0:
            self.state.topology_dirty[None] = 1
        return removed


def plane_separates(x, c, point, normal, radius, blade=None) -> np.ndarray:
    """Per pair: x and c lie on opposite sides of the plane through `point`, the
    crossing within `radius` of it (if > 0), or inside a blade's swept
    parallelogram (dual vectors of its edge and sweep), as cut_memberships tests."""
    dx, dc = (x - point) @ normal, (c - point) @ normal
    cross = dx * dc < 0
    t = np.where(cross, dx / np.where(cross, dx - dc, 1.0), 0.0)
    crossing = x + t[:, None] * (c - x) - point
    if radius > 0:
        cross &= np.linalg.norm(crossing, axis=1) <= radius
    if blade is not None:
        s_, u_ = crossing @ blade[0], crossing @ blade[1]
        cross &= (s_ >= 0) & (s_ <= 1) & (u_ >= 0) & (u_ <= 1)
    return cross


class Simulation:
    """Bodies + environment + solver: the public simulation object."""

    def __init__(self, bodies: list[Body], env: Environment | None = None, *, dt: float = 1 / 60,
                 substeps: int = 4, gravity=(0.0, -9.81, 0.0), orphans: str = "reattach", seed: int = 0,
                 auto_substeps: bool = True):
        runtime.ensure_init()
        if not (np.isfinite(dt) and 0 < dt <= 1.0):
            raise InputError(f"dt: {dt!r} is out of range; allowed: (0, 1]")
        if not (isinstance(substeps, (int, np.integer)) and 1 <= substeps <= 1000):
            raise InputError(f"substeps: {substeps!r} is out of range; allowed: integers 1..1000")
        if orphans not in ("reattach", "drop", "free"):
            raise InputError(f"orphans: {orphans!r}; allowed: reattach, drop, free")
        self.model = Model(bodies)
        self.state = State(self.model)
        self.env = env or Environment()
        self.env.attach(self.model, self.state)
        from .elastic import Elastic  # elastic.py builds on this module's kernels
        self.elastic = Elastic(self.model, self.state, self.env, bodies, seed=seed)
        self.solver = Solver(self.model, self.state, self.env, self.elastic)
        self.dt, self.substeps = float(dt), int(substeps)
        self.gravity = gravity
        if auto_substeps and self.elastic.active:
            # Stiff physical objects need shorter substeps to vibrate at their own
            # frequency (elastic.substeps_for): raised here, once, for this dt.
            needed = self.elastic.substeps_for(self.dt, self.substeps)
            if needed > self.substeps:
                warnings.warn(f"substeps: {self.substeps} raised to {needed} per frame for the stiffness of "
                              "the physical material (so that it vibrates at its own frequency; "
                              "scene.auto_substeps = false keeps the number given)", stacklevel=2)
            self.substeps = needed
        self._fracturing = any(b.material.fracture > 0 for b in bodies)
        self.orphans = orphans
        self.fracture_enabled = True
        self.time = 0.0
        self.steps = 0
        self._pending_cuts = sorted(self.env.cuts, key=lambda cut: cut.time)
        self._blades = []  # [cut, fraction of its sweep done] of blade cuts under way
        self._converge = True  # next substep iterates the rotations to convergence
        self._cluster_spread = runtime.parallel_spread(self.model.k)
        self._state_version = 0      # bumped by every substep, reset and outside state change: the
        self._gradients_fitted = -1  # normal gradients are refitted only when it has moved on
        self._frames_behind = 0      # substeps since the splat frames were formed (form_frames)

    # ------------------------------------------------------------------ stepping
    @property
    def gravity(self) -> np.ndarray:
        return self._gravity_np

    @gravity.setter
    def gravity(self, value) -> None:
        self._gravity_np = np.asarray(value, np.float32).reshape(3)
        self._gravity = tuple(float(g) for g in self._gravity_np)  # scalars: vector kernel args are slow

    @property
    def num_splats(self) -> int:
        return self.model.n

    @property
    def n_pieces(self) -> int:
        """Connected cluster groups over all objects (an intact object counts 1)."""
        return self.state.n_pieces

    def open_objects(self) -> list[bool]:
        """Per object: its surface is open (an open mesh, or cut or torn since
        the last reset), so its inside can show."""
        opened = self.state.host_open_surface
        return [bool(opened[self.model.host_object == o].any()) for o in range(self.model.n_objects)]

    def body_pieces(self) -> list[int]:
        """Number of pieces of every object."""
        labels = self.state.host_cluster_piece
        live = np.bincount(self.state.host_mem_cluster, minlength=self.model.k) > 0
        obj = self.model.host_cluster_object
        return [len(np.unique(labels[live & (obj == o)])) for o in range(self.model.n_objects)]

    def step(self, n: int = 1) -> None:
        """Advance n frames of length dt, each in `substeps` substeps. The splat
        frames (what is drawn) are not formed here: reading them forms them
        (form_frames), so frames nobody draws or exports cost nothing."""
        h = self.dt / self.substeps
        for _ in range(n):
            for s in range(self.substeps):
                self._substep(h, self.substeps - s)
            self.steps += 1

    def form_frames(self) -> None:
        """Form the splat frames (rotations, ellipse axes, normals: the state's
        `rotation`, `axis_u`, `axis_v`, `normal`) from the last substep's goals, if
        a substep has run since they were last formed. Everything that reads
        them here calls it (render_fields, shading_fields, frames, export); code
        that reads those fields itself calls it first."""
        if self._frames_behind:
            # Warm-started from the last formed frame: allow more iterations when
            # many substeps have passed since (the extraction stops once converged).
            self.solver.form_frames(SPLAT_ROTATION_ITERATIONS if self._frames_behind <= SPLAT_ROTATION_ITERATIONS
                                    else CONVERGE_ITERATIONS)
            self._frames_behind = 0

    def frames(self) -> dict[str, np.ndarray]:
        """The splat frames now: axis_u, axis_v (world semi-axes), normal (N x 3 each)."""
        self.form_frames()
        return self.state.frames()

    def _substep(self, h: float, remaining: int = 1) -> None:
        while self._pending_cuts and self._pending_cuts[0].time <= self.time + 1e-9:
            cut = self._pending_cuts.pop(0)
            if cut.is_blade:
                self._blades.append([cut, 0.0])
            else:
                self.cut_plane(cut.point, cut.normal, cut.radius)
        self._advance_blades(h)
        self.env.update_tools(self.time, h)
        self._express_new_grab()
        self.env.move_handle(h, remaining)
        fracture = self.fracture_enabled and self._fracturing
        self.model.set_substep(h)
        self.solver.substep(h, CONVERGE_ITERATIONS if self._converge else ROTATION_ITERATIONS, self._cluster_spread,
                            *self._gravity, int(fracture))
        self._frames_behind += 1
        self._converge = False
        self.env.resolve_pieces(h)
        self.time += h
        self._state_version += 1
        if fracture and self.state.topology_dirty[None]:  # reading the flag syncs: only when it can be set
            self.refresh_topology()

    def reset(self) -> None:
        self.state.reset()
        self.env.reset()
        self.elastic.reset()
        self.time, self.steps = 0.0, 0
        self._pending_cuts = sorted(self.env.cuts, key=lambda cut: cut.time)
        self._blades = []
        self._converge = True
        self._state_version += 1
        self._frames_behind = 0   # the state's reset put the frames at rest

    def converge_rotations(self) -> None:
        """After the state was set from outside: re-centre the clusters on the new
        positions and iterate their rotations to convergence at the next substep
        (last step's rotations are no warm start then)."""
        self.state.recentre()
        self._converge = True
        self._state_version += 1

    # ------------------------------------------------------------------ topology
    def cut_plane(self, point, normal, radius: float = 0.0) -> int:
        """Cut now along a plane (or a disk of `radius` on it). Returns memberships removed."""
        normal = np.asarray(normal, np.float32)
        norm = float(np.linalg.norm(normal))
        if not norm > 0:
            raise InputError("cut.normal must be a non-zero vector")
        zero = ti.Vector([0.0, 0.0, 0.0])
        removed = self.solver.cut_memberships(ti.Vector(np.asarray(point, np.float32)),
                                              ti.Vector(normal / norm), float(radius), zero, zero, 0)
        removed += self.elastic.cut(lambda x, c: plane_separates(x, c, point, normal / norm, radius))
        if removed:
            self.refresh_topology(cut=(np.asarray(point, np.float64), normal / norm))
        return int(removed)

    def cut_blade(self, start, end, sweep) -> int:
        """Cut now what a blade edge from `start` to `end` sweeps when it moves by
        `sweep` (the parallelogram start + s (end - start) + u sweep, 0 <= s, u <= 1).
        Returns memberships removed. Each call rebuilds the memberships' rest data
        when it cuts (tens of ms for tens of thousands of memberships)."""
        start, end, sweep = (np.asarray(a, np.float64).reshape(3) for a in (start, end, sweep))
        problem = cut_problem(start, None, 0.0, end, sweep, 0.0)
        if problem:
            raise InputError(f"cut blade: {problem}")
        edge = end - start
        normal = np.cross(edge, sweep)
        normal /= np.linalg.norm(normal)
        ee, es, ss = edge @ edge, edge @ sweep, sweep @ sweep
        gram = ee * ss - es * es  # float64 here: the kernel only takes dot products
        f32 = lambda a: ti.Vector(np.asarray(a, np.float32))  # noqa: E731
        dual_edge, dual_sweep = (ss * edge - es * sweep) / gram, (ee * sweep - es * edge) / gram
        removed = self.solver.cut_memberships(f32(start), f32(normal), 0.0, f32(dual_edge), f32(dual_sweep), 1)
        removed += self.elastic.cut(lambda x, c: plane_separates(x, c, start, normal, 0.0, (dual_edge, dual_sweep)))
        if removed:
            self.refresh_topology(cut=(start, normal))
        return int(removed)

    def _advance_blades(self, h: float) -> None:
        """Blade cuts under way cut everything their edge has swept so far (not only
        this substep's band: a membership that moved into the trail is cut too)."""
        for blade in list(self._blades):
            cut, done = blade
            reach = 1.0 if cut.duration <= 0 else min(1.0, (self.time + h - cut.time) / cut.duration)
            if reach > done:
                self.cut_blade(cut.point, cut.blade_end, reach * np.asarray(cut.sweep, np.float64))
                blade[1] = reach
            if reach >= 1.0:
                self._blades.remove(blade)

    def set_fracture(self, enabled: bool) -> None:
        self.fracture_enabled = bool(enabled)

    def refresh_topology(self, cut=None) -> None:
        """Rebuild memberships after fracture or a cut (point, unit normal); handle
        splats left in no cluster."""
        self.form_frames()  # from the goals matched with the memberships and pieces they were matched on
        lost = np.bincount(self.model.host_object[self.state.host_mem_splat], minlength=self.model.n_objects)
        mem_splat, mem_cluster = self.state.active_memberships()
        lost -= np.bincount(self.model.host_object[mem_splat], minlength=self.model.n_objects)
        self.state.open_objects(np.flatnonzero(lost > 0))  # a cut or tear opens the surface
        n = self.model.n
        orphan = np.bincount(mem_splat, minlength=n) == 0
        if orphan.any():
            mem_splat, mem_cluster = self._place_orphans(np.flatnonzero(orphan), mem_splat, mem_cluster, cut)
        self.state.upload_memberships(mem_splat, mem_cluster)
        if self.orphans == "drop" and orphan.any():
            self.env.drop_splats(np.flatnonzero(np.bincount(mem_splat, minlength=n) == 0))

    def _place_orphans(self, orphans, mem_splat, mem_cluster, cut=None):
        """Re-attach orphans to the nearest live cluster of their object on their
        side of the cut that orphaned them (policy 'reattach'); otherwise leave them free."""
        if self.orphans != "reattach":
            return mem_splat, mem_cluster
        x = self.state.position.to_numpy().astype(np.float64)
        cm = self.state.cm.to_numpy().astype(np.float64)
        live = np.bincount(mem_cluster, minlength=self.model.k) > 0
        obj_s, obj_c = self.model.host_object, self.model.host_cluster_object
        side_ok = np.ones((len(orphans), self.model.k), bool)
        if cut is not None:
            p, nrm = cut
            side_ok = (((x[orphans] - p) @ nrm) >= 0)[:, None] == (((cm - p) @ nrm) >= 0)[None, :]
        d = np.linalg.norm(x[orphans, None, :] - cm[None, :, :], axis=2)
        d[~(live[None, :] & side_ok & (obj_c[None, :] == obj_s[orphans, None]))] = np.inf
        best = np.argmin(d, axis=1)
        ok = np.isfinite(d[np.arange(len(orphans)), best])
        return (np.concatenate([mem_splat, orphans[ok]]), np.concatenate([mem_cluster, best[ok]]))

    # ------------------------------------------------------------------ tools
    def grab_begin(self, splat_id: int, world_point=None, radius: float | None = None) -> int:
        """Attach the splats near splat `splat_id` (within radius) to a handle."""
        x = self.state.position.to_numpy()
        if not (0 <= splat_id < self.model.n):
            raise InputError(f"grab: splat id {splat_id} out of range [0, {self.model.n})")
        centre = x[splat_id] if world_point is None else np.asarray(world_point, np.float32)
        if radius is None:
            radius = 3.0 * float(np.median(self.model.host_radius[self.model.host_radius > 0])
                                 if (self.model.host_radius > 0).any() else 0.05)
        obj = self.model.host_object[splat_id]
        count = self.env.grab(centre, radius, obj)
        self._express_new_grab()
        return count

    def _express_new_grab(self) -> None:
        if self.env.grab_started:
            self.env.grab_started = False
            self.solver.express_grab_offsets()

    def grab_move(self, world_point) -> None:
        self.env.move_grab(np.asarray(world_point, np.float32))

    def grab_end(self) -> None:
        self.env.release_grab()

    # ------------------------------------------------------------------ read back
    def positions(self) -> np.ndarray:
        return self.state.positions()

    def render_fields(self):
        """The renderer's positional inputs: centres, axes, normals, colours,
        interior colours and the splat count (``SplatRenderer.render``); the frames
        are formed first."""
        self.form_frames()
        return (self.state.position, self.state.axis_u, self.state.axis_v, self.state.normal,
                self.model.color, self.state.interior_color, self.model.n)

    def shading_fields(self) -> dict:
        """The renderer's keyword inputs: Phong-splatting normal gradients fitted
        to the current frame (refitted only once the state has moved on, so a
        paused viewer redraws without it), and which splats lie on an open surface."""
        self.form_frames()
        if self._gradients_fitted != self._state_version:
            fit_normal_gradients(self.state.position, self.state.axis_u, self.state.axis_v, self.state.normal,
                                 self.model.shading_neighbours, self.state.normal_du, self.state.normal_dv, self.model.n)
            self._gradients_fitted = self._state_version
        return {"normal_gradients": (self.state.normal_du, self.state.normal_dv), "open_splats": self.state.open_surface}

    def momentum(self) -> np.ndarray:
        """Linear momentum of everything that moves: splats and the interior samples."""
        return (self.model.host_mass[:, None] * self.state.velocities().astype(np.float64)).sum(0) \
            + self.elastic.interior_momentum()

    def field_bytes(self) -> dict[str, int]:
        out = {f"model.{k}": v for k, v in self.model.field_bytes().items()}
        out.update({f"state.{k}": v for k, v in self.state.field_bytes().items()})
        out.update({f"solver.{k}": v for k, v in self.solver.field_bytes().items()})  # its per-substep scratch
        out.update({f"env.{k}": v for k, v in self.env.field_bytes().items()})
        out.update({f"elastic.{k}": v for k, v in self.elastic.field_bytes().items()})
        return out

    def memory_bytes(self) -> int:
        return int(sum(self.field_bytes().values()))


__all__ = ["Simulation", "Solver", "MODES"]
