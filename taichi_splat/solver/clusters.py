"""Shape matching of one cluster: its centre, A_pq, rotation, goal and plastic flow (METHOD.md section 4).

A mixin of `Solver` (core.py): its methods read the fields of `self.model`, `self.state` and
`self.env` and call one another through `self`."""
import taichi as ti

from ..model import mat3
from .constants import CLUSTER_MOMENTS, SPLAT_MOMENTS
from .linalg import extract_rotation, matmul_3x9_9x9, plastic_flow, quadratic_terms, quat_to_matrix, safe_inverse3, volume_scale


class ClusterMatching:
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
                if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
        if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
        if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
            if mode == 2:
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
        if ti.static(self.model.any_plastic):  # no plastic object: none of this is compiled
            if self.model.obj_plastic[o]:
                self.state.plastic[c] = plastic_flow(rot.transpose() @ a_lin @ safe_inverse3(sp), sp, h,
                                                     self.model.obj_yield[o], self.model.obj_creep[o],
                                                     self.model.obj_max_plastic[o])
        self.state.goal_offset[c] = offset
        self.state.cluster_rotation[c] = qr
        self.state.goal_matrix[c] = goal
