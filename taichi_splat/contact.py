"""Contact stage: ground, static obstacles, kinematic tools, pins, grabbing, and
collisions between pieces through cluster-sphere proxies (METHOD.md section 6)."""
import dataclasses

import numpy as np
import taichi as ti

from . import runtime
from .errors import InputError
from .field_io import load_fields

MAX_OBSTACLES = 32
MAX_PROBES = 8
# State.contact: what held a splat last substep. Both anchor its piece's placement;
# an attachment (pin, grabber) also shapes its piece's bending fit (match_piece).
HELD_BY_CONTACT, HELD_BY_ATTACHMENT = 1, 2


@dataclasses.dataclass
class Plane:
    point: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 1.0, 0.0)


@dataclasses.dataclass
class Sphere:
    centre: tuple = (0.0, 0.0, 0.0)
    radius: float = 1.0


@dataclasses.dataclass
class Box:
    """Axis-aligned box."""
    centre: tuple = (0.0, 0.0, 0.0)
    half_extents: tuple = (0.5, 0.5, 0.5)


@dataclasses.dataclass
class Probe:
    """A kinematic sphere moving through keyframes (time, position), linearly interpolated."""
    radius: float
    keyframes: list  # [(t, (x, y, z)), ...] sorted by t

    def position(self, t: float) -> np.ndarray:
        times = np.array([k[0] for k in self.keyframes], np.float64)
        pos = np.array([k[1] for k in self.keyframes], np.float64)
        return np.array([np.interp(t, times, pos[:, d]) for d in range(3)])


@dataclasses.dataclass
class Grabber:
    """Attach the splats within `radius` of `point` at time `start`, move them along
    `keyframes` (time, position of the handle), release at `end`."""
    point: tuple
    radius: float
    start: float
    end: float
    keyframes: list


@dataclasses.dataclass
class Cut:
    """A cut at `time`: along a plane through `point` (or a disk of `radius` on it,
    0 = the whole plane); or, with `blade_end` and `sweep`, by a blade whose edge
    runs from `point` to `blade_end` and moves by `sweep` over `duration` seconds
    (0: at once), cutting the surface the edge sweeps as it goes."""
    time: float
    point: tuple
    normal: tuple | None = None
    radius: float = 0.0
    blade_end: tuple | None = None
    sweep: tuple | None = None
    duration: float = 0.0

    def __post_init__(self):
        problem = cut_problem(self.point, self.normal, self.radius, self.blade_end, self.sweep, self.duration)
        if problem:
            raise InputError(f"cut at time {self.time}: {problem}")

    @property
    def is_blade(self) -> bool:
        return self.blade_end is not None


def cut_problem(point, normal, radius, blade_end, sweep, duration) -> str | None:
    """What is wrong with a cut's keys (None when nothing): the one check that scene
    files and Cut objects share."""
    blade = blade_end is not None or sweep is not None
    if blade == (normal is not None):
        return "needs either 'normal' (a plane cut) or both 'blade_end' and 'sweep' (a blade cut), not both"
    if blade:
        if blade_end is None or sweep is None:
            return "a blade cut needs both 'blade_end' and 'sweep'"
        if radius > 0:
            return f"'radius' = {radius} applies to plane cuts only; a blade cuts what its edge sweeps"
        edge = np.subtract(np.asarray(blade_end, np.float64), np.asarray(point, np.float64))
        sweep = np.asarray(sweep, np.float64)
        cross = float(np.linalg.norm(np.cross(edge, sweep)))
        if not (np.isfinite(cross) and cross > 1e-3 * np.linalg.norm(edge) * np.linalg.norm(sweep) > 0):
            return (f"blade_end - point = {tuple(edge.tolist())} and sweep = {tuple(sweep.tolist())} "
                    f"must be non-zero and not (nearly) parallel")
    else:
        if not np.linalg.norm(np.asarray(normal, np.float64)) > 0:
            return f"normal = {tuple(normal)} must be non-zero"
        if duration > 0:
            return f"'duration' = {duration} applies to blade cuts only; a plane cut happens at once"
    return None


@ti.data_oriented
class Environment:
    """Everything that is not an object: ground, obstacles, tools."""

    def __init__(self, *, ground: float | None = 0.0, planes=(), spheres=(), boxes=(), probes=(),
                 grabbers=(), cuts=(), piece_collisions: bool = True):
        for name, items in (("planes", planes), ("spheres", spheres), ("boxes", boxes)):
            if len(items) > MAX_OBSTACLES:
                raise InputError(f"environment.{name}: at most {MAX_OBSTACLES}, got {len(items)}")
        if len(probes) > MAX_PROBES:
            raise InputError(f"tools.probes: at most {MAX_PROBES}, got {len(probes)}")
        runtime.ensure_init()
        self.grab_version = 0  # bumped when a grab begins or ends
        self.ground = ground
        self.planes, self.spheres, self.boxes = list(planes), list(spheres), list(boxes)
        if ground is not None:
            self.planes.insert(0, Plane((0.0, float(ground), 0.0), (0.0, 1.0, 0.0)))
        self.probes, self.grabbers, self.cuts = list(probes), list(grabbers), list(cuts)
        self.piece_collisions = piece_collisions
        # Obstacles.
        self.plane_point = ti.Vector.field(3, ti.f32, MAX_OBSTACLES)
        self.plane_normal = ti.Vector.field(3, ti.f32, MAX_OBSTACLES)
        self.sphere_data = ti.Vector.field(4, ti.f32, MAX_OBSTACLES)
        self.box_centre = ti.Vector.field(3, ti.f32, MAX_OBSTACLES)
        self.box_half = ti.Vector.field(3, ti.f32, MAX_OBSTACLES)
        self.n_planes, self.n_spheres, self.n_boxes = len(self.planes), len(self.spheres), len(self.boxes)
        self.counts = ti.field(ti.i32, 4)  # planes, spheres, boxes, probes: read by contact_splat
        # Kinematic probes: position, velocity (set per substep), radius.
        self.probe_pos = ti.Vector.field(3, ti.f32, MAX_PROBES)
        self.probe_vel = ti.Vector.field(3, ti.f32, MAX_PROBES)
        self.probe_radius = ti.field(ti.f32, MAX_PROBES)
        self.handle = ti.Vector.field(3, ti.f32, ())
        self.handle_vel = ti.Vector.field(3, ti.f32, ())
        self.grab_count = ti.field(ti.i32, ())
        self._grab_active = False
        self._scripted_grab = None
        self._snap_handle = False  # scripted grabbers give the handle per substep
        self.grab_started = False
        self._obstacles = self._obstacle_arrays()  # checked now, loaded with the tools (reset)

    def _obstacle_arrays(self) -> list:
        pp = np.zeros((MAX_OBSTACLES, 3), np.float32)
        pn = np.zeros((MAX_OBSTACLES, 3), np.float32)
        for i, p in enumerate(self.planes):
            nrm = np.asarray(p.normal, np.float64)
            if not np.linalg.norm(nrm) > 0:
                raise InputError(f"environment.planes[{i}].normal must be non-zero")
            pp[i], pn[i] = p.point, nrm / np.linalg.norm(nrm)
        sd = np.zeros((MAX_OBSTACLES, 4), np.float32)
        for i, sph in enumerate(self.spheres):
            sd[i] = (*sph.centre, sph.radius)
        bc = np.zeros((MAX_OBSTACLES, 3), np.float32)
        bh = np.zeros((MAX_OBSTACLES, 3), np.float32)
        for i, b in enumerate(self.boxes):
            bc[i], bh[i] = b.centre, b.half_extents
        return [(self.plane_point, pp), (self.plane_normal, pn), (self.sphere_data, sd), (self.box_centre, bc),
                (self.box_half, bh)]

    def attach(self, model, state):
        """Bind to a model/state (called by Simulation) and allocate per-splat tool data."""
        self.model, self.state = model, state
        n = model.n
        self.grab_offset = ti.Vector.field(3, ti.f32, n)
        self.grabbed = ti.field(ti.i32, n)
        self.dropped = ti.field(ti.i32, n)
        self.reset()

    def reset(self):
        self._grab_active = False
        self._scripted_grab = None
        self._snap_handle = False
        n = self.model.n
        load_fields([(self.grabbed, np.zeros(n, np.int32)), (self.dropped, np.zeros(n, np.int32)),
                     (self.counts, [self.n_planes, self.n_spheres, self.n_boxes, len(self.probes)]),
                     (self.probe_radius, [p.radius for p in self.probes] + [0.0] * (MAX_PROBES - len(self.probes))),
                     (self.grab_count, 0), *self._obstacles])
        self._probe_prev = [p.position(0.0) for p in self.probes]

    def field_bytes(self):
        from .model import _field_bytes
        return _field_bytes(self)

    # ------------------------------------------------------------------ tools from the host
    def update_tools(self, t: float, h: float):
        """Move probes and scripted grabbers to their positions at time t + h."""
        if self.probes:
            pos = np.zeros((MAX_PROBES, 3), np.float32)
            vel = np.zeros((MAX_PROBES, 3), np.float32)
            for i, p in enumerate(self.probes):
                pos[i] = p.position(t + h)
                vel[i] = (pos[i] - p.position(t)) / h
            load_fields([(self.probe_pos, pos), (self.probe_vel, vel)])
        for g in self.grabbers:
            if g.start <= t < g.end and self._scripted_grab is not g:
                self.grab(np.asarray(g.point, np.float32), g.radius, -1)
                self._scripted_grab = g
                self._snap_handle = True
            if self._scripted_grab is g:
                if t >= g.end:
                    self.release_grab()
                    self._scripted_grab = None
                    self._snap_handle = False
                else:
                    self.move_grab(Probe(0.0, g.keyframes).position(t + h))

    def grab(self, centre, radius: float, obj: int) -> int:
        """Attach splats within radius of centre (of object obj, or any if obj < 0)."""
        self.grab_version += 1  # what is held changed (elastic.py refactors its matrix)
        self.handle[None] = ti.Vector(np.asarray(centre, np.float32))
        self.handle_vel[None] = ti.Vector([0.0, 0.0, 0.0])
        self._handle_target = np.asarray(centre, np.float32)
        self._handle_np = np.asarray(centre, np.float32)  # host copy: no read-back per substep
        self._grab_radius = float(radius)
        self.grab_count[None] = 0
        self._attach_grab(float(radius), int(obj))
        self._grab_active = True
        self.grab_started = True  # the solver expresses the offsets in the material's frame
        return int(self.grab_count[None])

    def move_grab(self, point):
        """Where the handle should be; it moves there at the next substep."""
        if self._grab_active:
            self._handle_target = np.asarray(point, np.float32)

    def grab_handle(self):
        """(position, grab radius) of the grab handle while a grab is active, else None
        (host values: no read-back; the renderer draws the handle there)."""
        if not self._grab_active:
            return None
        return np.asarray(self._handle_np, np.float64), self._grab_radius

    def release_grab(self):
        self.grab_version += 1
        self.grabbed.fill(0)
        self._grab_active = False

    def drop_splats(self, ids: np.ndarray):
        d = self.dropped.to_numpy()
        d[ids] = 1
        self.dropped.from_numpy(d)

    @ti.kernel
    def _attach_grab(self, radius: ti.f32, obj: ti.i32):
        for i in range(self.model.n):
            offset = self.state.position[i] - self.handle[None]
            if offset.norm() <= radius and (obj < 0 or self.model.object_id[i] == obj):
                self.grabbed[i] = 1
                self.grab_offset[i] = offset
                self.grab_count[None] += 1

    # ------------------------------------------------------------------ per substep
    def move_handle(self, h: float, remaining: int = 1):
        """Before a substep: the grab handle covers 1/remaining of the way to its
        target (`remaining` substeps, this one included, are left in the frame), so
        a frame's move is spread evenly over its substeps."""
        if self._grab_active:
            old = self._handle_np
            step = (self._handle_target - old) / (1 if self._snap_handle else max(int(remaining), 1))
            self._handle_np = (old + step).astype(np.float32)
            self.handle_vel[None] = ti.Vector((step / h).astype(np.float32))
            self.handle[None] = ti.Vector(self._handle_np)

    def resolve_pieces(self, h: float):
        """After a substep: fractured pieces push apart through their cluster proxies."""
        if self.piece_collisions and self.state.n_pieces > 1:
            spread = runtime.parallel_spread(self.model.k)
            self.push_apart_pieces(spread)
            self.apply_piece_push(h)

    @ti.func
    def _bounce(self, v, n, vel_surface, restitution, friction):
        """Velocity after contact with a surface of normal n moving at vel_surface."""
        rel = v - vel_surface
        vn = rel.dot(n)
        if vn < 0:
            vt = rel - vn * n
            vt_norm = vt.norm()
            keep = 0.0
            if vt_norm > 1.0e-12:
                keep = ti.max(0.0, 1.0 - friction * (1.0 + restitution) * (-vn) / vt_norm)
            rel = vt * keep - restitution * vn * n
        return rel + vel_surface

    @ti.func
    def contact_splat(self, i, o, x, v, x_prev, h, turn):
        """Position and velocity of splat i (object o) after contact with obstacles
        and probes, pins, grabbing, and whether it is held (by an obstacle, a pin
        or a grabber: these anchor its piece's fit; a moving probe only pushes);
        called by the solver's per-splat pass. x_prev: its position before the
        substep of length h; turn: the rotation of the material around it since
        it was grabbed (Solver.splat_turn), used only if it is grabbed."""
        e, mu = self.model.obj_restitution[o], self.model.obj_friction[o]
        start = x
        zero = ti.Vector([0.0, 0.0, 0.0])
        n_planes, n_spheres, n_boxes, n_probes = self.counts[0], self.counts[1], self.counts[2], self.counts[3]
        for p in range(n_planes):
            d = (x - self.plane_point[p]).dot(self.plane_normal[p])
            if d < 0:
                x -= d * self.plane_normal[p]
                v = self._bounce(v, self.plane_normal[p], zero, e, mu)
        for k in range(n_spheres):
            c = ti.Vector([self.sphere_data[k][0], self.sphere_data[k][1], self.sphere_data[k][2]])
            r = self.sphere_data[k][3]
            off = x - c
            dist = off.norm()
            if dist < r:
                nrm = off / ti.max(dist, 1.0e-12) if dist > 1.0e-12 else ti.Vector([0.0, 1.0, 0.0])
                x = c + nrm * r
                v = self._bounce(v, nrm, zero, e, mu)
        for b in range(n_boxes):
            local = x - self.box_centre[b]
            half = self.box_half[b]
            inside = ti.abs(local[0]) < half[0] and ti.abs(local[1]) < half[1] and ti.abs(local[2]) < half[2]
            if inside:
                # Leave through the nearest face.
                axis = 0
                depth = half[0] - ti.abs(local[0])
                for a in ti.static(range(1, 3)):
                    da = half[a] - ti.abs(local[a])
                    if da < depth:
                        depth, axis = da, a
                nrm = ti.Vector([0.0, 0.0, 0.0])
                nrm[axis] = 1.0 if local[axis] >= 0 else -1.0
                x += depth * nrm
                v = self._bounce(v, nrm, zero, e, mu)
        held = HELD_BY_CONTACT if (x - start).norm_sqr() > 0 else 0
        for k in range(n_probes):
            off = x - self.probe_pos[k]
            r = self.probe_radius[k]
            dist = off.norm()
            if dist < r:
                nrm = off / ti.max(dist, 1.0e-12) if dist > 1.0e-12 else ti.Vector([0.0, 1.0, 0.0])
                x = self.probe_pos[k] + nrm * r
                v = self._bounce(v, nrm, self.probe_vel[k], 0.0, mu)
        if self.state.pinned[i]:
            x = self.state.pin_target[i]
            v = zero
            held = HELD_BY_ATTACHMENT
        if self.grabbed[i]:
            # The handle holds the splat at its offset, turned as the material
            # around it turns (`turn`): a grabbed patch swings and bends with the
            # body instead of keeping its orientation (a kink at its rim).
            target = self.handle[None] + turn @ self.grab_offset[i]
            v = (target - x_prev) / h
            x = target
            held = HELD_BY_ATTACHMENT
        if self.dropped[i]:  # stays where it was cut: neither moved nor moving
            x = x_prev
            v = zero
        return x, v, held

    @ti.kernel
    def push_apart_pieces(self, spread: ti.i32):
        """Cluster-sphere proxies of different pieces that overlap push apart (Jones et al.
        2016). A pair pushes only when closer than both the proxy reach and its rest
        distance, so neighbours separated by a cut or a crack do not spring apart.
        Each cluster gathers its own push (no atomics: deterministic)."""
        k = self.model.k
        for t in range(k * spread):  # spread: see runtime.parallel_spread
            a = t // spread
            push = ti.Vector([0.0, 0.0, 0.0])
            if t % spread == 0 and self.state.cluster_offset[a + 1] > self.state.cluster_offset[a]:
                for b in range(k):
                    if self.state.piece[a] != self.state.piece[b] and \
                            self.state.cluster_offset[b + 1] > self.state.cluster_offset[b]:
                        d = self.state.cm[a] - self.state.cm[b]
                        dist = d.norm()
                        reach = ti.min(self.state.proxy_radius[a] + self.state.proxy_radius[b],
                                       (self.state.rest_cm[a] - self.state.rest_cm[b]).norm())
                        if dist < reach and dist > 1.0e-9:
                            push += 0.5 * (reach - dist) * d / dist
            if t % spread == 0:
                self.state.cluster_push[a] = push

    @ti.kernel
    def apply_piece_push(self, h: ti.f32):
        for i in range(self.model.n):
            push = ti.Vector([0.0, 0.0, 0.0])
            wsum = 0.0
            for jj in range(self.state.splat_mem_offset[i], self.state.splat_mem_offset[i + 1]):
                j = self.state.splat_mem[jj]
                if self.state.mem_active[j]:
                    push += self.state.mem_weight[j] * self.state.cluster_push[self.state.mem_cluster[j]]
                    wsum += self.state.mem_weight[j]
            if wsum > 0 and push.norm() > 0:
                push /= wsum
                n = push / push.norm()
                v = self.state.velocity[i]
                vn = v.dot(n)
                if vn < 0:
                    v -= vn * n
                self.state.position[i] += push
                self.state.velocity[i] = v
