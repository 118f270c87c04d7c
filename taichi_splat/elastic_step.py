"""The kernels of one projective-dynamics substep (elastic.py): predict, local step (per-cluster rotations and
plastic flow), right-hand sides, the exact global solve for the cluster centres, and moving the samples.

A mixin of `Elastic` (elastic.py): its methods use the fields `Elastic` allocates."""
import taichi as ti

from .model import mat3, vec3
from .solver.linalg import extract_rotation, plastic_flow, quat_to_matrix, volume_scale


class ElasticStep:
    @ti.kernel
    def _reset_fields(self):
        for s in range(self.n_samples):
            if s >= self.n_surface:
                self.interior_position[s] = ti.cast(self.interior_rest[s], self.real)
                self.interior_velocity[s] = ti.Vector.zero(self.real, 3)
        for c in range(self.k):
            self.rotation[c] = ti.Vector([1.0, 0.0, 0.0, 0.0])
            self.plastic[c] = ti.Matrix.identity(ti.f32, 3)

    @ti.kernel
    def predict(self, h: ti.f32, gx: ti.f32, gy: ti.f32, gz: ti.f32):
        """y = x + h v + h^2 g, the velocity damped relative to the rigid motion of the
        piece around the sample first; held samples get their target."""
        for s in range(self.n_samples):
            o = self.sample_object[s]
            i = self.sample_splat[s]
            x = self.interior_position[s]
            v = self.interior_velocity[s]
            if i >= 0:
                x = ti.cast(self.state.position[i], self.real)
                v = ti.cast(self.state.velocity[i], self.real)
            p = self.state.splat_piece[self.sample_anchor[s]]
            if p >= 0:
                offset = ti.cast((ti.cast(x, ti.f32) - self.state.piece_ref[p]) - self.state.piece_shift[p], self.real)
                spin = ti.cast(self.state.piece_omega[p], self.real).cross(offset)
                rigid = ti.cast(self.state.piece_vref[p] + self.state.piece_vshift[p], self.real) + spin
                v += self.model.obj_damp[o] * (rigid - v)
            v *= 1.0 - self.model.obj_drag[o]
            y = x + h * v + h * h * ti.Vector([gx, gy, gz], self.real)
            self.previous[s] = x
            self.predicted[s] = y
            self.iterate[s] = y
            held = 0
            if i >= 0:
                if self.state.pinned[i]:
                    self.target[s] = ti.cast(self.state.pin_target[i], self.real)
                    held = 1
                if self.env.grabbed[i]:
                    turn = self.solver.splat_turn(i, o)
                    self.target[s] = ti.cast(self.env.handle[None] + turn @ self.env.grab_offset[i], self.real)
                    held = 1
            elif self.interior_pinned[s]:
                self.target[s] = ti.cast(self.interior_rest[s], self.real)
                held = 1
            self.held[s] = held

    @ti.kernel
    def local_step(self, h: ti.f32, iterations: ti.i32, flow: ti.i32):
        """Every cluster's goal map from the current iterate (rotation warm-started),
        the mean prediction over it, and (first iteration) its plastic flow. Sums of
        offsets from the first member (small numbers); A_pq and the goal in float32."""
        for c in range(self.k):
            start, end = self.cluster_offset[c], self.cluster_offset[c + 1]
            if end > start:
                ref = self.iterate[self.mem_sample[start]]
                msum = ti.cast(0.0, self.real)
                ysum = ti.Vector.zero(self.real, 3)
                psum = ti.Vector.zero(self.real, 3)
                apq = mat3(0.0)
                qsum = vec3(0.0)
                for j in range(start, end):
                    s = self.mem_sample[j]
                    a = self.mem_weight[j]
                    d = self.iterate[s] - ref
                    msum += a
                    ysum += a * d
                    psum += a * (self.predicted[s] - ref)
                    apq += ti.cast(a * d, ti.f32).outer_product(self.mem_rest[j])
                    qsum += ti.cast(a, ti.f32) * self.mem_rest[j]
                centre = ysum / msum
                apq -= ti.cast(centre, ti.f32).outer_product(qsum)   # sum a (x - cm) q0^T (qsum ~ 0)
                self.centre[c] = ref + centre
                self.mean_predicted[c] = ref + psum / msum
                sp = self.plastic[c]
                qr = extract_rotation(apq @ sp.transpose(), self.rotation[c], iterations, 0.0)
                rot = quat_to_matrix(qr)
                o = self.cluster_object[c]
                f = apq @ self.aqq_inv[c] @ sp.inverse()   # the fit F, acting on q = S_p q0
                det = f.determinant()
                stretch = rot
                if det > 1.0e-6:
                    stretch = f * volume_scale(det)
                b = self.cluster_share[c]
                self.goal[c] = ((1.0 - b) * rot + b * stretch) @ sp
                self.rotation[c] = qr
                if ti.static(self.model.any_plastic):  # no plastic object: none of this is compiled
                    if flow and self.model.obj_plastic[o]:
                        self.plastic[c] = plastic_flow(rot.transpose() @ f, sp, h, self.model.obj_yield[o],
                                                       self.model.obj_creep[o], self.model.obj_max_plastic[o])

    @ti.kernel
    def sample_rhs(self):
        """beta_i = sum_c k_c a_ic (mean y_c + G_c q_ic - y_i) of every free sample."""
        for s in range(self.n_samples):
            if not self.held[s]:
                y = self.predicted[s]
                acc = ti.Vector.zero(self.real, 3)
                for jj in range(self.sample_offset[s], self.sample_offset[s + 1]):
                    c = self.smem_cluster[jj]
                    goal = ti.cast(self.goal[c] @ self.smem_rest[jj], self.real)
                    acc += self.cluster_k[c] * self.smem_weight[jj] * ((self.mean_predicted[c] - y) + goal)
                self.beta[s] = acc

    @ti.kernel
    def cluster_rhs(self):
        """r_c = k_c (sum over free members of a beta / D + sum over held ones of a (z - y))."""
        for c in range(self.k):
            acc = ti.Vector.zero(self.real, 3)
            for j in range(self.cluster_offset[c], self.cluster_offset[c + 1]):
                s = self.mem_sample[j]
                a = self.mem_weight[j]
                if self.held[s]:
                    acc += a * (self.target[s] - self.predicted[s])
                else:
                    acc += a * self.inv_diagonal[s] * self.beta[s]
            self.rhs[c] = self.cluster_k[c] * acc

    @ti.kernel
    def solve_centres(self):
        """tau = S^-1 r, object by object (dense rows)."""
        for c in range(self.k):
            first, last = self.block[c][0], self.block[c][1]
            row = self.row_offset[c]
            acc = ti.Vector.zero(self.real, 3)
            for d in range(first, last):
                acc += self.inverse[row + d - first] * self.rhs[d]
            self.tau[c] = acc

    @ti.kernel
    def move_samples(self, last: ti.i32, h: ti.f32):
        """x = y + (beta + sum_c k_c a tau_c) / D; on the last iteration interior samples
        take their step (surface ones: in the solver's per-splat pass, with contact)."""
        for s in range(self.n_samples):
            e = ti.Vector.zero(self.real, 3)
            if self.held[s]:
                e = self.target[s] - self.predicted[s]
            else:
                acc = self.beta[s]
                for jj in range(self.sample_offset[s], self.sample_offset[s + 1]):
                    c = self.smem_cluster[jj]
                    acc += self.cluster_k[c] * self.smem_weight[jj] * self.tau[c]
                e = acc * self.inv_diagonal[s]
            x = self.predicted[s] + e
            self.iterate[s] = x
            if last and self.sample_splat[s] < 0:
                self.interior_velocity[s] = (x - self.previous[s]) / h
                self.interior_position[s] = x
