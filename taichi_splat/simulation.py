"""The public simulation object: bodies + environment + solver, stepping, cuts, grabs and read-back."""
import warnings

import numpy as np
import taichi as ti

from . import runtime
from .contact import Environment, cut_problem
from .errors import InputError
from .model import Body, Model
from .render.frames import fit_normal_gradients
from .solver import Solver, plane_separates
from .solver.constants import CONVERGE_ITERATIONS, ROTATION_ITERATIONS, SPLAT_ROTATION_ITERATIONS
from .state import State


class Simulation:
    """Bodies + environment + solver: the public simulation object."""

    def __init__(self, bodies: list[Body], env: Environment | None = None, *, dt: float = 1 / 60,
                 substeps: int = 4, gravity=(0.0, -9.81, 0.0), orphans: str = "reattach", seed: int = 0,
                 auto_substeps: bool = True):
        runtime.ensure_init()
        if not (np.isfinite(dt) and 0 < dt <= 1.0):
            raise InputError(f"dt: {dt!r} is out of range; allowed: (0, 1]")
        if not (isinstance(substeps, (int, np.integer)) and 1 <= substeps <= 1000):
            raise InputError(f"substeps: {substeps!r} is out of range; allowed: integers 1..1000")
        if orphans not in ("reattach", "drop", "free"):
            raise InputError(f"orphans: {orphans!r}; allowed: reattach, drop, free")
        self.model = Model(bodies)
        self.state = State(self.model)
        self.env = env or Environment()
        self.env.attach(self.model, self.state)
        from .elastic import Elastic  # elastic.py builds on the solver's kernels
        self.elastic = Elastic(self.model, self.state, self.env, bodies, seed=seed)
        self.solver = Solver(self.model, self.state, self.env, self.elastic)
        self.dt, self.substeps = float(dt), int(substeps)
        self.gravity = gravity
        if auto_substeps and self.elastic.active:
            # Stiff physical objects need shorter substeps to vibrate at their own
            # frequency (elastic.substeps_for): raised here, once, for this dt.
            needed = self.elastic.substeps_for(self.dt, self.substeps)
            if needed > self.substeps:
                warnings.warn(f"substeps: {self.substeps} raised to {needed} per frame for the stiffness of "
                              "the physical material (so that it vibrates at its own frequency; "
                              "scene.auto_substeps = false keeps the number given)", stacklevel=2)
            self.substeps = needed
        self._fracturing = any(b.material.fracture > 0 for b in bodies)
        self.orphans = orphans
        self.fracture_enabled = True
        self.time = 0.0
        self.steps = 0
        self._pending_cuts = sorted(self.env.cuts, key=lambda cut: cut.time)
        self._blades = []  # [cut, fraction of its sweep done] of blade cuts under way
        self._converge = True  # next substep iterates the rotations to convergence
        self._cluster_spread = runtime.parallel_spread(self.model.k)
        self._state_version = 0      # bumped by every substep, reset and outside state change: the
        self._gradients_fitted = -1  # normal gradients are refitted only when it has moved on
        self._frames_behind = 0      # substeps since the splat frames were formed (form_frames)

    # ------------------------------------------------------------------ stepping
    @property
    def gravity(self) -> np.ndarray:
        return self._gravity_np

    @gravity.setter
    def gravity(self, value) -> None:
        self._gravity_np = np.asarray(value, np.float32).reshape(3)
        self._gravity = tuple(float(g) for g in self._gravity_np)  # scalars: vector kernel args are slow

    @property
    def num_splats(self) -> int:
        return self.model.n

    @property
    def n_pieces(self) -> int:
        """Connected cluster groups over all objects (an intact object counts 1)."""
        return self.state.n_pieces

    def open_objects(self) -> list[bool]:
        """Per object: its surface is open (an open mesh, or cut or torn since
        the last reset), so its inside can show."""
        opened = self.state.host_open_surface
        return [bool(opened[self.model.host_object == o].any()) for o in range(self.model.n_objects)]

    def body_pieces(self) -> list[int]:
        """Number of pieces of every object."""
        labels = self.state.host_cluster_piece
        live = np.bincount(self.state.host_mem_cluster, minlength=self.model.k) > 0
        obj = self.model.host_cluster_object
        return [len(np.unique(labels[live & (obj == o)])) for o in range(self.model.n_objects)]

    def step(self, n: int = 1) -> None:
        """Advance n frames of length dt, each in `substeps` substeps. The splat
        frames (what is drawn) are not formed here: reading them forms them
        (form_frames), so frames nobody draws or exports cost nothing."""
        h = self.dt / self.substeps
        for _ in range(n):
            for s in range(self.substeps):
                self._substep(h, self.substeps - s)
            self.steps += 1

    def form_frames(self) -> None:
        """Form the splat frames (rotations, ellipse axes, normals: the state's
        `rotation`, `axis_u`, `axis_v`, `normal`) from the last substep's goals, if
        a substep has run since they were last formed. Everything that reads
        them here calls it (render_fields, shading_fields, frames, export); code
        that reads those fields itself calls it first."""
        if self._frames_behind:
            # Warm-started from the last formed frame: allow more iterations when
            # many substeps have passed since (the extraction stops once converged).
            self.solver.form_frames(SPLAT_ROTATION_ITERATIONS if self._frames_behind <= SPLAT_ROTATION_ITERATIONS
                                    else CONVERGE_ITERATIONS)
            self._frames_behind = 0

    def frames(self) -> dict[str, np.ndarray]:
        """The splat frames now: axis_u, axis_v (world semi-axes), normal (N x 3 each)."""
        self.form_frames()
        return self.state.frames()

    def _substep(self, h: float, remaining: int = 1) -> None:
        while self._pending_cuts and self._pending_cuts[0].time <= self.time + 1e-9:
            cut = self._pending_cuts.pop(0)
            if cut.is_blade:
                self._blades.append([cut, 0.0])
            else:
                self.cut_plane(cut.point, cut.normal, cut.radius)
        self._advance_blades(h)
        self.env.update_tools(self.time, h)
        self._express_new_grab()
        self.env.move_handle(h, remaining)
        fracture = self.fracture_enabled and self._fracturing
        self.model.set_substep(h)
        self.solver.substep(h, CONVERGE_ITERATIONS if self._converge else ROTATION_ITERATIONS, self._cluster_spread,
                            *self._gravity, int(fracture))
        self._frames_behind += 1
        self._converge = False
        self.env.resolve_pieces(h)
        self.time += h
        self._state_version += 1
        if fracture and self.state.topology_dirty[None]:  # reading the flag syncs: only when it can be set
            self.refresh_topology()

    def reset(self) -> None:
        self.state.reset()
        self.env.reset()
        self.elastic.reset()
        self.time, self.steps = 0.0, 0
        self._pending_cuts = sorted(self.env.cuts, key=lambda cut: cut.time)
        self._blades = []
        self._converge = True
        self._state_version += 1
        self._frames_behind = 0   # the state's reset put the frames at rest

    def converge_rotations(self) -> None:
        """After the state was set from outside: re-centre the clusters on the new
        positions and iterate their rotations to convergence at the next substep
        (last step's rotations are no warm start then)."""
        self.state.recentre()
        self._converge = True
        self._state_version += 1

    # ------------------------------------------------------------------ topology
    def cut_plane(self, point, normal, radius: float = 0.0) -> int:
        """Cut now along a plane (or a disk of `radius` on it). Returns memberships removed."""
        normal = np.asarray(normal, np.float32)
        norm = float(np.linalg.norm(normal))
        if not norm > 0:
            raise InputError("cut.normal must be a non-zero vector")
        zero = ti.Vector([0.0, 0.0, 0.0])
        removed = self.solver.cut_memberships(ti.Vector(np.asarray(point, np.float32)),
                                              ti.Vector(normal / norm), float(radius), zero, zero, 0)
        removed += self.elastic.cut(lambda x, c: plane_separates(x, c, point, normal / norm, radius))
        if removed:
            self.refresh_topology(cut=(np.asarray(point, np.float64), normal / norm))
        return int(removed)

    def cut_blade(self, start, end, sweep) -> int:
        """Cut now what a blade edge from `start` to `end` sweeps when it moves by
        `sweep` (the parallelogram start + s (end - start) + u sweep, 0 <= s, u <= 1).
        Returns memberships removed. Each call rebuilds the memberships' rest data
        when it cuts (tens of ms for tens of thousands of memberships)."""
        start, end, sweep = (np.asarray(a, np.float64).reshape(3) for a in (start, end, sweep))
        problem = cut_problem(start, None, 0.0, end, sweep, 0.0)
        if problem:
            raise InputError(f"cut blade: {problem}")
        edge = end - start
        normal = np.cross(edge, sweep)
        normal /= np.linalg.norm(normal)
        ee, es, ss = edge @ edge, edge @ sweep, sweep @ sweep
        gram = ee * ss - es * es  # float64 here: the kernel only takes dot products
        f32 = lambda a: ti.Vector(np.asarray(a, np.float32))  # noqa: E731
        dual_edge, dual_sweep = (ss * edge - es * sweep) / gram, (ee * sweep - es * edge) / gram
        removed = self.solver.cut_memberships(f32(start), f32(normal), 0.0, f32(dual_edge), f32(dual_sweep), 1)
        removed += self.elastic.cut(lambda x, c: plane_separates(x, c, start, normal, 0.0, (dual_edge, dual_sweep)))
        if removed:
            self.refresh_topology(cut=(start, normal))
        return int(removed)

    def _advance_blades(self, h: float) -> None:
        """Blade cuts under way cut everything their edge has swept so far (not only
        this substep's band: a membership that moved into the trail is cut too)."""
        for blade in list(self._blades):
            cut, done = blade
            reach = 1.0 if cut.duration <= 0 else min(1.0, (self.time + h - cut.time) / cut.duration)
            if reach > done:
                self.cut_blade(cut.point, cut.blade_end, reach * np.asarray(cut.sweep, np.float64))
                blade[1] = reach
            if reach >= 1.0:
                self._blades.remove(blade)

    def set_fracture(self, enabled: bool) -> None:
        self.fracture_enabled = bool(enabled)

    def refresh_topology(self, cut=None) -> None:
        """Rebuild memberships after fracture or a cut (point, unit normal); handle
        splats left in no cluster."""
        self.form_frames()  # from the goals matched with the memberships and pieces they were matched on
        lost = np.bincount(self.model.host_object[self.state.host_mem_splat], minlength=self.model.n_objects)
        mem_splat, mem_cluster = self.state.active_memberships()
        lost -= np.bincount(self.model.host_object[mem_splat], minlength=self.model.n_objects)
        self.state.open_objects(np.flatnonzero(lost > 0))  # a cut or tear opens the surface
        n = self.model.n
        orphan = np.bincount(mem_splat, minlength=n) == 0
        if orphan.any():
            mem_splat, mem_cluster = self._place_orphans(np.flatnonzero(orphan), mem_splat, mem_cluster, cut)
        self.state.upload_memberships(mem_splat, mem_cluster)
        if self.orphans == "drop" and orphan.any():
            self.env.drop_splats(np.flatnonzero(np.bincount(mem_splat, minlength=n) == 0))

    def _place_orphans(self, orphans, mem_splat, mem_cluster, cut=None):
        """Re-attach orphans to the nearest live cluster of their object on their
        side of the cut that orphaned them (policy 'reattach'); otherwise leave them free."""
        if self.orphans != "reattach":
            return mem_splat, mem_cluster
        x = self.state.position.to_numpy().astype(np.float64)
        cm = self.state.cm.to_numpy().astype(np.float64)
        live = np.bincount(mem_cluster, minlength=self.model.k) > 0
        obj_s, obj_c = self.model.host_object, self.model.host_cluster_object
        side_ok = np.ones((len(orphans), self.model.k), bool)
        if cut is not None:
            p, nrm = cut
            side_ok = (((x[orphans] - p) @ nrm) >= 0)[:, None] == (((cm - p) @ nrm) >= 0)[None, :]
        d = np.linalg.norm(x[orphans, None, :] - cm[None, :, :], axis=2)
        d[~(live[None, :] & side_ok & (obj_c[None, :] == obj_s[orphans, None]))] = np.inf
        best = np.argmin(d, axis=1)
        ok = np.isfinite(d[np.arange(len(orphans)), best])
        return (np.concatenate([mem_splat, orphans[ok]]), np.concatenate([mem_cluster, best[ok]]))

    # ------------------------------------------------------------------ tools
    def grab_begin(self, splat_id: int, world_point=None, radius: float | None = None) -> int:
        """Attach the splats near splat `splat_id` (within radius) to a handle."""
        x = self.state.position.to_numpy()
        if not (0 <= splat_id < self.model.n):
            raise InputError(f"grab: splat id {splat_id} out of range [0, {self.model.n})")
        centre = x[splat_id] if world_point is None else np.asarray(world_point, np.float32)
        if radius is None:
            radius = 3.0 * float(np.median(self.model.host_radius[self.model.host_radius > 0])
                                 if (self.model.host_radius > 0).any() else 0.05)
        obj = self.model.host_object[splat_id]
        count = self.env.grab(centre, radius, obj)
        self._express_new_grab()
        return count

    def _express_new_grab(self) -> None:
        if self.env.grab_started:
            self.env.grab_started = False
            self.solver.express_grab_offsets()

    def grab_move(self, world_point) -> None:
        self.env.move_grab(np.asarray(world_point, np.float32))

    def grab_end(self) -> None:
        self.env.release_grab()

    # ------------------------------------------------------------------ read back
    def positions(self) -> np.ndarray:
        return self.state.positions()

    def render_fields(self):
        """The renderer's positional inputs: centres, axes, normals, colours,
        interior colours and the splat count (``SplatRenderer.render``); the frames
        are formed first."""
        self.form_frames()
        return (self.state.position, self.state.axis_u, self.state.axis_v, self.state.normal,
                self.model.color, self.state.interior_color, self.model.n)

    def shading_fields(self) -> dict:
        """The renderer's keyword inputs: Phong-splatting normal gradients fitted
        to the current frame (refitted only once the state has moved on, so a
        paused viewer redraws without it), which splats lie on an open surface, and
        the disks' clip lines (a coarse mesh's disks stop at its face edges)."""
        self.form_frames()
        if self._gradients_fitted != self._state_version:
            fit_normal_gradients(self.state.position, self.state.axis_u, self.state.axis_v, self.state.normal,
                                 self.model.shading_neighbours, self.state.normal_du, self.state.normal_dv, self.model.n)
            self._gradients_fitted = self._state_version
        return {"normal_gradients": (self.state.normal_du, self.state.normal_dv), "open_splats": self.state.open_surface,
                "clips": self.model.clip}

    def momentum(self) -> np.ndarray:
        """Linear momentum of everything that moves: splats and the interior samples."""
        return (self.model.host_mass[:, None] * self.state.velocities().astype(np.float64)).sum(0) \
            + self.elastic.interior_momentum()

    def field_bytes(self) -> dict[str, int]:
        out = {f"model.{k}": v for k, v in self.model.field_bytes().items()}
        out.update({f"state.{k}": v for k, v in self.state.field_bytes().items()})
        out.update({f"solver.{k}": v for k, v in self.solver.field_bytes().items()})  # its per-substep scratch
        out.update({f"env.{k}": v for k, v in self.env.field_bytes().items()})
        out.update({f"elastic.{k}": v for k, v in self.elastic.field_bytes().items()})
        return out

    def memory_bytes(self) -> int:
        return int(sum(self.field_bytes().values()))


__all__ = ["Simulation"]
