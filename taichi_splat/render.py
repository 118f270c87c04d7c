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
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import taichi as ti

from . import runtime

__all__ = [
    "Camera",
    "Light",
    "Shading",
    "DEFAULT_LIGHTS",
    "SplatRenderer",
    "PointRenderer",
    "coverage_mask",
    "hole_fraction",
    "iou",
    "sphere_silhouette",
    "mesh_silhouette",
    "tangent_frame",
    "splat_axes_from_deformation",
]

MAX_LIGHTS = 8
_DEPTH_FAR_BITS = 0x7F7FFFFF  # bit pattern of the largest finite f32
_NO_ID = 0x7FFFFFFF
_FIXED = 65536.0  # fixed-point scale of the blending sums (2^16)
_NO_KEY = (_DEPTH_FAR_BITS << 32) | _NO_ID  # packed (depth bits, id) of an empty pixel
_TILE = 16  # high-res pixels per side of a screen tile (splat rasteriser)


def _vec3(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(3)
    return a


def _normalize(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a)
    if n == 0.0:
        raise ValueError("cannot normalise a zero vector")
    return a / n


# ----------------------------------------------------------------------------
# Camera and lights
# ----------------------------------------------------------------------------
@dataclass
class Camera:
    """Pinhole camera; y is up. Angles in degrees.

    ``position`` is the eye, ``target`` the look-at point (the orbit centre),
    ``fov_y`` the full vertical field of view.
    """

    position: Sequence[float] = (0.0, 0.0, 3.0)
    target: Sequence[float] = (0.0, 0.0, 0.0)
    up: Sequence[float] = (0.0, 1.0, 0.0)
    fov_y: float = 45.0
    near: float = 1e-3

    def __post_init__(self) -> None:
        self.position = _vec3(self.position)
        self.target = _vec3(self.target)
        self.up = _vec3(self.up)
        self.fov_y = float(self.fov_y)
        if np.allclose(self.position, self.target):
            raise ValueError("camera position and target coincide")

    # -- frame ---------------------------------------------------------------
    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, up) unit vectors of the view."""
        f = _normalize(self.target - self.position)
        r = np.cross(f, self.up)
        if np.linalg.norm(r) < 1e-9:  # looking along up: pick any right vector
            alt = np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
            r = np.cross(f, alt)
        r = _normalize(r)
        u = np.cross(r, f)
        return f, r, u

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.position - self.target))

    def tan_half_fov(self, aspect: float) -> tuple[float, float]:
        ty = math.tan(math.radians(self.fov_y) * 0.5)
        return ty * aspect, ty

    # -- motion --------------------------------------------------------------
    def look_at(self, target, position=None, up=None) -> "Camera":
        self.target = _vec3(target)
        if position is not None:
            self.position = _vec3(position)
        if up is not None:
            self.up = _vec3(up)
        return self

    def orbit(self, yaw_deg: float, pitch_deg: float) -> "Camera":
        """Rotate the eye about the target: yaw about world up, pitch about the
        view's right axis (positive pitch raises the eye). Pitch is clamped
        so the eye never passes over a pole. Mutates and returns self."""
        off = self.position - self.target
        dist = np.linalg.norm(off)
        upw = _normalize(self.up)
        # spherical coordinates relative to up
        elev = math.asin(float(np.clip(np.dot(off, upw) / dist, -1.0, 1.0)))
        elev = float(np.clip(elev + math.radians(pitch_deg), -math.radians(89.0), math.radians(89.0)))
        horiz = off - np.dot(off, upw) * upw
        if np.linalg.norm(horiz) < 1e-12:
            horiz = self.basis()[1]
        horiz = _normalize(horiz)
        yaw = math.radians(yaw_deg)
        # rotate horiz about up by yaw (Rodrigues, horiz is perpendicular to up)
        side = np.cross(upw, horiz)
        horiz = math.cos(yaw) * horiz + math.sin(yaw) * side
        self.position = self.target + dist * (math.cos(elev) * horiz + math.sin(elev) * upw)
        return self

    def zoom(self, factor: float) -> "Camera":
        """Move the eye toward the target: the distance is divided by factor
        (factor > 1 zooms in). Mutates and returns self."""
        if factor <= 0:
            raise ValueError("zoom factor must be positive")
        self.position = self.target + (self.position - self.target) / float(factor)
        return self

    def pan(self, dx: float, dy: float) -> "Camera":
        """Translate eye and target along the view's right/up axes (world units)."""
        _, r, u = self.basis()
        d = dx * r + dy * u
        self.position = self.position + d
        self.target = self.target + d
        return self

    def copy(self) -> "Camera":
        return Camera(self.position.copy(), self.target.copy(), self.up.copy(), self.fov_y, self.near)

    @classmethod
    def framing(
        cls,
        bounds_min,
        bounds_max,
        *,
        direction=(0.55, 0.4, 1.0),
        fov_y: float = 40.0,
        aspect: float = 4.0 / 3.0,
        margin: float = 1.15,
        up=(0.0, 1.0, 0.0),
    ) -> "Camera":
        """A camera looking at the box centre from `direction` (eye relative to
        centre), far enough that the box's bounding sphere fits the narrower
        field of view with `margin`."""
        lo, hi = _vec3(bounds_min), _vec3(bounds_max)
        centre = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
        tx, ty = math.tan(math.radians(fov_y) * 0.5) * aspect, math.tan(math.radians(fov_y) * 0.5)
        half = math.atan(min(tx, ty))
        dist = margin * radius / math.sin(half)
        d = _normalize(_vec3(direction))
        return cls(centre + dist * d, centre, up, fov_y, near=max(1e-4, 1e-4 * dist))

    # -- rays ----------------------------------------------------------------
    def pixel_rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """World ray origins (H, W, 3) and directions (H, W, 3) through pixel
        centres, row 0 the top. Directions have unit forward component, so the
        ray parameter is the view depth (same convention as the renderer)."""
        f, r, u = self.basis()
        tx, ty = self.tan_half_fov(width / height)
        xs = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tx
        ys = (2.0 * (np.arange(height) + 0.5) / height - 1.0) * ty
        ys = ys[::-1]  # row 0 is the top
        d = f[None, None, :] + xs[None, :, None] * r[None, None, :] + ys[:, None, None] * u[None, None, :]
        o = np.broadcast_to(self.position, d.shape).copy()
        return o, d

    def ray_through(self, u01: float, v01: float, aspect: float) -> np.ndarray:
        """World direction (unit forward component) through normalised image
        coordinates u, v in [0, 1] with v = 0 the bottom (GGUI cursor)."""
        f, r, u = self.basis()
        tx, ty = self.tan_half_fov(aspect)
        return f + (2.0 * u01 - 1.0) * tx * r + (2.0 * v01 - 1.0) * ty * u

    def project(self, points: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (x to the right, y down from the top, continuous,
        pixel centres at +0.5) and view depth of world points."""
        f, r, u = self.basis()
        tx, ty = self.tan_half_fov(width / height)
        d = np.asarray(points, dtype=np.float64) - self.position
        z = d @ f
        sx = (d @ r) / z / tx
        sy = (d @ u) / z / ty
        px = (sx + 1.0) * 0.5 * width
        py = (1.0 - (sy + 1.0) * 0.5) * height
        return px, py, z


@dataclass
class Light:
    """Directional light. `direction` points from the surface toward the light
    (world space, need not be unit); `color` is its RGB intensity."""

    direction: Sequence[float] = (-0.4, 0.8, 0.6)
    color: Sequence[float] = (0.85, 0.85, 0.85)


DEFAULT_LIGHTS = (
    Light((-0.45, 0.85, 0.55), (0.85, 0.84, 0.80)),
    Light((0.6, 0.25, -0.5), (0.25, 0.27, 0.32)),
)


@dataclass
class Shading:
    """Material and scene parameters shared by both renderers."""

    ambient: float = 0.22
    specular: float = 0.25
    shininess: float = 40.0
    background: Sequence[float] = (0.93, 0.94, 0.96)
    ground_y: float | None = None
    checker_size: float = 0.25
    ground_colors: tuple = ((0.78, 0.78, 0.80), (0.55, 0.56, 0.60))
    ground_fade: float = 30.0  # view distance (world units) over which the ground fades into the background
    default_interior: Sequence[float] = (0.85, 0.25, 0.2)


# ----------------------------------------------------------------------------
# Shared target: camera, lights, ground, buffers and resolve
# ----------------------------------------------------------------------------
@ti.data_oriented
class _RasterTarget:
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
        self._uploaded: dict = {}  # uniforms as last sent to the fields

    # -- uniforms --------------------------------------------------------------
    def _upload_uniforms(self, camera: Camera, lights) -> None:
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
        # each upload is a kernel launch: only send what changed since the last frame
        new = {"cam_vec": vec, "cam_par": par, "light_dir": ld, "light_col": lc, "shade_par": spar, "shade_col": scol}
        last = self._uploaded
        for name, arr in new.items():
            if name not in last or not np.array_equal(last[name], arr):
                getattr(self, name).from_numpy(arr)
                last[name] = arr
        if last.get("n_lights") != len(lights):
            self.n_lights[None] = len(lights)
            last["n_lights"] = len(lights)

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

    @ti.func
    def _blinn_phong(self, n: ti.math.vec3, albedo: ti.math.vec3, view: ti.math.vec3) -> ti.math.vec3:
        """n: unit normal facing the viewer; view: unit vector toward the eye."""
        c = self.shade_par[0] * albedo
        for k in range(self.n_lights[None]):
            ldir = self.light_dir[k]
            ndl = n.dot(ldir)
            if ndl > 0.0:
                h = (ldir + view).normalized()
                spec = ti.pow(ti.max(n.dot(h), 0.0), self.shade_par[2])
                c += self.light_col[k] * (albedo * ndl + self.shade_par[1] * spec)
        return c

    @ti.func
    def _ground_or_background(self, px: ti.i32, py: ti.i32, has_obj: ti.i32, zfront: ti.f32, obj: ti.math.vec3) -> ti.math.vec3:
        """Composite the object colour over the ground plane and background."""
        col = self.shade_col[0]
        if has_obj:
            col = obj
        if self.shade_par[3] > 0.5:
            dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
            oy = self.cam_vec[0][1]
            gy = self.shade_par[4]
            if dw[1] * (gy - oy) > 0.0:  # the ray heads toward the plane
                t = (gy - oy) / dw[1]
                if t > self.cam_par[2] and (not has_obj or t < zfront):
                    hit = self.cam_vec[0] + t * dw
                    cs = self.shade_par[5]
                    parity = (ti.cast(ti.floor(hit[0] / cs), ti.i32) + ti.cast(ti.floor(hit[2] / cs), ti.i32)) & 1
                    base = self.shade_col[1]
                    if parity == 1:
                        base = self.shade_col[2]
                    nrm = ti.math.vec3(0.0, 1.0, 0.0)
                    if oy < gy:
                        nrm = -nrm
                    view = (-dw).normalized()
                    g = self._blinn_phong(nrm, base, view)
                    dist = t * dw.norm()
                    fade = ti.exp(-((dist / self.shade_par[6]) ** 2))
                    col = fade * g + (1.0 - fade) * self.shade_col[0]
        return col

    @ti.kernel
    def _clear_common(self):
        for px, py in self.depth:
            self.depth_id[px, py] = ti.i64(_NO_KEY)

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
            self.ids[x, y] = -1 if idv == _NO_ID else idv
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


@ti.func
def _round_fixed(x):
    """round(x * _FIXED) as i32, halves away from zero, exactly as ti.round
    (|x * _FIXED| < 2^24) but without a libm call per value."""
    y = x * _FIXED
    i = ti.cast(y, ti.i32)  # truncation
    f = y - ti.cast(i, ti.f32)  # exact
    return i + ti.select(f >= 0.5, 1, 0) - ti.select(f <= -0.5, 1, 0)


# ----------------------------------------------------------------------------
# Splat renderer
# ----------------------------------------------------------------------------
@ti.data_oriented
class SplatRenderer(_RasterTarget):
    """EWA-style surface-splat rasteriser.

    ``render(camera, centers, axes_u, axes_v, normals, colors, interior_colors, n)``
    takes ``ti.Vector.field(3, ti.f32, shape=(capacity,))`` fields (the first n
    entries are drawn) or numpy arrays (copied into internal fields). A splat is
    the ellipse {c + s u + t v : s^2 + t^2 <= 1}; a splat with a zero axis is
    skipped. ``depth_epsilon`` is the blending window as a fraction of each
    splat's larger semi-axis.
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
        kernel_sharpness: float = 2.0,
    ):
        super().__init__(width, height, supersample, shading)
        if capacity < 1:
            raise ValueError("capacity must be positive")
        self.capacity = int(capacity)
        self.depth_epsilon = float(depth_epsilon)
        self.kernel_sharpness = float(kernel_sharpness)
        self.params = ti.field(ti.f32, shape=2)  # depth epsilon, kernel sharpness
        self.depth_off = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.acc_w = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.acc_c = ti.Vector.field(3, ti.i32, shape=(self.wi, self.hi))
        self.acc_n = ti.Vector.field(3, ti.i32, shape=(self.wi, self.hi))
        self._inputs = None  # internal fields for numpy inputs, made on demand
        self._params_sent = None
        # per-splat frame, computed once per frame and shared by both passes
        self.sf_cc = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_pn = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_a = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_b = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_eps = ti.field(ti.f32, shape=self.capacity)
        self.sf_zmin = ti.field(ti.f32, shape=self.capacity)  # nearest view depth of the ellipse
        self.sf_front = ti.field(ti.i32, shape=self.capacity)  # 1: the oriented normal faces the eye
        # the blending inputs, copied so that the tile kernel reads only the
        # renderer's own fields: it is then compiled once, identically for
        # numpy and any field inputs (bit-identical frames either way)
        self.sf_n = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_col = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_icol = ti.Vector.field(3, ti.f32, shape=self.capacity)
        self.sf_box = ti.Vector.field(4, ti.i32, shape=self.capacity)  # x0, x1, y0, y1 (empty: not drawn)
        # screen tiles: each splat is listed in every tile its box touches, and
        # one thread owns a tile, so no pixel update needs an atomic
        self.ntx = (self.wi + _TILE - 1) // _TILE
        self.nty = (self.hi + _TILE - 1) // _TILE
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
        out = []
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
            f.from_numpy(buf)
            out.append(f)
        return tuple(out)

    def render(self, camera: Camera, centers, axes_u, axes_v, normals, colors, interior_colors=None, n: int | None = None, lights=None):
        """Draw the first n splats; returns self (read ``image``, ``ids``,
        ``to_numpy()``)."""
        if n is None:
            n = centers.shape[0]
        n = int(n)
        if n > self.capacity and not isinstance(centers, ti.Field):
            raise ValueError(f"n={n} exceeds the renderer capacity {self.capacity}")
        if interior_colors is None:
            interior_colors = np.asarray(self.shading.default_interior, np.float32)
        c, u, v, nr, col, icol = self._as_fields((centers, axes_u, axes_v, normals, colors, interior_colors), n)
        self._upload_uniforms(camera, lights)
        params = (self.depth_epsilon, self.kernel_sharpness)
        if params != self._params_sent:
            self.params.from_numpy(np.array(params, np.float32))
            self._params_sent = params
        self._setup(c, u, v, nr, col, icol, n)
        total = int(self._prefix())
        if total > self._list_cap:
            self._list_cap = max(1 << 16, 1 << int(math.ceil(math.log2(total * 1.25))))
            self._tile_list = ti.field(ti.i32, shape=self._list_cap)
        lst = self._tile_list if self._tile_list is not None else self._empty_list()
        if total > 0:
            self._fill(lst, n)
        self._tiles(lst)
        if self.ss > 1:
            self._downsample()
        return self

    def _empty_list(self):
        self._list_cap = 1 << 16
        self._tile_list = ti.field(ti.i32, shape=self._list_cap)
        return self._tile_list

    # -- Taichi: per-splat setup --------------------------------------------------
    @ti.func
    def _splat_frame(self, c: ti.math.vec3, u: ti.math.vec3, v: ti.math.vec3):
        """Camera-space centre, plane normal and dual axes (so that s = d.a,
        t = d.b for an offset d in the plane), the high-res pixel box
        [x0, x1) x [y0, y1), the depth epsilon, and whether to draw it."""
        cc = self._world_to_cam(c)
        uc = self._world_to_cam_dir(u)
        vc = self._world_to_cam_dir(v)
        uu, vv, uv = uc.dot(uc), vc.dot(vc), uc.dot(vc)
        det = uu * vv - uv * uv
        ok = uu > 0.0 and vv > 0.0 and det > 1e-12 * uu * vv
        a = ti.math.vec3(0.0)
        b = ti.math.vec3(0.0)
        pn = uc.cross(vc)
        x0, x1, y0, y1 = 0, 0, 0, 0
        if ok:
            a = (vv * uc - uv * vc) / det
            b = (uu * vc - uv * uc) / det
            ext = ti.sqrt(uc * uc + vc * vc)  # half extents of the ellipse's box
            zmin, zmax = cc[2] - ext[2], cc[2] + ext[2]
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
                pad = 0.05  # pixels, for rounding: a pixel centre this close to the rim is tested anyway
                fx0 = ti.max(ti.ceil(self._screen_x(X0) - pad), -1.0)
                fx1 = ti.min(ti.floor(self._screen_x(X1) + pad) + 1.0, self.wi + 1.0)
                fy0 = ti.max(ti.ceil(self._screen_y(Y0) - pad), -1.0)
                fy1 = ti.min(ti.floor(self._screen_y(Y1) + pad) + 1.0, self.hi + 1.0)
                x0 = ti.max(ti.cast(fx0, ti.i32), 0)
                x1 = ti.min(ti.cast(fx1, ti.i32), self.wi)
                y0 = ti.max(ti.cast(fy0, ti.i32), 0)
                y1 = ti.min(ti.cast(fy1, ti.i32), self.hi)
                if x0 >= x1 or y0 >= y1:
                    ok = False
        eps = self.params[0] * ti.sqrt(ti.max(uu, vv))
        zlo = cc[2] - ti.sqrt(uc[2] * uc[2] + vc[2] * vc[2])
        return ok, cc, pn, a, b, eps, x0, x1, y0, y1, zlo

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
    def _ray_splat(self, px: ti.i32, py: ti.i32, cc: ti.math.vec3, pn: ti.math.vec3, a: ti.math.vec3, b: ti.math.vec3):
        """Intersect the pixel ray with the splat plane: (inside, depth, s^2+t^2)."""
        d = self._pixel_dir_cam(px, py)
        denom = d.dot(pn)
        inside = False
        z = 0.0
        r2 = 2.0
        if denom != 0.0:
            z = cc.dot(pn) / denom
            if z > self.cam_par[2]:
                off = z * d - cc
                s = off.dot(a)
                t = off.dot(b)
                r2 = s * s + t * t
                inside = r2 <= 1.0
        return inside, z, r2

    @ti.func
    def _tile_range(self, i: ti.i32):
        b = self.sf_box[i]
        t0, t1, u0, u1 = 0, 0, 0, 0
        if b[0] < b[1] and b[2] < b[3]:
            t0, t1 = b[0] // _TILE, (b[1] - 1) // _TILE + 1
            u0, u1 = b[2] // _TILE, (b[3] - 1) // _TILE + 1
        return t0, t1, u0, u1

    @ti.kernel
    def _setup(self, c: ti.template(), u: ti.template(), v: ti.template(), nrm: ti.template(), col: ti.template(), icol: ti.template(), n: ti.i32):
        """Per splat: camera-space frame and pixel box, and how many splats touch each tile."""
        for t in self.tile_cnt:
            self.tile_cnt[t] = 0
        for i in range(n):
            ok, cc, pn, a, b, eps, x0, x1, y0, y1, zlo = self._splat_frame(c[i], u[i], v[i])
            self.sf_zmin[i] = zlo
            ni = nrm[i]
            if ni.norm_sqr() == 0.0:
                ni = u[i].cross(v[i])
            self.sf_front[i] = 1 if ni.dot(self.cam_vec[0] - c[i]) > 0.0 else 0
            self.sf_n[i] = ni.normalized()
            self.sf_col[i] = col[i]
            self.sf_icol[i] = icol[i]
            self.sf_cc[i] = cc
            self.sf_pn[i] = pn
            self.sf_a[i] = a
            self.sf_b[i] = b
            self.sf_eps[i] = eps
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
            tx0 = (t % self.ntx) * _TILE
            ty0 = (t // self.ntx) * _TILE
            tx1 = ti.min(tx0 + _TILE, self.wi)
            ty1 = ti.min(ty0 + _TILE, self.hi)
            empty = False
            if ti.static(self.ss == 1):
                empty = self.tile_cnt[t] == 0
            if empty:  # no splat touches this tile: ground or background only
                for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                    colr = self._ground_or_background(px, py, False, 0.0, ti.math.vec3(0.0))
                    self.image[px, py] = ti.math.clamp(colr, 0.0, 1.0)
                    self.ids[px, py] = -1
                    self.depth_out[px, py] = ti.bit_cast(_DEPTH_FAR_BITS, ti.f32)
            else:
                for px, py in ti.ndrange((tx0, tx1), (ty0, ty1)):
                    self.depth_id[px, py] = ti.i64(_NO_KEY)
                    self.depth_off[px, py] = _DEPTH_FAR_BITS
                    self.acc_w[px, py] = 0
                    self.acc_c[px, py] = ti.math.ivec3(0)
                    self.acc_n[px, py] = ti.math.ivec3(0)
                k0 = self.tile_start[t]
                k1 = k0 + self.tile_cnt[t]
                # splats facing the eye first, then the others; a splat wholly
                # behind the tile's farthest blending window (depth_off >= depth)
                # can change neither buffer (e.g. the back of a closed surface)
                off_max = _DEPTH_FAR_BITS
                for sweep in ti.static(range(2)):
                    if ti.static(sweep == 1):
                        off_max = self._tile_off_max(tx0, tx1, ty0, ty1)
                    for k in range(k0, k1):
                        i = lst[k]
                        if self.sf_front[i] != 1 - sweep or self._culled(i, off_max):
                            continue
                        b = self.sf_box[i]
                        cc, pn, a, bb, eps = self.sf_cc[i], self.sf_pn[i], self.sf_a[i], self.sf_b[i], self.sf_eps[i]
                        for px in range(ti.max(b[0], tx0), ti.min(b[1], tx1)):
                            for py in range(ti.max(b[2], ty0), ti.min(b[3], ty1)):
                                inside, z, r2 = self._ray_splat(px, py, cc, pn, a, bb)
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
                    ni = self.sf_n[i]
                    for px in range(ti.max(b[0], tx0), ti.min(b[1], tx1)):
                        for py in range(ti.max(b[2], ty0), ti.min(b[3], ty1)):
                            inside, z, r2 = self._ray_splat(px, py, cc, pn, a, bb)
                            zb = ti.bit_cast(z, ti.i32)
                            if inside and zb <= self.depth_off[px, py]:
                                w = ti.exp(-self.params[1] * r2)
                                dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
                                albedo = self.sf_col[i]
                                nf = ni
                                if ni.dot(dw) > 0.0:  # seen from behind: the inside
                                    albedo = self.sf_icol[i]
                                    nf = -ni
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
                        self.ids[px, py] = -1 if idv == _NO_ID else idv
                        self.depth_out[px, py] = zf
                    else:
                        self.color_hi[px, py] = colr


# ----------------------------------------------------------------------------
# Point renderer (the baseline)
# ----------------------------------------------------------------------------
@ti.data_oriented
class PointRenderer(_RasterTarget):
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
            fields = []
            for a, f in zip(arrays, self._input_fields()):
                if isinstance(a, ti.Field):
                    a = a.to_numpy()[:n]
                a = np.asarray(a, np.float32)
                if a.shape == (3,):
                    a = np.broadcast_to(a, (n, 3))
                buf = np.zeros((self.capacity, 3), np.float32)
                buf[:n] = a[:n]
                f.from_numpy(buf)
                fields.append(f)
        self._upload_uniforms(camera, lights)
        self._clear_common()
        if n > 0:
            self._points_depth(fields[0], n)
        self._points_resolve(*fields)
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
            has_obj = i != _NO_ID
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
            self.ids[px, py] = -1 if i == _NO_ID else i
            self.depth_out[px, py] = zf


# ----------------------------------------------------------------------------
# Measurement helpers (numpy; independent of the rasterisers)
# ----------------------------------------------------------------------------
def coverage_mask(renderer: _RasterTarget) -> np.ndarray:
    """Object pixels (id >= 0) of the renderer's last frame, (H, W) bool, row 0 top."""
    return renderer.mask()


def hole_fraction(mask: np.ndarray, silhouette: np.ndarray) -> float:
    """Fraction of the silhouette's pixels that the mask leaves uncovered."""
    sil = np.asarray(silhouette, bool)
    total = int(sil.sum())
    if total == 0:
        return 0.0
    return float((sil & ~np.asarray(mask, bool)).sum()) / total


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    u = int((a | b).sum())
    return 1.0 if u == 0 else float((a & b).sum()) / u


def sphere_silhouette(camera: Camera, width: int, height: int, center, radius: float) -> np.ndarray:
    """Analytic silhouette (H, W) of a sphere: pixels whose centre ray meets it."""
    o, d = camera.pixel_rays(width, height)
    c = _vec3(center)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    oc = c - o
    tproj = np.einsum("hwk,hwk->hw", oc, dn)
    dist2 = np.einsum("hwk,hwk->hw", oc, oc) - tproj**2
    return (dist2 <= radius * radius) & (tproj > 0)


def mesh_silhouette(vertices: np.ndarray, faces: np.ndarray, camera: Camera, width: int, height: int, chunk: int | None = None) -> np.ndarray:
    """Silhouette (H, W) of a triangle mesh by Moller-Trumbore ray casting of
    every pixel-centre ray, in numpy (no acceleration structure needed)."""
    if chunk is None:  # keep the (rays x faces x 3) temporaries near 50 MB
        chunk = int(max(16, 2_000_000 // max(1, len(faces))))
    o, d = camera.pixel_rays(width, height)
    d = d.reshape(-1, 3)
    org = camera.position
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    tvec = org[None, :] - v0  # (F, 3), shared origin
    qvec = np.cross(tvec, e1)  # (F, 3)
    hit = np.zeros(d.shape[0], bool)
    for s in range(0, d.shape[0], chunk):
        dd = d[s : s + chunk]  # (R, 3)
        pvec = np.cross(dd[:, None, :], e2[None, :, :])  # (R, F, 3)
        det = np.einsum("rfk,fk->rf", pvec, e1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        uu = np.einsum("rfk,fk->rf", pvec, tvec) * inv
        vv = (dd @ qvec.T) * inv
        tt = np.einsum("fk,fk->f", e2, qvec)[None, :] * inv
        h = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (tt > 0)
        hit[s : s + chunk] = h.any(axis=1)
    return hit.reshape(height, width)


def tangent_frame(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents perpendicular to each (unit) normal, (N, 3) each."""
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, 0:1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return t1, t2


@ti.kernel
def splat_axes_from_deformation(
    F: ti.template(),
    t1: ti.template(),
    t2: ti.template(),
    radius: ti.template(),
    normal0: ti.template(),
    axes_u: ti.template(),
    axes_v: ti.template(),
    normals: ti.template(),
    n: ti.i32,
):
    """Renderer inputs from a deformed state (METHOD.md section 5):
    axes_u = F t1 r, axes_v = F t2 r and normals = normalize(F^-T n0), the
    latter computed as the cofactor form (F t1) x (F t2), oriented like n0.
    F: ti.Matrix.field(3, 3); t1, t2, normal0, outputs: ti.Vector.field(3);
    radius: ti.field(f32). A splat with radius 0 (dropped) gets zero axes."""
    for i in range(n):
        r = radius[i]
        u = F[i] @ t1[i]
        v = F[i] @ t2[i]
        nn = u.cross(v)
        if t1[i].cross(t2[i]).dot(normal0[i]) < 0.0:
            nn = -nn
        if r > 0.0 and nn.norm_sqr() > 0.0:
            axes_u[i] = u * r
            axes_v[i] = v * r
            normals[i] = nn.normalized()
        else:
            axes_u[i] = ti.math.vec3(0.0)
            axes_v[i] = ti.math.vec3(0.0)
            normals[i] = normal0[i]
