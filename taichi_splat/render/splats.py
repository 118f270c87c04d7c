"""Headless surface-splat rasteriser in Taichi (METHOD.md section 7).

Three passes, after Botsch, Hornung, Zwicker, Kobbelt 2005 ("High-quality
surface splatting on today's GPUs") and Zwicker et al. 2001:

1. visibility: every splat's elliptical disk is bounded on screen; for each
   pixel of that box the pixel ray is intersected with the splat plane, giving
   local coordinates (s, t); where s^2 + t^2 <= 1 the nearest depth, offset by
   epsilon (a fraction of the splat radius), is kept with an atomic minimum;
2. blending: every splat whose depth at a pixel lies within that offset depth
   accumulates w = kernel(s^2 + t^2) times its colour and normal, and w;
3. shading: the sums are normalised and shaded (Blinn-Phong, several lights,
   two-sided: a splat seen from behind contributes its interior colour), the
   optional checker ground plane and the background are composited and the
   supersampled image is box-filtered down.

Each splat's box is the exact screen extent of its projected ellipse; the
splats are binned into 16 x 16 pixel tiles and one thread runs all three
passes for a tile, so no pixel update needs an atomic. Depths are compared as
the integer bit patterns of positive floats and the blending sums are
fixed-point integers, so a frame is bit-for-bit deterministic whatever the
order of a tile's list or of the threads.

Image convention: Taichi fields are indexed [x, y] with y = 0 the bottom row
(what ``ti.ui.Canvas.set_image`` expects); the ``*_numpy`` helpers return
arrays with row 0 the top of the image.
"""


import math

import numpy as np
import taichi as ti

from ..field_io import load_fields
from .camera import Camera
from .constants import DEPTH_FAR_BITS, FIXED, NO_ID, NO_KEY, TILE
from .pinholes import PinholeFill
from .shading import Shading
from .splat_binning import CLIP_LINES, FRONT, OPEN, RIM_COS2, SplatBinning  # noqa: F401 (flags used by the passes)
from .target import RasterTarget

KERNEL_FLOOR = 1.0 / 4096.0  # smallest blending weight (the kernel's rim), 16 fixed-point units

__all__ = ["SplatRenderer"]


@ti.func
def _round_fixed(x):
    """round(x * FIXED) as i32, halves away from zero, exactly as ti.round
    (|x * FIXED| < 2^24) but without a libm call per value."""
    y = x * FIXED
    i = ti.cast(y, ti.i32)  # truncation
    f = y - ti.cast(i, ti.f32)  # exact
    return i + ti.select(f >= 0.5, 1, 0) - ti.select(f <= -0.5, 1, 0)


@ti.data_oriented
class SplatRenderer(SplatBinning, PinholeFill, RasterTarget):
    """EWA-style surface-splat rasteriser.

    ``render(camera, centers, axes_u, axes_v, normals, colors, interior_colors, n)``
    takes ``ti.Vector.field(3, ti.f32, shape=(capacity,))`` fields (the first n
    entries are drawn) or numpy arrays (copied into internal fields). A splat is
    the ellipse {c + s u + t v : s^2 + t^2 <= 1}; a splat with a zero axis is
    skipped. ``depth_epsilon`` is the blending window as a fraction of each
    splat's larger semi-axis.

    Phong splatting: with ``normal_gradients=(du, dv)`` a splat's normal at
    (s, t) is n + s du + t dv (``frames.fit_normal_gradients``), so shading is
    smooth across a few thousand splats; without, each splat has its constant
    normal. The blending kernel (1 - s^2 - t^2)^2 falls to zero at the rim.

    Back faces: a splat facing away from the eye is culled unless it lies on
    an open surface (``open_splats``: per-splat flags, or True for all), where
    it shows the interior colour; a closed object never shows its inside.
    Splats smaller than a pixel are drawn at least at the pixel of their centre
    (a screen-space prefilter of ``prefilter_px`` high-res pixels), so far
    objects do not break up. ``fill_pinholes``: a background pixel nearly
    surrounded by covered ones takes their colour (pinholes.py).
    """

    def __init__(
        self,
        width: int,
        height: int,
        capacity: int,
        supersample: int = 1,
        *,
        shading: Shading | None = None,
        depth_epsilon: float = 1.0,
        prefilter_px: float = 0.5,
        fill_pinholes: bool = True,
    ):
        super().__init__(width, height, supersample, shading)
        if capacity < 1:
            raise ValueError("capacity must be positive")
        self.capacity = int(capacity)
        self.depth_epsilon = float(depth_epsilon)
        self.prefilter_px = float(prefilter_px)
        self.fill_pinholes = bool(fill_pinholes)
        self._init_pinholes()
        self.params = ti.field(ti.f32, shape=2)  # depth epsilon, prefilter radius (high-res pixels)
        self.depth_off = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.acc_w = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.acc_c = ti.Vector.field(3, ti.i32, shape=(self.wi, self.hi))
        self.acc_n = ti.Vector.field(3, ti.i32, shape=(self.wi, self.hi))
        self._inputs = None  # internal fields for numpy inputs, made on demand
        # (du, dv) for numpy gradients or none given (zeros), and open flags for numpy or
        # constant input: made with the other fields (each field made after a kernel
        # launch starts a new SNode tree, and Taichi's CPU backend holds at most 512)
        self._gradient_inputs = tuple(ti.Vector.field(3, ti.f32, shape=self.capacity) for _ in range(2))
        self._gradients_zero = True
        self._open_input = ti.field(ti.i32, shape=self.capacity)
        self._open_sent = None
        self._clip_input = ti.Matrix.field(CLIP_LINES, 3, ti.f32, shape=self.capacity)
        self._clips_sent = True  # unknown: the first frame without clips fills in NO_CLIP
        # per-splat frame, computed once per frame and shared by both passes
        self.sf_cc = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_pn = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_a = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_b = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_eps = ti.field(ti.f32, shape=self.capacity)
        self.sf_clip = ti.Matrix.field(CLIP_LINES, 3, ti.f32, shape=self.capacity)  # clip lines in the disk's (s, t)
        self.sf_bend = ti.Vector.field(3, ti.f32, shape=self.capacity)  # curvature (k_ss, k_st, k_tt): _ray_splat
        self.sf_zmin = ti.field(ti.f32, shape=self.capacity)  # nearest view depth of the ellipse
        self.sf_flags = ti.field(ti.i32, shape=self.capacity)  # FRONT: faces the eye; OPEN: on an open surface
        self.sf_px = ti.Vector.field(3, ti.f32, shape=self.capacity)  # projected centre (high-res pixels), prefilter radius
        # the blending inputs, copied so that the tile kernel reads only the
        # renderer's own fields: it is then compiled once, identically for
        # numpy and any field inputs (bit-identical frames either way)
        self.sf_n = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_du = ti.Vector.field(3, ti.f32, shape=self.capacity)  # normal gradient along s
        self.sf_pl = ti.Vector.field(3, ti.f32, shape=self.capacity)  # the disk's plane normal, on the shading normal's side
        self.sf_dv = ti.Vector.field(3, ti.f32, shape=self.capacity)  # and along t
        self.sf_col = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_icol = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_box = ti.Vector.field(4, ti.i32, shape=self.capacity)  # x0, x1, y0, y1 (empty: not drawn)
        # screen tiles: each splat is listed in every tile its box touches, and
        # one thread owns a tile, so no pixel update needs an atomic
        self.ntx = (self.wi + TILE - 1) // TILE
        self.nty = (self.hi + TILE - 1) // TILE
        self.tile_cnt = ti.field(ti.i32, shape=self.ntx * self.nty)
        self.tile_start = ti.field(ti.i32, shape=self.ntx * self.nty)
        self.tile_fill = ti.field(ti.i32, shape=self.ntx * self.nty)
        self._list_cap = 0
        self._tile_list = None

    # -- inputs ----------------------------------------------------------------
    def _input_fields(self):
        if self._inputs is None:
            self._inputs = tuple(ti.Vector.field(3, ti.f32, shape=self.capacity) for _ in range(6))
        return self._inputs

    def _as_fields(self, arrays, n):
        if all(isinstance(a, ti.Field) for a in arrays):
            for a in arrays:
                if a.shape[0] < n:
                    raise ValueError(f"field of shape {a.shape} holds fewer than n={n} splats")
            return arrays
        if n > self.capacity:
            raise ValueError(f"n={n} exceeds the renderer capacity {self.capacity}")
        fields = self._input_fields()
        pairs = []
        for a, f in zip(arrays, fields):
            if isinstance(a, ti.Field):
                a = a.to_numpy()[:n]
            a = np.asarray(a, dtype=np.float32)
            if a.shape == (3,):
                a = np.broadcast_to(a, (n, 3))
            if a.shape[0] < n or a.shape[1:] != (3,):
                raise ValueError(f"expected an array of shape ({n}, 3), got {a.shape}")
            buf = np.zeros((self.capacity, 3), np.float32)
            buf[:n] = a[:n]
            pairs.append((f, buf))
        load_fields(pairs)  # one kernel for the six
        return fields

    def _gradient_fields(self, gradients, n):
        """(du, dv) as fields: the caller's fields, numpy arrays copied in, or zeros."""
        if gradients is not None and all(isinstance(g, ti.Field) for g in gradients):
            return tuple(gradients)
        if gradients is None:
            if not self._gradients_zero:
                for f in self._gradient_inputs:
                    f.fill(0.0)
                self._gradients_zero = True
            return self._gradient_inputs
        for g, f in zip(gradients, self._gradient_inputs):
            g = g.to_numpy() if isinstance(g, ti.Field) else np.asarray(g, np.float32)
            if g.shape[0] < n or g.shape[1:] != (3,):
                raise ValueError(f"normal gradients: expected arrays of shape ({n}, 3), got {g.shape}")
            buf = np.zeros((self.capacity, 3), np.float32)
            buf[:n] = g[:n]
            f.from_numpy(buf)
        self._gradients_zero = False
        return self._gradient_inputs

    def _open_field(self, open_splats, n):
        """Per-splat open-surface flags as an i32 field (a bool: the same for all)."""
        if isinstance(open_splats, ti.Field):
            return open_splats
        if open_splats is None or isinstance(open_splats, (bool, np.bool_)):
            value = int(bool(open_splats))
            if self._open_sent != value:
                self._open_input.fill(value)
                self._open_sent = value
            return self._open_input
        flags = np.asarray(open_splats).reshape(-1)
        if flags.shape[0] < n:
            raise ValueError(f"open_splats: expected {n} flags, got {flags.shape[0]}")
        buf = np.zeros(self.capacity, np.int32)
        buf[:n] = flags[:n] != 0
        self._open_input.from_numpy(buf)
        self._open_sent = None
        return self._open_input

    def render(self, camera: Camera, centers, axes_u, axes_v, normals, colors, interior_colors=None, n: int | None = None, lights=None,
               *, normal_gradients=None, open_splats=None, clips=None):
        """Draw the first n splats; returns self (read ``image``, ``ids``,
        ``to_numpy()``). ``normal_gradients``: (du, dv) per splat (fields or
        arrays) for Phong splatting; ``open_splats``: per-splat flags (field,
        array) or a bool, where back faces show the interior colour; ``clips``:
        per-splat clip lines (a, b, e) (field or array, Splats.disk_clips)."""
        if n is None:
            n = centers.shape[0]
        n = int(n)
        if n > self.capacity and not isinstance(centers, ti.Field):
            raise ValueError(f"n={n} exceeds the renderer capacity {self.capacity}")
        if interior_colors is None:
            interior_colors = np.asarray(self.shading.default_interior, np.float32)
        c, u, v, nr, col, icol = self._as_fields((centers, axes_u, axes_v, normals, colors, interior_colors), n)
        du, dv = self._gradient_fields(normal_gradients, n)
        opened = self._open_field(open_splats, n)
        clip = self._clip_field(clips, n)
        self._upload_uniforms(camera, lights, [(self.params, (self.depth_epsilon, self.prefilter_px * self.ss))])
        self._setup(c, u, v, nr, col, icol, du, dv, opened, clip, n)
        total = int(self._prefix())
        if total > self._list_cap:
            self._list_cap = max(1 << 16, 1 << int(math.ceil(math.log2(total * 1.25))))
            self._tile_list = ti.field(ti.i32, shape=self._list_cap)
        lst = self._tile_list if self._tile_list is not None else self._empty_list()
        if total > 0:
            self._fill(lst, n)
        self._tiles(lst)
        if self.fill_pinholes:
            self._fill_pinholes()
        self._draw_tools()  # tools and obstacles (overlays.py): no launch when there are none
        if self.ss > 1:
            self._downsample()
        return self

    def _empty_list(self):
        self._list_cap = 1 << 16
        self._tile_list = ti.field(ti.i32, shape=self._list_cap)
        return self._tile_list

    @ti.kernel
    def _tiles(self, lst: ti.template()):
        """One thread per screen tile: clear its pixels, then

        1. visibility: nearest depth (true, and offset by epsilon) per pixel;
        2. blending: accumulate kernel-weighted colour and viewer-facing normal
           of every splat within epsilon of the visible surface;
        3. shading: normalise, shade, composite over ground and background.

        Depth keys are minima and the sums integers, so the result does not
        depend on the order of a tile's list."""
        ti.loop_config(block_dim=1)
        for t in range(self.ntx * self.nty):
            tx0 = (t % self.ntx) * TILE
            ty0 = (t // self.ntx) * TILE
            tx1 = ti.min(tx0 + TILE, self.wi)
            ty1 = ti.min(ty0 + TILE, self.hi)
            empty = False
            if ti.static(self.ss == 1):
                empty = self.tile_cnt[t] == 0
            if empty:  # no splat touches this tile: ground or background only
                for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                    colr = self._ground_or_background(px, py, False, 0.0, ti.math.vec3(0.0))
                    self.image[px, py] = ti.math.clamp(colr, 0.0, 1.0)
                    self.ids[px, py] = -1
                    self.depth_out[px, py] = ti.bit_cast(DEPTH_FAR_BITS, ti.f32)
            else:
                for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                    self.depth_id[px, py] = ti.i64(NO_KEY)
                    self.depth_off[px, py] = DEPTH_FAR_BITS
                    self.acc_w[px, py] = 0
                    self.acc_c[px, py] = ti.math.ivec3(0)
                    self.acc_n[px, py] = ti.math.ivec3(0)
                k0 = self.tile_start[t]
                k1 = k0 + self.tile_cnt[t]
                # splats facing the eye first, then the others; a splat wholly
                # behind the tile's farthest blending window (depth_off >= depth)
                # can change neither buffer (e.g. the back of a closed surface)
                off_max = DEPTH_FAR_BITS
                for sweep in ti.static(range(2)):
                    if ti.static(sweep == 1):
                        off_max = self._tile_off_max(tx0, tx1, ty0, ty1)
                    for k in range(k0, k1):
                        i = lst[k]
                        if (self.sf_flags[i] & FRONT) != ti.static(FRONT if sweep == 0 else 0) or self._culled(i, off_max):
                            continue
                        b = self.sf_box[i]
                        cc, pn, a, bb, eps = self.sf_cc[i], self.sf_pn[i], self.sf_a[i], self.sf_b[i], self.sf_eps[i]
                        cpx, clip, bend = self.sf_px[i], self.sf_clip[i], self.sf_bend[i]
                        for px in range(ti.max(b[0], tx0), ti.min(b[1], tx1)):
                            for py in range(ti.max(b[2], ty0), ti.min(b[3], ty1)):
                                inside, z, r2, s, tt = self._ray_splat(px, py, cc, pn, a, bb, cpx, clip, bend)
                                if inside:
                                    key = self._depth_key(z, i)
                                    if key < self.depth_id[px, py]:
                                        self.depth_id[px, py] = key
                                    zo = ti.bit_cast(z + eps, ti.i32)
                                    if zo < self.depth_off[px, py]:
                                        self.depth_off[px, py] = zo
                off_max = self._tile_off_max(tx0, tx1, ty0, ty1)
                for k in range(k0, k1):
                    i = lst[k]
                    if self._culled(i, off_max):
                        continue
                    b = self.sf_box[i]
                    cc, pn, a, bb = self.sf_cc[i], self.sf_pn[i], self.sf_a[i], self.sf_b[i]
                    cpx, clip, bend = self.sf_px[i], self.sf_clip[i], self.sf_bend[i]
                    ni, du, dv = self.sf_n[i], self.sf_du[i], self.sf_dv[i]
                    open_surface = (self.sf_flags[i] & OPEN) != 0
                    for px in range(ti.max(b[0], tx0), ti.min(b[1], tx1)):
                        for py in range(ti.max(b[2], ty0), ti.min(b[3], ty1)):
                            inside, z, r2, s, tt = self._ray_splat(px, py, cc, pn, a, bb, cpx, clip, bend)
                            zb = ti.bit_cast(z, ti.i32)
                            if inside and zb <= self.depth_off[px, py]:
                                # zero at the rim, so overlapping splats blend without a step;
                                # the floor keeps a rim pixel's weight above the fixed-point unit
                                w = ti.max((1.0 - r2) * (1.0 - r2), KERNEL_FLOOR)
                                dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
                                albedo = self.sf_col[i]
                                nf = ni + s * du + tt * dv  # Phong splatting: the splat's linear normal field
                                if self.sf_pl[i].dot(dw) > 0.0 and open_surface:  # an open surface's inside
                                    albedo = self.sf_icol[i]
                                    nf = -nf
                                if nf.dot(dw) > 0.0:  # facing away (the field tilts past the silhouette, or a
                                    # kept rim disk): edge-on, as the surface is where it turns away
                                    nf -= nf.dot(dw) / dw.norm_sqr() * dw
                                # plain load and store: this thread owns the pixel
                                self.acc_w[px, py] = self.acc_w[px, py] + _round_fixed(w)
                                self.acc_c[px, py] = self.acc_c[px, py] + _round_fixed(w * albedo)
                                self.acc_n[px, py] = self.acc_n[px, py] + _round_fixed(w * nf)
                for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                    self._unpack_depth_id(px, py)
                    wsum = self.acc_w[px, py]
                    has_obj = wsum > 0
                    obj = ti.math.vec3(0.0)
                    zf = ti.bit_cast(self.depth[px, py], ti.f32)
                    if has_obj:
                        inv = 1.0 / ti.cast(wsum, ti.f32)
                        albedo = ti.cast(self.acc_c[px, py], ti.f32) * inv
                        nsum = ti.cast(self.acc_n[px, py], ti.f32)
                        dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
                        view = (-dw).normalized()
                        nn = view
                        if nsum.norm_sqr() > 0.0:
                            nn = nsum.normalized()
                        obj = self._blinn_phong(nn, albedo, view)
                    colr = self._ground_or_background(px, py, has_obj, zf, obj)
                    if ti.static(self.ss == 1):  # the output pixel itself: no downsample pass
                        self.image[px, py] = ti.math.clamp(colr, 0.0, 1.0)
                        idv = self.id_hi[px, py]
                        self.ids[px, py] = -1 if idv == NO_ID else idv
                        self.depth_out[px, py] = zf
                    else:
                        self.color_hi[px, py] = colr
