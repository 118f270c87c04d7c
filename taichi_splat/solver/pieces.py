"""The piece level of the hierarchy: a piece's fit from the sums over blocks of its splats, and its bending fit in quadratic mode.

A mixin of `Solver` (core.py): its methods read the fields of `self.model`, `self.state` and
`self.env` and call one another through `self`."""
import taichi as ti

from ..contact import HELD_BY_ATTACHMENT
from ..model import mat3, vec3, vec6
from .constants import CONTACT_WEIGHT, PIECE_BEND_SUM_NAMES, PIECE_SUM_NAMES, PieceBendSums, PieceSums, mat36, mat6
from .linalg import extract_rotation, inverse_psd3, quadratic_terms, quat_to_matrix, solve_right_spd9, volume_scale


class PieceLevel:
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
        ref = self.state.piece_centre(p)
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
        if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
            ref = self.state.piece_centre(p)
            vref = self.state.piece_velocity[p]
            quadratic = self.model.obj_mode[o] == 2
            inv_len = 1.0 / ti.max(self.state.piece_radius[p], 1.0e-30)
            total = self.piece_sums[first]
            bend = self.piece_bend_sums[first]
            for b in range(first + 1, last):
                part = self.piece_sums[b]
                for name in ti.static(PIECE_SUM_NAMES):
                    total[name] += part[name]
                if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
                if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
