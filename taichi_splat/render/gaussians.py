"""Gaussian-splat captures drawn as they were captured (METHOD.md section 9).

The 3DGS rasteriser's equations (Kerbl et al. 2023, eqs. 2-3; EWA splatting,
Zwicker et al. 2001), in Taichi:

1. per Gaussian: its covariance now, ``Sigma = A A^T`` with A its three scaled
   axes (the disk's deformed frame times its rest standard deviations: F Sigma_0
   F^T of the disk's local deformation F), projected as ``Sigma' = J W Sigma W^T
   J^T`` with 0.3 px^2 added to the diagonal, its conic (the inverse), a 3-sigma
   pixel box, and its colour: the SH of degree 0-3 evaluated for the view
   direction turned into the rest frame (the rotation of the disk's frame), 0.5 + sum c Y,
   clamped at 0;
2. the Gaussians sorted by view depth (NumPy's stable argsort of the centres'
   depths) and listed per 16 x 16 pixel tile in that order;
3. one thread per tile composites every pixel front to back:
   ``alpha = min(0.99, opacity exp(-d^T Sigma'^-1 d / 2))`` inside the 3-sigma
   ellipse (the reference rasteriser evaluates a Gaussian over the whole of every
   tile its 3-sigma circle touches; beyond 3 sigma alpha is under 1.1 % of the
   opacity), skipped below 1/255, ``C += T alpha c``, ``T *= 1 - alpha``, stopping before T falls under
   1e-4; then ``C + T background``.

A 2DGS Gaussian (no third axis) is evaluated instead where the pixel ray meets
its plane, ``exp(-(u^2 + v^2) / 2)``, with the 2DGS paper's screen-space floor
(the larger of that and ``exp(-|x - c|^2)``, a low-pass of sqrt(2)/2 px).

The background is an image and a depth per pixel (the opaque renderer's frame:
floor, tools and sampled meshes): a pixel's compositing stops at the first
Gaussian behind that depth, so captures and opaque objects hide each other.
"""
import numpy as np
import taichi as ti

from ..field_io import load_fields
from .camera import Camera
from .constants import TILE
from .target import RasterTarget

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
LOW_PASS = 0.3       # pixels^2 added to the projected covariance
SIGMAS = 3.0         # a Gaussian is cut at 3 standard deviations (its ellipse and that ellipse's box)
CUT_POWER = -0.5 * SIGMAS * SIGMAS
SH_MAX = 16

__all__ = ["GaussianRenderer"]


@ti.func
def _sh_color(sh: ti.template(), i: ti.i32, degree: ti.i32, d: ti.math.vec3) -> ti.math.vec3:
    """0.5 + sum_k c_k Y_k(d) for Gaussian i (the 3DGS reference's order and signs)."""
    x, y, z = d[0], d[1], d[2]
    c = 0.28209479177387814 * sh[i, 0]
    if degree >= 1:
        c += 0.4886025119029199 * (-y * sh[i, 1] + z * sh[i, 2] - x * sh[i, 3])
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        c += (1.0925484305920792 * xy * sh[i, 4] - 1.0925484305920792 * yz * sh[i, 5]
              + 0.31539156525252005 * (2.0 * zz - xx - yy) * sh[i, 6] - 1.0925484305920792 * xz * sh[i, 7]
              + 0.5462742152960396 * (xx - yy) * sh[i, 8])
        if degree >= 3:
            c += (-0.5900435899266435 * y * (3.0 * xx - yy) * sh[i, 9] + 2.890611442640554 * xy * z * sh[i, 10]
                  - 0.4570457994644658 * y * (4.0 * zz - xx - yy) * sh[i, 11]
                  + 0.3731763325901154 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[i, 12]
                  - 0.4570457994644658 * x * (4.0 * zz - xx - yy) * sh[i, 13]
                  + 1.445305721320277 * z * (xx - yy) * sh[i, 14]
                  - 0.5900435899266435 * x * (xx - 3.0 * yy) * sh[i, 15])
    return ti.max(c + 0.5, 0.0)


@ti.data_oriented
class GaussianRenderer(RasterTarget):
    """Draws Gaussians given per frame as disk frames (centre, axis_u = F t1 r,
    axis_v = F t2 r, normal) and once (``set_gaussians``) as their rest data: rest
    frame (t1, t2, n), radius r, standard deviations relative to r, opacity, SH
    coefficients in the rest frame, and which splats are Gaussians at all."""

    def __init__(self, width: int, height: int, capacity: int):
        super().__init__(width, height, 1, None)
        if capacity < 1:
            raise ValueError("capacity must be positive")
        self.capacity = n = int(capacity)
        vec = lambda: ti.Vector.field(3, ti.f32, shape=n)  # noqa: E731
        self.rest_t1, self.rest_t2, self.rest_n, self.rel = vec(), vec(), vec(), vec()
        self.radius = ti.field(ti.f32, shape=n)
        self.opacity = ti.field(ti.f32, shape=n)
        self.drawn = ti.field(ti.i32, shape=n)      # 1: a 3D Gaussian, 2: a 2D Gaussian, 0: not drawn here
        self.sh = ti.Vector.field(3, ti.f32, shape=(n, SH_MAX))
        self.degree = ti.field(ti.i32, shape=())
        self._inputs = tuple(vec() for _ in range(4))
        # per frame
        self.g_mean = ti.Vector.field(2, ti.f32, shape=n)
        self.g_conic = ti.Vector.field(3, ti.f32, shape=n)
        self.g_depth = ti.field(ti.f32, shape=n)
        self.g_color = ti.Vector.field(3, ti.f32, shape=n)
        self.g_cc, self.g_da, self.g_db, self.g_pn = vec(), vec(), vec(), vec()  # 2D Gaussians: plane and dual axes
        self.g_box = ti.Vector.field(4, ti.i32, shape=n)     # tile range x0, x1, y0, y1 (empty: not drawn)
        self.g_pbox = ti.Vector.field(4, ti.i32, shape=n)    # pixel range x0, x1, y0, y1 of its 3-sigma box
        self.order = ti.field(ti.i32, shape=n)
        self.ntx = (self.width + TILE - 1) // TILE
        self.nty = (self.height + TILE - 1) // TILE
        self.tile_cnt = ti.field(ti.i32, shape=self.ntx * self.nty)
        self.tile_start = ti.field(ti.i32, shape=self.ntx * self.nty)
        self.bg_color = ti.Vector.field(3, ti.f32, shape=(self.width, self.height))
        self.bg_depth = ti.field(ti.f32, shape=(self.width, self.height))
        # per-pixel compositing state (one thread owns a tile's pixels)
        self.px_trans = ti.field(ti.f32, shape=(self.width, self.height))
        self.px_col = ti.Vector.field(3, ti.f32, shape=(self.width, self.height))
        self.px_near = ti.field(ti.f32, shape=(self.width, self.height))
        self.px_done = ti.field(ti.i32, shape=(self.width, self.height))
        self.n_drawn = 0
        self._list_cap = 0
        self._tile_list = None

    # -- inputs ----------------------------------------------------------------
    def set_gaussians(self, rest_t1, rest_t2, rest_n, radius, rel_scales, opacity, sh, drawn) -> None:
        """Rest data of the first len(radius) splats: `drawn` 0 (not a Gaussian), 1 (3D), 2 (2D)."""
        n = len(radius)
        if n > self.capacity:
            raise ValueError(f"{n} Gaussians exceed the renderer capacity {self.capacity}")
        k = sh.shape[1]
        if k > SH_MAX:
            raise ValueError(f"SH of {k} coefficients: at most degree 3 ({SH_MAX})")
        pad = lambda a, shape: np.concatenate([np.asarray(a, np.float32), np.zeros((self.capacity - n,) + shape,  # noqa: E731
                                                                                   np.float32)])
        full = np.zeros((self.capacity, SH_MAX, 3), np.float32)
        full[:n, :k] = sh
        load_fields([*((field, pad(value, (3,))) for field, value in ((self.rest_t1, rest_t1), (self.rest_t2, rest_t2),
                                                                       (self.rest_n, rest_n), (self.rel, rel_scales))),
                     (self.radius, pad(radius, ())), (self.opacity, pad(opacity, ())), (self.sh, full),
                     (self.drawn, np.concatenate([np.asarray(drawn, np.int32), np.zeros(self.capacity - n, np.int32)])),
                     (self.degree, int(round(np.sqrt(k))) - 1)])
        self.n_drawn = n

    def _as_fields(self, arrays, n):
        if all(isinstance(a, ti.Field) for a in arrays):
            return arrays
        pairs = []
        for a, f in zip(arrays, self._inputs):
            a = a.to_numpy() if isinstance(a, ti.Field) else np.asarray(a, np.float32)
            buf = np.zeros((self.capacity, 3), np.float32)
            buf[:n] = a[:n]
            pairs.append((f, buf))
        load_fields(pairs)  # one kernel for the four
        return self._inputs

    def render(self, camera: Camera, centers, axes_u, axes_v, normals, background=None, background_depth=None):
        """Draw the Gaussians over `background` ((H, W, 3) uint8 or float in [0, 1],
        row 0 the top; default the shading's background colour) whose pixels lie at
        `background_depth` ((H, W) view depth, inf: nothing)."""
        n = self.n_drawn
        c, u, v, nr = self._as_fields((centers, axes_u, axes_v, normals), n)
        self._upload_uniforms(camera, None)
        self._set_background(background, background_depth)
        self._project(c, u, v, nr, n)
        depth = self.g_depth.to_numpy()[:n]
        visible = np.flatnonzero(np.isfinite(depth))
        order = visible[np.argsort(depth[visible], kind="stable")].astype(np.int32)
        buf = np.zeros(self.capacity, np.int32)
        buf[:len(order)] = order
        self.order.from_numpy(buf)
        total = int(self._count(len(order)))
        if total > self._list_cap or self._tile_list is None:
            self._list_cap = max(1 << 16, 1 << int(np.ceil(np.log2(max(total, 1) * 1.25))))
            self._tile_list = ti.field(ti.i32, shape=self._list_cap)
        self._fill(self._tile_list, len(order))
        self._composite(self._tile_list)
        return self

    def _set_background(self, background, depth):
        if background is None:
            background = np.broadcast_to(np.asarray(self.shading.background, np.float32), (self.height, self.width, 3))
        bg = np.asarray(background)
        bg = bg.astype(np.float32) / 255.0 if bg.dtype == np.uint8 else bg.astype(np.float32)
        d = np.full((self.height, self.width), np.inf, np.float32) if depth is None else np.asarray(depth, np.float32)
        load_fields([(self.bg_color, bg[::-1].transpose(1, 0, 2)),
                     (self.bg_depth, np.minimum(d, np.finfo(np.float32).max)[::-1].T)])

    # -- Taichi -------------------------------------------------------------------
    @ti.kernel
    def _project(self, c: ti.template(), u: ti.template(), v: ti.template(), nrm: ti.template(), n: ti.i32):
        """Per Gaussian: projected mean, conic, pixel box, depth (inf: not drawn), colour."""
        fx = 0.5 * self.width / self.cam_par[0]
        fy = 0.5 * self.height / self.cam_par[1]
        for i in range(n):
            kind = self.drawn[i]
            self.g_depth[i] = ti.math.inf
            self.g_box[i] = ti.math.ivec4(0, 0, 0, 0)
            t = self._world_to_cam(c[i])
            if kind != 0 and t[2] > self.cam_par[2]:
                r = self.radius[i]
                nn = nrm[i].normalized()
                a1 = self._world_to_cam_dir(u[i] * self.rel[i][0])
                a2 = self._world_to_cam_dir(v[i] * self.rel[i][1])
                a3 = self._world_to_cam_dir(nn * (self.rel[i][2] * r))
                # EWA: the Jacobian of the projection at the mean (its x/z, y/z clamped as the reference does)
                lx, ly = 1.3 * self.cam_par[0], 1.3 * self.cam_par[1]
                tz = t[2]
                tx = ti.math.clamp(t[0] / tz, -lx, lx) * tz
                ty = ti.math.clamp(t[1] / tz, -ly, ly) * tz
                j0 = ti.math.vec3(fx / tz, 0.0, -fx * tx / (tz * tz))
                j1 = ti.math.vec3(0.0, fy / tz, -fy * ty / (tz * tz))
                p1 = ti.math.vec2(j0.dot(a1), j1.dot(a1))
                p2 = ti.math.vec2(j0.dot(a2), j1.dot(a2))
                p3 = ti.math.vec2(j0.dot(a3), j1.dot(a3))
                cxx = p1[0] * p1[0] + p2[0] * p2[0] + p3[0] * p3[0] + LOW_PASS
                cxy = p1[0] * p1[1] + p2[0] * p2[1] + p3[0] * p3[1]
                cyy = p1[1] * p1[1] + p2[1] * p2[1] + p3[1] * p3[1] + LOW_PASS
                det = cxx * cyy - cxy * cxy
                if det > 0.0:
                    self.g_conic[i] = ti.math.vec3(cyy / det, -cxy / det, cxx / det)
                    # the exact box of the 3-sigma ellipse (half widths 3 sqrt of the diagonal)
                    hx = SIGMAS * ti.sqrt(cxx)
                    hy = SIGMAS * ti.sqrt(cyy)
                    mx = fx * t[0] / tz + 0.5 * self.width - 0.5
                    my = fy * t[1] / tz + 0.5 * self.height - 0.5
                    self.g_mean[i] = ti.math.vec2(mx, my)
                    px0 = ti.max(ti.cast(ti.ceil(mx - hx), ti.i32), 0)
                    px1 = ti.min(ti.cast(ti.floor(mx + hx), ti.i32) + 1, self.width)
                    py0 = ti.max(ti.cast(ti.ceil(my - hy), ti.i32), 0)
                    py1 = ti.min(ti.cast(ti.floor(my + hy), ti.i32) + 1, self.height)
                    self.g_pbox[i] = ti.math.ivec4(px0, px1, py0, py1)
                    x0, x1, y0, y1 = 0, 0, 0, 0
                    if px0 < px1 and py0 < py1:
                        x0, x1 = px0 // TILE, (px1 - 1) // TILE + 1
                        y0, y1 = py0 // TILE, (py1 - 1) // TILE + 1
                    if x0 < x1 and y0 < y1:
                        self.g_box[i] = ti.math.ivec4(x0, x1, y0, y1)
                        self.g_depth[i] = tz
                    if kind == 2:  # the plane's dual axes: s = off . da, t = off . db in standard deviations
                        uu, vv, uv = a1.dot(a1), a2.dot(a2), a1.dot(a2)
                        dd = uu * vv - uv * uv
                        if dd > 0.0:
                            self.g_da[i] = (vv * a1 - uv * a2) / dd
                            self.g_db[i] = (uu * a2 - uv * a1) / dd
                        else:
                            self.g_da[i] = ti.math.vec3(0.0)
                            self.g_db[i] = ti.math.vec3(0.0)
                        self.g_pn[i] = a1.cross(a2)
                        self.g_cc[i] = t
                    # the view direction in the rest frame: turned back by the rotation of the
                    # disk's frame (F t1, F t2 orthonormalised: exact for a rigid motion, and
                    # within the strain of the rotation of F otherwise; the export uses the polar)
                    e1 = u[i].normalized()
                    e3 = u[i].cross(v[i]).normalized()
                    e2 = e3.cross(e1)
                    d = (c[i] - self.cam_vec[0]).normalized()
                    local = ti.math.vec3(d.dot(e1), d.dot(e2), d.dot(e3))
                    rest_d = local[0] * self.rest_t1[i] + local[1] * self.rest_t2[i] + local[2] * self.rest_n[i]
                    self.g_color[i] = _sh_color(self.sh, i, self.degree[None], rest_d)

    @ti.kernel
    def _count(self, m: ti.i32) -> ti.i32:
        for t in self.tile_cnt:
            self.tile_cnt[t] = 0
        for k in range(m):
            b = self.g_box[self.order[k]]
            for ty in range(b[2], b[3]):
                for tx in range(b[0], b[1]):
                    ti.atomic_add(self.tile_cnt[ty * self.ntx + tx], 1)
        total = 0
        ti.loop_config(serialize=True)
        for t in range(self.ntx * self.nty):
            self.tile_start[t] = total
            total += self.tile_cnt[t]
        return total

    @ti.kernel
    def _fill(self, lst: ti.template(), m: ti.i32):
        """Each tile's list in depth order: one serial pass over the sorted Gaussians."""
        for t in self.tile_cnt:
            self.tile_cnt[t] = 0
        ti.loop_config(serialize=True)
        for k in range(m):
            i = self.order[k]
            b = self.g_box[i]
            for ty in range(b[2], b[3]):
                for tx in range(b[0], b[1]):
                    t = ty * self.ntx + tx
                    lst[self.tile_start[t] + self.tile_cnt[t]] = i
                    self.tile_cnt[t] += 1

    @ti.func
    def _alpha_2d(self, i: ti.i32, px: ti.i32, py: ti.i32, op: ti.f32) -> ti.f32:
        """A 2D Gaussian at a pixel: where the pixel ray meets its plane, with the
        2DGS screen-space floor exp(-|x - c|^2)."""
        d = self.g_mean[i] - ti.math.vec2(ti.cast(px, ti.f32), ti.cast(py, ti.f32))
        rho = 2.0 * d.norm_sqr()
        ray = self._pixel_dir_cam(px, py)
        pn = self.g_pn[i]
        den = ray.dot(pn)
        if den != 0.0:
            off = (self.g_cc[i].dot(pn) / den) * ray - self.g_cc[i]
            s, tt = off.dot(self.g_da[i]), off.dot(self.g_db[i])
            rho = ti.min(rho, s * s + tt * tt)
        return ti.min(ALPHA_MAX, op * ti.exp(-0.5 * rho))

    @ti.kernel
    def _composite(self, lst: ti.template()):
        """One thread per tile; the tile's Gaussians in depth order, each over the
        pixels of its box only, each pixel front to back until it is done (its
        transmittance would fall under T_MIN, or the background is nearer)."""
        ti.loop_config(block_dim=1)
        for t in range(self.ntx * self.nty):
            tx0 = (t % self.ntx) * TILE
            ty0 = (t // self.ntx) * TILE
            tx1 = ti.min(tx0 + TILE, self.width)
            ty1 = ti.min(ty0 + TILE, self.height)
            for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                self.px_trans[px, py] = 1.0
                self.px_col[px, py] = ti.math.vec3(0.0)
                self.px_near[px, py] = ti.math.inf
                self.px_done[px, py] = 0
                self.ids[px, py] = -1  # the Gaussian that takes the transmittance below 1/2
            left = (tx1 - tx0) * (ty1 - ty0)  # pixels not done yet
            k0 = self.tile_start[t]
            for k in range(k0, k0 + self.tile_cnt[t]):
                if left == 0:
                    break
                i = lst[k]
                b = self.g_pbox[i]
                zi = self.g_depth[i]
                q = self.g_conic[i]          # loaded once per Gaussian, not per pixel
                mean = self.g_mean[i]
                op = self.opacity[i]
                colr = self.g_color[i]
                flat = self.drawn[i] == 2
                for px in range(ti.max(b[0], tx0), ti.min(b[1], tx1)):
                    dx = mean[0] - ti.cast(px, ti.f32)
                    for py in range(ti.max(b[2], ty0), ti.min(b[3], ty1)):
                        if self.px_done[px, py] == 0:
                            if zi > self.bg_depth[px, py]:  # sorted: every later one is behind it too
                                self.px_done[px, py] = 1
                                left -= 1
                            else:
                                alpha = 0.0
                                if flat:
                                    alpha = self._alpha_2d(i, px, py, op)
                                else:
                                    dy = mean[1] - ti.cast(py, ti.f32)
                                    power = -0.5 * (q[0] * dx * dx + q[2] * dy * dy) - q[1] * dx * dy
                                    if power >= CUT_POWER:
                                        alpha = ti.min(ALPHA_MAX, op * ti.exp(power))
                                if alpha >= ALPHA_MIN:
                                    trans = self.px_trans[px, py]
                                    test = trans * (1.0 - alpha)
                                    if test < T_MIN:
                                        self.px_done[px, py] = 1
                                        left -= 1
                                    else:
                                        self.px_col[px, py] += trans * alpha * colr
                                        if trans >= 0.5 and test < 0.5:
                                            self.ids[px, py] = i
                                        self.px_trans[px, py] = test
                                        self.px_near[px, py] = ti.min(self.px_near[px, py], zi)
            for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                behind = self.bg_depth[px, py]
                self.image[px, py] = ti.math.clamp(self.px_col[px, py] + self.px_trans[px, py] * self.bg_color[px, py],
                                                   0.0, 1.0)
                near = self.px_near[px, py]
                self.depth_out[px, py] = ti.select(near < behind, near, behind)


@ti.kernel
def masked_axes(src_u: ti.template(), src_v: ti.template(), hidden: ti.template(), dst_u: ti.template(),
                dst_v: ti.template(), n: ti.i32):
    """The splat axes with those of the `hidden` splats zeroed (the opaque pass
    skips a splat with a zero axis: the Gaussians of a capture are drawn apart)."""
    for i in range(n):
        keep = hidden[i] == 0
        dst_u[i] = ti.select(keep, src_u[i], ti.math.vec3(0.0))
        dst_v[i] = ti.select(keep, src_v[i], ti.math.vec3(0.0))
