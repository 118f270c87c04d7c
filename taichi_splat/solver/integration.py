"""Per splat: its goal averaged over its clusters, fracture test, integration and the hand-off to contact; grab offsets and the piece-level plastic flow.

A mixin of `Solver` (core.py): its methods read the fields of `self.model`, `self.state` and
`self.env` and call one another through `self`."""
import taichi as ti

from .constants import SPLAT_MOMENTS, SPLAT_ROTATION_ITERATIONS
from .linalg import quadratic_terms, quat_to_matrix


class SplatIntegration:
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
    def move_through_contact(self, i, o, free, v, x, h):
        """Hand splat i's unconstrained move (from x to `free`, velocity v) to contact
        (a grabbed splat's offset turns with its clusters: splat_turn) and store the
        result; returns the new position and velocity."""
        turn = ti.Matrix.identity(ti.f32, 3)
        if self.env.grabbed[i]:
            turn = self.splat_turn(i, o)
        x_new, v_new, held = self.env.contact_splat(i, o, free, v, x, h, turn)
        self.state.contact[i] = held
        self.state.velocity[i] = v_new
        self.state.position[i] = x_new
        return x_new, v_new

    @ti.func
    def integrate_elastic_splat(self, i, o, h):
        """A splat of a physical object: the elastic solve's position (its damping,
        drag and gravity included), then contact."""
        x = self.state.position[i]
        free = ti.cast(self.elastic.iterate[self.splat_sample[i]], ti.f32)
        self.move_through_contact(i, o, free, (free - x) / h, x, h)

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
                if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
            if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
        x, v = self.move_through_contact(i, o, x + h * v, v, x, h)
        if ti.static(self.model.splat_moments):
            if self.model.obj_moments[o] == SPLAT_MOMENTS and not self.model.obj_points[o]:
                frame, deformed = self.deformation_gradient(i, o)
                if deformed:
                    self.update_splat_rotation(i, frame, SPLAT_ROTATION_ITERATIONS)
                self.state.splat_moment[i] = quat_to_matrix(self.state.rotation[i]) @ self.model.moment[i]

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
