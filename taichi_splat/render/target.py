"""The raster target both rasterisers draw into: buffers, uniforms, outputs."""

import math

import numpy as np
import taichi as ti

from .. import runtime
from ..field_io import load_fields
from .camera import Camera, _normalize, _vec3
from .constants import MAX_LIGHTS, NO_ID, NO_KEY
from .floor import Floor
from .overlays import Overlays
from .shading import DEFAULT_LIGHTS, BlinnPhong, Light, Shading


@ti.data_oriented
class RasterTarget(BlinnPhong, Overlays, Floor):
    """Image buffers, camera and shading uniforms, ray helpers, the supersample
    resolve and the outputs (image, ids, depth, picking) shared by both rasterisers;
    tools and obstacles (``set_tools``) are drawn over the finished colour by a
    depth-tested pass (overlays.py) before the resolve."""

    def __init__(self, width: int, height: int, supersample: int = 1, shading: Shading | None = None):
        runtime.ensure_init()
        if width < 1 or height < 1:
            raise ValueError("image size must be positive")
        if supersample < 1:
            raise ValueError("supersample must be >= 1")
        self.width, self.height, self.ss = int(width), int(height), int(supersample)
        self.wi, self.hi = self.width * self.ss, self.height * self.ss
        self.shading = shading or Shading()
        self.lights: tuple[Light, ...] = DEFAULT_LIGHTS

        # camera: origin, right, up, forward | tan_x, tan_y, near
        self.cam_vec = ti.Vector.field(3, ti.f32, shape=4)
        self.cam_par = ti.field(ti.f32, shape=3)
        # lights
        self.light_dir = ti.Vector.field(3, ti.f32, shape=MAX_LIGHTS)
        self.light_col = ti.Vector.field(3, ti.f32, shape=MAX_LIGHTS)
        self.n_lights = ti.field(ti.i32, shape=())
        # shading: ambient, specular, shininess, ground_on, ground_y, checker, fade
        self.shade_par = ti.field(ti.f32, shape=7)
        # background, ground colour a, ground colour b, default interior
        self.shade_col = ti.Vector.field(3, ti.f32, shape=4)

        # high-resolution buffers
        # (bits of the nearest view depth << 32) | id of that primitive: one
        # 64-bit atomic minimum gives depth and winner consistently
        self.depth_id = ti.field(ti.i64, shape=(self.wi, self.hi))
        self.depth = ti.field(ti.i32, shape=(self.wi, self.hi))  # bits of nearest view depth (unpacked)
        self.id_hi = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.color_hi = ti.Vector.field(3, ti.f32, shape=(self.wi, self.hi))
        # outputs
        self.image = ti.Vector.field(3, ti.f32, shape=(self.width, self.height))
        self.ids = ti.field(ti.i32, shape=(self.width, self.height))
        self.depth_out = ti.field(ti.f32, shape=(self.width, self.height))
        self.camera: Camera | None = None
        self._uploaded: list = []  # uniforms as last sent to the fields
        self._init_overlays()

    # -- uniforms --------------------------------------------------------------
    def _upload_uniforms(self, camera: Camera, lights, extra=()) -> None:
        """Camera, lights and shading (and a rasteriser's `extra` (field, array) pairs)
        into their fields: all in one kernel launch when any changed (field_io)."""
        f, r, u = camera.basis()
        self.camera = camera.copy()
        vec = np.stack([camera.position, r, u, f]).astype(np.float32)
        tx, ty = camera.tan_half_fov(self.width / self.height)
        par = np.array([tx, ty, camera.near], np.float32)
        lights = tuple(lights) if lights is not None else self.lights
        if not 1 <= len(lights) <= MAX_LIGHTS:
            raise ValueError(f"between 1 and {MAX_LIGHTS} lights are supported")
        ld = np.zeros((MAX_LIGHTS, 3), np.float32)
        lc = np.zeros((MAX_LIGHTS, 3), np.float32)
        for k, lt in enumerate(lights):
            ld[k] = _normalize(_vec3(lt.direction))
            lc[k] = _vec3(lt.color)
        sh = self.shading
        gy = 0.0 if sh.ground_y is None else float(sh.ground_y)
        spar = np.array(
            [
                sh.ambient,
                sh.specular,
                sh.shininess,
                0.0 if sh.ground_y is None else 1.0,
                gy,
                sh.checker_size,
                sh.ground_fade,
            ],
            np.float32,
        )
        scol = np.stack([_vec3(sh.background), _vec3(sh.ground_colors[0]), _vec3(sh.ground_colors[1]), _vec3(sh.default_interior)]).astype(np.float32)
        pairs = [(self.cam_vec, vec), (self.cam_par, par), (self.light_dir, ld), (self.light_col, lc),
                 (self.shade_par, spar), (self.shade_col, scol), (self.n_lights, len(lights)), *extra]
        values = [np.asarray(a, np.float64) for _, a in pairs]
        last = self._uploaded
        if len(last) != len(values) or not all(np.array_equal(a, b) for a, b in zip(last, values)):
            load_fields(pairs)
            self._uploaded = values
        self._upload_tools(camera)

    # -- Taichi helpers -----------------------------------------------------------
    @ti.func
    def _pixel_dir_cam(self, px: ti.i32, py: ti.i32) -> ti.math.vec3:
        """Camera-space ray direction (unit z) through the centre of a high-res pixel."""
        sx = (2.0 * (ti.cast(px, ti.f32) + 0.5) / self.wi - 1.0) * self.cam_par[0]
        sy = (2.0 * (ti.cast(py, ti.f32) + 0.5) / self.hi - 1.0) * self.cam_par[1]
        return ti.math.vec3(sx, sy, 1.0)

    @ti.func
    def _cam_to_world_dir(self, d: ti.math.vec3) -> ti.math.vec3:
        return d[0] * self.cam_vec[1] + d[1] * self.cam_vec[2] + d[2] * self.cam_vec[3]

    @ti.func
    def _world_to_cam(self, p: ti.math.vec3) -> ti.math.vec3:
        d = p - self.cam_vec[0]
        return ti.math.vec3(d.dot(self.cam_vec[1]), d.dot(self.cam_vec[2]), d.dot(self.cam_vec[3]))

    @ti.func
    def _world_to_cam_dir(self, d: ti.math.vec3) -> ti.math.vec3:
        return ti.math.vec3(d.dot(self.cam_vec[1]), d.dot(self.cam_vec[2]), d.dot(self.cam_vec[3]))

    @ti.func
    def _screen_x(self, sx: ti.f32) -> ti.f32:
        """Continuous high-res pixel index whose centre is at tangent sx."""
        return (sx / self.cam_par[0] + 1.0) * 0.5 * self.wi - 0.5

    @ti.func
    def _screen_y(self, sy: ti.f32) -> ti.f32:
        return (sy / self.cam_par[1] + 1.0) * 0.5 * self.hi - 0.5


    @ti.kernel
    def _clear_common(self):
        for px, py in self.depth:
            self.depth_id[px, py] = ti.i64(NO_KEY)

    @ti.func
    def _depth_key(self, z: ti.f32, i: ti.i32) -> ti.i64:
        return (ti.cast(ti.bit_cast(z, ti.i32), ti.i64) << 32) | ti.cast(i, ti.i64)

    @ti.func
    def _unpack_depth_id(self, px: ti.i32, py: ti.i32):
        key = self.depth_id[px, py]
        self.depth[px, py] = ti.cast(key >> 32, ti.i32)
        self.id_hi[px, py] = ti.cast(key & 0x7FFFFFFF, ti.i32)

    @ti.kernel
    def _downsample(self):
        """Box-filter the supersampled colour; ids and depth from the centre sample."""
        s = ti.static(self.ss)
        for x, y in self.image:
            acc = ti.math.vec3(0.0)
            for i, j in ti.ndrange(s, s):
                acc += self.color_hi[x * s + i, y * s + j]
            self.image[x, y] = ti.math.clamp(acc / (s * s), 0.0, 1.0)
            cx, cy = x * s + s // 2, y * s + s // 2
            idv = self.id_hi[cx, cy]
            self.ids[x, y] = -1 if idv == NO_ID else idv
            self.depth_out[x, y] = ti.bit_cast(self.depth[cx, cy], ti.f32)

    # -- outputs -------------------------------------------------------------
    @ti.kernel
    def _to_u8(self, out: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        """The image as uint8 straight into a numpy (H, W, 3) array, row 0 the top."""
        for x, y in self.image:
            c = ti.math.clamp(self.image[x, y], 0.0, 1.0) * 255.0 + 0.5
            for k in ti.static(range(3)):
                out[self.height - 1 - y, x, k] = ti.cast(c[k], ti.u8)

    def to_numpy(self) -> np.ndarray:
        """The last frame as uint8 (H, W, 3), row 0 the top."""
        out = np.empty((self.height, self.width, 3), np.uint8)
        self._to_u8(out)
        return out

    def ids_numpy(self) -> np.ndarray:
        """Winning primitive id per pixel (H, W) int32, -1 for background; row 0 the top."""
        return self.ids.to_numpy().T[::-1].copy()

    def depth_numpy(self) -> np.ndarray:
        """View depth of the nearest surface per pixel (H, W) float32, inf for background."""
        d = self.depth_out.to_numpy().T[::-1].copy()
        d[d >= np.finfo(np.float32).max] = np.inf
        return d

    def mask(self) -> np.ndarray:
        """Object coverage (H, W) bool."""
        return self.ids_numpy() >= 0

    def save_png(self, path) -> None:
        import imageio.v3 as iio

        iio.imwrite(path, self.to_numpy())

    def pick(self, u01: float, v01: float) -> tuple[int, np.ndarray | None]:
        """Primitive id and world point under normalised image coordinates
        (u to the right, v = 0 at the bottom, as ti.ui's cursor)."""
        x = int(np.clip(math.floor(u01 * self.width), 0, self.width - 1))
        y = int(np.clip(math.floor(v01 * self.height), 0, self.height - 1))
        pid = int(self.ids[x, y])
        if pid < 0 or self.camera is None:
            return -1, None
        z = float(self.depth_out[x, y])
        d = self.camera.ray_through((x + 0.5) / self.width, (y + 0.5) / self.height, self.width / self.height)
        return pid, self.camera.position + z * d
