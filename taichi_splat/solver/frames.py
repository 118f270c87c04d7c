"""The drawn splat frames (rotation, ellipse axes, normal), formed only when read: the deformation gradient around a splat and the surface-following pass (METHOD.md section 5).

A mixin of `Solver` (core.py): its methods read the fields of `self.model`, `self.state` and
`self.env` and call one another through `self`."""
import taichi as ti

from ..model import mat3
from ..render.frames import cofactor_times
from .constants import FRAME_CREASE_COS, FRAME_REACH2, SPLAT_ROTATION_TOLERANCE
from .linalg import extract_rotation_within, quadratic_part_jacobian, quat_to_matrix


class DrawnFrames:
    def form_frames(self, iterations: int) -> None:
        """The splats' drawn frames from the last match. Two kernels: fused into
        one, the surface-following pass ran slower (2.7 ms instead of 1.4-1.8 at
        20k splats), though it reads only the splat's own frame."""
        self.form_splat_frames(iterations)
        self.follow_surface_frames()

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
                if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
            if ti.static(self.model.any_quadratic):  # no quadratic object: none of this is compiled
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
        p0 = t1.cross(t2).normalized()  # the disk's plane at rest (n0, the shading normal, may lean off it)
        u, v = self.state.axis_u[i] / r, self.state.axis_v[i] / r  # F t1, F t2
        nf = u.cross(v)
        nf = nf / (nf.norm() + 1.0e-12)  # F^-T p0
        shade = self.state.normal[i]  # F^-T n0 (update_splat_axes)
        u_old, v_old, n_old = u, v, nf
        corrected = False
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
                        a, b, c = dX.dot(t1), dX.dot(t2), dX.dot(p0)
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
            if n.dot(nf) > 0.5 * n.norm() and nf.dot(shade) > 0.0:  # not folded over (nor F inverted): take it
                u, v, nf = uu, vv, n.normalized()
                corrected = True
        # A linear fit smooths a sharp stretch (next to a pin or a grabber) and
        # leaves the disks short of each other: grow the splat until it reaches
        # the midpoint to every neighbour as far, in its own radii, as at rest.
        grow = self.coverage_growth(u, v, offsets, rest2)
        self.state.axis_u[i] = u * (r * grow)
        self.state.axis_v[i] = v * (r * grow)
        if corrected:
            # the shading normal turns with the correction G (taking the frame u, v, nf
            # before it to the one after): G^-T m by the dual basis of the new frame
            n = (shade.dot(u_old) * v.cross(nf) + shade.dot(v_old) * nf.cross(u)
                 + shade.dot(n_old) * u.cross(v))
            self.state.normal[i] = n / (n.norm() + 1.0e-12)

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
        # the shading normal F^-T n0, up to the positive factor det F; u x v / r^2 where n0 = t1 x t2
        n0 = self.model.rest_normal[i]
        n = cofactor_times(f, n0)
        if f.determinant() <= 0 or n.norm() < 1.0e-12:
            n = quat_to_matrix(qr) @ n0
        self.state.normal[i] = n / (n.norm() + 1.0e-12)
