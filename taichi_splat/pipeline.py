"""Whole jobs: render a scene to MP4/PNG, simulate and export PLY frames."""
from pathlib import Path

import numpy as np

from . import geometry
from .errors import InputError
from .field_io import read_fields
from .geometry.clips import world_clips
from .health import HealthGuard
from .scene import BuiltScene
from .sink import Mp4Sink, MultiSink, PngSequenceSink, Progress


class SceneRenderer:
    """Draws a built scene's current state: splat objects with the splat
    rasteriser, point objects (the baseline) with the point renderer, composited
    by depth; with `draw_tools` (default: the scene's render.draw_tools) the
    probes, grab handle, blades and obstacles too (render/overlays.py). With
    draw = "mesh" the objects' skinned source meshes (skinning.py) are drawn
    instead of the splats (render/mesh.py), with the same camera, floor and tools."""

    def __init__(self, built: BuiltScene, resolution=None, supersample: int | None = None,
                 draw_tools: bool | None = None, draw: str = "splats", skinning: str = "splats"):
        from .render import PointRenderer, Shading, SplatRenderer
        cfg = built.config
        w, h = resolution or built.resolution
        env = cfg["environment"]
        ground = env["ground"] if (env["ground_enabled"] and cfg["render"]["checker_floor"]) else None
        # The floor's checker and fade follow the objects' size: the same look in any unit of length.
        x, ids = built.sim.model.host_rest_position, built.sim.model.host_object
        size = max(max(float(np.ptp(x[ids == o], axis=0).max()) for o in np.unique(ids)), 1e-9)
        shading = Shading(background=cfg["render"]["background"], ground_y=ground,
                          checker_size=0.25 * size, ground_fade=30.0 * size)
        sim = built.sim
        self.sim, self.camera = sim, built.camera
        self.draw_tools = bool(cfg["render"]["draw_tools"] if draw_tools is None else draw_tools)
        self.bounds = built.bounds  # the objects' rest box: where planes are drawn
        ss = supersample or cfg["render"]["supersample"]
        if draw not in ("splats", "mesh"):
            raise InputError(f"draw {draw!r}: allowed: splats, mesh")
        self.mesh = None
        if draw == "mesh":
            from .render.mesh import MeshRenderer
            from .skinning import Skinning
            self.skinning = Skinning(sim, mode=skinning)
            faces = sum(len(self.skinning.meshes[o][1]) for o in self.skinning.objects)
            self.mesh = MeshRenderer(w, h, 3 * faces, faces, supersample=ss, shading=shading)
            self.splats = self.mesh  # what the viewer and callers read the image from
            self.points = None
            return
        self.splats = SplatRenderer(w, h, sim.num_splats, supersample=ss, shading=shading)
        m = sim.model
        is_points = np.array([b.primitive == "points" for b in m.bodies])[m.host_object]
        self.point_ids = np.flatnonzero(is_points)
        self.gaussians = capture_renderer(sim, w, h, shading)
        if self.gaussians is not None:  # the opaque pass draws the rest, from axes without the captures'
            import taichi as ti
            self._masked = tuple(ti.Vector.field(3, ti.f32, shape=m.n) for _ in range(2))
            self._hidden = ti.field(ti.i32, shape=m.n)
            self._hidden.from_numpy((self.gaussians.drawn.to_numpy()[:m.n] != 0).astype(np.int32))
        self.points = None
        if len(self.point_ids):
            self.points = PointRenderer(w, h, len(self.point_ids), point_size=1, shading=shading)
            hide_point_primitives(sim, self.point_ids)

    def tools(self) -> list:
        """The tool and obstacle primitives of the current frame (none when hidden)."""
        from .render.overlays import simulation_tools
        return simulation_tools(self.sim, bounds=self.bounds) if self.draw_tools else []

    def render(self) -> np.ndarray:
        if self.mesh is not None:
            return self.render_mesh()
        fields = self.sim.render_fields()
        tools = self.tools()
        self.splats.set_tools(tools)
        front = self.splats
        if self.gaussians is None:
            self.splats.render(self.camera, *fields, **self.sim.shading_fields())
            image = self.splats.to_numpy()
        else:
            from .render.gaussians import masked_axes
            pos, au, av, nrm, n = fields[0], fields[1], fields[2], fields[3], fields[-1]
            masked_axes(au, av, self._hidden, *self._masked, n)
            self.splats.render(self.camera, pos, *self._masked, *fields[3:], **self.sim.shading_fields())
            self.gaussians.render(self.camera, pos, au, av, nrm, background=self.splats.to_numpy(),
                                  background_depth=self.splats.depth_numpy())
            image = self.gaussians.to_numpy()
            front = self.gaussians
        if self.points is None:
            return image
        ids = self.point_ids
        x, n, col = (a[ids] for a in read_fields((self.sim.state.position, self.sim.state.normal, self.sim.model.color)))
        self.points.set_tools(tools)  # both draw them: each image is right where its objects are nearer
        self.points.render(self.camera, x, n, col)
        pimg = self.points.to_numpy()
        nearer = self.points.depth_numpy() < front.depth_numpy()
        image[nearer] = pimg[nearer]
        return image


    def render_mesh(self) -> np.ndarray:
        """The skinned meshes of all pieces, one triangle list."""
        pieces = self.skinning.pieces()
        bodies = self.sim.model.bodies
        starts = np.cumsum([0] + [len(p.vertices) for p in pieces])
        cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros((0,) + shape)  # noqa: E731
        vertices = cat([p.vertices for p in pieces], (3,))
        normals = cat([p.normals for p in pieces], (3,))
        faces = cat([p.faces + s for p, s in zip(pieces, starts)], (3,)).astype(np.int32)
        colors = cat([np.tile(bodies[p.object].color, (len(p.faces), 1)) for p in pieces], (3,))
        inside = cat([np.tile(bodies[p.object].interior_color, (len(p.faces), 1)) for p in pieces], (3,))
        self.mesh.set_tools(self.tools())
        self.mesh.render(self.camera, vertices, normals, faces, colors, inside)
        return self.mesh.to_numpy()


def capture_renderer(sim, width: int, height: int, shading):
    """A GaussianRenderer for the scene's captures drawn as captured (None: there are none)."""
    m = sim.model
    bodies = [(o, b) for o, b in enumerate(m.bodies) if b.gaussians is not None and b.look == "captured"]
    if not bodies:
        return None
    from .render.gaussians import GaussianRenderer
    k = max(b.gaussians.sh.shape[1] for _, b in bodies)
    rel = np.zeros((m.n, 3))
    opacity = np.zeros(m.n)
    sh = np.zeros((m.n, k, 3), np.float32)
    drawn = np.zeros(m.n, np.int32)
    for o, b in bodies:
        lo, hi = m.splat_start[o], m.splat_start[o + 1]
        g = b.gaussians
        rel[lo:hi], opacity[lo:hi] = g.rel_scales, g.opacity
        sh[lo:hi, :g.sh.shape[1]] = g.sh
        drawn[lo:hi] = 2 if g.two_d else 1
    renderer = GaussianRenderer(width, height, m.n)
    renderer.shading = shading
    renderer.set_gaussians(m.host_tangent_u, m.host_tangent_v, m.host_normal, m.host_radius, rel, opacity, sh, drawn)
    return renderer


def hide_point_primitives(sim, ids) -> None:
    """Point primitives have no extent: zero their splat axes so the splat
    rasteriser skips them (the point renderer draws them)."""
    for field in (sim.state.axis_u, sim.state.axis_v):
        axes = field.to_numpy()
        axes[ids] = 0.0
        field.from_numpy(axes)


def render_scene(built: BuiltScene, *, output: str | None = None, frames_dir: str | None = None,
                 quiet: bool = False, write_mp4: bool = True, verbose: bool = False, draw: str = "splats") -> dict:
    """Simulate and render every frame; MP4 (atomic: complete or absent) and/or PNGs.
    `verbose` passes ffmpeg's own messages through; `draw`: "splats" or "mesh"
    (the skinned source meshes)."""
    out_path = output or built.output
    if write_mp4 and out_path and not str(out_path).lower().endswith(".mp4"):
        raise InputError(f"render output {out_path!r}: must be an .mp4 path (use --frames-dir for PNG frames)")
    sinks = []
    if write_mp4 and out_path:
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(Mp4Sink(out_path, fps=built.fps, verbose=verbose))
    if frames_dir:
        sinks.append(PngSequenceSink(frames_dir))
    if not sinks:
        raise InputError("render: nothing to write (give an MP4 path or a frames directory)")
    renderer = SceneRenderer(built, draw=draw)
    guard = health_guard(built)
    sink = MultiSink(*sinks)
    progress = Progress(built.frames, label="frames", quiet=quiet)
    with sink:
        for frame in range(built.frames):
            if frame > 0:
                built.sim.step(1)
                guard.check(frame)
            sink.write(renderer.render())
            progress.update()
    progress.finish()
    return {"frames": built.frames, "resets": guard.resets, "mp4": out_path if write_mp4 else None, "frames_dir": frames_dir,
            "splats": built.sim.num_splats, "pieces": built.sim.n_pieces}


def health_guard(built: BuiltScene) -> HealthGuard:
    sc = built.config["scene"]
    return HealthGuard(built.sim, max_speed=sc["max_speed"], policy=sc["on_divergence"])


EXPORT_FORMATS = ("splats", "3dgs", "2dgs")


def simulate_export(built: BuiltScene, steps: int, export_dir: str | None, every: int = 1,
                    quiet: bool = False, fmt: str = "splats", mesh_out: str | None = None,
                    skinning: str = "splats") -> dict:
    """Run `steps` frames; every `every`-th writes all splats as one PLY (atomically)
    into `export_dir` (the project's splat layout, or standard 3DGS / 2DGS Gaussians:
    export_state_gaussians), and/or the skinned source meshes (skinning.py) into
    `mesh_out`: one USD stage (.usd/.usda/.usdc, complete or absent) or one OBJ per
    step in a folder (mesh_export.py)."""
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"--format {fmt!r}: allowed: {', '.join(EXPORT_FORMATS)}")
    if steps < 0:
        raise InputError(f"--steps must be >= 0, got {steps}")
    if every < 1:
        raise InputError(f"--every must be >= 1, got {every}")
    sim = built.sim
    m = sim.model
    if export_dir:
        Path(export_dir).mkdir(parents=True, exist_ok=True)
    meshes = writer = None
    if mesh_out:
        from .mesh_export import mesh_writer
        from .skinning import Skinning
        meshes = Skinning(sim, mode=skinning)
        writer = mesh_writer(mesh_out, built.fps)
    progress = Progress(steps, label="steps", quiet=quiet)
    guard = health_guard(built)
    written = []
    try:
        for step in range(steps + 1):
            if step > 0:
                sim.step(1)
                guard.check(step)
                progress.update()
            if step % every == 0:
                if export_dir:
                    path = Path(export_dir) / f"step_{step:06d}.ply"
                    if fmt == "splats":
                        export_state_ply(sim, path)
                    else:
                        export_state_gaussians(sim, path, two_d=fmt == "2dgs")
                    written.append(str(path))
                if writer is not None:
                    writer.write(step, meshes.pieces())
    except BaseException:
        if writer is not None and hasattr(writer, "abort"):
            writer.abort()  # no partial stage is left
        raise
    mesh_files = writer.close() if writer is not None else []
    progress.finish()
    return {"steps": steps, "resets": guard.resets, "files": written, "mesh_files": mesh_files,
            "pieces": sim.n_pieces, "splats": m.n}


def export_state_ply(sim, path) -> None:
    s, m = sim.state, sim.model
    frames = sim.frames()
    u, v, n = frames["axis_u"], frames["axis_v"], frames["normal"]
    radius = np.linalg.norm(u, axis=1)
    clip_normals, clip_offsets = world_clips(u, v, m.host_clip)  # the disks' clips, as deformed
    x, colors = read_fields((s.position, m.color))
    splats = geometry.Splats(x, n, u / np.maximum(radius, 1e-30)[:, None],
                             v / np.maximum(np.linalg.norm(v, axis=1), 1e-30)[:, None], radius,
                             colors=colors, cluster_ids=own_clusters(sim),
                             clip_normals=clip_normals, clip_offsets=clip_offsets)
    geometry.write_splats_ply(path, splats, extra={"object": m.host_object.astype(np.int32),
                                                   "piece": np.asarray(s.splat_pieces(), np.int32)})


def state_gaussians(sim, two_d: bool = False):
    """Every object's Gaussians now (captures.Capture, 3DGS or 2DGS): a capture's own
    (covariance F Sigma F^T of each disk's local deformation, SH turned by its
    rotation), a sampled object's disks as flat Gaussians of its colour."""
    from . import captures
    m = sim.model
    frames = sim.frames()
    x = sim.state.position.to_numpy()
    turn = None  # rigid objects: F is the splat's rotation (the drawn frames also follow contact's nudges)
    rests = []
    for o, body in enumerate(m.bodies):
        lo, hi = m.splat_start[o], m.splat_start[o + 1]
        rest = body.gaussians if body.gaussians is not None else captures.disk_gaussians(m.host_color[lo:hi])
        rests.append(captures.with_layout(rest, two_d))
    degree = max(captures.sh_degree_of(r.sh.shape[1]) for r in rests)
    parts = []
    for o, rest in enumerate(rests):
        lo, hi = m.splat_start[o], m.splat_start[o + 1]
        sl = slice(lo, hi)
        t1, t2, r = m.host_tangent_u[sl], m.host_tangent_v[sl], m.host_radius[sl]
        # the disks' own frames (t1, t2, their plane's normal): the shading normals may lean off the planes
        n0 = m.bodies[o].splats.plane_normals
        u, v = frames["axis_u"][sl], frames["axis_v"][sl]
        n = np.cross(u, v)  # gaussians_from_frames takes it to unit length
        if m.bodies[o].material.mode == "rigid":
            if turn is None:
                turn = captures.quaternion_matrices(sim.state.rotation.to_numpy().astype(np.float64))
            rot = turn[sl]
            u, v, n = (np.einsum("nij,nj->ni", rot, a) for a in (t1 * r[:, None], t2 * r[:, None], n0))
        parts.append(captures.gaussians_from_frames(x[sl], u, v, n, t1, t2, n0, r,
                                                    captures.with_sh_degree(rest, degree)))
    return captures.concatenate(parts)


def export_state_gaussians(sim, path, two_d: bool = False) -> None:
    """One standard 3DGS (2DGS) PLY of the whole state (state_gaussians), written atomically."""
    from . import captures
    captures.write_capture(path, state_gaussians(sim, two_d))


def own_clusters(sim) -> np.ndarray:
    """First live cluster of every splat (-1 when it has none)."""
    mem_splat, mem_cluster = sim.state.active_memberships()
    own = np.full(sim.model.n, -1, np.int32)
    own[mem_splat[::-1]] = mem_cluster[::-1]
    return own
