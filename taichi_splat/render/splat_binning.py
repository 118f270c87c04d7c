"""Per-splat set-up and binning for the splat rasteriser (splats.py): each splat's screen frame and the exact bounds
of its projected ellipse, the ray-splat intersection, and the per-tile splat lists (counts, prefix sum, fill).

A mixin of `SplatRenderer` (splats.py): its methods use the fields `SplatRenderer` allocates."""
import numpy as np
import taichi as ti

from ..geometry.clips import CLIP_LINES, NO_CLIP
from ..geometry.coverage import RIM_COS
from .constants import TILE

FRONT = 1  # splat flags: the splat faces the eye
OPEN = 2  # it lies on an open surface (a cut, a tear, an open mesh): its back shows the interior colour
RIM_COS2 = RIM_COS**2  # closed surfaces: back faces facing away by more than asin(RIM_COS) = 30 degrees are culled


# Splats seen within acos(CURVED_BELOW_COS) = 45 degrees of face-on are drawn flat: only
# those nearer edge-on reach an outline (a splat reaches one from within r / R radians of
# it, R the radius of curvature, and the rise is kept under r / 2, so R > r), and a curved
# hit costs a quadratic per pixel. Face-on, curved and flat hits differ only in depth.
CURVED_BELOW_COS = 0.7
CURVED_FROM_PX = 0.05  # and those that rise off their plane by less than this (high-res pixels)

clip_lines = ti.types.matrix(CLIP_LINES, 3, ti.f32)


class SplatBinning:
    def _clip_field(self, clips, n):
        """Per-splat clip lines (a, b, e) (geometry/clips.py: s a + t b <= e is drawn for
        each) as a field: the caller's (CLIP_LINES x 3 per splat), an array copied in
        ((n, CLIP_LINES, 3), or (n, 3) for one line each), or none (NO_CLIP) for all."""
        if isinstance(clips, ti.Field):
            if clips.shape[0] < n:
                raise ValueError(f"clips: a field of shape {clips.shape} holds fewer than n={n} splats")
            return clips
        buf = lambda: np.tile(np.asarray(NO_CLIP, np.float32), (self.capacity, CLIP_LINES, 1))  # noqa: E731
        if clips is None:
            if self._clips_sent is not None:
                self._clip_input.from_numpy(buf())
                self._clips_sent = None
            return self._clip_input
        clips = np.asarray(clips, np.float32)
        if clips.ndim == 2:
            clips = clips[:, None, :]
        if clips.shape[0] < n or clips.shape[2:] != (3,) or not 1 <= clips.shape[1] <= CLIP_LINES:
            raise ValueError(f"clips: expected an array of shape ({n}, {CLIP_LINES}, 3), got {clips.shape}")
        full = buf()
        full[:n, :clips.shape[1]] = clips[:n]
        self._clip_input.from_numpy(full)
        self._clips_sent = True
        return self._clip_input

    # -- Taichi: per-splat setup --------------------------------------------------
    @ti.func
    def _splat_frame(self, c: ti.math.vec3, u: ti.math.vec3, v: ti.math.vec3, rise: ti.f32):
        """Camera-space centre, plane normal and dual axes (so that s = d.a,
        t = d.b for an offset d in the plane), the high-res pixel box
        [x0, x1) x [y0, y1) (the ellipse's, grown to the prefilter disk around
        the projected centre, and to the ellipses `rise` above and below it, between
        which a curved splat lies), the depth epsilon, the projected centre, the
        nearest depth and whether to draw it."""
        cc = self._world_to_cam(c)
        uc = self._world_to_cam_dir(u)
        vc = self._world_to_cam_dir(v)
        uu, vv, uv = uc.dot(uc), vc.dot(vc), uc.dot(vc)
        det = uu * vv - uv * uv
        ok = uu > 0.0 and vv > 0.0 and det > 1e-12 * uu * vv
        a = ti.math.vec3(0.0)
        b = ti.math.vec3(0.0)
        pn = uc.cross(vc)
        lift = ti.math.vec3(0.0)  # from the plane to the farthest a curved splat reaches off it
        if rise > 0.0 and ok:
            lift = pn.normalized() * rise
        half_depth = ti.sqrt(uc[2] * uc[2] + vc[2] * vc[2]) + ti.abs(lift[2])  # of the (curved) splat's box
        zmin = cc[2] - half_depth  # also returned: the nearest depth
        x0, x1, y0, y1 = 0, 0, 0, 0
        centre_px = ti.math.vec3(-1.0e9, -1.0e9, 0.0)  # projected centre (high-res pixels), prefilter radius
        if ok:
            a = (vv * uc - uv * vc) / det
            b = (uu * vc - uv * uc) / det
            zmax = cc[2] + half_depth
            near = self.cam_par[2]
            if zmax <= near:
                ok = False
            elif zmin <= near:  # crosses the near plane: test every pixel
                x0, x1, y0, y1 = 0, self.wi, 0, self.hi
            else:
                # exact screen bounds of the projected ellipse: the planes
                # through the eye containing the lines x = X z (y = Y z) that
                # touch the ellipse, a quadratic in X (Y)
                X0, X1 = self._conic_bounds(cc[0], cc[2], uc[0], uc[2], vc[0], vc[2])
                Y0, Y1 = self._conic_bounds(cc[1], cc[2], uc[1], uc[2], vc[1], vc[2])
                # a curved splat lies between the ellipses lifted by +-rise: a point moved by
                # |lift| at depth >= zmin moves its x / z by at most |lift| sqrt(1 + X^2) / zmin
                # (X its x / z: grown by a tenth, as the lifted point's may be larger)
                if rise > 0.0:
                    shift_x = 1.1 * rise * ti.sqrt(1.0 + ti.max(X0 * X0, X1 * X1)) / zmin
                    shift_y = 1.1 * rise * ti.sqrt(1.0 + ti.max(Y0 * Y0, Y1 * Y1)) / zmin
                    X0, X1, Y0, Y1 = X0 - shift_x, X1 + shift_x, Y0 - shift_y, Y1 + shift_y
                pad = 0.05  # pixels, for rounding: a pixel centre this close to the rim is tested anyway
                centre_px = ti.math.vec3(self._screen_x(cc[0] / cc[2]), self._screen_y(cc[1] / cc[2]), 0.0)
                # the prefilter only for splats under a pixel across: on larger ones
                # it would only dilate the silhouette
                across = ti.sqrt(ti.max(uu, vv)) / cc[2] * (0.5 * self.hi / self.cam_par[1])
                rp = ti.select(across < ti.static(float(self.ss)), self.params[1], 0.0)
                centre_px[2] = rp
                fx0 = ti.max(ti.min(ti.ceil(self._screen_x(X0) - pad), ti.ceil(centre_px[0] - rp)), -1.0)
                fx1 = ti.min(ti.max(ti.floor(self._screen_x(X1) + pad), ti.floor(centre_px[0] + rp)) + 1.0, self.wi + 1.0)
                fy0 = ti.max(ti.min(ti.ceil(self._screen_y(Y0) - pad), ti.ceil(centre_px[1] - rp)), -1.0)
                fy1 = ti.min(ti.max(ti.floor(self._screen_y(Y1) + pad), ti.floor(centre_px[1] + rp)) + 1.0, self.hi + 1.0)
                x0 = ti.max(ti.cast(fx0, ti.i32), 0)
                x1 = ti.min(ti.cast(fx1, ti.i32), self.wi)
                y0 = ti.max(ti.cast(fy0, ti.i32), 0)
                y1 = ti.min(ti.cast(fy1, ti.i32), self.hi)
                if x0 >= x1 or y0 >= y1:
                    ok = False
        eps = self.params[0] * ti.sqrt(ti.max(uu, vv))
        return ok, cc, pn, a, b, eps, x0, x1, y0, y1, zmin, centre_px

    @ti.func
    def _conic_bounds(self, A: ti.f32, B: ti.f32, ux: ti.f32, uz: ti.f32, vx: ti.f32, vz: ti.f32):
        """Range [X0, X1] of x/z over the ellipse {(A, B) + cos(q) (ux, uz) +
        sin(q) (vx, vz)} (x, z camera components), for an ellipse wholly in
        front of the eye: the roots of (A - X B)^2 = (ux - X uz)^2 + (vx - X vz)^2."""
        qa = B * B - uz * uz - vz * vz  # > 0: the ellipse is in front of the eye
        qb = A * B - ux * uz - vx * vz
        # discriminant qb^2 - qa qc, expanded so that no large terms cancel
        w = ux * vz - vx * uz
        disc = (A * uz - B * ux) ** 2 + (A * vz - B * vx) ** 2 - w * w
        r = ti.sqrt(ti.max(disc, 0.0))
        return (qb - r) / qa, (qb + r) / qa

    @ti.func
    def _in_disk(self, s: ti.f32, t: ti.f32, clip: clip_lines):
        """(s, t) lies in the unit disk and on the kept side of every clip line."""
        kept = s * s + t * t <= 1.0
        for line in ti.static(range(CLIP_LINES)):
            kept = kept and s * clip[line, 0] + t * clip[line, 1] <= clip[line, 2]
        return kept

    @ti.func
    def _ray_splat(self, px: ti.i32, py: ti.i32, cc: ti.math.vec3, pn: ti.math.vec3, a: ti.math.vec3, b: ti.math.vec3,
                   centre_px: ti.math.vec3, clip: clip_lines, bend: ti.math.vec3):
        """Intersect the pixel ray with the splat: (inside, depth, r2, s, t) with
        r2 = s^2 + t^2 and (s, t) the hit's disk coordinates; inside the disk and on the
        kept side of its clip lines (s clip[l, 0] + t clip[l, 1] <= clip[l, 2]).

        A splat with `bend` = |pn| (k_ss, k_st, k_tt) != 0 is curved: the surface
        h(s, t) = -(k_ss s^2 + 2 k_st s t + k_tt t^2) / 2 above its plane (along pn), the
        height that its linear normal field integrates to (_splat_bend). A flat disk
        reaches past a curved outline by the surface's sag, r^2 kappa / 2; a ray that
        passes beyond the curved splat misses it. The nearest hit of the ray x = z d is
        a root of a quadratic in z.

        Screen-space prefilter: a pixel within the prefilter radius of the projected
        centre is inside too (at the centre's depth, r2 its screen distance over that
        radius), so a splat smaller than a pixel still covers the pixel it falls in."""
        d = self._pixel_dir_cam(px, py)
        inside = False
        z = 0.0
        r2 = 2.0
        s, t = 0.0, 0.0
        if bend[0] == 0.0 and bend[1] == 0.0 and bend[2] == 0.0:
            denom = d.dot(pn)
            if denom != 0.0:
                z = cc.dot(pn) / denom
                if z > self.cam_par[2]:
                    off = z * d - cc
                    s = off.dot(a)
                    t = off.dot(b)
                    r2 = s * s + t * t
                    inside = self._in_disk(s, t, clip)
        else:
            # for x = (cc_z + dz) d: s = s1 dz + s0, t = t1 dz + t0, w = w1 dz + w0 (the height
            # over the plane), offsets from the ray's point at the centre's depth, so all terms are
            # of the disk's size (from the eye they are distance / radius: float32 cancels);
            # the curved splat is w + Q(s, t) / 2 = 0: qa dz^2 + qb dz + qc = 0 (w and bend
            # both scaled by |pn|: _setup stores bend so, sparing a square root per pixel)
            e0 = cc[2] * d - cc
            s1, s0 = d.dot(a), e0.dot(a)
            t1, t0 = d.dot(b), e0.dot(b)
            w1, w0 = d.dot(pn), e0.dot(pn)
            qa = 0.5 * (bend[0] * s1 * s1 + 2.0 * bend[1] * s1 * t1 + bend[2] * t1 * t1)
            qb = w1 + bend[0] * s1 * s0 + bend[1] * (s1 * t0 + t1 * s0) + bend[2] * t1 * t0
            qc = w0 + 0.5 * (bend[0] * s0 * s0 + 2.0 * bend[1] * s0 * t0 + bend[2] * t0 * t0)
            disc = qb * qb - 4.0 * qa * qc
            if disc >= 0.0:
                q = -0.5 * (qb + ti.select(qb >= 0.0, 1.0, -1.0) * ti.sqrt(disc))  # no cancellation
                za, zb = -1.0, -1.0  # the roots' depths (-1: none): qc / q near the plane's hit, q / qa
                if q != 0.0:
                    za = cc[2] + qc / q
                if qa != 0.0:
                    zb = cc[2] + q / qa
                for root in ti.static(range(2)):  # the nearer first
                    zr = ti.select(root == 0, ti.min(za, zb), ti.max(za, zb))
                    if not inside and zr > self.cam_par[2]:
                        sr, tr = s1 * (zr - cc[2]) + s0, t1 * (zr - cc[2]) + t0
                        if self._in_disk(sr, tr, clip):
                            inside, z, s, t, r2 = True, zr, sr, tr, sr * sr + tr * tr
        rp = centre_px[2]
        dp = ti.math.vec2(ti.cast(px, ti.f32) - centre_px[0], ti.cast(py, ti.f32) - centre_px[1])
        r2_screen = dp.norm_sqr() / ti.max(rp * rp, 1e-12)
        if r2_screen < ti.min(r2, 1.0):
            if not inside:
                z, s, t = cc[2], 0.0, 0.0
            inside = True
            r2 = r2_screen
        return inside, z, r2, s, t

    @ti.func
    def _splat_bend(self, u: ti.math.vec3, v: ti.math.vec3, du: ti.math.vec3, dv: ti.math.vec3, clip: clip_lines):
        """The curvature of a splat, (k_ss, k_st, k_tt) along its shading normal, and the
        most its surface rises off the plane over the disk. The normal field
        n + s du + t dv tilts as the gradient of a height h(s, t) does:
        dh/ds = -(s du + t dv).u, so k_ss = du.u, k_st = (du.v + dv.u) / 2, k_tt = dv.v.
        A clipped disk lies in its face's plane (geometry/clips.py): flat. The rise is
        kept under half the radius (a fit across a fold stays a gentle bowl)."""
        bend = ti.math.vec3(du.dot(u), 0.5 * (du.dot(v) + dv.dot(u)), dv.dot(v))
        for line in ti.static(range(CLIP_LINES)):
            if clip[line, 2] < 1.5:  # NO_CLIP's e is 2: beyond any disk point
                bend = ti.math.vec3(0.0)
        mean = 0.5 * (bend[0] + bend[2])
        half_gap = ti.sqrt(0.25 * (bend[0] - bend[2]) ** 2 + bend[1] ** 2)
        rise = 0.5 * (ti.abs(mean) + half_gap)  # |Q(s, t)| / 2 <= rise for s^2 + t^2 <= 1
        cap = 0.5 * ti.sqrt(ti.max(u.norm_sqr(), v.norm_sqr()))
        if rise > cap:
            bend *= cap / rise
            rise = cap
        return bend, rise

    @ti.func
    def _tile_range(self, i: ti.i32):
        b = self.sf_box[i]
        t0, t1, u0, u1 = 0, 0, 0, 0
        if b[0] < b[1] and b[2] < b[3]:
            t0, t1 = b[0] // TILE, (b[1] - 1) // TILE + 1
            u0, u1 = b[2] // TILE, (b[3] - 1) // TILE + 1
        return t0, t1, u0, u1

    @ti.kernel
    def _setup(self, c: ti.template(), u: ti.template(), v: ti.template(), nrm: ti.template(), col: ti.template(), icol: ti.template(),
               du: ti.template(), dv: ti.template(), opened: ti.template(), clip: ti.template(), n: ti.i32):
        """Per splat: camera-space frame and pixel box, and how many splats touch
        each tile. A back-facing splat of a closed surface gets no box (culled)."""
        for t in self.tile_cnt:
            self.tile_cnt[t] = 0
        for i in range(n):
            ni = nrm[i]
            # which side faces the eye is the disk's plane's (u x v, on the shading
            # normal's side): on a coarse mesh the smooth shading normal leans off it
            pl = u[i].cross(v[i])
            if ni.norm_sqr() == 0.0:
                ni = pl
            bend, rise = ti.math.vec3(0.0), 0.0
            to_eye = self.cam_vec[0] - c[i]
            if pl.dot(to_eye) ** 2 < ti.static(CURVED_BELOW_COS**2) * pl.norm_sqr() * to_eye.norm_sqr():
                bend, rise = self._splat_bend(u[i], v[i], du[i], dv[i], clip[i])
                if rise * (0.5 * self.hi / self.cam_par[1]) < ti.static(CURVED_FROM_PX) * to_eye.norm():
                    bend, rise = ti.math.vec3(0.0), 0.0  # its rise would not show on screen
            ok, cc, pn, a, b, eps, x0, x1, y0, y1, zlo, centre_px = self._splat_frame(c[i], u[i], v[i], rise)
            self.sf_zmin[i] = zlo
            self.sf_px[i] = centre_px
            # _ray_splat measures heights along the camera-space pn, scaled by |pn|
            self.sf_bend[i] = bend * ti.select(pn.dot(self._world_to_cam_dir(ni)) < 0.0, -1.0, 1.0) * pn.norm()
            if pl.dot(ni) < 0.0:
                pl = -pl
            facing = pl.dot(to_eye)
            front = facing > 0.0
            open_surface = opened[i] != 0
            self.sf_flags[i] = ti.select(front, FRONT, 0) | ti.select(open_surface, OPEN, 0)
            # a closed surface's back faces are culled, but for those seen nearly
            # edge-on, just past the silhouette: they cover its rim
            if not front and not open_surface and facing * facing > RIM_COS2 * pl.norm_sqr() * to_eye.norm_sqr():
                ok = False
            self.sf_n[i] = ni.normalized()
            self.sf_pl[i] = pl
            self.sf_du[i] = du[i]
            self.sf_dv[i] = dv[i]
            self.sf_col[i] = col[i]
            self.sf_icol[i] = icol[i]
            self.sf_cc[i] = cc
            self.sf_pn[i] = pn
            self.sf_a[i] = a
            self.sf_b[i] = b
            self.sf_eps[i] = eps
            self.sf_clip[i] = clip[i]
            if not ok:
                x0, x1, y0, y1 = 0, 0, 0, 0
            self.sf_box[i] = ti.math.ivec4(x0, x1, y0, y1)
            t0, t1, u0, u1 = self._tile_range(i)
            for ty in range(u0, u1):
                for tx in range(t0, t1):
                    ti.atomic_add(self.tile_cnt[ty * self.ntx + tx], 1)

    @ti.kernel
    def _prefix(self) -> ti.i32:
        total = 0
        ti.loop_config(serialize=True)
        for t in range(self.ntx * self.nty):
            self.tile_start[t] = total
            self.tile_fill[t] = 0
            total += self.tile_cnt[t]
        return total

    @ti.kernel
    def _fill(self, lst: ti.template(), n: ti.i32):
        """List every splat in the tiles it touches (order within a tile is
        arbitrary; every per-pixel reduction below is order-independent)."""
        for i in range(n):
            t0, t1, u0, u1 = self._tile_range(i)
            for ty in range(u0, u1):
                for tx in range(t0, t1):
                    t = ty * self.ntx + tx
                    slot = ti.atomic_add(self.tile_fill[t], 1)
                    lst[self.tile_start[t] + slot] = i

    @ti.func
    def _tile_off_max(self, tx0: ti.i32, tx1: ti.i32, ty0: ti.i32, ty1: ti.i32) -> ti.i32:
        m = 0
        for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
            m = ti.max(m, self.depth_off[px, py])
        return m

    @ti.func
    def _culled(self, i: ti.i32, off_max: ti.i32) -> ti.i32:
        # 1e-3 relative margin: far above the rounding of a ray's depth; a
        # splat crossing the near plane has zmin < 0, negative bits, never culled
        return ti.bit_cast(self.sf_zmin[i] * (1.0 - 1e-3), ti.i32) > off_max
