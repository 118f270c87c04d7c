"""The baseline point rasteriser: one z-buffered pixel square per point."""

import numpy as np
import taichi as ti

from ..field_io import load_fields
from .camera import Camera
from .constants import NO_ID
from .shading import Shading
from .target import RasterTarget

__all__ = ["PointRenderer"]


@ti.data_oriented
class PointRenderer(RasterTarget):
    """Baseline: each point a fixed `point_size` x `point_size` pixel square,
    z-buffered; Lambert/Blinn-Phong shading from the per-point normal when
    given (two-sided, back faces in the interior colour), flat otherwise."""

    def __init__(self, width: int, height: int, capacity: int, point_size: int = 1, *, shading: Shading | None = None):
        super().__init__(width, height, 1, shading)
        if capacity < 1:
            raise ValueError("capacity must be positive")
        if point_size < 1:
            raise ValueError("point_size must be >= 1")
        self.capacity = int(capacity)
        self.point_size = int(point_size)
        self._inputs = None

    def _input_fields(self):
        if self._inputs is None:
            self._inputs = tuple(ti.Vector.field(3, ti.f32, shape=self.capacity) for _ in range(4))
        return self._inputs

    def render(self, camera: Camera, centers, normals=None, colors=None, interior_colors=None, n: int | None = None, lights=None, **_ignored):
        """Draw the first n points. `normals` may be None (flat shading).
        Extra keyword arguments (e.g. axes) are ignored so the call can mirror
        SplatRenderer.render."""
        if n is None:
            n = centers.shape[0]
        n = int(n)
        if n > self.capacity:
            raise ValueError(f"n={n} exceeds the renderer capacity {self.capacity}")
        if normals is None:
            normals = np.zeros(3, np.float32)
        if colors is None:
            colors = np.array([0.8, 0.8, 0.8], np.float32)
        if interior_colors is None:
            interior_colors = np.asarray(self.shading.default_interior, np.float32)
        arrays = (centers, normals, colors, interior_colors)
        if all(isinstance(a, ti.Field) for a in arrays):
            fields = arrays
        else:
            fields, pairs = self._input_fields(), []
            for a, f in zip(arrays, fields):
                if isinstance(a, ti.Field):
                    a = a.to_numpy()[:n]
                a = np.asarray(a, np.float32)
                if a.shape == (3,):
                    a = np.broadcast_to(a, (n, 3))
                buf = np.zeros((self.capacity, 3), np.float32)
                buf[:n] = a[:n]
                pairs.append((f, buf))
            load_fields(pairs)  # one kernel for the four
        self._upload_uniforms(camera, lights)
        self._clear_common()
        if n > 0:
            self._points_depth(fields[0], n)
        self._points_resolve(*fields)
        self._draw_tools()
        return self

    def render_like_splats(self, camera: Camera, centers, axes_u, axes_v, normals, colors, interior_colors=None, n: int | None = None, lights=None):
        """SplatRenderer.render's signature; the axes are ignored."""
        return self.render(camera, centers, normals, colors, interior_colors, n=n, lights=lights)

    @ti.func
    def _point_pixel(self, p: ti.math.vec3):
        pc = self._world_to_cam(p)
        ok = pc[2] > self.cam_par[2]
        x = -1
        y = -1
        if ok:
            x = ti.cast(ti.floor(self._screen_x(pc[0] / pc[2]) + 0.5), ti.i32) - (self.point_size - 1) // 2
            y = ti.cast(ti.floor(self._screen_y(pc[1] / pc[2]) + 0.5), ti.i32) - (self.point_size - 1) // 2
        return ok, pc[2], x, y

    @ti.kernel
    def _points_depth(self, c: ti.template(), n: ti.i32):
        for i in range(n):
            ok, z, x, y = self._point_pixel(c[i])
            if ok:
                for dx, dy in ti.ndrange(self.point_size, self.point_size):
                    px, py = x + dx, y + dy
                    if 0 <= px < self.wi and 0 <= py < self.hi:
                        ti.atomic_min(self.depth_id[px, py], self._depth_key(z, i))

    @ti.kernel
    def _points_resolve(self, c: ti.template(), nrm: ti.template(), col: ti.template(), icol: ti.template()):
        for px, py in self.color_hi:
            self._unpack_depth_id(px, py)
            i = self.id_hi[px, py]
            has_obj = i != NO_ID
            obj = ti.math.vec3(0.0)
            zf = ti.bit_cast(self.depth[px, py], ti.f32)
            if has_obj:
                dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
                view = (-dw).normalized()
                ni = nrm[i]
                albedo = col[i]
                nn = view
                if ni.norm_sqr() > 0.0:
                    nn = ni.normalized()
                    if nn.dot(view) < 0.0:
                        nn = -nn
                        albedo = icol[i]
                obj = self._blinn_phong(nn, albedo, view)
            # points render at ss = 1: the output pixel itself, no downsample pass
            self.image[px, py] = ti.math.clamp(self._ground_or_background(px, py, has_obj, zf, obj), 0.0, 1.0)
            self.ids[px, py] = -1 if i == NO_ID else i
            self.depth_out[px, py] = zf
