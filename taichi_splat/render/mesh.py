"""A z-buffered triangle rasteriser for the skinned source meshes (render --draw mesh).

It draws into the same raster target as the splat rasteriser (camera, lights,
floor, background, tools, supersampling), so a mesh frame and a splat frame of
one scene compare pixel for pixel. Each triangle is bounded on screen and every
high-res pixel centre in its box casts its ray at it (Moeller-Trumbore); the
nearest hit wins by one 64-bit atomic minimum of (depth bits, triangle id), so
a frame is deterministic. The winner's vertex normals are interpolated at the
hit and shaded Blinn-Phong; a back face shows the object's interior colour
(the inside of a cut piece or an open mesh). Triangles with a corner behind
the near plane are skipped.
"""
import numpy as np
import taichi as ti

from .camera import Camera
from .constants import NO_ID
from .shading import Shading
from .target import RasterTarget

__all__ = ["MeshRenderer"]

vec3 = ti.types.vector(3, ti.f32)


@ti.data_oriented
class MeshRenderer(RasterTarget):
    """Triangles of up to `max_vertices` vertices and `max_faces` faces."""

    def __init__(self, width: int, height: int, max_vertices: int, max_faces: int, supersample: int = 1, *,
                 shading: Shading | None = None):
        super().__init__(width, height, supersample, shading)
        self.max_vertices, self.max_faces = max(int(max_vertices), 1), max(int(max_faces), 1)
        self.vertex = ti.Vector.field(3, ti.f32, self.max_vertices)
        self.vnormal = ti.Vector.field(3, ti.f32, self.max_vertices)
        self.face = ti.Vector.field(3, ti.i32, self.max_faces)
        self.fcolor = ti.Vector.field(3, ti.f32, self.max_faces)
        self.ficolor = ti.Vector.field(3, ti.f32, self.max_faces)

    def render(self, camera: Camera, vertices, normals, faces, colors, interior_colors, lights=None):
        """Draw the triangles `faces` (F, 3) of `vertices`/`normals` (V, 3), with a
        colour and an interior colour per face (F, 3)."""
        nv, nf = len(vertices), len(faces)
        if nv > self.max_vertices or nf > self.max_faces:
            raise ValueError(f"{nv} vertices / {nf} faces exceed the renderer's {self.max_vertices} / {self.max_faces}")
        f32 = lambda a, rows: np.ascontiguousarray(np.resize(np.asarray(a, np.float32), (max(rows, 1), 3)))  # noqa: E731
        self._load(nv, nf, f32(vertices, nv), f32(normals, nv), np.ascontiguousarray(
                   np.resize(np.asarray(faces, np.int32), (max(nf, 1), 3))), f32(colors, nf), f32(interior_colors, nf))
        self._upload_uniforms(camera, lights)
        self._clear_common()
        if nf:
            self._triangles_depth(nf)
        self._resolve()
        self._draw_tools()
        if self.ss > 1:
            self._downsample()
        return self

    @ti.kernel
    def _load(self, nv: ti.i32, nf: ti.i32, v: ti.types.ndarray(dtype=vec3, ndim=1),
              n: ti.types.ndarray(dtype=vec3, ndim=1), f: ti.types.ndarray(dtype=ti.types.vector(3, ti.i32), ndim=1),
              col: ti.types.ndarray(dtype=vec3, ndim=1), icol: ti.types.ndarray(dtype=vec3, ndim=1)):
        for i in range(nv):
            self.vertex[i], self.vnormal[i] = v[i], n[i]
        for i in range(nf):
            self.face[i], self.fcolor[i], self.ficolor[i] = f[i], col[i], icol[i]

    @ti.func
    def _hit(self, t: ti.i32, dw: ti.math.vec3):
        """Ray from the eye along dw (camera z = 1) against triangle t: hit, depth
        (camera z) and barycentric (b1, b2)."""
        f = self.face[t]
        a, b, c = self.vertex[f[0]], self.vertex[f[1]], self.vertex[f[2]]
        e1, e2 = b - a, c - a
        p = dw.cross(e2)
        det = e1.dot(p)
        hit = False
        z, u, v = 0.0, 0.0, 0.0
        if ti.abs(det) > 1e-30:
            inv = 1.0 / det
            s = self.cam_vec[0] - a
            u = s.dot(p) * inv
            q = s.cross(e1)
            v = dw.dot(q) * inv
            z = e2.dot(q) * inv
            hit = u >= 0.0 and v >= 0.0 and u + v <= 1.0 and z > self.cam_par[2]
        return hit, z, u, v

    @ti.kernel
    def _triangles_depth(self, nf: ti.i32):
        for t in range(nf):
            f = self.face[t]
            lo = ti.math.vec2(1e30, 1e30)
            hi = ti.math.vec2(-1e30, -1e30)
            front = True
            for k in ti.static(range(3)):
                pc = self._world_to_cam(self.vertex[f[k]])
                if pc[2] <= self.cam_par[2]:
                    front = False
                else:
                    sx, sy = self._screen_x(pc[0] / pc[2]), self._screen_y(pc[1] / pc[2])
                    lo = ti.min(lo, ti.math.vec2(sx, sy))
                    hi = ti.max(hi, ti.math.vec2(sx, sy))
            if front:
                x0 = ti.max(ti.cast(ti.ceil(lo[0]), ti.i32), 0)
                x1 = ti.min(ti.cast(ti.floor(hi[0]), ti.i32), self.wi - 1)
                y0 = ti.max(ti.cast(ti.ceil(lo[1]), ti.i32), 0)
                y1 = ti.min(ti.cast(ti.floor(hi[1]), ti.i32), self.hi - 1)
                for px, py in ti.ndrange((x0, x1 + 1), (y0, y1 + 1)):
                    dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
                    hit, z, _u, _v = self._hit(t, dw)
                    if hit:
                        ti.atomic_min(self.depth_id[px, py], self._depth_key(z, t))

    @ti.kernel
    def _resolve(self):
        for px, py in self.color_hi:
            self._unpack_depth_id(px, py)
            t = self.id_hi[px, py]
            has_obj = t != NO_ID
            obj = ti.math.vec3(0.0)
            zf = ti.bit_cast(self.depth[px, py], ti.f32)
            if has_obj:
                dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
                view = (-dw).normalized()
                _hit, _z, u, v = self._hit(t, dw)
                f = self.face[t]
                a, b, c = self.vertex[f[0]], self.vertex[f[1]], self.vertex[f[2]]
                nn = (1.0 - u - v) * self.vnormal[f[0]] + u * self.vnormal[f[1]] + v * self.vnormal[f[2]]
                geo = (b - a).cross(c - a)
                albedo = self.fcolor[t]
                if geo.dot(view) < 0.0:  # a back face: the inside
                    albedo = self.ficolor[t]
                    nn = -nn
                if nn.norm_sqr() > 0.0:
                    nn = nn.normalized()
                else:
                    nn = view
                if nn.dot(view) < 0.0:
                    nn = view
                obj = self._blinn_phong(nn, albedo, view)
            colr = self._ground_or_background(px, py, has_obj, zf, obj)
            if ti.static(self.ss == 1):  # the output pixel itself: no downsample pass
                self.image[px, py] = ti.math.clamp(colr, 0.0, 1.0)
                self.ids[px, py] = -1 if t == NO_ID else t
                self.depth_out[px, py] = zf
            else:
                self.color_hi[px, py] = colr
