"""Tools and obstacles drawn into the frame: probes, grabber handles, blades,
static spheres, boxes and planes (issue #12: objects should not dent for no
visible reason).

Each is a small analytic primitive (sphere, oriented box, parallelogram quad,
capsule), ray cast per high-resolution pixel by one pass (``_tools_pass``)
that runs after the rasteriser has drawn the objects, the ground and the
background and before the supersample resolve, over the screen rectangle
the primitives cover:

1. opaque primitives: the nearest hit in front of the object's depth (so a
   probe pressing into an object is partly hidden by it) and of the ground
   plane replaces the pixel's colour, shaded with the same Blinn-Phong as the
   objects;
2. translucent primitives (a blade's swept area, planes): blended over that
   colour where they are nearer than the object, the opaque tools and the
   ground, in list order.

Tool pixels are colour only: ``ids`` stays -1 there and ``depth_out`` the
object's depth (or far), so ``mask()``, ``pick()`` and coverage measurements
see the objects alone. With no primitive on screen the pass is not launched,
so a frame without tools costs exactly what it did before and is
bit-identical.

The primitives' parameters are packed on the host into one float array and
uploaded only when they (or the camera, which decides each primitive's
screen rectangle) change, as the other uniforms are.

``simulation_tools(sim)`` builds the list from a Simulation's Environment at
its current time (see ``environment_tools`` for what is drawn and how)."""

import dataclasses

import numpy as np
import taichi as ti

__all__ = [
    "ToolPrimitive",
    "simulation_tools",
    "environment_tools",
    "MAX_TOOLS",
    "TOOL_COLOR",
    "OBSTACLE_COLOR",
    "BLADE_COLOR",
    "SWEEP_COLOR",
    "BLADE_LINGER",
]

MAX_TOOLS = 128
TOOL_COLOR = (0.50, 0.55, 0.62)      # probes, grabber handles, blade edges: steel blue-grey
OBSTACLE_COLOR = (0.66, 0.69, 0.73)  # static spheres, boxes, planes: steel grey
BLADE_COLOR = (0.80, 0.83, 0.88)     # a blade's body: bright steel
SWEEP_COLOR = (0.45, 0.65, 0.95)     # a blade's swept area (translucent)
SWEEP_ALPHA = 0.28
PLANE_ALPHA = 0.30
BLADE_LINGER = 0.3  # seconds a blade stays drawn (at its end position) after its sweep
BLADE_BAR = 0.008   # radius of a blade's edge bar, as a fraction of the edge length
BLADE_BODY = 0.10   # height of a blade's body behind its edge, as a fraction of the edge length
HANDLE_SCALE = 0.35  # a grabber's handle sphere, as a fraction of its grab radius
PLANE_EXTENT = 1.5  # half size of a drawn plane, in bounding radii of the objects

KINDS = {"sphere": 0, "box": 1, "quad": 2, "capsule": 3}
# packed row: kind, alpha, colour (3), screen rect x0 x1 y0 y1 (4), p (3), a (3), b (3), c (3), d (3), radius
# (sphere: p, radius; box: p, a = half extents, b c d = axes; quad: p, a b = dual vectors of its edges,
# c = e1 x e2; capsule: p, a = q - p, radius)
ROW = 26
_K, _ALPHA, _COL, _RECT, _P, _A, _B, _C, _D, _R = 0, 1, 2, 5, 9, 12, 15, 18, 21, 24
BIG = 3.0e38


@dataclasses.dataclass
class ToolPrimitive:
    """One drawn primitive (world units):

    - ``sphere``: ``p`` the centre, ``radius``;
    - ``box``: ``p`` the centre, ``half`` the half extents along its ``axes``
      (rows, orthonormal; default the world axes);
    - ``quad``: the parallelogram ``p + s e1 + t e2``, 0 <= s, t <= 1;
    - ``capsule``: the segment ``p`` to ``q`` thickened by ``radius``.

    ``alpha`` < 1 draws it translucent (blended over everything behind it)."""

    kind: str
    p: tuple
    radius: float = 0.0
    half: tuple = (0.0, 0.0, 0.0)
    axes: tuple | None = None
    e1: tuple = (0.0, 0.0, 0.0)
    e2: tuple = (0.0, 0.0, 0.0)
    q: tuple = (0.0, 0.0, 0.0)
    color: tuple = TOOL_COLOR
    alpha: float = 1.0

    @classmethod
    def sphere(cls, centre, radius, color=TOOL_COLOR, alpha=1.0):
        return cls("sphere", tuple(centre), radius=float(radius), color=tuple(color), alpha=float(alpha))

    @classmethod
    def box(cls, centre, half_extents, axes=None, color=OBSTACLE_COLOR, alpha=1.0):
        return cls("box", tuple(centre), half=tuple(half_extents), axes=axes, color=tuple(color), alpha=float(alpha))

    @classmethod
    def quad(cls, origin, e1, e2, color=OBSTACLE_COLOR, alpha=1.0):
        return cls("quad", tuple(origin), e1=tuple(e1), e2=tuple(e2), color=tuple(color), alpha=float(alpha))

    @classmethod
    def capsule(cls, a, b, radius, color=TOOL_COLOR, alpha=1.0):
        return cls("capsule", tuple(a), q=tuple(b), radius=float(radius), color=tuple(color), alpha=float(alpha))

    def packed(self) -> np.ndarray | None:
        """The primitive's row (rect left empty), or None when it is degenerate."""
        row = np.zeros(ROW, np.float64)
        if self.kind not in KINDS:
            raise ValueError(f"tool primitive kind {self.kind!r}; allowed: {', '.join(KINDS)}")
        row[_K] = KINDS[self.kind]
        row[_ALPHA] = min(max(float(self.alpha), 0.0), 1.0)
        row[_COL:_COL + 3] = self.color
        p = np.asarray(self.p, np.float64)
        row[_P:_P + 3] = p
        if self.kind == "sphere":
            if not self.radius > 0:
                return None
            row[_R] = self.radius
        elif self.kind == "box":
            half = np.asarray(self.half, np.float64)
            if not np.all(half > 0):
                return None
            axes = np.eye(3) if self.axes is None else np.asarray(self.axes, np.float64).reshape(3, 3)
            axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
            row[_A:_A + 3] = half
            row[_B:_B + 3], row[_C:_C + 3], row[_D:_D + 3] = axes
        elif self.kind == "quad":
            e1, e2 = np.asarray(self.e1, np.float64), np.asarray(self.e2, np.float64)
            aa, bb, ab = e1 @ e1, e2 @ e2, e1 @ e2
            det = aa * bb - ab * ab
            if not det > 1e-12 * aa * bb or not aa > 0 or not bb > 0:
                return None
            # dual vectors: for an offset x in the plane, s = x . da, t = x . db
            row[_A:_A + 3] = (bb * e1 - ab * e2) / det
            row[_B:_B + 3] = (aa * e2 - ab * e1) / det
            row[_C:_C + 3] = np.cross(e1, e2)
        else:  # capsule
            q = np.asarray(self.q, np.float64)
            if not self.radius > 0:
                return None
            row[_A:_A + 3] = q - p
            row[_R] = self.radius
        return row

    def balls(self) -> np.ndarray:
        """(8, 4) spheres (centre, radius) whose union's convex hull holds the
        primitive: its screen rectangle is that of their projections."""
        p = np.asarray(self.p, np.float64)
        if self.kind == "sphere":
            pts, r = p[None], self.radius
        elif self.kind == "capsule":
            pts, r = np.stack([p, np.asarray(self.q, np.float64)]), self.radius
        elif self.kind == "box":
            axes = np.eye(3) if self.axes is None else np.asarray(self.axes, np.float64).reshape(3, 3)
            axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
            signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
            pts, r = p + (signs * np.asarray(self.half, np.float64)) @ axes, 0.0
        else:  # quad
            e1, e2 = np.asarray(self.e1, np.float64), np.asarray(self.e2, np.float64)
            pts, r = np.stack([p, p + e1, p + e2, p + e1 + e2]), 0.0
        out = np.empty((8, 4))
        out[:, :3] = pts[np.arange(8) % len(pts)]
        out[:, 3] = r
        return out




@ti.data_oriented
class Overlays:
    """Mixin of a raster target: the tool and obstacle primitives (``set_tools``)
    and the pass that draws them (``_draw_tools``)."""

    def _init_overlays(self):
        # the primitives' fields are made when the first one is drawn: a renderer
        # that never draws a tool has exactly the buffers (and memory layout) it had
        self.tool_par = None  # (MAX_TOOLS, ROW) f32: the packed rows
        self.tool_n = None  # opaque ones, all (the opaque come first)
        self._tools = np.zeros((0, ROW), np.float64)
        self._tool_balls = np.zeros((0, 8, 4), np.float64)
        self._tools_sent = None  # (rows with rects, counts) as last uploaded
        self._counts_sent = None

    # -- host ------------------------------------------------------------------
    def set_tools(self, primitives) -> None:
        """The primitives drawn from the next frame on (a list of
        ToolPrimitive; empty: none). Kept until set again."""
        kept = [(r, p) for r, p in ((p.packed(), p) for p in primitives) if r is not None]
        if len(kept) > MAX_TOOLS:
            raise ValueError(f"at most {MAX_TOOLS} tool primitives are drawn, got {len(kept)}")
        rows = np.array([r for r, _ in kept], np.float64).reshape(-1, ROW)
        balls = np.array([p.balls() for _, p in kept], np.float64).reshape(-1, 8, 4)
        order = np.argsort(rows[:, _ALPHA] < 1.0, kind="stable")  # opaque first
        self._tools, self._tool_balls = rows[order], balls[order]

    def clear_tools(self) -> None:
        self.set_tools([])

    @property
    def n_tools(self) -> int:
        return len(self._tools)

    def _upload_tools(self, camera) -> None:
        """Screen rectangles for the camera, then send what changed."""
        rows = self._tools
        n_all = len(rows)
        n_op = int(np.count_nonzero(rows[:, _ALPHA] >= 1.0))
        if n_all:
            rows = rows.copy()
            rows[:, _RECT:_RECT + 4] = self._tool_rects(camera)
            rows = rows[rows[:, _RECT] < rows[:, _RECT + 1]]  # off screen: not drawn
            rows = rows[rows[:, _RECT + 2] < rows[:, _RECT + 3]]
            n_all = len(rows)
            n_op = int(np.count_nonzero(rows[:, _ALPHA] >= 1.0))
        sent = self._tools_sent
        counts = (n_op, n_all)
        if sent is not None and sent[1] == counts and np.array_equal(sent[0], rows):
            return
        if n_all:  # (none: the pass is not launched, nothing to send)
            fresh = self.tool_par is None
            if fresh:
                self.tool_par = ti.field(ti.f32, shape=(MAX_TOOLS, ROW))
                self.tool_n = ti.field(ti.i32, shape=2)
            buf = np.zeros((MAX_TOOLS, ROW), np.float32)
            buf[:n_all] = rows
            self.tool_par.from_numpy(buf)
            if fresh or self._counts_sent != counts:
                self.tool_n.from_numpy(np.array(counts, np.int32))
                self._counts_sent = counts
        self._tools_sent = (rows, counts)

    def _tool_rects(self, camera) -> np.ndarray:
        """Half-open high-res pixel rectangles holding each primitive's projection
        (that of its balls' bounding cubes; the whole screen when one reaches the
        near plane)."""
        f, r, u = camera.basis()
        tx, ty = camera.tan_half_fov(self.width / self.height)
        balls = self._tool_balls
        d = balls[..., :3] - camera.position
        radius = balls[..., 3]
        cx, cy, cz = d @ r, d @ u, d @ f
        z0, z1 = cz - radius, cz + radius
        full = (z0 <= camera.near * 1.01).any(axis=1)
        z0 = np.maximum(z0, camera.near)
        out = np.zeros((len(balls), 4))
        for k, (c, tan, size) in enumerate(((cx, tx, self.wi), (cy, ty, self.hi))):
            lo_c, hi_c = c - radius, c + radius
            # x / z over a ball's bounding cube (z > 0) is extreme at its corners
            lo = np.minimum(lo_c / z0, lo_c / z1).min(axis=1)
            hi = np.maximum(hi_c / z0, hi_c / z1).max(axis=1)
            lo_px = (lo / tan + 1.0) * 0.5 * size - 0.5
            hi_px = (hi / tan + 1.0) * 0.5 * size - 0.5
            out[:, 2 * k] = np.clip(np.floor(lo_px) - 1, 0, size)
            out[:, 2 * k + 1] = np.clip(np.ceil(hi_px) + 2, 0, size)
        out[full] = (0, self.wi, 0, self.hi)
        return out

    # -- Taichi ----------------------------------------------------------------
    @ti.func
    def _tool_vec(self, k: ti.i32, at: ti.template()) -> ti.math.vec3:
        return ti.math.vec3(self.tool_par[k, at], self.tool_par[k, at + 1], self.tool_par[k, at + 2])

    @ti.func
    def _tool_in_rect(self, k: ti.i32, px: ti.i32, py: ti.i32) -> ti.i32:
        fx, fy = ti.cast(px, ti.f32), ti.cast(py, ti.f32)
        return (fx >= self.tool_par[k, _RECT] and fx < self.tool_par[k, _RECT + 1]
                and fy >= self.tool_par[k, _RECT + 2] and fy < self.tool_par[k, _RECT + 3])

    @ti.func
    def _ray_sphere(self, o: ti.math.vec3, d: ti.math.vec3, c: ti.math.vec3, r: ti.f32, near: ti.f32):
        """Nearest hit beyond near of the ray o + t d with a sphere: (hit, t, normal)."""
        oc = o - c
        dd = d.dot(d)
        b = oc.dot(d)
        # discriminant from the ray's distance to the centre (no large terms cancel)
        perp = oc - (b / dd) * d
        h = r * r - perp.dot(perp)
        hit = False
        t = 0.0
        nrm = ti.math.vec3(0.0, 1.0, 0.0)
        if h >= 0.0:
            t = (-b - ti.sqrt(h * dd)) / dd
            if t > near:
                hit = True
                nrm = (o + t * d - c) / r
        return hit, t, nrm

    @ti.func
    def _tool_hit(self, k: ti.i32, o: ti.math.vec3, d: ti.math.vec3, near: ti.f32):
        """(hit, t, outward normal) of the pixel ray with primitive k; t is the view depth."""
        kind = ti.cast(self.tool_par[k, _K], ti.i32)
        p = self._tool_vec(k, _P)
        hit = False
        t = 0.0
        nrm = ti.math.vec3(0.0, 1.0, 0.0)
        if kind == 0:  # sphere
            hit, t, nrm = self._ray_sphere(o, d, p, self.tool_par[k, _R], near)
        elif kind == 1:  # box: slabs in its own frame
            half = self._tool_vec(k, _A)
            ax0, ax1, ax2 = self._tool_vec(k, _B), self._tool_vec(k, _C), self._tool_vec(k, _D)
            rel = o - p
            lo_ = ti.math.vec3(rel.dot(ax0), rel.dot(ax1), rel.dot(ax2))
            ld = ti.math.vec3(d.dot(ax0), d.dot(ax1), d.dot(ax2))
            tn, tf = -BIG, BIG
            axis = 0
            sign = 1.0
            ok = True
            for a in ti.static(range(3)):
                if ti.abs(ld[a]) < 1e-20:
                    if ti.abs(lo_[a]) > half[a]:
                        ok = False
                else:
                    t1 = (-half[a] - lo_[a]) / ld[a]
                    t2 = (half[a] - lo_[a]) / ld[a]
                    s = -1.0  # entering through the -a face
                    if t1 > t2:
                        t1, t2 = t2, t1
                        s = 1.0
                    if t1 > tn:
                        tn, axis, sign = t1, a, s
                    tf = ti.min(tf, t2)
            if ok and tn <= tf and tn > near:
                hit = True
                t = tn
                nrm = sign * ax0
                if axis == 1:
                    nrm = sign * ax1
                elif axis == 2:
                    nrm = sign * ax2
        elif kind == 2:  # quad
            n = self._tool_vec(k, _C)
            denom = d.dot(n)
            if denom != 0.0:
                tq = (p - o).dot(n) / denom
                if tq > near:
                    x = o + tq * d - p
                    s = x.dot(self._tool_vec(k, _A))
                    u = x.dot(self._tool_vec(k, _B))
                    if s >= 0.0 and s <= 1.0 and u >= 0.0 and u <= 1.0:
                        hit = True
                        t = tq
                        nrm = n.normalized()
        else:  # capsule: the two end spheres and the cylinder between them
            r = self.tool_par[k, _R]
            ba = self._tool_vec(k, _A)
            hit, t, nrm = self._ray_sphere(o, d, p, r, near)
            h2, t2, n2 = self._ray_sphere(o, d, p + ba, r, near)
            if h2 and (not hit or t2 < t):
                hit, t, nrm = h2, t2, n2
            oa = o - p
            cu = ba.cross(d)
            cw = ba.cross(oa)
            baba = ba.dot(ba)
            qa = cu.dot(cu)
            if qa > 1e-12 * baba * d.dot(d):
                qb = cu.dot(cw)
                qc = cw.dot(cw) - r * r * baba
                disc = qb * qb - qa * qc
                if disc >= 0.0:
                    tc = (-qb - ti.sqrt(disc)) / qa
                    y = ba.dot(oa + tc * d)
                    if tc > near and y > 0.0 and y < baba and (not hit or tc < t):
                        hit = True
                        t = tc
                        x = oa + tc * d
                        nrm = (x - (y / baba) * ba) / r
        return hit, t, nrm

    @ti.func
    def _tool_shade(self, k: ti.i32, nrm: ti.math.vec3, dw: ti.math.vec3) -> ti.math.vec3:
        view = (-dw).normalized()
        nn = nrm.normalized()
        if nn.dot(view) < 0.0:  # two-sided (quads; the inside of a primitive the eye is in)
            nn = -nn
        return self._blinn_phong(nn, self._tool_vec(k, _COL), view)

    def _draw_tools(self) -> None:
        """The tools pass, after the objects, ground and background are drawn and
        before the supersample resolve: nothing at all when no primitive is on screen."""
        rows, (n_op, n_all) = self._tools_sent if self._tools_sent is not None else (None, (0, 0))
        if n_all:
            rect = rows[:, _RECT:_RECT + 4]
            self._tools_pass(int(rect[:, 0].min()), int(rect[:, 1].max()), int(rect[:, 2].min()),
                             int(rect[:, 3].max()))

    @ti.kernel
    def _tools_pass(self, x0: ti.i32, x1: ti.i32, y0: ti.i32, y1: ti.i32):
        """Per high-res pixel of the tools' screen rectangle: the nearest opaque tool
        in front of the object and the ground replaces the colour; translucent ones
        in front of all three are blended over it."""
        for px, py in ti.ndrange((x0, x1), (y0, y1)):
            n_op, n_all = self.tool_n[0], self.tool_n[1]
            inside = False
            for k in range(n_all):
                if self._tool_in_rect(k, px, py):
                    inside = True
            if not inside:  # between the primitives' rectangles
                continue
            o = self.cam_vec[0]
            near = self.cam_par[2]
            dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
            zlim = BIG
            if ti.static(self.ss == 1):
                zlim = ti.min(self.depth_out[px, py], BIG)
            else:
                zlim = ti.min(ti.bit_cast(self.depth[px, py], ti.f32), BIG)
            if self.shade_par[3] > 0.5:  # the ground hides what is behind it
                gy = self.shade_par[4]
                if dw[1] * (gy - o[1]) > 0.0:
                    tg = (gy - o[1]) / dw[1]
                    if tg > near:
                        zlim = ti.min(zlim, tg)
            best = -1
            bn = ti.math.vec3(0.0, 1.0, 0.0)
            for k in range(n_op):
                if self._tool_in_rect(k, px, py):
                    hit, t, nrm = self._tool_hit(k, o, dw, near)
                    if hit and t < zlim:
                        zlim, best, bn = t, k, nrm
            col = ti.math.vec3(0.0)
            if ti.static(self.ss == 1):
                col = self.image[px, py]
            else:
                col = self.color_hi[px, py]
            changed = False
            if best >= 0:
                col = self._tool_shade(best, bn, dw)
                changed = True
            for k in range(n_op, n_all):
                if self._tool_in_rect(k, px, py):
                    hit, t, nrm = self._tool_hit(k, o, dw, near)
                    if hit and t < zlim:
                        a = self.tool_par[k, _ALPHA]
                        col = (1.0 - a) * col + a * self._tool_shade(k, nrm, dw)
                        changed = True
            if changed:
                if ti.static(self.ss == 1):  # the output pixel itself (no resolve pass)
                    self.image[px, py] = ti.math.clamp(col, 0.0, 1.0)
                else:
                    self.color_hi[px, py] = col


# --------------------------------------------------------------------------- from a simulation
def environment_tools(env, time: float, *, bounds=None) -> list[ToolPrimitive]:
    """The primitives that show an Environment at simulated time `time`:

    - obstacle spheres and boxes (axis-aligned, as contact.py has them), opaque
      steel grey;
    - planes other than the ground (drawn by the checker floor): they are
      infinite in contact.py, so each is drawn as a translucent square of half
      size PLANE_EXTENT x the objects' bounding radius, centred on the
      objects' centre projected onto it (`bounds`: (lo, hi) of the objects;
      without it, planes are not drawn);
    - probes: spheres of their radius at their position at `time`;
    - the grab handle while a grab is active (scripted or interactive): a
      sphere of HANDLE_SCALE x the grab radius at the handle;
    - blades, from their start until BLADE_LINGER s after their sweep ends:
      the edge as a thin bar (radius BLADE_BAR x its length) where it is at
      `time`, a body behind it (the side it comes from, height BLADE_BODY x
      its length) and the area swept so far as a translucent quad.
    Plane cuts happen at once and are not drawn."""
    out: list[ToolPrimitive] = []
    for s in env.spheres:
        out.append(ToolPrimitive.sphere(s.centre, s.radius, OBSTACLE_COLOR))
    for b in env.boxes:
        out.append(ToolPrimitive.box(b.centre, b.half_extents, color=OBSTACLE_COLOR))
    planes = env.planes[1:] if env.ground is not None else env.planes
    if planes and bounds is not None:
        lo, hi = (np.asarray(x, np.float64) for x in bounds)
        centre = 0.5 * (lo + hi)
        half = PLANE_EXTENT * max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
        for pl in planes:
            n = np.asarray(pl.normal, np.float64)
            n = n / np.linalg.norm(n)
            c = centre - ((centre - np.asarray(pl.point, np.float64)) @ n) * n
            t1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 0.0, 1.0])
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(n, t1)
            out.append(ToolPrimitive.quad(c - half * (t1 + t2), 2 * half * t1, 2 * half * t2, OBSTACLE_COLOR,
                                          PLANE_ALPHA))
    for pr in env.probes:
        out.append(ToolPrimitive.sphere(pr.position(time), pr.radius, TOOL_COLOR))
    handle = env.grab_handle() if hasattr(env, "grab_handle") else None
    if handle is not None:
        pos, radius = handle
        out.append(ToolPrimitive.sphere(pos, HANDLE_SCALE * radius, TOOL_COLOR))
    for cut in env.cuts:
        if cut.is_blade:
            out.extend(blade_primitives(cut, time))
    return out


def blade_primitives(cut, time: float) -> list[ToolPrimitive]:
    """A blade cut drawn at `time` (empty outside its time window)."""
    end = cut.time + max(cut.duration, 0.0)
    if time < cut.time - 1e-9 or time > end + BLADE_LINGER + 1e-9:
        return []
    reach = 1.0 if cut.duration <= 0 else min(max((time - cut.time) / cut.duration, 0.0), 1.0)
    a, b = np.asarray(cut.point, np.float64), np.asarray(cut.blade_end, np.float64)
    sweep = np.asarray(cut.sweep, np.float64)
    edge = b - a
    length = float(np.linalg.norm(edge))
    shift = reach * sweep
    out = [ToolPrimitive.capsule(a + shift, b + shift, BLADE_BAR * length, TOOL_COLOR)]
    back = -(sweep - (sweep @ edge) / (edge @ edge) * edge)  # away from where it goes, across the edge
    nb = float(np.linalg.norm(back))
    if nb > 0:
        out.append(ToolPrimitive.quad(a + shift, edge, BLADE_BODY * length * back / nb, BLADE_COLOR))
    if reach > 0:
        out.append(ToolPrimitive.quad(a, edge, shift, SWEEP_COLOR, SWEEP_ALPHA))
    return out


def simulation_tools(sim, *, bounds=None) -> list[ToolPrimitive]:
    """environment_tools of a Simulation at its current time (`bounds`: the
    objects' (lo, hi), for planes; default their rest positions' box). A
    simulation-like object without an environment gives none."""
    env = getattr(sim, "env", None)
    if env is None:
        return []
    if bounds is None and (env.planes[1:] if env.ground is not None else env.planes):
        x = sim.model.host_rest_position
        bounds = (x.min(0), x.max(0))
    return environment_tools(env, float(sim.time), bounds=bounds)
